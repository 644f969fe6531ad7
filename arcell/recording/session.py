"""Collection-session plan: objects over the table's 3 x 8 = 24 positions x 8 orientations (§2.3.1).

A session is a list of scenes; each scene places a group of objects on grid positions
of one row, far enough apart that their pedestals do not overlap, each with one of 8
azimuths (45° apart, 0° along the table's x axis, counter-clockwise as in Fig 2.7). The
order is stratified: for each object the first 24 scenes of its group visit every position
once with every orientation 3 times, and 24 x 8 visit every (position, orientation) pair
exactly once, so a short session is still spread over the table.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from arcell.perception.coverage import TableGrid

N_ORIENTATIONS = 8


@dataclasses.dataclass(frozen=True)
class Placement:
    """One object on its pedestal in one scene."""

    scene: int
    label: str
    position: int  # 0 .. rows*cols-1, row-major
    row: int
    col: int
    x: float  # table frame, m
    y: float
    orientation: int  # 0 .. n_orientations-1
    yaw_deg: float


def grid_positions(grid: TableGrid | None = None) -> np.ndarray:
    """(rows*cols, 2) float: table (x, y) in metres of each position, row-major (the coverage grid's cells)."""
    return (grid or TableGrid()).centres_mm() / 1000.0


def min_gap_cells(grid: TableGrid, pedestal_radius_m: float) -> int:
    """Columns between two objects of one scene so that their pedestals do not overlap."""
    if pedestal_radius_m <= 0:
        raise ValueError(f"pedestal radius must be > 0, got {pedestal_radius_m}")
    return max(1, math.ceil(2000.0 * pedestal_radius_m / grid.pitch_mm[1] - 1e-9))


def plan_session(labels: Sequence[str], grid: TableGrid | None = None, scenes: int | None = None,
                 n_orientations: int = N_ORIENTATIONS, gap_cells: int = 2) -> list[list[Placement]]:
    """Scenes of a session; every (position, orientation) pair per object when ``scenes`` is None.

    Objects of one scene stand in one grid row, ``gap_cells`` columns apart (so pedestals do not
    overlap); more objects than fit in a row are split into groups that take turns. Scene ``s``
    of a group walks position ``p`` = its index mod 24 and orientation (k + p + j) mod 8 with
    k = index // 24 and j the object's place in the group: after 24 x 8 scenes of a group
    every object has stood once on every pair.
    """
    grid = grid or TableGrid()
    labels = list(labels)
    if n_orientations < 1:
        raise ValueError(f"n_orientations must be >= 1, got {n_orientations}")
    if gap_cells < 1:
        raise ValueError(f"gap_cells must be >= 1, got {gap_cells}")
    if not labels:
        raise ValueError("a session needs at least one object")
    if len(set(labels)) != len(labels):
        raise ValueError(f"duplicate object labels {labels}")
    per_row = max(1, grid.cols // gap_cells)
    n_groups = math.ceil(len(labels) / per_row)
    size = math.ceil(len(labels) / n_groups)  # balanced groups
    groups = [labels[g * size:(g + 1) * size] for g in range(n_groups)]
    n_pos, n_ori = grid.n, n_orientations
    total = n_pos * n_ori
    n_scenes = total * n_groups if scenes is None else int(scenes)
    if n_scenes < 1:
        raise ValueError(f"scenes must be >= 1, got {scenes}")
    xy = grid_positions(grid)
    out = []
    for s in range(n_scenes):
        group = groups[s % n_groups]
        i = (s // n_groups) % total
        k, p = divmod(i, n_pos)
        row, col0 = divmod(p, grid.cols)
        scene = []
        for j, label in enumerate(group):
            col = (col0 + j * gap_cells) % grid.cols
            pos = row * grid.cols + col
            # At a fixed position p, k = 0..n_ori-1 gives every orientation once.
            ori = (k + p + j) % n_ori
            scene.append(Placement(s, label, pos, row, col, float(xy[pos, 0]), float(xy[pos, 1]), ori,
                                   360.0 * ori / n_ori))
        out.append(scene)
    return out
