"""A product built by the arms on the physics path, in-process: what is arm-built, what is scripted, what fails.

`arcell bench build [-- --product case_study_1] [--seed S] [--json FILE] [--cache DIR]`

The sequence planner's order (its ROS-free core, SequencePlanner, with the node's parameters) is repaired
for one jig and given Algorithm 1's fixing plan exactly as the scenario does (arcell.cell.scenario's
_execution_plan); the executor runs it with ``ExecParams(insertion="skill")`` over ``DirectPort`` on a
``sim.Cell`` with friction grasps (``grasp_model: friction``) and parts colliding through convex pieces
(``part_collision: pieces``): nothing joined, fastened or read from the simulator on the way in. Each pick
aims at the pose the hand-eye look measured (arcell.cell.locator.PocketLocator: the camera arm's camera over
the part's tray pocket, the part's mesh matched to its silhouette); a part the look does not find is not
picked. ``--no-locator``: the picks take the presented tray pose instead (the ``tray_truth`` shortcut).
``--solver-iterations N``: the physics solver's iterations a step (default SOLVER_ITERATIONS, 1000; pybullet's 50 is
faster, and lets thin and light parts turn in the friction grasp).

Prints per step: the part, method (arm / scripted), the skill's insertion outcome, the seated depth, the
error at the end (mm / deg, the simulator's truth: scoring only), the peak contact force, the shortcuts
it used and the note; then the ``arm_built`` / ``scripted`` / ``failed`` counts (RunReport.summary) and
the wall time, and ``arm_built_but_tray_truth``: the steps that succeeded with no shortcut but the pick's
tray pose. ``--json FILE`` writes ``{"product", "seed", "summary", "steps": [...], "wall_s"}``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

# the physics solver's most iterations a step (sim.params.CellParams.solver_iterations). At pybullet's 50 the friction
# grasps let light or thin parts sink into the pads and turn in them: motor_plate_bolts' plate ended 1.31 deg off
# on the motor, a 2.35 g pair of bolts squeezed at 40 N slipped out of the fingers; at 1000: 0.40 deg, and the bolts held
SOLVER_ITERATIONS = 1000


def build(product_name: str, seed: int = 0, cache: str = "", locator: bool = True,
          cell_feasible: bool = False, solver_iterations: int = SOLVER_ITERATIONS) -> dict:
    """Plan and build ``product_name`` on the physics path; the run's figures as a dict (see the module doc)."""
    from arcell.cell.executor import DirectPort, ExecParams, Executor
    from arcell.cell.locator import PocketLocator
    from arcell.cell.report import RunReport
    from arcell.cell.scenario import _execution_plan, _export
    from arcell.planning.planner import SequencePlanner, SequencePlannerParams
    from sim.cell import Cell
    from sim.params import CellParams

    t0 = time.monotonic()
    planner = SequencePlanner(SequencePlannerParams(product=product_name, cell_feasible=cell_feasible))
    ok, msg = planner.plan(warm_start=False)
    if not ok:
        raise RuntimeError(f"the sequence planner found no plan for {product_name}: {msg}")
    folder = Path(tempfile.mkdtemp(prefix="arcell_build_"))
    product, meshes = _export(product_name, folder)
    order, dirs, info, fixing = _execution_plan(product, planner.data, [])
    report = RunReport(product=product_name, started=time.strftime("%Y-%m-%dT%H:%M:%S"))
    locate = None
    cell = Cell(CellParams(grasp_model="friction", part_collision="pieces", collision_cache=cache,
                           real_time=False, renderer="tiny", seed=seed,
                           solver_iterations=solver_iterations))
    try:
        port, params = DirectPort(cell), ExecParams(insertion="skill", seed=seed)
        locate = PocketLocator(port, product, lift=params.lift, camera_arm=params.camera_arm) if locator else None
        ex = Executor(port, product, meshes, params, locate=locate)
        fix_steps = fixing["steps"]
        report.steps.append(ex.start(order[0], fix_steps[0]))
        for k in range(1, len(order)):
            fstep = fix_steps[k - 1] if k - 1 < len(fix_steps) else None
            report.steps.append(ex.step(k, order[k], dirs[k], fstep))
        final = ex.final_errors()
        for st in report.steps:  # where the part is at the end counts, as in the scenario's verify phase
            if st.part in final:
                st.step_position_error_mm, st.step_angle_error_deg = st.position_error_mm, st.angle_error_deg
                st.position_error_mm, st.angle_error_deg = final[st.part]
                if st.success and (st.position_error_mm > ex.p.tolerance_mm or st.angle_error_deg > ex.p.tolerance_deg):
                    st.success = False
                    st.note = (st.note + "; " if st.note else "") + "outside tolerance at the end"
    finally:
        if locate is not None:
            locate.close()
        cell.close()
    steps = [{"index": s.index, "part": s.part, "direction": s.direction, "success": s.success, "method": s.method,
              "insertion": s.insertion, "seated_depth_mm": s.seated_depth_mm,
              "position_error_mm": s.position_error_mm, "angle_error_deg": s.angle_error_deg,
              "peak_contact_force_n": s.peak_contact_force_n, "shortcuts": [k.split(":", 1)[0] for k in s.shortcuts],
              "blocked_by": s.blocked_by, "pick_error_mm": s.pick_error_mm, "azimuth_error_deg": s.azimuth_error_deg,
              "located_by": (s.hand_eye or {}).get("source") if s.detected else None,
              "note": s.note} for s in report.steps]
    summary = report.summary()
    # with --no-locator every pick is tray_truth: the steps the arms did under physics apart from that one
    summary["arm_built_but_tray_truth"] = sum(1 for s in steps if s["success"] and set(s["shortcuts"]) <= {"tray_truth"})
    return {"product": product_name, "seed": seed, "solver_iterations": solver_iterations, "order": order, "directions": dirs, "repair": info,
            "summary": summary, "steps": steps, "wall_s": round(time.monotonic() - t0, 1)}


