"""Session plan: 24 positions x 8 orientations, stratified order, distinct positions per scene."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from arcell.perception.coverage import TableGrid
from arcell.recording.session import grid_positions, plan_session


def test_grid_is_the_coverage_grid():
    g = TableGrid()
    xy = grid_positions(g)
    assert xy.shape == (24, 2) and len({tuple(p) for p in np.round(xy, 6)}) == 24
    # every planned position falls in its own coverage cell
    assert [g.index(x * 1000, y * 1000) for x, y in xy] == list(range(24))


@pytest.mark.parametrize("labels", ["abc", "abcdef"])
def test_full_session_covers_every_pair_once_per_object(labels):
    scenes = plan_session(list(labels))
    n_groups = 1 if len(labels) <= 4 else 2
    assert len(scenes) == 24 * 8 * n_groups
    for label in labels:
        pairs = Counter((p.position, p.orientation) for s in scenes for p in s if p.label == label)
        assert len(pairs) == 192 and set(pairs.values()) == {1}
    for s in scenes:
        assert len({p.row for p in s}) == 1  # one row, columns >= 2 apart: pedestals never overlap
        cols = sorted(p.col for p in s)
        assert all(min(abs(a - b), 8 - abs(a - b)) >= 2 for a in cols for b in cols if a != b)
        assert all(abs(a - b) >= 2 for a in cols for b in cols if a != b)
    assert {p.yaw_deg for s in scenes for p in s} == {45.0 * k for k in range(8)}


def test_short_session_is_stratified():
    scenes = plan_session(["a"], scenes=24)
    assert Counter(s[0].position for s in scenes) == Counter(range(24))
    assert set(Counter(s[0].orientation for s in scenes).values()) == {3}


def test_gap_from_pedestal_size():
    from arcell.recording.session import min_gap_cells

    assert min_gap_cells(TableGrid(), 0.113) == 2  # the database's 226 mm pedestals on a 120 mm pitch
    assert min_gap_cells(TableGrid(), 0.05) == 1


def test_bad_plans_rejected():
    with pytest.raises(ValueError):
        plan_session([])
    with pytest.raises(ValueError):
        plan_session(["a", "a"])
    with pytest.raises(ValueError):
        plan_session(["a"], scenes=0)
    with pytest.raises(ValueError):
        plan_session(["a"], n_orientations=0)
