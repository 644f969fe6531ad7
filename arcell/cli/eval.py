"""`arcell eval CKPT DATASET`: Table 2.3 metrics, COCO AP, azimuth accuracy, position error; JSON + PNG."""

from __future__ import annotations

import sys
from pathlib import Path

HELP = "evaluate a checkpoint on a COCO dataset"


def add_arguments(p) -> None:
    p.add_argument("checkpoint", help="checkpoint written by `arcell train`")
    p.add_argument("dataset", help="COCO dataset folder or json, or sim:N[:SEED[:LIGHT]] for N held-out "
                                   "synthetic scenes (unseen poses, clutter, the 'test' light)")
    p.add_argument("-o", "--output", default=None, help="folder for metrics.json, table.txt, detections.png "
                                                        "(default: eval_<checkpoint stem> beside the dataset)")
    p.add_argument("--score", type=float, default=0.5, help="confidence threshold (default 0.5)")
    p.add_argument("--iou", type=float, default=0.5, help="IoU threshold (default 0.5)")
    p.add_argument("--max-images", type=int, default=0)
    p.add_argument("--device", default="cpu")


def run(args) -> int:
    from arcell.learning.checkpoint import CheckpointError
    from arcell.learning.data import CocoDataset, resolve_dataset
    from arcell.learning.eval import evaluate, format_table
    from arcell.learning.infer import Detector

    try:
        det = Detector.load(args.checkpoint, device=args.device)
        path = resolve_dataset(args.dataset)
        ds = CocoDataset(path)
    except (CheckpointError, FileNotFoundError, ValueError) as exc:
        print(f"arcell eval: {exc}", file=sys.stderr)
        return 1
    root = path if path.is_dir() else path.parent
    out = Path(args.output) if args.output else root / f"eval_{Path(args.checkpoint).stem}"
    m = evaluate(det, ds, out, score_threshold=args.score, iou_threshold=args.iou, max_images=args.max_images)
    print(format_table(m, f"{args.checkpoint} on {ds.json_path} ({m['images']} images) [%]"))
    c = m["coco"]
    print(f"COCO AP {100 * c['AP']:.1f}  AP50 {100 * c['AP50']:.1f}  AP75 {100 * c['AP75']:.1f}   "
          f"{m['ms_per_image']:.1f} ms/image")
    print(f"wrote {out}/metrics.json, table.txt, detections.png")
    return 0