def _fmt(v, digits=1) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench build", description=__doc__.split("\n")[0])
    ap.add_argument("--product", default="case_study_1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default="", help="collision pieces cache folder ('': ~/.cache/arcell/collision)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--no-locator", action="store_true", help="the picks take the presented tray pose (tray_truth)")
    ap.add_argument("--cell-feasible", action="store_true",
                    help="plan with the sequence planner's cell_feasible (a sequence the two-finger hands can do)")
    ap.add_argument("--solver-iterations", type=int, default=SOLVER_ITERATIONS,
                    help="the physics solver's most iterations a step (sim.params.CellParams.solver_iterations)")
    a = ap.parse_args(argv)
    out = build(a.product, a.seed, a.cache, locator=not a.no_locator, cell_feasible=a.cell_feasible,
                solver_iterations=a.solver_iterations)
    print(f"{a.product}: order {' '.join(out['order'])} (seed {a.seed})")
    print(f"{'#':>2} {'part':<14} {'method':<8} {'insertion':<10} {'depth':>6} {'mm':>6} {'deg':>6} {'peak N':>7}  "
          f"shortcuts / note")
    for s in out["steps"]:
        print(f"{s['index']:>2} {s['part']:<14} {s['method'] + ('' if s['success'] else '!'):<8} "
              f"{s['insertion'] or '-':<10} {_fmt(s['seated_depth_mm']):>6} {_fmt(s['position_error_mm'], 2):>6} "
              f"{_fmt(s['angle_error_deg'], 2):>6} {_fmt(s['peak_contact_force_n']):>7}  "
              f"{','.join(s['shortcuts']) or '-'} | "
              + (f"pick {_fmt(s['pick_error_mm'], 2)} mm / {_fmt(s['azimuth_error_deg'], 2)} deg off (truth); "
                 if s["pick_error_mm"] is not None else "") + s["note"])
    sm = out["summary"]
    print(f"arm_built {sm['arm_built']}  scripted {sm['scripted']}  failed {sm['failed']}  of {sm['steps']} steps "
          f"('!': failed); by the arms under physics but for tray_truth: {sm['arm_built_but_tray_truth']}; "
          f"wall {out['wall_s']:.0f} s")
    if a.json:
        a.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
