"""Detector (CenterNet-like, 300x300), 8-class azimuth classifier (Fig 2.15) and Eq 2.4 position regressor.

Everything here is torch/numpy only: box geometry (IoU, NMS) is written out because torchvision
is not available beside this torch build.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

INPUT_SIZE = 300  # SSD300 input, §2.3.3
STRIDE = 4  # heatmap resolution: 300 / 4 = 75
CROP_SIZE = 128  # orientation classifier input, §2.3.3 (checkpoints that do not name their crop size)
N_AZIMUTH = 8  # 45 degree bins
N_FINE = 40  # the orientation head's training bins: 9 degrees, 5 per azimuth class


# ----------------------------------------------------------------------------- box geometry
def box_iou(a: np.ndarray | torch.Tensor, b: np.ndarray | torch.Tensor) -> np.ndarray:
    """Pairwise IoU. a : (n, 4), b : (m, 4) as x0, y0, x1, y1 -> (n, m) float64."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    area_a = np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return iou


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy non-maximum suppression. boxes : (n, 4), scores : (n,) -> kept indices, best first."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if boxes.shape[0] != scores.shape[0]:
        raise ValueError(f"nms: {boxes.shape[0]} boxes but {scores.shape[0]} scores")
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    while order.size:
        i = int(order[0])
        keep.append(i)
        if order.size == 1:
            break
        ious = box_iou(boxes[i:i + 1], boxes[order[1:]])[0]
        order = order[1:][ious <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def batched_nms(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou_threshold: float) -> np.ndarray:
    """NMS within each class; returns kept indices sorted by score."""
    classes = np.asarray(classes).reshape(-1)
    keep = []
    for c in np.unique(classes):
        idx = np.flatnonzero(classes == c)
        keep.extend(idx[nms(boxes[idx], scores[idx], iou_threshold)].tolist())
    keep = np.asarray(keep, dtype=np.int64)
    return keep[np.argsort(-np.asarray(scores)[keep], kind="stable")] if keep.size else keep


# ----------------------------------------------------------------------------- detector
def _conv(cin: int, cout: int, k: int = 3, s: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


@dataclass(frozen=True)
class DetectorConfig:
    """Widths of the small encoder-decoder; ``width`` scales all of them."""

    width: int = 16
    head: int = 32

    def to_dict(self) -> dict:
        return {"width": self.width, "head": self.head}


class CenterNet(nn.Module):
    """Single-shot multi-class detector at 300x300: heatmap (C), size (2) and offset (2) at stride 4.

    forward(x : (b, 3, 300, 300) float in [0, 1]) -> dict of heatmap logits (b, C, 75, 75),
    wh (b, 2, 75, 75) box size in input px / STRIDE, offset (b, 2, 75, 75) sub-cell centre.
    """

    def __init__(self, num_classes: int, config: DetectorConfig = DetectorConfig()):
        super().__init__()
        if num_classes < 1:
            raise ValueError("num_classes must be >= 1")
        w = config.width
        self.num_classes = num_classes
        self.config = config
        self.s2 = nn.Sequential(_conv(3, w, s=2), _conv(w, w))  # 150
        self.s4 = nn.Sequential(_conv(w, 2 * w, s=2), _conv(2 * w, 2 * w))  # 75
        self.s8 = nn.Sequential(_conv(2 * w, 4 * w, s=2), _conv(4 * w, 4 * w))  # 38
        self.s16 = nn.Sequential(_conv(4 * w, 6 * w, s=2), _conv(6 * w, 6 * w), _conv(6 * w, 6 * w))  # 19
        self.up16 = _conv(6 * w, 4 * w, k=1)
        self.fuse8 = _conv(4 * w, 4 * w)
        self.up8 = _conv(4 * w, 2 * w, k=1)
        self.fuse4 = _conv(2 * w, config.head)
        self.hm = nn.Sequential(_conv(config.head, config.head), nn.Conv2d(config.head, num_classes, 1))
        self.wh = nn.Sequential(_conv(config.head, config.head), nn.Conv2d(config.head, 2, 1))
        self.off = nn.Conv2d(config.head, 2, 1)
        # Focal-loss prior (CenterNet): start with p = 0.01 everywhere so early loss is sane.
        nn.init.constant_(self.hm[-1].bias, -4.6)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        f4 = self.s4(self.s2(x))
        f8 = self.s8(f4)
        f16 = self.s16(f8)
        u8 = F.interpolate(self.up16(f16), size=f8.shape[-2:], mode="nearest") + f8
        u8 = self.fuse8(u8)
        u4 = F.interpolate(self.up8(u8), size=f4.shape[-2:], mode="nearest") + f4
        h = self.fuse4(u4)
        return {"hm": self.hm(h), "wh": self.wh(h), "off": self.off(h)}


SMALL_SIDE = 12.0  # heatmap cells (48 input px): objects whose sqrt(w h) is under this count as small


def gaussian_targets(boxes: list[np.ndarray], labels: list[np.ndarray], num_classes: int,
                     size: int = INPUT_SIZE, small_weight: float = 1.0) -> dict[str, torch.Tensor]:
    """CenterNet training targets for a batch.

    boxes[i] : (n, 4) x0, y0, x1, y1 in input px; labels[i] : (n,) class index.
    Returns hm (b, C, R, R), wh and off (b, 2, R, R), mask (b, 1, R, R) with R = size / STRIDE, and
    pos_weight (b, 1, R, R): at each centre the weight of that object's positive heatmap loss,
    ``SMALL_SIDE / sqrt(w h)`` clipped to [1, small_weight] (1 everywhere with small_weight 1).
    """
    r = int(np.ceil(size / STRIDE))
    b = len(boxes)
    hm = np.zeros((b, num_classes, r, r), np.float32)
    wh = np.zeros((b, 2, r, r), np.float32)
    off = np.zeros((b, 2, r, r), np.float32)
    mask = np.zeros((b, 1, r, r), np.float32)
    pw = np.ones((b, 1, r, r), np.float32)
    ys, xs = np.mgrid[0:r, 0:r].astype(np.float32)
    for i, (bx, lb) in enumerate(zip(boxes, labels)):
        bx = np.asarray(bx, np.float32).reshape(-1, 4) / STRIDE
        # Large boxes first, so a small object's centre cell keeps its own size target.
        order = np.argsort(-(bx[:, 2] - bx[:, 0]) * (bx[:, 3] - bx[:, 1]))
        for j in order:
            x0, y0, x1, y1 = bx[j]
            w, h = x1 - x0, y1 - y0
            if w <= 0.25 or h <= 0.25:
                continue
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            ix, iy = int(np.clip(cx, 0, r - 1)), int(np.clip(cy, 0, r - 1))
            # Elliptical gaussian with sigma ~ box/6 (TTFNet), at least one cell.
            sx, sy = max(w / 6.0, 0.8), max(h / 6.0, 0.8)
            g = np.exp(-((xs - ix) ** 2) / (2 * sx * sx) - ((ys - iy) ** 2) / (2 * sy * sy))
            c = int(lb[j])
            hm[i, c] = np.maximum(hm[i, c], g)
            hm[i, c, iy, ix] = 1.0
            wh[i, :, iy, ix] = (w, h)
            off[i, :, iy, ix] = (cx - ix, cy - iy)
            mask[i, 0, iy, ix] = 1.0
            pw[i, 0, iy, ix] = min(max(SMALL_SIDE / float(np.sqrt(w * h)), 1.0), max(small_weight, 1.0))
    return {k: torch.from_numpy(v) for k, v in (("hm", hm), ("wh", wh), ("off", off), ("mask", mask),
                                                ("pos_weight", pw))}


def centernet_loss(out: dict[str, torch.Tensor], tgt: dict[str, torch.Tensor],
                   wh_weight: float = 0.1) -> tuple[torch.Tensor, dict[str, float]]:
    """Penalty-reduced focal loss on the heatmap + L1 size/offset at object centres (CenterNet).

    Each object's positive term is weighted by ``tgt['pos_weight']`` where given (still normalised
    by the object count, so a weight above 1 adds to that object's share)."""
    logits = out["hm"]
    gt = tgt["hm"]
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = gt.eq(1).float()
    wpos = pos * tgt["pos_weight"] if "pos_weight" in tgt else pos
    neg = 1.0 - pos
    pos_loss = (torch.log(p) * (1 - p) ** 2 * wpos).sum()
    neg_loss = (torch.log(1 - p) * p ** 2 * (1 - gt) ** 4 * neg).sum()
    n = pos.sum().clamp(min=1.0)
    l_hm = -(pos_loss + neg_loss) / n
    m = tgt["mask"]
    nm = m.sum().clamp(min=1.0)
    l_wh = (torch.abs(out["wh"] - tgt["wh"]) * m).sum() / nm
    l_off = (torch.abs(out["off"] - tgt["off"]) * m).sum() / nm
    loss = l_hm + wh_weight * l_wh + l_off
    return loss, {"hm": l_hm.item(), "wh": l_wh.item(), "off": l_off.item()}


@torch.no_grad()
def decode(out: dict[str, torch.Tensor], top_k: int = 50, score_threshold: float = 0.05,
           nms_iou: float = 0.6) -> list[dict[str, np.ndarray]]:
    """Peaks of the heatmap -> per image boxes (n, 4) in input px, scores (n,), classes (n,)."""
    hm = torch.sigmoid(out["hm"])
    peaks = F.max_pool2d(hm, 3, stride=1, padding=1)
    hm = hm * (peaks == hm).float()
    b, c, r, _ = hm.shape
    results = []
    for i in range(b):
        flat = hm[i].reshape(-1)
        k = min(top_k, flat.numel())
        scores, idx = torch.topk(flat, k)
        keep = scores >= score_threshold
        scores, idx = scores[keep], idx[keep]
        cls = idx // (r * r)
        pix = idx % (r * r)
        ys, xs = (pix // r), (pix % r)
        w = out["wh"][i, 0, ys, xs].clamp(min=0)
        h = out["wh"][i, 1, ys, xs].clamp(min=0)
        cx = xs.float() + out["off"][i, 0, ys, xs]
        cy = ys.float() + out["off"][i, 1, ys, xs]
        boxes = torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1) * STRIDE
        boxes = boxes.clamp(0, r * STRIDE).numpy().astype(np.float64)
        s = scores.numpy().astype(np.float64)
        cl = cls.numpy().astype(np.int64)
        if len(s) and nms_iou < 1.0:
            k = batched_nms(boxes, s, cl, nms_iou)
            boxes, s, cl = boxes[k], s[k], cl[k]
        results.append({"boxes": boxes, "scores": s, "classes": cl})
    return results


# ----------------------------------------------------------------------------- orientation (Fig 2.15)
class OrientationNet(nn.Module):
    """VGG-like azimuth classifier on square crops: 5x5 then 3x3 convolutions, FC layers at the end.

    forward(x : (b, 3, crop_size, crop_size), labels (b,)) -> logits (b, fine_bins); ``class_probs`` turns them into
    the probabilities of the 8 azimuth classes (class k means azimuth in [45k - 22.5, 45k + 22.5) deg).
    Class-conditional: the detected label is given as a one-hot so one net serves all objects.

    The head has ``fine_bins`` outputs (9 degrees each, 5 per class), trained on a circular Gaussian
    around the true azimuth (``soft_targets``): a crop 3 degrees from a class boundary is taught that,
    not only its class, which gains about 4 points of class accuracy over plain 8-way training at equal
    steps. fine_bins == n_bins is the plain 8-way classifier (checkpoints written before this change).
    """

    def __init__(self, num_classes: int, width: int = 16, n_bins: int = N_AZIMUTH, fine_bins: int = N_FINE,
                 sigma_bins: float = 1.0, crop_size: int = CROP_SIZE):
        super().__init__()
        if fine_bins % n_bins or (fine_bins // n_bins) % 2 == 0:
            raise ValueError(f"fine_bins must be an odd multiple of n_bins ({n_bins}), got {fine_bins}")
        if crop_size < 32 or crop_size % 16:
            raise ValueError(f"crop_size must be a multiple of 16 and >= 32 (four 2x poolings), got {crop_size}")
        w = width
        self.crop_size = crop_size
        self.num_classes = num_classes
        self.n_bins, self.fine_bins, self.sigma_bins = n_bins, fine_bins, sigma_bins
        per = fine_bins // n_bins
        # fine bin j (centred on j * 360 / fine_bins) lies inside azimuth class ((j + per // 2) // per) % n_bins
        self.register_buffer("fine_to_class", ((torch.arange(fine_bins) + per // 2) // per) % n_bins,
                             persistent=False)
        self.features = nn.Sequential(
            _conv(3, w, 5), nn.MaxPool2d(2),  # crop / 2 (64 at 128)
            _conv(w, 2 * w, 5), nn.MaxPool2d(2),  # / 4
            _conv(2 * w, 4 * w, 3), _conv(4 * w, 4 * w, 3), nn.MaxPool2d(2),  # / 8
            _conv(4 * w, 4 * w, 3), nn.MaxPool2d(2),  # / 16
        )
        cells = (crop_size // 16) ** 2
        self.fc = nn.Sequential(
            nn.Linear(4 * w * cells + num_classes, 128), nn.ReLU(inplace=True), nn.Dropout(0.2),
            nn.Linear(128, fine_bins),
        )

    def forward(self, x: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        f = self.features(x).flatten(1)
        onehot = F.one_hot(labels.long(), self.num_classes).float()
        return self.fc(torch.cat([f, onehot], 1))

    def class_probs(self, logits: torch.Tensor) -> torch.Tensor:
        """(b, fine_bins) logits -> (b, n_bins) probabilities of the azimuth classes."""
        p = torch.softmax(logits.float(), 1)
        out = torch.zeros(p.shape[0], self.n_bins, device=p.device)
        return out.index_add_(1, self.fine_to_class, p)

    def soft_targets(self, azimuth_deg: np.ndarray) -> torch.Tensor:
        """(b,) azimuths in degrees -> (b, fine_bins) target distributions (circular Gaussian)."""
        step = 360.0 / self.fine_bins
        d = (np.arange(self.fine_bins)[None] * step - np.asarray(azimuth_deg, np.float64)[:, None] + 180.0) % 360.0 - 180.0
        w = np.exp(-0.5 * (d / (self.sigma_bins * step)) ** 2)
        return torch.as_tensor(w / w.sum(1, keepdims=True), dtype=torch.float32)


def azimuth_bin(azimuth_deg: float | np.ndarray, n_bins: int = N_AZIMUTH) -> np.ndarray | int:
    """Azimuth in degrees -> bin index (bin k centred on k * 360 / n_bins)."""
    step = 360.0 / n_bins
    b = np.floor((np.asarray(azimuth_deg, dtype=np.float64) % 360.0 + step / 2) / step).astype(np.int64) % n_bins
    return int(b) if b.ndim == 0 else b


def crop_square(rgb: np.ndarray, box, size: int = CROP_SIZE, pad: float = 0.1) -> np.ndarray:
    """Crop ``box`` (x0, y0, x1, y1 px, padded by ``pad``) and letterbox it into size x size (aspect fixed).

    rgb : (h, w, 3) uint8 -> (size, size, 3) uint8.
    """
    import cv2

    h, w = rgb.shape[:2]
    x0, y0, x1, y1 = (float(v) for v in box)
    bw, bh = max(x1 - x0, 1.0), max(y1 - y0, 1.0)
    x0, x1 = x0 - pad * bw, x1 + pad * bw
    y0, y1 = y0 - pad * bh, y1 + pad * bh
    ix0, iy0 = int(np.clip(np.floor(x0), 0, w - 1)), int(np.clip(np.floor(y0), 0, h - 1))
    ix1, iy1 = int(np.clip(np.ceil(x1), ix0 + 1, w)), int(np.clip(np.ceil(y1), iy0 + 1, h))
    crop = rgb[iy0:iy1, ix0:ix1]
    ch, cw = crop.shape[:2]
    scale = size / max(ch, cw)
    nw, nh = max(1, int(round(cw * scale))), max(1, int(round(ch * scale)))
    resized = cv2.resize(crop, (nw, nh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    out = np.zeros((size, size, 3), np.uint8)
    oy, ox = (size - nh) // 2, (size - nw) // 2
    out[oy:oy + nh, ox:ox + nw] = resized
    return out


# ----------------------------------------------------------------------------- position (Eq 2.4)
def position_features(boxes: np.ndarray, intercept: bool = True, order: int = 1) -> np.ndarray:
    """Eq 2.4 inputs X1..X4 = centre x, centre y, height, width (px) of (n, 4) boxes; plus 1 if intercept.

    order 2 appends the ten second-order products of X1..X4 (scaled to 100 px units): a perspective
    camera maps the table to the image by a homography, which a first-order model only approximates
    (14 mm mean error over the synthetic table against 5 mm with order 2, ground-truth boxes).
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    cx = (boxes[:, 0] + boxes[:, 2]) / 2
    cy = (boxes[:, 1] + boxes[:, 3]) / 2
    h = boxes[:, 3] - boxes[:, 1]
    w = boxes[:, 2] - boxes[:, 0]
    base = [cx, cy, h, w]
    cols = list(base)
    if order >= 2:
        u = [v / 100.0 for v in base]
        cols += [u[i] * u[j] for i in range(4) for j in range(i, 4)]
    if intercept:
        cols.append(np.ones_like(cx))
    return np.stack(cols, 1)


@dataclass
class PositionRegressor:
    """Eq 2.4: P_x = sum a_i X_i, P_y = sum b_i X_i, fitted by least squares, one pair per class.

    The pure Eq 2.4 has no constant term (``intercept=False``) and is first order (``order=1``); with a
    table frame whose origin is not at the principal point the constant term is what makes the linear
    model fit, and a tilted camera's perspective needs the second-order terms, so both are on by default.
    coef[label] : (k, 2) with k = 4 (+10 for order 2) (+1); row i holds (a_i, b_i). ``global`` is the fit
    over all classes.
    """

    intercept: bool = True
    coef: dict[str, list[list[float]]] | None = None
    order: int = 2

    def __post_init__(self):
        if self.order not in (1, 2):
            raise ValueError(f"PositionRegressor order must be 1 or 2, not {self.order}")

    def _features(self, boxes: np.ndarray) -> np.ndarray:
        return position_features(boxes, self.intercept, self.order)

    def fit(self, boxes: np.ndarray, labels: list[str], positions_mm: np.ndarray,
            min_per_class: int = 8) -> PositionRegressor:
        """boxes : (n, 4) px, labels : n names, positions_mm : (n, 2) table position in mm."""
        X = self._features(boxes)
        Y = np.asarray(positions_mm, dtype=np.float64).reshape(-1, 2)
        if X.shape[0] != Y.shape[0] or X.shape[0] != len(labels):
            raise ValueError("fit: boxes, labels and positions differ in length")
        if X.shape[0] < X.shape[1]:
            raise ValueError(f"fit: need at least {X.shape[1]} samples, got {X.shape[0]}")
        coef = {"global": np.linalg.lstsq(X, Y, rcond=None)[0].tolist()}
        labels_arr = np.asarray(labels)
        for name in sorted(set(labels)):
            sel = labels_arr == name
            if sel.sum() >= max(min_per_class, 2 * X.shape[1]):
                coef[name] = np.linalg.lstsq(X[sel], Y[sel], rcond=None)[0].tolist()
        self.coef = coef
        return self

    def predict(self, boxes: np.ndarray, labels: list[str]) -> np.ndarray:
        """(n, 4) boxes in px + n labels -> (n, 2) positions in mm."""
        if not self.coef:
            raise RuntimeError("PositionRegressor is not fitted")
        X = self._features(boxes)
        out = np.zeros((X.shape[0], 2))
        for i, name in enumerate(labels):
            A = np.asarray(self.coef.get(name, self.coef["global"]))
            out[i] = X[i] @ A
        return out

    def to_dict(self) -> dict:
        return {"intercept": self.intercept, "order": self.order, "coef": self.coef}

    @classmethod
    def from_dict(cls, d: dict | None) -> PositionRegressor:
        if not d:
            return cls()
        # checkpoints written before the order field hold first-order fits
        return cls(intercept=bool(d.get("intercept", True)), coef=d.get("coef"), order=int(d.get("order", 1)))


def to_tensor(rgb_batch: np.ndarray) -> torch.Tensor:
    """(b, h, w, 3) uint8 -> (b, 3, h, w) float in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(rgb_batch)).permute(0, 3, 1, 2).float().div_(255.0)
