"""Collision pieces that keep holes open (sim.collision): fidelity per part, cost, and the clearance drop test.

`arcell bench collision [PRODUCT ...] [--tol MM] [--cache DIR] [--json OUT]`
For every distinct part mesh of the products (default: case_study_1, motor_plate_bolts, belt_drive):
method, pieces, max deviation outside the part (mm), max gap (mm), volume ratio, seconds to cut
(the cache is bypassed unless --cache is given). Then the drop test of tests/unit/test_sim_collision.py
for 10.5 / 10.2 / 10.0 / 9.8 mm bores: where a 10 mm pin comes to rest.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def fidelity_table(products: list[str], tol: float, cache: str | None) -> list[dict]:
    from arcell.products import load_product
    from sim.collision import DecompositionParams, decompose, mesh_key

    rows, seen = [], set()
    p = DecompositionParams(tol=tol)
    for name in products:
        product = load_product(name)
        for part in product.parts:
            key = mesh_key(part.mesh, p)
            if key in seen:
                continue
            seen.add(key)
            t0 = time.perf_counter()
            f = decompose(part.mesh, p, cache_dir=cache).fidelity
            rows.append({"product": name, "part": part.id, **f.to_dict(), "wall_s": round(time.perf_counter() - t0, 2)})
            print(f"  {name:18s} {part.id:26s} {f.method:9s} {f.pieces:5d} pieces  {f.max_deviation_mm:6.3f} mm out  "
                  f"{f.max_gap_mm:6.3f} mm gap  volume x{f.volume_ratio:.4f}  {rows[-1]['wall_s']:6.1f} s", flush=True)
    return rows


def drop_test(bores_mm=(10.5, 10.2, 10.0, 9.8)) -> dict:
    from arcell.frames import translation
    from sim.cell import Cell
    from sim.params import CellParams
    from sim.probes import PLATE_T, bored_plate, pin

    out = {}
    with tempfile.TemporaryDirectory() as cache:
        for d in bores_mm:
            cell = Cell(CellParams(renderer="tiny", part_collision="pieces", collision_cache=cache))
            try:
                at = np.array([0.8, 0.2, 0.0])
                cell.spawn_part("plate", bored_plate(d * 1e-3), translation(at), mass=0.1)
                cell.step(120)
                cell.spawn_part("pin", pin(), translation(at + [0, 0, PLATE_T + 0.005]), mass=0.02)
                cell.step(480)
                z = float(cell.part_pose("pin")[2, 3] - cell.part_pose("plate")[2, 3])
            finally:
                cell.close()
            where = "through the bore" if z < 0.5 * PLATE_T else "on the plate"
            out[str(d)] = {"pin_bottom_above_plate_bottom_mm": round(z * 1000, 3), "rest": where}
            print(f"  bore {d:5.2f} mm, pin 10.00 mm: rests {where} ({z * 1000:.2f} mm)", flush=True)
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench collision", description=__doc__.splitlines()[0])
    ap.add_argument("products", nargs="*", default=["case_study_1", "motor_plate_bolts", "belt_drive"])
    ap.add_argument("--tol", type=float, default=0.05, help="how far a piece may reach outside its part, mm")
    ap.add_argument("--cache", help="collision cache folder (default: none, every part is cut afresh)")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = fidelity_table(args.products, args.tol * 1e-3, args.cache)
    total = time.perf_counter() - t0
    print(f"  {len(rows)} distinct parts cut in {total:.1f} s; max deviation "
          f"{max(r['max_deviation_mm'] for r in rows):.3f} mm, most pieces {max(r['pieces'] for r in rows)}")
    drop = drop_test()
    if args.json:
        args.json.write_text(json.dumps({"parts": rows, "total_s": round(total, 1), "drop": drop}, indent=2))
    return 0
