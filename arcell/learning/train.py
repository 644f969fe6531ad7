"""Training of the detector and the orientation classifier, and the least-squares fit of Eq 2.4."""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from arcell.learning import calibrate
from arcell.learning.checkpoint import save_checkpoint
from arcell.learning.data import CocoDataset, SimSource, orientation_crops, to_input
from arcell.learning.infer import Detector, autocast, pick_device
from arcell.learning.models import (
    CenterNet,
    DetectorConfig,
    OrientationNet,
    PositionRegressor,
    centernet_loss,
    gaussian_targets,
    to_tensor,
)
from arcell.learning.pace import Pace
from arcell.learning.synth import CLASSES as SYNTH_CLASSES

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """What ``arcell train`` does; the defaults are the default model (<= 15 min on 2 CPU cores)."""

    minutes: float = 12.0
    max_steps: int = 0  # > 0: stop after this many steps (then a fixed dataset run is deterministic)
    seed: int = 0
    batch: int = 12
    lr: float = 2e-3
    weight_decay: float = 1e-4
    width: int = 16
    orientation_width: int = 16
    orientation_batch: int = 24
    orientation_crop: int = 64  # px side of the azimuth crops (objects are 27-72 px in a 320x240 frame)
    orientation_updates: int = 4  # orientation optimiser steps per training step
    orientation_frames: int = 0  # > 0: draw crops from up to this many frames (the batch's, then more
    #                              buffered ones) to fill orientation_batch; 0: the batch's frames only
    small_weight: float = 1.0  # max weight of a small object's positive heatmap loss (models.gaussian_targets)
    calibration_frames: int = 200  # per-class score thresholds learned on this many unseen training
    #                                frames after the last step (arcell.learning.calibrate); 0: none
    position_fit: str = "detections"  # Eq 2.4 fitted on the detector's own boxes on the calibration
    #                                   frames ("detections"), or on the true boxes of every frame ("truth")
    sim_fresh: bool = False
    sim_workers: int = 1
    sim_fraction: float = 0.7  # share of a batch drawn from the simulator when a dataset is given too
    buffer: int = 384
    device: str = "auto"
    precision: str = "auto"  # auto: bf16 autocast where the CPU has native bf16 (AMX / AVX512-BF16) or on CUDA
    threads: int = 0  # 0: leave torch's default
    checkpoint_every_s: float = 60.0
    adapt: bool = True  # with a time budget: fewer threads / a throttled renderer / a smaller batch when contended
    sim_scene: tuple[tuple[str, object], ...] = ()  # SceneConfig overrides for the sim workers

    def __post_init__(self):
        if self.minutes <= 0 and self.max_steps <= 0:
            raise ValueError("give minutes > 0 or max_steps > 0")
        if self.batch < 1 or self.orientation_batch < 0 or self.orientation_frames < 0 or self.orientation_updates < 1:
            raise ValueError("batch and orientation_updates must be >= 1, orientation_batch and "
                             "orientation_frames >= 0")
        if self.orientation_crop < 32 or self.orientation_crop % 16:
            raise ValueError(f"orientation_crop must be a multiple of 16 and >= 32, not {self.orientation_crop}")
        if self.small_weight < 1.0 or self.calibration_frames < 0:
            raise ValueError("small_weight must be >= 1 and calibration_frames >= 0")
        if not 0.0 <= self.sim_fraction <= 1.0:
            raise ValueError("sim_fraction must be in [0, 1]")
        if self.position_fit not in ("detections", "truth"):
            raise ValueError(f"position_fit must be detections or truth, not {self.position_fit!r}")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision must be auto, fp32 or bf16, not {self.precision!r}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["sim_scene"] = [list(kv) for kv in self.sim_scene]
        return d


def _fit_position(records: list[tuple[np.ndarray, list[str], np.ndarray]]) -> PositionRegressor:
    boxes = np.concatenate([r[0] for r in records]) if records else np.zeros((0, 4))
    labels = [lab for r in records for lab in r[1]]
    pos = np.concatenate([r[2] for r in records]) if records else np.zeros((0, 2))
    ok = np.all(np.isfinite(pos), axis=1)
    reg = PositionRegressor()
    if ok.sum() >= 8:
        reg.fit(boxes[ok], [lab for lab, k in zip(labels, ok) if k], pos[ok])
    else:
        log.warning("too few annotations with a table position (%d): position regressor not fitted", ok.sum())
    return reg


