"""Real CAD in (issue 15): a 30-part STEP assembly made in code imports and plans; target <= 30 s.

`arcell bench cad [--bolts N] [--units N] [--repeats N] [--json OUT]`
arcell.products.samples.make_bolted_plate: a plate with N tapped holes (washer + M5 bolt at
nominal size each: thread fits) and bearing units (housing, pressed bearing, collared shaft),
1 + 2 N + 3 units parts (default 10 and 3: 30 parts). Timed: STEP import (OpenCASCADE read,
tessellation at 0.02 mm, repair) and planning with params/sequence_planner.yaml (relations +
NSGA-II 100 x 10). Writing the STEP file is not timed. The best of ``--repeats`` is reported.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench cad", description=__doc__.splitlines()[0])
    ap.add_argument("--bolts", type=int, default=10)
    ap.add_argument("--units", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    import os

    from arcell.params import load
    from arcell.planning.planner import SequencePlannerParams, plan_product
    from arcell.planning.relations import RelationCache
    from arcell.products.cad import import_step
    from arcell.products.samples import make_bolted_plate, write_step

    params = load(SequencePlannerParams, "sequence_planner")
    with tempfile.TemporaryDirectory() as d:
        path = write_step(make_bolted_plate(args.bolts, args.units), Path(d) / "bolted_plate.step")
        size = path.stat().st_size
        best = None
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            product = import_step(path, repair=params.repair())
            t1 = time.perf_counter()
            plan = plan_product(product, params.ga(), tol=params.tolerances(), cache=RelationCache())
            t2 = time.perf_counter()
            row = {"parts": len(product.parts), "step_bytes": size, "import_s": t1 - t0,
                   "relations_s": plan.timing_s["relations"], "optimise_s": plan.timing_s["optimise"],
                   "total_s": t2 - t0, "feasible": plan.best.feasible,
                   "fits": sum(o["treatment"] == "fit" for o in plan.relations.overlaps),
                   "triangles": sum(len(p.mesh.faces) for p in product.parts)}
            if best is None or row["total_s"] < best["total_s"]:
                best = row
    best["cpu"] = f"{_cpu()}, {os.cpu_count()} CPUs"
    print(f"30-part STEP ({best['parts']} parts, {best['step_bytes'] / 1024:.0f} KiB, {best['triangles']} triangles, "
          f"{best['fits']} interference fits) on {best['cpu']}, best of {args.repeats}:")
    print(f"  import {best['import_s']:.2f} s + relations {best['relations_s']:.2f} s + NSGA-II "
          f"{params.generations} x {params.iterations} {best['optimise_s']:.2f} s = {best['total_s']:.2f} s "
          f"(target <= 30 s), {'feasible' if best['feasible'] else 'INFEASIBLE'}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(best, indent=1) + "\n")
    ok = best["feasible"] and best["total_s"] <= 30.0
    print("cad bench:", "OK" if ok else "over the target (see above)")
    return 0 if ok else 1
