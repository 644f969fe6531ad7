"""`arcell bench collect`: throughput of the whole collection loop and closed loop vs fixed sweep.

The loop: arm through the viewpoint patterns, stage turns, physics, rendering 640x480 in two render
worker processes (both cores), the marker annotator on every frame, coverage bookkeeping. Runs the
fixed sweep (every viewpoint x orientation) and the closed loop (next-best view until every
(viewpoint, azimuth sector) bin holds --per-bin kept frames) on the same object; reports images/s
and how many frames each needed for full coverage.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def _run(db, label: str, plan: str, orientations: int, per_bin: int, workers: int) -> dict:
    from arcell.perception.collection import CollectionParams, Collector

    p = CollectionParams(plan=plan, orientations=orientations, per_bin=per_bin, workers=workers)
    with Collector(db, p) as col:
        t0 = time.perf_counter()
        rep = col.run([label])[0]
        wall = time.perf_counter() - t0
    d = rep.as_dict()
    d.update(plan=plan, workers=workers, wall_s=round(wall, 2), images_per_s=round(rep.frames / wall, 2))
    return d


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench collect", description=__doc__)
    ap.add_argument("--object", default="PB-A")
    ap.add_argument("--orientations", type=int, default=120)
    ap.add_argument("--per-bin", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    from arcell.perception.objects import load_db

    db = load_db()
    res = {}
    for plan in ("sweep", "closed"):
        r = _run(db, args.object, plan, args.orientations, args.per_bin, args.workers)
        res[plan] = r
        print(f"{plan:6s}: {r['frames']:4d} frames in {r['wall_s']:6.1f} s = {r['images_per_s']:5.2f} images/s "
              f"(incl. arm moves, stage, rendering 640x480 with {args.workers} worker(s), annotation); "
              f"kept {r['kept']}, coverage {100 * r['coverage']:.0f} %, full after {r['frames_to_full_coverage']}"
              f" frames", flush=True)
    s, c = res["sweep"]["frames_to_full_coverage"], res["closed"]["frames_to_full_coverage"]
    print(f"frames to full coverage ({args.per_bin} per bin, 5 viewpoints x 8 sectors): closed loop {c}, "
          f"fixed sweep {s} of {res['sweep']['frames']}")
    print("dissertation robot: 8.1 images/s (12.3 s per 100 images); goal >= 10 images/s")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0
