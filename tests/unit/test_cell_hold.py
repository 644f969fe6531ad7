"""The jig's hold as a feasibility criterion of the sequence planner's cell model (CellModel.held, the ``hold``
issue), on case_study_1: ROS-free, no simulator (sim.jig's holding model only)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from arcell.frames import DIRECTIONS
from arcell.planning.cell_feasible import CellModel
from arcell.products import load_product
from sim.jig import G0
from sim.params import CellParams
from tests.unit.test_ga_products import relations

HEAD_R, BOLT_LEN = 0.007, 0.044  # case_study_1's bolt p1: its 14 mm head, tip to head's top (arcell.products.builtin)


@pytest.fixture(scope="module")
def cs1():
    product = load_product("case_study_1")
    R = relations("case_study_1")
    return product, R, CellModel.from_product(product, R)


def _tipping_friction(cm: CellModel, P: CellParams) -> float:
    """The friction coefficient across the insertion at which the head-down bolt tips (sim.jig's limit, worked by
    hand): the lateral mu F acts at the shank's tip, BOLT_LEN above the bed, about the pivot at the membrane's edge
    (conform depth d up, on the head's rim); the weight, the holding stress p_h on the head's disc, the embedded wall
    and the push F itself (down on the axis, HEAD_R inside the rim) resist:
    mu* F (L - d) = m g0 r + p_h pi r^2 r + p_h d 2 r d / 2 + F r."""
    m, r, d, F = cm.props["p1"].mass, HEAD_R, P.jig_conform_depth, cm.seat_force
    ph = P.jig_vacuum_pressure * P.jig_hold_efficiency
    resist = m * G0 * r + ph * np.pi * r ** 2 * r + ph * d * 2 * r * d / 2 + F * r
    return resist / ((BOLT_LEN - d) * F)


def test_the_head_down_bolt_is_not_held_under_the_plates_insertion(cs1):
    _, _, cm = cs1
    ok, why = cm.held("p2", "-y", ["p1"])
    assert not ok
    assert "the jig does not hold p1" in why and "insertion of p2" in why and "(tip," in why
    assert "1.5 cm2" in why  # the head's disc: pi 7^2 mm^2
    # the plates stacked on it do not touch the bed (p2 hangs 1 mm above the head): still the head alone
    ok, why = cm.held("p5", "-y", ["p1", "p2", "p3"])
    assert not ok and "does not hold p1 (" in why


def test_the_block_first_is_held_under_every_insertion(cs1):
    _, _, cm = cs1
    for part, members in (("p3", ["p5"]), ("p2", ["p5", "p3"]), ("p1", ["p5", "p3", "p2"])):
        assert cm.held(part, "+y", members) == (True, "")


def test_the_tipping_limit_is_sim_jigs_worked_by_hand(cs1):
    """Across the friction a hand-worked limit predicts, the verdict flips: held at 0.95 mu*, not at 1.05 mu* (the
    48-gon head's area and levers are within 0.3 % of the disc's; the 16 load directions include the pivots')."""
    product, R, _ = cs1
    P = CellParams()
    mu = _tipping_friction(CellModel.from_product(product, R), P)
    assert 0.1 < mu < 0.8  # the default part_friction (0.8) tips it
    for f, held in ((0.95, True), (1.05, False)):
        cm = CellModel.from_product(product, R, jig=dataclasses.replace(P, part_friction=f * mu))
        assert cm.held("p2", "-y", ["p1"])[0] is held, f


def test_a_push_along_the_axis_alone_does_not_tip_it(cs1):
    """Without friction across the insertion the force line stays inside the head's footprint: held."""
    product, R, _ = cs1
    cm = CellModel.from_product(product, R, jig=dataclasses.replace(CellParams(), part_friction=1e-6))
    assert cm.held("p2", "-y", ["p1"]) == (True, "")


def test_the_bolt_first_order_has_hold_issues_where_the_jig_lost_it(cs1):
    """p1 p2 p3 p5 p4 (branch armorder's bench build: the jig lost the assembly at p2, p3, p5): a hold issue at each
    of those steps; without the criterion (hold=False) none."""
    product, R, cm = cs1
    order, dirs = ["p1", "p2", "p3", "p5", "p4"], ["+x", "+y", "+y", "+y", "-z"]
    holds = [i for i in cm.issues(order, dirs) if i.kind == "hold"]
    assert [(i.index, i.part) for i in holds] == [(1, "p2"), (2, "p3"), (3, "p5")]
    off = CellModel.from_product(product, R, hold=False)
    assert not [i for i in off.issues(order, dirs) if i.kind == "hold"]
    o = np.array([cm.index[p] for p in order])
    d = np.array([DIRECTIONS.index(x) for x in dirs])
    assert cm.cost(o, d) == 4 * (len(order) + 1) > off.cost(o, d) == 1 * (len(order) + 1)
