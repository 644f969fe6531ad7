"""Collection-session plan: objects over the table's 3 x 8 = 24 positions x 8 orientations (§2.3.1).

A session is a list of scenes; each scene places every selected object at its own
grid position with one of 8 azimuths (45° apart, 0° along the table's x axis,
counter-clockwise as in Fig 2.7). The order is stratified: for each object the
first 24 scenes visit every position once with every orientation 3 times, and
24 x 8 scenes visit every (position, orientation) pair exactly once, so a short
session (``frames``) is still spread over the table.
"""

from __future__ import annotations

import dataclasses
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


def plan_session(labels: Sequence[str], grid: TableGrid | None = None, scenes: int | None = None,
                 n_orientations: int = N_ORIENTATIONS) -> list[list[Placement]]:
    """Scenes of a session; all (position, orientation) pairs per object when ``scenes`` is None.

    Objects of one scene sit on distinct positions (spread evenly round the grid).
    """
    grid = grid or TableGrid()
    labels = list(labels)
    if n_orientations < 1:
        raise ValueError(f"n_orientations must be >= 1, got {n_orientations}")
    if not labels:
        raise ValueError("a session needs at least one object")
    if len(set(labels)) != len(labels):
        raise ValueError(f"duplicate object labels {labels}")
    n_pos, n_ori = grid.n, n_orientations
    if len(labels) > n_pos:
        raise ValueError(f"{len(labels)} objects do not fit on {n_pos} positions")
    total = n_pos * n_ori
    n_scenes = total if scenes is None else int(scenes)
    if n_scenes < 1:
        raise ValueError(f"scenes must be >= 1, got {scenes}")
    xy = grid_positions(grid)
    out = []
    for s in range(n_scenes):
        i = s % total
        k, p = divmod(i, n_pos)
        scene = []
        for j, label in enumerate(labels):
            pos = (p + j * n_pos // len(labels)) % n_pos
            # (k + p) mod n_ori over k = 0..n_ori-1 visits every orientation at each position;
            # j shifts objects so they do not all face the same way.
            ori = (k + p + j) % n_ori
            row, col = divmod(pos, grid.cols)
            scene.append(Placement(s, label, pos, row, col, float(xy[pos, 0]), float(xy[pos, 1]), ori,
                                   360.0 * ori / n_ori))
        out.append(scene)
    return out
