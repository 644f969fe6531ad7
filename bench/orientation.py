"""`arcell bench orientation`: the azimuth classifier alone, trained N steps as `arcell train` trains it.

The per-lever study of issue 19: ``OrientationNet`` on jittered crops of fresh simulator frames (the
trainer's renderer, replay buffer, crop jitter, warm-up + cosine schedule, AdamW), ``--updates``
optimiser steps of ``--crops`` crops at ``--size`` px per training step, scored on the ground-truth
boxes of the held-out scenes (``sim:150:1000:test``). No detector: a lever costs minutes, not the
20-60 of a full run. The figure is a few points above `arcell eval`'s, which crops the detector's boxes.

    arcell bench orientation -- --size 128 --updates 1     # the previous default
    arcell bench orientation -- --size 64 --updates 4      # the default since issue 19
    arcell bench orientation -- --bf16                      # autocast (native on AMX / AVX512-BF16)

Prints one JSON line (accuracy, per class, CPU and wall seconds); --out writes it too.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench orientation", description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=64, help="crop side in px (multiple of 16)")
    ap.add_argument("--crops", type=int, default=24, help="crops per update")
    ap.add_argument("--updates", type=int, default=4, help="optimiser steps per training step")
    ap.add_argument("--frames", type=int, default=12, help="frames per update (the trainer's batch)")
    ap.add_argument("--steps", type=int, default=580)
    ap.add_argument("--lr", type=float, default=1e-3, help="the trainer's orientation LR (half of --lr 2e-3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--bf16", action="store_true", help="bf16 autocast for the forward pass")
    ap.add_argument("--test", default="sim:150:1000:test", help="held-out set (dataset path or sim:N:SEED:LIGHT)")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    a = ap.parse_args(argv)

    import torch

    from arcell.learning.data import CocoDataset, SimSource, orientation_crops, resolve_dataset
    from arcell.learning.models import OrientationNet, azimuth_bin, to_tensor
    from arcell.learning.synth import CLASSES
    from arcell.learning.train import _lr_factor

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    classes = list(CLASSES)
    fmt = torch.channels_last
    ori = OrientationNet(len(classes), 16, crop_size=a.size).to(memory_format=fmt)
    opt = torch.optim.AdamW(ori.parameters(), lr=a.lr, weight_decay=1e-4)
    with SimSource(classes, workers=1, capacity=384, seed=a.seed, scene={"classes": tuple(classes)}) as sim:
        c0, w0 = time.process_time(), time.monotonic()
        for step in range(a.steps):
            sim.refresh()
            for g in opt.param_groups:
                g["lr"] = a.lr * _lr_factor(step / a.steps, step)
            for _ in range(a.updates):
                cs, cl, ca = [], [], []
                for _ in range(a.frames):
                    c, lab, az = orientation_crops(sim.sample(rng), rng, size=a.size)
                    cs.append(c)
                    cl.append(lab)
                    ca.append(az)
                crops, labs, azs = np.concatenate(cs), np.concatenate(cl), np.concatenate(ca)
                if not len(crops):
                    continue
                pick = rng.permutation(len(crops))[:a.crops]
                ori.train()
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=a.bf16):
                    logits = ori(to_tensor(crops[pick]).contiguous(memory_format=fmt), torch.as_tensor(labs[pick]))
                loss = torch.nn.functional.cross_entropy(logits.float(), ori.soft_targets(azs[pick]))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        cpu, wall = time.process_time() - c0, time.monotonic() - w0
    ds = CocoDataset(resolve_dataset(a.test))
    ori.eval()
    per: dict[str, list[bool]] = {}
    with torch.no_grad():
        for i in range(len(ds)):
            s = ds[i]
            s["labels"] = np.array([classes.index(ds.classes[k]) for k in s["labels"]], np.int64)
            c, lab, az = orientation_crops(s, None, size=a.size)
            if not len(c):
                continue
            pred = ori.class_probs(ori(to_tensor(c), torch.as_tensor(lab))).argmax(1).numpy()
            for k, ok in zip(lab, pred == azimuth_bin(az)):
                per.setdefault(classes[k], []).append(bool(ok))
    n = sum(len(v) for v in per.values())
    res = {"args": vars(a), "accuracy": round(sum(sum(v) for v in per.values()) / max(n, 1), 4), "n": n,
           "per_class": {k: round(float(np.mean(v)), 3) for k, v in per.items()},
           "cpu_s": round(cpu, 1), "wall_s": round(wall, 1)}
    print(json.dumps(res), flush=True)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
