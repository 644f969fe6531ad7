"""`arcell bench sim`: real-time factor of the cell simulator with both arms moving at 240 Hz physics and
both cameras at 10 Hz, rendered frames per second at 640x480, peak RSS. Prints a table, writes nothing.

RTF = simulated seconds / wall seconds with the physics running flat out but never ahead of rendering:
every camera tick (10 Hz sim time per camera) is rendered, so the figure is the speed at which the node
can deliver both image streams at their full rate. Modes:
  inline   render in the physics process (what a plain Cell does)
  workers  one render process per camera mirroring the scene (what the cell_sim node does by default)
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

import numpy as np
import trimesh


def _scene(cell) -> None:
    box = trimesh.creation.box([0.04, 0.04, 0.06])
    box.apply_translation([0, 0, 0.03])
    cell.spawn_part("on_stage", box, cell.stage_top_pose() @ _tz(0.001), mass=0.2)
    cell.spawn_part("on_jig", trimesh.creation.cylinder(0.02, 0.07), cell.jig_top_pose() @ _tz(0.036), mass=0.3)
    for i in range(3):
        cell.spawn_part(f"tray_{i}", box, cell.tray_slot_pose(i) @ _tz(0.001), mass=0.1, rgba=[0.2, 0.6, 0.3, 1])
    cell.set_stage_angle(6.0)
    for k, arm in enumerate(("left", "right")):
        q0 = np.asarray(cell.params.arm_home)
        t = np.linspace(0.5, 30, 60)
        qs = q0 + 0.3 * np.sin(t[:, None] * (0.7 + 0.2 * k) + np.arange(7)[None, :]) * np.array([1, 0.5, 1, 0.5, 1, 0.5, 1])
        cell.follow_trajectory(arm, cell.arms[arm].joint_names, qs, t)


def _tz(z: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


THREADS = 0
MASK = True
_TCK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int | None = None) -> float:
    """CPU seconds (user + system) a process has used so far; this process when pid is None."""
    if pid is None:
        t = os.times()
        return t.user + t.system
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TCK


def run_mode(mode: str, params, seconds: float) -> dict:
    from sim.cell import Cell
    from sim.names import CAMERAS
    from sim.render_worker import RenderWorker, close_all

    cell = Cell(params, render_only=False)
    _scene(cell)
    cell.step(24)
    hz = params.physics_hz
    every = max(1, int(round(hz / params.camera_rate_hz)))
    workers = {}
    if mode == "workers":
        workers = {cam: RenderWorker(params, [cam], threads=THREADS) for cam in CAMERAS}
    frames = 0
    render_s = []
    n_steps = int(seconds * hz)
    physics_s = 0.0
    pids = [w._proc.pid for w in workers.values()]
    cpu0 = [_cpu_s()] + [_cpu_s(pid) for pid in pids]
    t0 = time.perf_counter()
    for k in range(n_steps):
        if k % every == 0:
            if mode == "inline":
                for cam in CAMERAS:
                    tr = time.perf_counter()
                    cell.render(cam, mask=MASK)
                    render_s.append(time.perf_counter() - tr)
                    frames += 1
            else:
                state, specs = cell.kinematic_state(), cell.part_specs()
                for w in workers.values():
                    if w.busy:  # the previous frame must be done before the next tick: wait for it
                        out = w.poll(timeout=30.0)
                        frames += len(out)
                        render_s += [f.render_s for f in out]
                    w.submit(cell.time_s, state, specs, 1, mask=MASK)
        tp = time.perf_counter()
        cell.step(1)
        physics_s += time.perf_counter() - tp
    for w in workers.values():
        if w.busy:
            out = w.poll(timeout=30.0)
            frames += len(out)
            render_s += [f.render_s for f in out]
    wall = time.perf_counter() - t0
    cpu = [b - a for a, b in zip(cpu0, [_cpu_s()] + [_cpu_s(pid) for pid in pids])]
    close_all(workers.values())
    cell.close()
    sim_s = n_steps / hz
    # CPU seconds per simulated second, whatever else the machine runs: n idle cores allow at most an RTF
    # of n / that (a ceiling, not a promise: the physics process waits for the frames it needs)
    cpu_total = sum(cpu) / sim_s
    return {"mode": mode, "sim_s": sim_s, "wall_s": wall, "rtf": sim_s / wall, "frames": frames,
            "cpu_per_sim_s": cpu_total, "rtf_ceiling_2_cores": 2.0 / cpu_total,
            "fps": frames / wall, "render_ms": 1000 * float(np.mean(render_s)) if render_s else float("nan"),
            "physics_ms_per_step": 1000 * physics_s / n_steps}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench sim", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per mode")
    ap.add_argument("--renderer", choices=["tiny", "egl", "both"], default="both")
    ap.add_argument("--modes", default="workers,inline", help="comma list of: workers, inline")
    ap.add_argument("--robot-visual", choices=["light", "full"], default="light")
    ap.add_argument("--threads", type=int, default=0, help="llvmpipe threads per render worker (0: default)")
    ap.add_argument("--no-mask", action="store_true", help="skip the ground-truth mask (gt_mask_every: 0)")
    args = ap.parse_args(argv)
    global THREADS, MASK
    THREADS = args.threads
    MASK = not args.no_mask

    from sim.params import CellParams

    renderers = ["egl", "tiny"] if args.renderer == "both" else [args.renderer]
    rows = []
    for r in renderers:
        for mode in args.modes.split(","):
            params = CellParams(renderer=r, robot_visual=args.robot_visual)
            res = run_mode(mode.strip(), params, args.seconds)
            res["renderer"] = r
            rows.append(res)
            print(f"  {r:4s} {res['mode']:7s} RTF {res['rtf']:.2f}", flush=True)
    peak_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    peak_children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print()
    print("cell simulator: both arms moving, 240 Hz physics, hand_eye + overhead at 10 Hz, 640x480, "
          f"robot_visual={args.robot_visual}, mask={'no' if args.no_mask else 'every frame'}")
    print(f"{'renderer':8s} {'mode':8s} {'sim s':>6s} {'wall s':>7s} {'RTF':>5s} {'frames':>6s} {'fps':>6s} "
          f"{'ms/frame':>8s} {'physics ms/step':>15s} {'CPU s/sim s':>11s} {'2-core ceiling':>14s}")
    for r in rows:
        print(f"{r['renderer']:8s} {r['mode']:8s} {r['sim_s']:6.1f} {r['wall_s']:7.2f} {r['rtf']:5.2f} {r['frames']:6d} "
              f"{r['fps']:6.1f} {r['render_ms']:8.1f} {r['physics_ms_per_step']:15.3f} {r['cpu_per_sim_s']:11.2f} "
              f"{r['rtf_ceiling_2_cores']:14.2f}")
    print(f"peak RSS: physics process {peak_self:.0f} MiB, largest render worker {peak_children:.0f} MiB")
    ok = any(r["rtf"] >= 1.0 for r in rows if r["mode"] == "workers")
    print(f"goal RTF >= 1.0 with workers: {'met' if ok else 'NOT met'} (load average now "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; '2-core ceiling' = the most RTF this CPU use allows on 2 idle cores)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
