"""`arcell bench memory`: the sequence planner's resident memory before and after failed plans.

The planner core (what the sequence_planner node runs in its worker thread, with the same
``release_memory`` after every plan) plans motor_plate_bolts, then products that fail:
a 100x-scaled mesh (one part) and the whole product read with the wrong units (x 1000), both refused
before any ray is cast, and the bolts scaled 30x (0.9 m: under the size limit, so their ray layers
are cast, about 1 GB) with the plate sunk into the motor, so the plan fails on that overlap after the
rays are cast; last, a plan of belt_drive cancelled half-way through NSGA-II (as the node's worker
cancels a plan when a new product comes). The target: RSS back within 20 % of its start after each.

`arcell bench memory [--json FILE]`
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _peak_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _scaled(folder: Path, part: str | None, factor: float, units: str | None = None, sink: bool = False) -> None:
    import trimesh
    import yaml

    spec = yaml.safe_load((folder / "product.yaml").read_text())
    for p in spec["parts"]:
        if part is None or p["id"] == part:
            mesh = folder / p["mesh"]
            m = trimesh.load(str(mesh))
            m.apply_scale(factor)
            m.export(str(mesh))
    if units:
        spec["units"] = units
    if sink:  # the plate sunk 20 mm into the motor: refused as interpenetrating, after the rays are cast
        spec["parts"][1]["pose"][2][3] = -20.0
    (folder / "product.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))


def main(argv: list[str]) -> int:
    import dataclasses
    import tempfile

    from arcell.planning.planner import SequencePlanner, SequencePlannerParams
    from arcell.planning.worker import PlanCancelled, release_memory
    from arcell.products import load_product, save_product

    ap = argparse.ArgumentParser(prog="arcell bench memory")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="arcell_bench_memory_"))
    core = SequencePlanner(SequencePlannerParams(product="motor_plate_bolts", generations=20, iterations=2))
    ok, msg = core.plan()
    release_memory()
    if not ok:
        print(msg)
        return 1
    start = _rss_mb()
    print(f"after a good plan of motor_plate_bolts: RSS {start:.0f} MB")
    cases = {"bolts mesh x100": ("bolts", 100.0, None, False), "units m on mm meshes (x1000)": (None, 1.0, "m", False),
             "bolts mesh x30 (0.9 m) and the plate sunk into the motor": ("bolts", 30.0, None, True)}
    rows = []
    for k, (name, (part, factor, units, sink)) in enumerate(cases.items()):
        folder = tmp / f"case{k}"
        save_product(load_product("motor_plate_bolts"), folder, units="mm")
        _scaled(folder, part, factor, units, sink)
        t = time.perf_counter()
        core.set_params(dataclasses.replace(core.params, product=str(folder)))
        ok, msg = core.plan(warm_start=True)
        release_memory()
        after = _rss_mb()
        row = {"case": name, "failed": not ok, "message": msg, "s": time.perf_counter() - t,
               "rss_after_mb": after, "peak_mb": _peak_mb(), "within_20pct": after <= 1.2 * start}
        rows.append(row)
        print(f"{name}: {'failed' if not ok else 'planned'} in {row['s']:.1f} s, RSS after {after:.0f} MB "
              f"({100 * (after / start - 1):+.0f} %), peak so far {row['peak_mb']:.0f} MB\n    {msg}")
    def cancel_half_way(phase: str, frac: float) -> None:
        if phase == "optimise" and frac >= 0.5:
            raise PlanCancelled("a new product")

    name = "belt_drive, cancelled half-way through NSGA-II"
    t = time.perf_counter()
    core.set_params(dataclasses.replace(core.params, product="belt_drive"))
    try:
        ok, msg = core.plan(progress=cancel_half_way)
    except PlanCancelled:
        ok, msg = False, "cancelled"
    release_memory()
    after = _rss_mb()
    rows.append({"case": name, "failed": not ok, "message": msg, "s": time.perf_counter() - t,
                 "rss_after_mb": after, "peak_mb": _peak_mb(), "within_20pct": after <= 1.2 * start})
    print(f"{name}: {msg} after {rows[-1]['s']:.1f} s, RSS after {after:.0f} MB ({100 * (after / start - 1):+.0f} %), "
          f"peak so far {rows[-1]['peak_mb']:.0f} MB")
    out = {"start_rss_mb": start, "cases": rows}
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0 if all(r["failed"] and r["within_20pct"] for r in rows) else 1
