"""Inference: ``Detector.load(ckpt).detect(rgb)`` -> labelled boxes with azimuth class and table position."""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import cv2
import numpy as np
import torch

from arcell.learning import calibrate
from arcell.learning.checkpoint import CheckpointError, load_checkpoint
from arcell.learning.models import (
    CROP_SIZE,
    INPUT_SIZE,
    N_AZIMUTH,
    CenterNet,
    DetectorConfig,
    OrientationNet,
    PositionRegressor,
    crop_square,
    decode,
    to_tensor,
)
from arcell.learning.serving import DetectorParams, detections_payload  # noqa: F401 (the node's API)

log = logging.getLogger(__name__)


def pick_device(device: str | None = None) -> torch.device:
    """'cpu', 'cuda' or None (CUDA when present, else CPU)."""
    if device in (None, "", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def native_bf16(device: torch.device) -> bool:
    """Whether bf16 matmuls / convolutions run natively (faster than fp32) on ``device``."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:  # the kernels torch dispatches to: ATEN_CPU_CAPABILITY=avx2 makes an AMX machine run as an AVX2 one
        if torch.backends.cpu.get_cpu_capability() in ("DEFAULT", "NO AVX", "AVX2", "ZVECTOR", "VSX"):
            return False
    except (AttributeError, RuntimeError):
        pass
    cpu = getattr(torch, "cpu", None)
    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        fn = getattr(cpu, probe, None)
        try:
            if fn is not None and fn():
                return True
        except RuntimeError:
            pass
    return False


def autocast(device: torch.device, precision: str = "auto"):
    """(context, used): bf16 autocast for training (weights and the optimiser stay fp32) or a no-op.

    precision 'auto' uses bf16 where it runs natively (:func:`native_bf16`): about 3x per detector
    step on an AMX CPU; elsewhere fp32, since emulated bf16 is slower than fp32.
    """
    use = precision == "bf16" or (precision == "auto" and native_bf16(device))
    return (torch.autocast(device.type, dtype=torch.bfloat16) if use else contextlib.nullcontext()), use


class Detector:
    """Detector + orientation classifier + Eq 2.4 position regressor, as restored from one checkpoint.

    ``score_thresholds`` (one raw score per class, :mod:`arcell.learning.calibrate`) calibrate the
    scores: a detection's ``score`` is then the calibrated one (its class's threshold maps to 0.5) and
    ``raw_score`` the heatmap peak. None: the raw scores as they are."""

    def __init__(self, classes: list[str], detector: CenterNet, orientation: OrientationNet | None,
                 position: PositionRegressor, position_image_size: tuple[int, int] | None = None,
                 device: torch.device | str = "cpu", source: str = "",
                 score_thresholds: list[float] | None = None):
        self.classes = list(classes)
        self.device = torch.device(device)
        self.net = detector.to(self.device).eval()
        self.orientation = orientation.to(self.device).eval() if orientation is not None else None
        self.position = position
        self.position_image_size = position_image_size  # (w, h) of the images the regressor was fitted on
        self.source = source
        self.score_thresholds = calibrate.check_thresholds(score_thresholds, len(self.classes))

    @classmethod
    def load(cls, path: str | Path, device: str | None = "cpu",
             expected_classes: list[str] | None = None) -> Detector:
        """Restore from a checkpoint; CheckpointError (a ValueError) names what is wrong."""
        ck = load_checkpoint(path, expected_classes)
        classes = list(ck["classes"])
        try:
            net = CenterNet(len(classes), DetectorConfig(**ck["detector_config"]))
            net.load_state_dict(ck["detector"])
            ori = None
            if ck.get("orientation") is not None:
                # checkpoints without the key have the plain 8-way head
                # and those without orientation_crop were trained on 128 px crops
                ori = OrientationNet(len(classes), width=int(ck.get("orientation_width", 16)),
                                     fine_bins=int(ck.get("orientation_fine_bins", N_AZIMUTH)),
                                     crop_size=int(ck.get("orientation_crop", CROP_SIZE)))
                ori.load_state_dict(ck["orientation"])
            thresholds = calibrate.check_thresholds(ck.get("score_thresholds"), len(classes))
        except (RuntimeError, TypeError, KeyError, ValueError) as exc:
            raise CheckpointError(f"checkpoint {path}: weights do not fit the model: {exc}") from None
        size = ck.get("position_image_size")
        return cls(classes, net, ori, PositionRegressor.from_dict(ck.get("position")),
                   tuple(size) if size else None, pick_device(device), str(path), thresholds)

    @torch.no_grad()
    def detect_batch(self, images: list[np.ndarray], score_threshold: float = 0.5,
                     orientation_min_score: float = 0.0) -> list[list[dict]]:
        """images : list of (h, w, 3) uint8 RGB -> per image a list of detection dicts:
        label, class_index, score, bbox [x0, y0, x1, y1] px, azimuth_bin, azimuth_deg, azimuth_score,
        position_mm [x, y] (None when the regressor is not fitted). The azimuth classifier runs only on
        detections scoring >= ``orientation_min_score`` (others get azimuth_bin -1): evaluation at a low
        threshold need not classify 50 crops per frame."""
        batch = []
        for img in images:
            if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                shape = getattr(img, "shape", None)
                raise ValueError(f"detect expects (h, w, 3) uint8 RGB, got {shape} {getattr(img, 'dtype', '')}")
            if img.shape[0] < 8 or img.shape[1] < 8:
                raise ValueError(f"image too small: {img.shape}")
            interp = cv2.INTER_AREA if img.shape[1] > INPUT_SIZE else cv2.INTER_LINEAR
            batch.append(cv2.resize(img, (INPUT_SIZE, INPUT_SIZE), interpolation=interp))
        out = self.net(to_tensor(np.stack(batch)).to(self.device))
        out = {k: v.float().cpu() for k, v in out.items()}
        thr = min(score_threshold, 1.0)
        decoded = decode(out, score_threshold=calibrate.raw_threshold(thr, self.score_thresholds))
        results = []
        for img, d in zip(images, decoded):
            h, w = img.shape[:2]
            raw = d["scores"]
            scores = calibrate.apply(raw, d["classes"], self.score_thresholds)
            keep = np.flatnonzero(scores >= thr) if self.score_thresholds is not None else np.arange(len(raw))
            keep = keep[np.argsort(-scores[keep], kind="stable")]
            boxes = d["boxes"][keep] * np.array([w, h, w, h]) / INPUT_SIZE
            results.append(self._describe(img, boxes, scores[keep], d["classes"][keep], orientation_min_score,
                                          raw[keep]))
        return results

    def detect(self, rgb: np.ndarray, score_threshold: float = 0.5, orientation_min_score: float = 0.0) -> list[dict]:
        return self.detect_batch([rgb], score_threshold, orientation_min_score)[0]

    def _describe(self, img, boxes, scores, classes, orientation_min_score: float = 0.0,
                  raw_scores=None) -> list[dict]:
        labels = [self.classes[int(c)] for c in classes]
        n = len(labels)
        az_bin = np.full(n, -1, np.int64)
        az_score = np.zeros(n)
        sel = np.flatnonzero(np.asarray(scores) >= orientation_min_score) if n else np.zeros(0, np.int64)
        if sel.size and self.orientation is not None:
            crops = np.stack([crop_square(img, boxes[i], self.orientation.crop_size) for i in sel])
            logits = self.orientation(to_tensor(crops).to(self.device),
                                      torch.as_tensor(np.asarray(classes)[sel], device=self.device))
            prob = self.orientation.class_probs(logits).cpu().numpy()
            az_bin[sel], az_score[sel] = prob.argmax(1), prob.max(1)
        pos = None
        if n and self.position.coef:
            b = boxes
            if self.position_image_size is not None:
                pw, ph = self.position_image_size
                h, w = img.shape[:2]
                b = boxes * np.array([pw / w, ph / h, pw / w, ph / h])
            pos = self.position.predict(b, labels)
        dets = []
        for i in range(n):
            dets.append({
                "label": labels[i], "class_index": int(classes[i]), "score": float(scores[i]),
                "raw_score": float(raw_scores[i] if raw_scores is not None else scores[i]),
                "bbox": [float(v) for v in boxes[i]],
                "azimuth_bin": int(az_bin[i]),
                "azimuth_deg": float(az_bin[i] * 360.0 / N_AZIMUTH) if az_bin[i] >= 0 else None,
                "azimuth_score": float(az_score[i]),
                "position_mm": [float(pos[i, 0]), float(pos[i, 1])] if pos is not None else None,
            })
        return dets


def load_detector(path: str | Path, device: str | None = "cpu", expected_classes: list[str] | None = None):
    """What the detector node serves: a :class:`Detector`, or a tray detector
    (arcell.learning.tray.TrayDetector) when the checkpoint is one. Both have ``classes``, ``source`` and
    ``detect(rgb, score_threshold)``; CheckpointError names what is wrong."""
    ck = load_checkpoint(path, expected_classes)
    if ck.get("tray") is not None:
        from arcell.learning.tray import TrayDetector

        return TrayDetector.load(path, expected_classes)
    return Detector.load(path, device=device, expected_classes=expected_classes)
