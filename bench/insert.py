"""Compliant peg-in-hole insertion (arcell.cell.skills.insert) in the simulated cell, by physics only.

`arcell bench insert [-- --trials N] [--clearances 0.2,0.5,1.0] [--seed S] [--jobs J] [--json FILE] [--cache DIR]
[--solver-iterations N]`

Per trial (500 Hz physics): a 10 mm x 50 mm steel-like peg (20 g) is squeezed at 70 N by the left
Panda hand's fingers (grasp_model 'friction': no constraint holds it; a fixture holds the peg while
they close and lets go, the trial's set-up), at a random in-hand error of up to +-1 mm (each axis)
and +-2 deg (each tilt) from its nominal pose; a 40 x 40 x 25 mm block, anchored to the table, has a
blind bore 15 mm deep of diameter 10 mm + the diametral clearance, colliding through sim.collision
convex pieces; the peg's tip has a 0.5 mm x 45 deg lead-in chamfer (a chamfer on the bore would be cut
into slabs with 0.05 mm ledges that catch a peg's edge). The skill knows the planned bore entry and
the nominal tip offset, never the error. A trial succeeds when the simulator's truth (scoring only)
has the peg's tip within 1 mm of the bore bottom, its axis within the bore's tilt play + 0.5 deg of
the bore axis, touching the block, with no contact penetrating more than PENETRATION_SLOP.

Reports per clearance: success rate, mean insertion time (sim s, successful trials), peak measured
force, outcomes; and the real-time factor (sim s / wall s) over the contact-rich skill time.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

PEG_D, PEG_L, PEG_MASS = 0.010, 0.050, 0.02
CHAMFER = 0.0005  # m, 45 deg lead-in on the peg's tip
GRIP_FROM_TOP = 0.015  # m of the peg above the grasp target
BLOCK = (0.04, 0.04, 0.025)
BORE_DEPTH = 0.015
BLOCK_AT = np.array([0.5, 0.2, 0.0])
PENETRATION_SLOP = 0.0005  # m: deeper contact than this is interpenetration, not contact
PHYSICS_HZ = 500
GRIPPER_FORCE = 70.0  # N, the Franka hand's continuous force
PART_FRICTION = 0.3  # machined metal on metal


def block_mesh(bore_d: float):
    """The block, frame at its bottom centre, with a blind bore (a 128-gon, as CAD tessellates) from the top."""
    from sim.probes import bored_plate

    assert BLOCK[0] == BLOCK[1], "sim.probes makes square blocks"
    return bored_plate(bore_d, size=BLOCK[0], thickness=BLOCK[2], depth=BORE_DEPTH)


def peg_mesh():
    """The peg, frame at the centre of its tip face, z along it; the tip has a CHAMFER x 45 deg lead-in
    (convex: it collides through its exact hull)."""
    import trimesh

    a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    ring = np.column_stack([np.cos(a), np.sin(a)])
    r = PEG_D / 2
    pts = np.vstack([np.column_stack([ring * (r - CHAMFER), np.zeros(64)]),
                     np.column_stack([ring * r, np.full(64, CHAMFER)]),
                     np.column_stack([ring * r, np.full(64, PEG_L)])])
    return trimesh.convex.convex_hull(pts)


def _rot(rx: float, ry: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xy", [rx, ry]).as_matrix()
    return T


def trial(clearance_mm: float, rng: np.random.Generator, cache: str, pos_err: float = 0.001,
          tilt_err_deg: float = 2.0, params=None, solver_iterations: int = 50) -> dict:
    """One insertion; returns its outcome, the skill's result, the truth's verdict and timings."""
    import pybullet as p

    from arcell.cell.skills import CellArm, InsertParams, insert
    from arcell.frames import translation
    from sim.cell import Cell
    from sim.params import CellParams

    bore_d = PEG_D + clearance_mm * 1e-3
    cell = Cell(CellParams(renderer="tiny", physics_hz=PHYSICS_HZ, grasp_model="friction", part_collision="pieces",
                           collision_cache=cache, real_time=False, gripper_force=GRIPPER_FORCE,
                           part_friction=PART_FRICTION, solver_iterations=solver_iterations))
    try:
        cell.spawn_part("block", block_mesh(bore_d), translation(BLOCK_AT), mass=1.0)
        cell.anchor_part("block")
        top = BLOCK_AT + [0, 0, BLOCK[2]]
        # the hand, pointing down, 15 mm above the planned entry with the nominal peg
        down = np.diag([1.0, -1.0, -1.0, 1.0])
        tip_offset = PEG_L - GRIP_FROM_TOP
        down[:3, 3] = top + [0, 0, tip_offset + 0.012]
        cell.set_arm_positions("left", cell.arm_ik("left", down))
        cell.servo_ee("left", down)
        cell.step(200)
        # the peg at its nominal in-hand pose (tip down the ee z axis) and a random error of it
        err = translation(rng.uniform(-pos_err, pos_err, 3)) @ _rot(*np.radians(rng.uniform(-tilt_err_deg, tilt_err_deg, 2)))
        T_ee_peg = translation([0, 0, tip_offset]) @ np.diag([1.0, -1.0, -1.0, 1.0])
        cell.spawn_part("peg", peg_mesh(), cell.ee_pose("left") @ T_ee_peg @ err, mass=PEG_MASS)
        # a presentation fixture holds it while the fingers close, then lets go (trial set-up, not the skill)
        body = cell.body_id("peg")
        pos, quat = cell.client.getBasePositionAndOrientation(body)
        fix = cell.client.createConstraint(body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos,
                                           childFrameOrientation=quat)
        cell.set_gripper("left", True)
        cell.step(300)
        cell.client.removeConstraint(fix)
        cell.step(200)
        width = cell.gripper_width("left")
        held = cell.grasped_part("left") == "peg"
        T_in_hand = np.linalg.inv(cell.ee_pose("left")) @ cell.part_pose("peg")
        if not held:
            return {"outcome": "not_held", "success": False, "reason": "the fingers did not hold the peg"}
        t0, w0 = cell.time_s, time.perf_counter()
        res = insert(CellArm(cell, "left"), top, np.array([0.0, 0.0, -1.0]), tip_offset, params or InsertParams())
        wall = time.perf_counter() - w0
        sim_s = cell.time_s - t0
        truth = score(cell, top, bore_d)
        return {"outcome": res.outcome, "reason": res.reason, "skill_success": res.success,
                "success": bool(res.success and truth["ok"]), "truth": truth, "time_s": res.duration,
                "peak_force_n": res.peak_force, "depth_mm": res.depth * 1e3, "phases": res.phases,
                "gripper_width_mm": width * 1e3, "in_hand_err_mm": float(np.linalg.norm(
                    (T_in_hand[:3, 3] - T_ee_peg[:3, 3]) * 1e3)), "sim_s": sim_s, "wall_s": wall,
                "still_held": cell.grasped_part("left") == "peg"}
    finally:
        cell.close()


def score(cell, top: np.ndarray, bore_d: float) -> dict:
    """The simulator's truth about the peg against the bore (scoring only; the skill never reads it)."""
    T = cell.part_pose("peg")
    tip = T[:3, 3]
    tilt = math.degrees(math.acos(min(1.0, max(-1.0, float(T[2, 2])))))
    bottom = top[2] - BORE_DEPTH
    lateral = float(np.linalg.norm(tip[:2] - top[:2]))
    play = math.degrees(math.atan2(bore_d - PEG_D, BORE_DEPTH)) + 0.5
    cps = cell.client.getContactPoints(bodyA=cell.body_id("peg"), bodyB=cell.body_id("block"))
    pen = max([-cp[8] for cp in cps] + [0.0])
    ok = bool(abs(tip[2] - bottom) < 1e-3 and lateral < (bore_d - PEG_D) / 2 + 5e-4 and tilt < play and cps
              and pen <= PENETRATION_SLOP)
    return {"ok": ok, "tip_above_bottom_mm": (tip[2] - bottom) * 1e3, "lateral_mm": lateral * 1e3, "tilt_deg": tilt,
            "tilt_play_deg": play, "in_contact": bool(cps), "penetration_mm": pen * 1e3}


