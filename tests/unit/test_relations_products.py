"""Relations of the built-in products against the dissertation's figures and the generators' truth."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from arcell.frames import DIRECTIONS
from arcell.planning.relations import Relations, extract_relations
from arcell.products import list_products, load_product


@lru_cache(maxsize=None)
def relations(name: str) -> Relations:
    return extract_relations(load_product(name))


def test_case_study_1_insertion_matrix_is_fig_3_13():
    R = relations("case_study_1")
    assert R.ids == ["p1", "p2", "p3", "p4", "p5"]
    fig_3_13 = [[0, 1, 1, 0, 1],
                [0, 0, 0, 0, 0],
                [0, 0, 0, 0, 0],
                [1, 0, 0, 0, 1],
                [0, 0, 0, 0, 0]]
    assert R.I.astype(int).tolist() == fig_3_13


def test_case_study_1_degree_of_constraint_matches_generator():
    p = load_product("case_study_1")
    R = relations("case_study_1")
    for pair, c in p.truth["degree_of_constraint"].items():
        a, b = pair.split("-")
        assert R.C[R.index(a), R.index(b)] == c, pair
    assert np.array_equal(R.C, R.C.T)
    # Fig 3.1: the bolt inserted last into p2, p3, p5 has CSTD 8 + 8 + 8
    p1 = R.index("p1")
    assert sum(R.C[p1, R.index(k)] for k in ("p2", "p3", "p5")) == 24


def test_motor_plate_bolts_is_fig_4_3():
    p = load_product("motor_plate_bolts")
    R = relations("motor_plate_bolts")
    for d in DIRECTIONS:
        expected = np.zeros((3, 3), dtype=bool)
        for moving, present in p.truth["interference_free"][d]:
            expected[R.index(moving), R.index(present)] = True
        assert np.array_equal(R.M[d], expected), d
    contacts = {tuple(sorted(c)) for c in p.truth["contacts"]}
    got = {tuple(sorted((R.ids[i], R.ids[j]))) for i, j in zip(*np.nonzero(R.contact)) if i < j}
    assert got == contacts


@pytest.mark.parametrize("name", ["belt_drive"])
def test_belt_drive_insertion_matrix_matches_truth_exactly(name):
    p = load_product(name)
    R = relations(name)
    truth = {tuple(t) for t in p.truth["insertions"]}
    got = set(R.insertions())
    n = len(R.ids)
    assert n == 33
    assert got == truth, (sorted(truth - got), sorted(got - truth))  # dissertation: 1021/1024; ours n*n/n*n
    ring = R.index("rubber_band")
    assert R.ring_scale["rubber_band"] > 1.0 and not R.I[ring].any() and not R.I[:, ring].any()


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in list_products() if n not in ("case_study_1", "motor_plate_bolts", "belt_drive")])
def test_variant_insertions_match_truth(name):
    p = load_product(name)
    R = relations(name)
    truth = {tuple(t) for t in p.truth["insertions"]}
    assert set(R.insertions()) == truth
    for d in DIRECTIONS:  # transposition symmetry of every rigid pair
        rigid = [k for k, q in enumerate(p.parts) if q.deformable != "ring"]
        sub = np.ix_(rigid, rigid)
        opp = ("-" if d[0] == "+" else "+") + d[1]
        assert np.array_equal(R.M[d][sub], R.M[opp][sub].T)
