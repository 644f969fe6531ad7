"""`arcell adapt DATASET --target SCENE -o DIR`: domain-adapted COCO datasets for a work scene.

DATASET is a collected COCO dataset (`arcell collect --dataset`, or
arcell.perception.adapted_sets.collect_dataset). SCENE is 'work' (the built-in work scene: other
lighting, a wood table, a camera 0.9 m away; rendered into DIR/target), a YAML file of
arcell.perception.workscene.WorkSceneParams fields, or a folder captured before
(background.png, crops/, scene.json). Writes DIR/<method>/ for Original, BS, BS+CC, SC, BS+HM,
BS+HM+EQ and Mixed, and the EMD / Bhattacharyya tables per category (DIR/tables.md,
DIR/report.json). What the target cannot serve is skipped and counted.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "domain-adapt a COCO dataset to a work scene"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from arcell.perception.adaptation import METHODS

    p.add_argument("dataset", type=Path, help="collected COCO dataset folder (or its annotations.json)")
    p.add_argument("--target", required=True, help="'work', a work-scene YAML, or a captured scene folder")
    p.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--seed", type=int, default=0, help="seed of Mixed and of the reference crop choice")


def run(args) -> int:
    import json

    from arcell.perception.adapted_sets import adapt_dataset
    from arcell.perception.objects import load_db
    from arcell.perception.workscene import load_target

    src = args.dataset
    jpath = src / "annotations.json" if src.is_dir() else src
    if not jpath.is_file():
        print(f"arcell adapt: no COCO annotations at {jpath}", file=sys.stderr)
        return 2
    try:
        data = json.loads(jpath.read_text())
    except ValueError as exc:
        print(f"arcell adapt: {jpath} is not JSON: {exc}", file=sys.stderr)
        return 2
    db = load_db()
    labels = [c["name"] for c in data.get("categories", []) if c.get("name") in db]
    try:
        target = load_target(args.target, db, labels, args.output / "target")
    except ValueError as exc:
        print(f"arcell adapt: {exc}", file=sys.stderr)
        return 2
    if target.empty:
        print(f"warning: the target scene is empty ({'; '.join(target.notes)}): only Original is written",
              file=sys.stderr)
    report = adapt_dataset(src, target, args.output, db, tuple(args.methods), args.seed)
    for k, v in sorted(report["counts"].items()):
        print(f"  {k}: {v}")
    print((args.output / "tables.md").read_text())
    return 0
