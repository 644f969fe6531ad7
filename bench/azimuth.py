"""The azimuth each pick aims at, in-process: how many presentations that need one are within the grasp's tolerance.

`arcell bench azimuth [-- --product belt_drive] [--layout pockets|random] [--seed S] [--json FILE]`

The scenario's plan (the sequence planner's core, repaired for one jig, Algorithm 1's fixing plan: as
arcell.cell.scenario's _execution_plan) executed by the scenario's executor (``ExecParams()``, the join path of
``make demo``; ``--layout`` sets ``tray_layout``) over ``DirectPort`` on a ``sim.Cell`` with cell_sim's
parameters. The overhead detector is stood in for (no trained net in-process): the presented position with
0.8 mm of noise (the demo's location error) and the orientation the holder was told (its nominal one, without
the jitter; with ``random`` the assembly orientation, azimuth unknown). Everything after that is the run's own:
the holder's turn to face the overhead camera (arcell.learning.tray.facing_yaw), the executor's hand-eye look
before the grasp and its scheduling (arcell.perception.hand_eye.look, the cell's hand-eye camera rendered).

Prints per presentation that needs an azimuth: the part, its fold about the vertical, how the azimuth was
found, its error against the presented pose (scoring only) and why it was not looked at; then the report's
``detection.azimuth`` figures (arcell.cell.scenario._azimuth_figures) and the wall time.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

NOISE_MM = 0.8  # the stand-in's mean location error (the belt_drive demo's 0.76-0.94 mm)


class StandInLocator:
    """Locate (arcell.cell.executor) for the bench: the overhead look stood in for, the hand-eye look real."""

    def __init__(self, port, product, seed: int = 0):
        from arcell.perception.hand_eye import ShadedTemplates

        self.port, self.product = port, product
        self.rng = np.random.default_rng(seed + 1000)
        self.nominal: dict[str, np.ndarray] = {}
        self.azimuth_unknown: set[str] = set()
        self.hand_eye_looks: list[dict] = []
        self.shaded = ShadedTemplates()

    def presentation_yaw(self, part_id, R_world, slot_pose) -> float:
        from arcell.frames import rot_z
        from arcell.learning import tray

        _K, T_cam = self.port.camera("overhead")
        turn = tray.facing_yaw(self.product.part(part_id).mesh.vertices, R_world, np.asarray(slot_pose)[:3, 3],
                               T_cam[:3, 3])
        self.nominal[part_id] = rot_z(turn)[:3, :3] @ np.asarray(R_world, float)
        self.azimuth_unknown.discard(part_id)
        return turn

    def presented_in_area(self, part_id, R_world, lo, hi) -> None:
        self.nominal[part_id] = np.asarray(R_world, float)
        self.azimuth_unknown.add(part_id)

    def turned(self, part_id, angle) -> None:
        from arcell.frames import rot_z

        if part_id in self.nominal:
            self.nominal[part_id] = rot_z(angle)[:3, :3] @ self.nominal[part_id]

    def __call__(self, part_id, slot, T_tray, look=0):
        xy = np.asarray(T_tray, float)[:2, 3] + self.rng.normal(0.0, NOISE_MM / 1.2533e3, 2)  # Rayleigh mean
        return xy, {"R": self.nominal[part_id].copy(),
                    "azimuth": "unknown" if part_id in self.azimuth_unknown else "nominal"}

    def hand_eye(self, part_id, T_believed, fold, move_camera, toward_xy):
        from arcell.perception import hand_eye as he

        mesh = self.product.part(part_id).mesh
        T, info = he.look(mesh.vertices, mesh.faces, T_believed, fold, lambda: self.port.camera("hand_eye"),
                          lambda: self.port.image("hand_eye"), move_camera, toward_xy, shaded=self.shaded,
                          search_deg=180.0 if part_id in self.azimuth_unknown else 20.0)
        self.hand_eye_looks.append({"part": part_id, "refined": T is not None,
                                    **{k: info[k] for k in ("why", "iou", "turn_deg") if k in info}})
        return T, info

    def close(self) -> None:
        self.shaded.close()


def run(product_name: str = "belt_drive", layout: str = "pockets", seed: int = 0) -> dict:
    """Plan and execute ``product_name`` with the stand-in overhead look; the run's azimuth figures (a dict)."""
    from arcell.cell.executor import DirectPort, ExecParams, Executor
    from arcell.cell.scenario import _azimuth_figures, _execution_plan, _export
    from arcell.params import PARAMS_DIR, load
    from arcell.planning.planner import SequencePlanner, SequencePlannerParams
    from sim.cell import Cell
    from sim.params import CellParams

    t0 = time.monotonic()
    planner = SequencePlanner(SequencePlannerParams(product=product_name))
    ok, msg = planner.plan(warm_start=False)
    if not ok:
        raise RuntimeError(f"the sequence planner found no plan for {product_name}: {msg}")
    product, meshes = _export(product_name, Path(tempfile.mkdtemp(prefix="arcell_azimuth_")))
    order, dirs, _info, fixing = _execution_plan(product, planner.data, [])
    import dataclasses

    cp = dataclasses.replace(load(CellParams, "cell_sim", PARAMS_DIR / "cell_sim.yaml"), real_time=False,
                             renderer="tiny", seed=seed)
    cell = Cell(cp)
    locate = None
    try:
        port = DirectPort(cell)
        locate = StandInLocator(port, product, seed)
        ex = Executor(port, product, meshes, ExecParams(tray_layout=layout, seed=seed), locate=locate)
        fix_steps = fixing["steps"]
        ex.set_plan(order, dirs, fix_steps)
        steps = [ex.start(order[0], fix_steps[0])]
        for k in range(1, len(order)):
            steps.append(ex.step(k, order[k], dirs[k], fix_steps[k - 1] if k - 1 < len(fix_steps) else None))
    finally:
        if locate is not None:
            locate.close()
        cell.close()
    looked = [s for s in steps if s.looks]
    return {"product": product_name, "layout": layout, "seed": seed, "order": order,
            "azimuth": _azimuth_figures(looked), "hand_eye_looks": locate.hand_eye_looks,
            "steps_ok": sum(1 for s in steps if s.success), "steps": len(steps),
            "per_step": [{"part": s.part, "fold": s.azimuth_fold, "azimuth": s.azimuth,
                          "error_deg": s.azimuth_error_deg, "pick_error_mm": s.pick_error_mm,
                          "arm_hold": s.arm_hold, "why": (s.hand_eye or {}).get("why"),
                          "success": s.success, "note": s.note, "position_error_mm": s.position_error_mm,
                          "angle_error_deg": s.angle_error_deg} for s in steps],
            "wall_s": round(time.monotonic() - t0, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench azimuth", description=__doc__.split("\n")[0])
    ap.add_argument("--product", default="belt_drive")
    ap.add_argument("--layout", default="pockets", choices=("pockets", "random"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    out = run(a.product, a.layout, a.seed)
    print(f"{a.product} ({a.layout}, seed {a.seed}): order {' '.join(out['order'])}")
    print(f"{'part':<22} {'fold':>4} {'azimuth':<10} {'error deg':>9}  hold  why not looked / note")
    for s in out["per_step"]:
        if s["error_deg"] is None:
            continue
        print(f"{s['part']:<22} {s['fold']:>4} {s['azimuth'] or '-':<10} {s['error_deg']:>9.2f}  "
              f"{'yes ' if s['arm_hold'] else '-   '}  {s['why'] or ''}")
    az = out["azimuth"]
    print(f"needing an azimuth: {az['needing_azimuth']}, within {az['tolerance_deg']} deg: "
          f"{az.get('within_tolerance')}; hand_eye {az['hand_eye']}, nominal {az['nominal']}, "
          f"unknown {az['unknown']}; hand-eye error {az.get('hand_eye_error_deg')}; "
          f"pick position {az.get('pick_position_error_mm')}")
    print(f"steps at their pose: {out['steps_ok']}/{out['steps']}; wall {out['wall_s']} s")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
