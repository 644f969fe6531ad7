"""`arcell bench collect`: throughput of the whole collection loop and closed loop vs fixed sweep.

The loop: arm through the 5 viewpoint patterns, stage turns, physics, rendering 640x480 in two render
worker processes (both cores), the marker annotator on every frame, coverage bookkeeping. Runs the
fixed sweep (5 viewpoints x 120 orientations) once and the closed loop (next-best view until every
(viewpoint, 45° sector) bin holds k kept frames) for k = 1, 2, 3 on the same object; reports images/s
and the frames each needed for full coverage (for the sweep: the first frame after which every
bin held k kept frames).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _run(db, label: str, plan: str, orientations: int, per_bin: int, workers: int) -> tuple[dict, list]:
    from arcell.perception.collection import CollectionParams, Collector

    p = CollectionParams(plan=plan, orientations=orientations, per_bin=per_bin, workers=workers)
    log = []
    with Collector(db, p) as col:
        t0 = time.perf_counter()
        rep = col.run([label], lambda f: log.append(f.bin if f.kept else None))[0]
        wall = time.perf_counter() - t0
    d = rep.as_dict()
    d.update(plan=plan, per_bin=per_bin, workers=workers, wall_s=round(wall, 2),
             images_per_s=round(rep.frames / wall, 2))
    return d, log


def _first_full(log: list, shape: tuple[int, int], k: int) -> int | None:
    h = np.zeros(shape, int)
    for n, b in enumerate(log, 1):
        if b is not None:
            h[b] += 1
            if np.all(h >= k):
                return n
    return None


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench collect", description=__doc__)
    ap.add_argument("--object", default="PB-A")
    ap.add_argument("--orientations", type=int, default=120)
    ap.add_argument("--per-bin", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    from arcell.perception.objects import load_db

    db = load_db()
    res = {}
    sweep, log = _run(db, args.object, "sweep", args.orientations, max(args.per_bin), args.workers)
    sweep["frames_to_full_by_per_bin"] = {k: _first_full(log, (5, 8), k) for k in args.per_bin}
    res["sweep"] = sweep
    print(f"sweep   : {sweep['frames']:4d} frames in {sweep['wall_s']:6.1f} s = {sweep['images_per_s']:5.2f} images/s; "
          f"kept {sweep['kept']} (appendix A.2 filter); full coverage after "
          f"{sweep['frames_to_full_by_per_bin']} frames (per bin k: frames)", flush=True)
    for k in args.per_bin:
        r, _ = _run(db, args.object, "closed", args.orientations, k, args.workers)
        res[f"closed_k{k}"] = r
        print(f"closed k={k}: {r['frames']:4d} frames in {r['wall_s']:6.1f} s = {r['images_per_s']:5.2f} images/s; "
              f"kept {r['kept']}, coverage {100 * r['coverage']:.0f} %, full after {r['frames_to_full_coverage']}"
              f" frames (fixed sweep: {sweep['frames_to_full_by_per_bin'][k]})", flush=True)
    print(f"(loop = arm moves + stage + physics + rendering 640x480 in {args.workers} worker process(es) + "
          "annotation; wall time includes the 5 background renders per object)")
    print("dissertation robot: 8.1 images/s (12.3 s per 100 images); goal >= 10 images/s")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0
