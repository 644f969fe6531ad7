"""Collection coverage: viewpoint novelty filter (appendix A.2), pose histograms and radar charts (Fig 2.7).

A frame is kept for an object only when its viewpoint is new: the object's pose in the camera
frame differs from every kept one by at least 25 mm along some axis (x, y or z) or by at least 30°
of rotation about some axis. Kept annotations fill a histogram per object over the table's
3 x 8 = 24 positions and the 8 orientation patterns of 45° (§2.3.1); the radar charts show it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from arcell.perception.annotator import N_AZIMUTH_BINS, ObjectAnnotation

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TableGrid:
    """The 24 placement positions: ``rows`` x ``cols`` cells centred from ``origin_mm`` with ``pitch_mm`` (table frame)."""

    origin_mm: tuple[float, float] = (250.0, -420.0)
    pitch_mm: tuple[float, float] = (120.0, 120.0)
    rows: int = 3
    cols: int = 8

    def __post_init__(self):
        if self.rows < 1 or self.cols < 1 or min(self.pitch_mm) <= 0:
            raise ValueError("a table grid needs rows, cols >= 1 and a positive pitch")

    @property
    def n(self) -> int:
        return self.rows * self.cols

    def centres_mm(self) -> np.ndarray:
        """(rows * cols, 2) float: cell centres (x, y) in mm, row-major (row = x index)."""
        i, j = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        return np.stack([self.origin_mm[0] + i.ravel() * self.pitch_mm[0],
                         self.origin_mm[1] + j.ravel() * self.pitch_mm[1]], axis=1)

    def index(self, x_mm: float, y_mm: float) -> int | None:
        """Cell of a table position (within half a pitch of a centre), None when off the grid."""
        i = round((x_mm - self.origin_mm[0]) / self.pitch_mm[0])
        j = round((y_mm - self.origin_mm[1]) / self.pitch_mm[1])
        if 0 <= i < self.rows and 0 <= j < self.cols:
            return int(i * self.cols + j)
        return None


class ViewpointFilter:
    """Appendix A.2: keep a pose only when it is new against every kept pose of the same object."""

    def __init__(self, min_translation_mm: float = 25.0, min_rotation_deg: float = 30.0):
        if min_translation_mm < 0 or min_rotation_deg < 0:
            raise ValueError("viewpoint thresholds must be >= 0")
        self.min_translation = min_translation_mm / 1000.0
        self.min_rotation = math.radians(min_rotation_deg)
        self._t: dict[str, list[np.ndarray]] = {}
        self._R: dict[str, list[np.ndarray]] = {}

    def is_novel(self, label: str, pose_camera: np.ndarray) -> bool:
        """pose_camera : (4, 4) float, the object in the camera frame."""
        T = np.asarray(pose_camera, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError("pose_camera must be a finite (4, 4) matrix")
        ts = self._t.get(label)
        if not ts:
            return True
        t = np.stack(ts)
        moved = np.max(np.abs(t - T[:3, 3]), axis=1) >= self.min_translation - 1e-12
        R = np.stack(self._R[label])
        rel = Rotation.from_matrix(np.einsum("ij,njk->nik", T[:3, :3], np.transpose(R, (0, 2, 1))))
        turned = np.max(np.abs(rel.as_rotvec()), axis=1) >= self.min_rotation - 1e-12
        return bool(np.all(moved | turned))

    def offer(self, label: str, pose_camera: np.ndarray) -> bool:
        """Keep the pose if it is novel; return whether it was kept."""
        if not self.is_novel(label, pose_camera):
            return False
        T = np.asarray(pose_camera, float)
        self._t.setdefault(label, []).append(T[:3, 3].copy())
        self._R.setdefault(label, []).append(T[:3, :3].copy())
        return True

    def kept(self, label: str) -> int:
        return len(self._t.get(label, []))


@dataclass
class Coverage:
    """Histograms of kept annotations per object: counts[label] is (24 positions, 8 azimuth bins) int.

    target_per_bin : images wanted per (position, orientation) cell; progress() is the filled fraction
    """

    labels: list[str]
    grid: TableGrid = field(default_factory=TableGrid)
    target_per_bin: int = 1
    viewpoints: ViewpointFilter = field(default_factory=ViewpointFilter)
    counts: dict[str, np.ndarray] = field(default_factory=dict)
    offered: int = 0
    kept: int = 0
    off_grid: int = 0

    def __post_init__(self):
        if self.target_per_bin < 1:
            raise ValueError("target_per_bin must be >= 1")
        for lb in self.labels:
            self.counts.setdefault(lb, np.zeros((self.grid.n, N_AZIMUTH_BINS), int))

    def offer(self, ann) -> bool:
        """Offer one annotation (ObjectAnnotation or an arcell.detections/1 detection dict).

        Kept when its viewpoint is novel (A.2); a kept annotation on the grid fills its histogram cell.
        """
        label, pose, pos, abin = _fields(ann)
        self.offered += 1
        if label not in self.counts:
            self.labels.append(label)
            self.counts[label] = np.zeros((self.grid.n, N_AZIMUTH_BINS), int)
        if pose is not None and not self.viewpoints.offer(label, pose):
            return False
        self.kept += 1
        cell = None if pos is None else self.grid.index(pos[0], pos[1])
        if cell is None:
            self.off_grid += 1
        elif abin is not None:
            self.counts[label][cell, abin] += 1
        return True

    def offer_frame(self, annotations) -> bool:
        """Offer every annotation of a frame; the frame is worth keeping when any of them was kept."""
        return any([self.offer(a) for a in annotations])

    def histogram(self, label: str) -> np.ndarray:
        """(24, 8) int: kept images per position and orientation pattern."""
        return self.counts[label]

    def azimuth_histogram(self, label: str) -> np.ndarray:
        """(8,) int over all positions."""
        return self.counts[label].sum(axis=0)

    def position_histogram(self, label: str) -> np.ndarray:
        """(24,) int over all orientations."""
        return self.counts[label].sum(axis=1)

    def progress(self, label: str | None = None) -> float:
        """Fraction of (position, orientation) cells with at least target_per_bin images, in [0, 1]."""
        labels = [label] if label is not None else self.labels
        if not labels:
            return 0.0
        filled = sum(int(np.sum(np.minimum(self.counts[lb], self.target_per_bin))) for lb in labels)
        return filled / (len(labels) * self.grid.n * N_AZIMUTH_BINS * self.target_per_bin)

    def least_covered(self, label: str) -> tuple[int, int]:
        """(position cell, azimuth bin) with the fewest images (ties: the first)."""
        c = self.counts[label]
        i = int(np.argmin(c))
        return divmod(i, N_AZIMUTH_BINS)

    def to_dict(self) -> dict:
        return {"grid": {"origin_mm": list(self.grid.origin_mm), "pitch_mm": list(self.grid.pitch_mm),
                         "rows": self.grid.rows, "cols": self.grid.cols},
                "target_per_bin": self.target_per_bin, "offered": self.offered, "kept": self.kept,
                "off_grid": self.off_grid, "progress": self.progress(),
                "counts": {lb: self.counts[lb].tolist() for lb in self.labels}}

    def radar_png(self, path: str | Path, label: str | None = None, dpi: int = 80) -> Path:
        """Fig 2.7: a rows x cols grid of radar charts (one per table position) of the 8 orientation
        patterns, 0° to the right and 45° steps counter-clockwise; all objects summed unless ``label``."""
        labels = [label] if label else self.labels
        counts = sum((self.counts[lb] for lb in labels), np.zeros((self.grid.n, N_AZIMUTH_BINS), int))
        title = label or ", ".join(labels)
        return radar_grid_png(path, counts, self.grid.cols, [f"pos {c}" for c in range(self.grid.n)],
                              self.target_per_bin,
                              f"collection coverage ({title}): {100 * self.progress(label):.0f} %", dpi=dpi)


def radar_grid_png(path: str | Path, counts, cols: int, titles, target: int, title: str, dpi: int = 80) -> Path:
    """A grid of radar charts, ``cols`` per row: one per row of ``counts`` ((cells, bins) int), its
    bins as equal azimuth sectors (0° to the right, counter-clockwise), the ``target`` per bin dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = np.asarray(counts)
    if counts.ndim != 2 or counts.shape[0] < 1 or counts.shape[1] < 3 or cols < 1:
        raise ValueError(f"radar charts need (cells >= 1, bins >= 3) counts and cols >= 1, got {counts.shape}")
    n, nb = counts.shape
    rows = -(-n // cols)
    top = max(int(counts.max()), target, 1)
    fig, axes = plt.subplots(rows, cols, subplot_kw={"projection": "polar"},
                             figsize=(1.6 * cols, 1.7 * rows + 0.4), squeeze=False)
    angles = np.radians(np.arange(nb) * 360.0 / nb)
    closed = np.r_[angles, angles[:1]]
    for cell in range(rows * cols):
        ax = axes[cell // cols][cell % cols]
        if cell >= n:
            ax.set_visible(False)
            continue
        v = counts[cell].astype(float)
        ax.plot(closed, np.r_[v, v[:1]], color="tab:blue", lw=1.2)
        ax.fill(closed, np.r_[v, v[:1]], color="tab:blue", alpha=0.3)
        ax.plot(closed, np.full(len(closed), target), color="tab:red", lw=0.6, ls="--")
        ax.set_ylim(0, 1.1 * top)  # the dashed target stays visible on a full bin
        ax.set_xticks(angles)
        ax.set_xticklabels([f"{int(round(a))}" for a in np.degrees(angles)], fontsize=5)
        ax.set_yticklabels([])
        ax.set_title(str(titles[cell]), fontsize=6, pad=2)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _fields(ann):
    """(label, pose_camera or None, table position mm or None, azimuth bin or None) of an annotation."""
    if isinstance(ann, ObjectAnnotation):
        return ann.label, ann.pose_camera, ann.table_position_mm, ann.azimuth_bin
    if isinstance(ann, dict):
        label = ann["results"][0]["hypothesis"]["class_id"]
        pose = ann.get("pose")
        pose = None if pose is None else np.asarray(pose, float)
        pos = ann.get("table_position_mm")
        return label, pose, pos, ann.get("azimuth_bin")
    raise TypeError(f"cannot read an annotation from {type(ann).__name__}")