def _run(job: tuple) -> dict:
    clearance, seed, i, cache, iterations = job
    return trial(clearance, np.random.default_rng([seed, int(round(clearance * 1000)) + 10_000, i]), cache,
                 solver_iterations=iterations)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench insert", description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--clearances", default="0.2,0.5,1.0", help="diametral clearances, mm (comma separated)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=1, help="trials run in this many processes at once")
    ap.add_argument("--json", default=None, help="write the summary here")
    ap.add_argument("--cache", default=None, help="collision cache folder (default: a temporary one)")
    ap.add_argument("--solver-iterations", type=int, default=50,
                    help="the physics solver's most iterations a step (sim.params.CellParams.solver_iterations)")
    a = ap.parse_args(argv)
    clearances = [float(x) for x in a.clearances.split(",") if x.strip()]
    out: dict = {"clearance_mm": {}}
    skill_sim = skill_wall = 0.0
    w0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        cache = a.cache or tmp
        for c in clearances:  # cut each block once before the pool forks
            from sim.collision import DecompositionParams, decompose

            decompose(block_mesh(PEG_D + c * 1e-3), DecompositionParams(), cache_dir=cache)
        jobs = [(c, a.seed, i, cache, a.solver_iterations) for c in clearances for i in range(a.trials)]
        if a.jobs > 1:
            import importlib
            import multiprocessing as mp
            import sys

            # `arcell bench` loads this file under another name: the workers import it as bench.insert
            sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
            run = importlib.import_module("bench.insert")._run
            with mp.get_context("spawn").Pool(a.jobs) as pool:
                results = pool.map(run, jobs, chunksize=1)
        else:
            results = [_run(j) for j in jobs]
        for c in clearances:
            rows = [r for j, r in zip(jobs, results) if j[0] == c]
            for i, r in enumerate(rows):
                skill_sim += r.get("sim_s", 0.0)
                skill_wall += r.get("wall_s", 0.0)
                tr = r.get("truth", {})
                print(f"  {c:.1f} mm #{i:2d} {'OK  ' if r['success'] else 'FAIL'} {r['outcome']:10s} "
                      f"{r.get('time_s', 0):5.2f} s  {r.get('peak_force_n', 0):5.1f} N  tip "
                      f"{tr.get('tip_above_bottom_mm', float('nan')):6.2f} mm above bottom, "
                      f"{tr.get('lateral_mm', float('nan')):4.2f} mm off axis, tilt {tr.get('tilt_deg', float('nan')):4.2f} "
                      f"deg  {r['reason']}", flush=True)
            ok = [r for r in rows if r["success"]]
            out["clearance_mm"][f"{c:.1f}"] = {
                "trials": len(rows), "success_rate": len(ok) / len(rows),
                "mean_time_s": float(np.mean([r["time_s"] for r in ok])) if ok else None,
                "peak_force_n": float(max(r.get("peak_force_n", 0.0) for r in rows)),
                "outcomes": {k: sum(r["outcome"] == k for r in rows) for k in sorted({r["outcome"] for r in rows})},
                "skill_said_seated_truth_not": sum(bool(r.get("skill_success")) and not r["success"] for r in rows)}
    out["real_time_factor"] = skill_sim / skill_wall if skill_wall > 0 else None
    out["physics_hz"] = PHYSICS_HZ
    out["solver_iterations"] = a.solver_iterations
    out["wall_s"] = time.perf_counter() - w0
    for c, s in out["clearance_mm"].items():
        print(f"clearance {c} mm: {s['success_rate'] * 100:.0f} % of {s['trials']}, mean {s['mean_time_s'] or float('nan'):.2f} s, "
              f"peak {s['peak_force_n']:.1f} N  {s['outcomes']}")
    print(f"real-time factor during the skill: {out['real_time_factor']:.2f} (sim s / wall s per process, "
          f"{PHYSICS_HZ} Hz physics, no cameras); {out['wall_s']:.0f} s wall in all")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
