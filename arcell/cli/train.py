"""`arcell train DATASET [-o CKPT] [--minutes M] [--sim-fresh]`: train detector, azimuth classifier and Eq 2.4."""

from __future__ import annotations

import json
import sys
import time

HELP = "train the detector, orientation classifier and position regressor"


def add_arguments(p) -> None:
    p.add_argument("dataset", help="COCO dataset folder or json (from `arcell dataset`), or 'sim' for "
                                   "simulator frames only")
    p.add_argument("-o", "--output", default="runs/detector.pt", help="checkpoint to write (default %(default)s)")
    p.add_argument("--minutes", type=float, default=None, help="training time budget (default 12)")
    p.add_argument("--steps", type=int, default=0, help="stop after N steps instead of a time budget")
    p.add_argument("--sim-fresh", action="store_true",
                   help="mix fresh simulator frames (rendered in a background process) into every batch")
    p.add_argument("--sim-fraction", type=float, default=0.7, help="share of sim frames with --sim-fresh")
    p.add_argument("--sim-workers", type=int, default=1, help="simulator rendering processes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=12)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--width", type=int, default=16, help="detector width multiplier")
    p.add_argument("--orientation-batch", type=int, default=None,
                   help="azimuth-classifier crops per step (default: TrainConfig's)")
    p.add_argument("--orientation-crop", type=int, default=None,
                   help="azimuth-crop side in px, a multiple of 16 (default: TrainConfig's)")
    p.add_argument("--orientation-frames", type=int, default=None,
                   help="frames the azimuth crops may come from per step (default: TrainConfig's)")
    p.add_argument("--orientation-updates", type=int, default=None,
                   help="azimuth-classifier optimiser steps per training step (default: TrainConfig's)")
    p.add_argument("--small-weight", type=float, default=None,
                   help="max weight of a small object's positive heatmap loss (1: off; default: TrainConfig's)")
    p.add_argument("--calibration-frames", type=int, default=None,
                   help="unseen training frames the per-class score thresholds are learned on (0: none; "
                        "default: TrainConfig's)")
    p.add_argument("--position-fit", choices=("detections", "truth"), default=None,
                   help="fit Eq 2.4's position regressor on the detector's own boxes on the calibration frames "
                        "(detections) or on the true boxes (truth; default: TrainConfig's)")
    p.add_argument("--no-adapt", action="store_true",
                   help="with --minutes: keep threads, renderer and batch fixed even on a contended CPU")
    p.add_argument("--device", default="auto", help="cpu, cuda or auto (CUDA when present)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                   help="auto: bf16 autocast where the CPU (AMX / AVX512-BF16) or GPU runs bf16 natively")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


class _Bar:
    """One-line progress bar on stderr (redrawn at most 4 times a second)."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and sys.stderr.isatty()
        self.plain = enabled and not self.enabled
        self._last = 0.0
        self._last_plain = 0.0

    def __call__(self, r: dict) -> None:
        now = time.monotonic()
        frac = r["frac"]
        text = (f"step {r['step']:5d}  {r['t']:6.0f}s  loss {r['ema']:.3f}  hm {r['hm']:.3f}  "
                f"az {r['orientation_loss'] if r['orientation_loss'] is not None else float('nan'):.3f}  "
                f"sim {r['sim_frames']}")
        if self.enabled and now - self._last > 0.25:
            n = int(frac * 30)
            sys.stderr.write(f"\r[{'#' * n}{'.' * (30 - n)}] {100 * frac:5.1f}%  {text}")
            sys.stderr.flush()
            self._last = now
        elif self.plain and now - self._last_plain > 15:
            print(f"{100 * frac:5.1f}%  {text}", file=sys.stderr, flush=True)
            self._last_plain = now

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def run(args) -> int:
    from arcell.learning.checkpoint import CheckpointError
    from arcell.learning.train import TrainConfig, train

    minutes = args.minutes if args.minutes is not None else (0.0 if args.steps else 12.0)
    try:
        cfg = TrainConfig(minutes=minutes, max_steps=args.steps, seed=args.seed, batch=args.batch, lr=args.lr,
                          width=args.width, sim_fresh=args.sim_fresh, sim_workers=args.sim_workers,
                          sim_fraction=args.sim_fraction, device=args.device, threads=args.threads,
                          precision=args.precision, adapt=not args.no_adapt,
                          **{k: v for k, v in (("orientation_batch", args.orientation_batch),
                                               ("orientation_crop", args.orientation_crop),
                                               ("orientation_frames", args.orientation_frames),
                                               ("orientation_updates", args.orientation_updates),
                                               ("small_weight", args.small_weight),
                                               ("calibration_frames", args.calibration_frames),
                                               ("position_fit", args.position_fit)) if v is not None})
    except ValueError as exc:
        print(f"arcell train: {exc}", file=sys.stderr)
        return 2
    dataset = None if args.dataset == "sim" else args.dataset
    bar = _Bar(not args.quiet)
    try:
        summary = train(dataset, args.output, cfg, progress=bar)
    except (FileNotFoundError, ValueError, RuntimeError, CheckpointError) as exc:
        bar.close()
        print(f"arcell train: {exc}", file=sys.stderr)
        return 1
    bar.close()
    print(json.dumps(summary, indent=1))
    return 0