def _lr_factor(frac: float, step: int, warmup: int = 30) -> float:
    warm = min(1.0, (step + 1) / warmup)
    return warm * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))


def _crop_batch(samples: list[dict], draw: Callable[[], dict], rng: np.random.Generator,
                config: TrainConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Jittered azimuth crops of the batch's frames, and of further drawn frames (up to
    ``orientation_frames`` in all) while there are fewer than ``orientation_batch``."""
    cs, cl, ca = [], [], []
    n = 0
    frames = list(samples)
    i = 0
    while i < len(frames):
        c, lab, az = orientation_crops(frames[i], rng, size=config.orientation_crop)
        cs.append(c)
        cl.append(lab)
        ca.append(az)
        n += len(c)
        i += 1
        if i == len(frames) and n < config.orientation_batch and len(frames) < config.orientation_frames:
            frames.append(draw())
    return np.concatenate(cs), np.concatenate(cl), np.concatenate(ca)


def train(dataset: str | Path | None, out: str | Path, config: TrainConfig = TrainConfig(),
          progress: Callable[[dict], bool | None] | None = None) -> dict:
    """Train on a COCO dataset and/or fresh simulator frames; write the checkpoint ``out``.

    dataset None means simulator frames only (``sim_fresh`` implied). ``progress`` gets each step's
    record; when it returns True the training stops there (checkpoint written, as at the end of the
    budget). Returns a summary dict.
    """
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    device = pick_device(config.device)
    ds = CocoDataset(dataset) if dataset is not None else None
    classes = ds.classes if ds is not None else list(SYNTH_CLASSES)
    use_sim = config.sim_fresh or ds is None
    sim = None
    if use_sim:
        sim_classes = [c for c in classes if c in SYNTH_CLASSES]
        if not sim_classes:
            raise ValueError(f"--sim-fresh: none of the dataset classes {classes} has a synthetic shape "
                             f"(known: {list(SYNTH_CLASSES)})")
        scene = dict(config.sim_scene)
        scene["classes"] = tuple(sim_classes)
        sim = SimSource(classes, workers=config.sim_workers, capacity=config.buffer, seed=config.seed, scene=scene)
    try:
        return _train_loop(ds, sim, classes, Path(out), config, rng, device, progress)
    finally:
        if sim is not None:
            sim.close()


def _train_loop(ds, sim, classes, out, config, rng, device, progress) -> dict:
    # channels_last: oneDNN's fast convolution layout on CPU (about 1.4x per step here), fine on CUDA
    fmt = torch.channels_last
    net = CenterNet(len(classes), DetectorConfig(width=config.width)).to(device, memory_format=fmt)
    ori = OrientationNet(len(classes), width=config.orientation_width,
                         crop_size=config.orientation_crop).to(device, memory_format=fmt)
    amp, bf16 = autocast(device, config.precision)
    log.info("training on %s, %s", device, "bf16 autocast" if bf16 else "fp32")
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    opt_o = torch.optim.AdamW(ori.parameters(), lr=config.lr * 0.5, weight_decay=config.weight_decay)
    budget = config.minutes * 60.0 if config.minutes > 0 else math.inf
    t0 = time.monotonic()
    last_save = t0
    history: list[dict] = []
    step = 0
    pos_records: list = []
    image_size = None
    if ds is not None:
        for i in range(len(ds)):
            a = ds.annotations(ds.image_ids[i])
            pos_records.append((a["boxes"], [classes[k] for k in a["labels"]], a["position"]))
        first = ds.coco.loadImgs([ds.image_ids[0]])[0]
        image_size = (int(first.get("width", 0)), int(first.get("height", 0)))
    seen_fresh = 0
    thresholds: list[float] | None = None
    calibration: dict = {}
    position_fit: tuple[PositionRegressor, dict] | None = None  # (regressor on the detector's boxes, report)
    ema = None
    batch = config.batch
    # A --steps run is a fixed computation (the same frames and batches on any machine): only a time
    # budget adapts to the CPU it gets.
    pace = None
    if config.adapt and not config.max_steps:
        pace = Pace(threads=torch.get_num_threads(), batch=config.batch, min_batch=max(1, config.batch // 2),
                    renderer=sim is not None)

    def payload(final: bool) -> dict:
        records = pos_records if ds is not None else sim.records
        size = image_size if ds is not None else sim.image_size
        return {
            "classes": list(classes),
            "detector_config": DetectorConfig(width=config.width).to_dict(),
            "detector": {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()},
            "orientation": {k: v.detach().cpu().contiguous() for k, v in ori.state_dict().items()},
            "orientation_width": config.orientation_width,
            "orientation_fine_bins": ori.fine_bins,
            "orientation_crop": ori.crop_size,
            "position": (position_fit[0] if position_fit is not None and position_fit[0] is not None
                         else _fit_position(records)).to_dict(),
            **({"position_fit": position_fit[1]} if position_fit is not None else {}),
            "position_image_size": list(size) if size else None,
            "train_config": config.to_dict(),
            "history": history[-200:] if not final else history,
            "steps": step,
            "sim_frames": seen_fresh,
            "pace": pace.actions if pace is not None else [],
            "dataset": str(ds.json_path) if ds is not None else None,
            **({"score_thresholds": thresholds, "calibration": calibration} if thresholds is not None else {}),
        }

    def draw():
        from_sim = sim is not None and (ds is None or rng.random() < config.sim_fraction)
        return sim.sample(rng) if from_sim else ds[int(rng.integers(len(ds)))]

    while True:
        elapsed = time.monotonic() - t0
        if (config.max_steps and step >= config.max_steps) or (not config.max_steps and elapsed >= budget):
            break
        w_step, c_step = time.monotonic(), time.process_time()
        if sim is not None:
            sim.allow()
            sim.refresh()
            seen_fresh = sim.fresh
        samples = [draw() for _ in range(batch)]
        frac = step / config.max_steps if config.max_steps else elapsed / budget
        f = _lr_factor(frac, step)
        for g in opt.param_groups:
            g["lr"] = config.lr * f
        for g in opt_o.param_groups:
            g["lr"] = config.lr * 0.5 * f
        # --- detector step
        imgs, boxes, labels = zip(*(to_input(s, rng) for s in samples))
        x = to_tensor(np.stack(imgs)).to(device, memory_format=fmt)
        tgt = {k: v.to(device) for k, v in gaussian_targets(list(boxes), list(labels), len(classes),
                                                             small_weight=config.small_weight).items()}
        net.train()
        with amp:
            pred = net(x)
        loss, parts = centernet_loss({k: v.float() for k, v in pred.items()}, tgt)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        # --- orientation updates: the first on jittered crops of the same frames, further ones
        # (orientation_updates > 1) on crops of other buffered frames
        o_loss = float("nan")
        for u in range(config.orientation_updates if config.orientation_batch else 0):
            frames = samples if u == 0 else [draw() for _ in samples]
            crops, clabels, cazim = _crop_batch(frames, draw, rng, config)
            if not len(crops):
                continue
            pick = rng.permutation(len(crops))[:config.orientation_batch]
            ori.train()
            with amp:
                logits = ori(to_tensor(crops[pick]).to(device, memory_format=fmt),
                             torch.as_tensor(clabels[pick], device=device))
            lo = torch.nn.functional.cross_entropy(logits.float(), ori.soft_targets(cazim[pick]).to(device))
            opt_o.zero_grad(set_to_none=True)
            lo.backward()
            opt_o.step()
            o_loss = lo.item()
        step += 1
        acted = []
        if pace is not None:
            now = time.monotonic()
            acted = pace.observe(step, now - w_step, time.process_time() - c_step, now - t0, budget)
            for a in acted:
                log.info("contended CPU (share %.2f, %.2f s/step): %s -> %s", a["share"], a["step_s"], a["what"],
                         a["value"])
                if a["what"] == "threads":
                    torch.set_num_threads(a["value"])
                elif a["what"] == "throttle" and sim is not None:
                    sim.throttle(a["value"])
                elif a["what"] == "batch":
                    batch = a["value"]
        ema = loss.item() if ema is None else 0.95 * ema + 0.05 * loss.item()
        rec = {"step": step, "t": round(time.monotonic() - t0, 2), "loss": round(loss.item(), 4),
               "ema": round(ema, 4), "orientation_loss": round(o_loss, 4) if o_loss == o_loss else None,
               **{k: round(v, 4) for k, v in parts.items()}, "sim_frames": seen_fresh, "lr": config.lr * f,
               "batch": batch}
        if acted:
            rec["pace"] = acted
        history.append(rec)
        if progress is not None and progress({**rec, "frac": min(1.0, frac), "budget_s": budget,
                                              "max_steps": config.max_steps}) is True:
            log.info("stopped by the caller after %d steps", step)
            break
        if time.monotonic() - last_save >= config.checkpoint_every_s:
            save_checkpoint(out, payload(final=False))
            last_save = time.monotonic()
    if config.calibration_frames:
        t_cal = time.monotonic()
        thresholds, calibration, frames = _calibrate(net, classes, device, ds, sim, rng, config.calibration_frames)
        calibration["seconds"] = round(time.monotonic() - t_cal, 1)
        log.info("score thresholds %s (%s frames, %.0f s)", dict(zip(classes, thresholds)), calibration["frames"],
                 calibration["seconds"])
        if config.position_fit == "detections":
            size = image_size if ds is not None else sim.image_size
            det = Detector(classes, net, None, PositionRegressor(), position_image_size=size, device=device,
                           score_thresholds=thresholds)
            position_fit = calibrate.fit_position(det, frames)
            log.info("position regressor: %s", position_fit[1])
    save_checkpoint(out, payload(final=True))
    wall = time.monotonic() - t0
    log.info("trained %d steps in %.0f s (%d fresh sim frames) -> %s", step, wall, seen_fresh, out)
    return {"checkpoint": str(out), "steps": step, "seconds": wall, "sim_frames": seen_fresh,
            "final_loss": ema, "classes": list(classes), "device": str(device), "bf16": bf16,
            "pace": pace.actions if pace is not None else [],
            "score_thresholds": dict(zip(classes, thresholds)) if thresholds is not None else None,
            "calibration_s": calibration.get("seconds"),
            "position_fit": position_fit[1] if position_fit is not None else {"source": "truth"}}


def _calibrate(net, classes, device, ds, sim, rng, n: int) -> tuple[list[float], dict]:
    """Per-class score thresholds (arcell.learning.calibrate) on ``n`` frames as training sees them
    (the trainer's crop/zoom and colour jitter): fresh simulator frames never trained on, or, with a
    dataset only, its own (trained-on) images. Also returns the frames, unjittered."""
    if sim is not None:
        frames, source = sim.take(n), "fresh sim frames"
    else:
        frames, source = [ds[int(i)] for i in rng.choice(len(ds), size=min(n, len(ds)), replace=False)], "dataset"
    samples = calibrate.jittered(frames, rng)
    det = Detector(classes, net, None, PositionRegressor(), device=device)
    thresholds, report = calibrate.fit(det, samples)
    return thresholds, {"frames": len(samples), "source": source, "jittered": True,
                        "per_class": dict(zip(classes, report))}, frames


def save_untrained(path: str | Path, classes: list[str], width: int = 8, orientation_width: int = 8,
                   seed: int = 0, orientation_crop: int = TrainConfig.orientation_crop) -> Path:
    """A randomly initialised checkpoint (tests, smoke runs of the node): same format as ``train`` writes."""
    torch.manual_seed(seed)
    net = CenterNet(len(classes), DetectorConfig(width=width))
    ori = OrientationNet(len(classes), width=orientation_width, crop_size=orientation_crop)
    return save_checkpoint(path, {
        "classes": list(classes), "detector_config": DetectorConfig(width=width).to_dict(),
        "detector": net.state_dict(), "orientation": ori.state_dict(), "orientation_width": orientation_width,
        "orientation_fine_bins": ori.fine_bins, "orientation_crop": ori.crop_size,
        "position": PositionRegressor().to_dict(), "position_image_size": None, "train_config": {},
        "history": [], "steps": 0, "sim_frames": 0, "dataset": None})
