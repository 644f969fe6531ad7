"""`arcell calibrate CKPT [--frames N] [--seed S]`: learn a checkpoint's per-class score thresholds."""

from __future__ import annotations

import sys

HELP = ("learn a checkpoint's per-class score thresholds (and refit its position regressor on its own boxes) "
        "on training-light simulator frames")


def add_arguments(p) -> None:
    p.add_argument("checkpoint", help="checkpoint written by `arcell train` (rewritten with the thresholds)")
    p.add_argument("--frames", type=int, default=200, help="training-light scenes to learn on (default 200)")
    p.add_argument("--seed", type=int, default=7,
                   help="scene seed (default 7; the held-out test scenes are seed 1000, 'test' light)")
    p.add_argument("-o", "--output", default=None, help="write here instead of over the checkpoint")
    p.add_argument("--position-fit", choices=("detections", "truth"), default="detections",
                   help="also refit Eq 2.4's position regressor on the detector's own boxes on the same (clean) "
                        "scenes (detections, the default) or keep the checkpoint's (truth)")


def run(args) -> int:
    import numpy as np

    from arcell.learning import calibrate
    from arcell.learning.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from arcell.learning.data import CocoDataset, resolve_dataset
    from arcell.learning.infer import Detector

    if args.frames < 1:
        print("arcell calibrate: --frames must be >= 1", file=sys.stderr)
        return 2
    try:
        ck = load_checkpoint(args.checkpoint)
        det = Detector.load(args.checkpoint)
        ds = CocoDataset(resolve_dataset(f"sim:{args.frames}:{args.seed}:train"), classes=det.classes)
    except (CheckpointError, FileNotFoundError, ValueError) as exc:
        print(f"arcell calibrate: {exc}", file=sys.stderr)
        return 1
    frames = [ds[i] for i in range(len(ds))]
    samples = calibrate.jittered(frames, np.random.default_rng(args.seed))
    thresholds, report = calibrate.fit(det, samples)
    ck = {k: v for k, v in ck.items() if k != "format"}
    ck["score_thresholds"] = thresholds
    ck["calibration"] = {"frames": len(samples), "source": f"sim:{args.frames}:{args.seed}:train", "jittered": True,
                         "per_class": dict(zip(det.classes, report))}
    if args.position_fit == "detections":
        det.score_thresholds = thresholds
        reg, fit = calibrate.fit_position(det, frames)
        if reg is not None:
            ck["position"] = reg.to_dict()
        ck["position_fit"] = fit
        print(f"position regressor: {fit}")
    out = save_checkpoint(args.output or args.checkpoint, ck)
    for name, r in zip(det.classes, report):
        print(f"{name:<8} threshold {r['threshold']:.3f}  F {100 * r['f']:5.1f} % (at 0.5: {100 * r['f_at_default']:5.1f} %)"
              f"  {r['instances']} instances")
    print(f"wrote {out}")
    return 0
