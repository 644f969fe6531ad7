"""`arcell dataset BAG -o DIR`: replay a bag's images through the annotator into a COCO dataset."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

HELP = "replay a bag through the annotator into a COCO dataset"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", type=Path, help="rosbag2 folder (mcap or sqlite3; a killed recording is fine)")
    p.add_argument("-o", "--output", type=Path, required=True, help="dataset folder to write")
    p.add_argument("--camera", default=None, help="camera whose images are replayed (default: annotator's)")
    p.add_argument("--method", choices=("multi", "single"), default=None, help="annotation method")
    p.add_argument("--annotator-params", type=Path, default=None,
                   help="annotator params file (default params/annotator.yaml when present)")
    p.add_argument("--objects", type=Path, default=None, help="object database YAML (default params/objects.yaml)")
    p.add_argument("--all", action="store_true",
                   help="keep every annotated object (default: only new viewpoints, appendix A.2)")
    p.add_argument("--session", action="store_true",
                   help="keep exactly the frames the recording session kept (its /recording/progress)")
    p.add_argument("--force", action="store_true", help="write into an existing non-empty output folder")


def _annotator_params(args):
    from arcell import params
    from arcell.perception.annotator import AnnotatorParams

    path = args.annotator_params
    if path is None and (params.PARAMS_DIR / "annotator.yaml").exists():
        path = params.PARAMS_DIR / "annotator.yaml"
    p = params.load(AnnotatorParams, "annotator", path) if path is not None else AnnotatorParams()
    changes = {}
    if args.camera:
        changes["camera"] = args.camera
    if args.method:
        changes["method"] = args.method
    if args.objects:
        changes["objects_file"] = str(args.objects)
    return dataclasses.replace(p, **changes) if changes else p


def novelty_filter(labels):
    """(is_novel(detection) -> bool, coverage): the appendix A.2 viewpoint filter with its histograms."""
    from arcell.perception.coverage import Coverage

    coverage = Coverage(list(labels))
    return coverage.offer, coverage


def run(args) -> int:
    logging.basicConfig(level=logging.ERROR)
    from arcell.perception.annotator import Annotator
    from arcell.perception.objects import load_db
    from arcell.recording.replay import export_dataset, recorded_camera_in_table, session_kept_stamps

    if not args.bag.exists():
        print(f"arcell dataset: no bag at {args.bag}", file=sys.stderr)
        return 2
    if args.output.exists() and any(args.output.iterdir()) and not args.force:
        print(f"arcell dataset: {args.output} is not empty (use --force)", file=sys.stderr)
        return 2
    try:
        p = _annotator_params(args)
        db = load_db(p.objects_file or None)
    except (ValueError, OSError) as exc:
        print(f"arcell dataset: {exc}", file=sys.stderr)
        return 2
    image_topic = f"/cell/{p.camera}/image_raw"
    info_topic = f"/cell/{p.camera}/camera_info"
    is_novel, coverage = novelty_filter(db.labels)
    if args.all:
        is_novel = None

    def progress(n: int) -> None:
        if n % 10 == 0:
            print(f"\r  {n} frame(s) replayed", end="", file=sys.stderr, flush=True)

    only = None
    if args.session:
        only = session_kept_stamps(args.bag)
        is_novel = None
        print(f"the session kept {len(only)} frame(s)", file=sys.stderr)
    T_tc = None
    if not p.has_camera_in_table:
        # Use the pose the recording's annotator had (table positions and table azimuths need it).
        T_tc = recorded_camera_in_table(args.bag, f"{p.camera}_optical")
    report = export_dataset(args.bag, args.output, lambda intr: Annotator(db, intr, p, camera_in_table=T_tc),
                            image_topic=image_topic, info_topic=info_topic, categories=db.labels,
                            is_novel=is_novel, only_stamps=only, progress=progress)
    print("", file=sys.stderr)
    summary = report.as_dict()
    if is_novel is not None:
        summary["coverage"] = coverage.to_dict()
        if coverage.kept:
            coverage.radar_png(args.output / "coverage.png")
    (args.output / "report.json").write_text(json.dumps(summary, indent=1))
    c = report.counts
    print(f"{args.output}: {c['images']} image(s), {c['annotations']} annotation(s) from {c['frames']} frame(s) "
          f"of {image_topic}")
    skipped = {k: v for k, v in sorted(c.items()) if k not in ("images", "annotations", "frames") and v
               and not k.startswith("annotator_")}
    if skipped:
        print("skipped: " + ", ".join(f"{k} {v}" for k, v in skipped.items()))
    b = report.bag
    if not b.closed or b.skipped:
        print(f"bag: {'not closed, ' if not b.closed else ''}{'truncated, ' if b.truncated else ''}"
              f"{b.skipped} unreadable part(s) skipped; {b.messages} message(s) recovered")
    return 0
