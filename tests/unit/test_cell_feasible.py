"""A sequence the cell's two-finger hands can do (arcell.planning.cell_feasible, GAParams.cell_feasible) and the
fixing plan that keeps the posture (plan_fixing's keep_posture), on case_study_1's extracted relations."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from arcell.fixing.planner import mass_props_from_product, plan_fixing
from arcell.fixing.service import relation_arrays
from arcell.frames import DIRECTIONS, opposite
from arcell.planning.cell_feasible import CellModel
from arcell.planning.ga import SequenceProblem, evaluate, feasible_directions
from arcell.planning.nsga import GAParams, optimise
from arcell.planning.planner import plan_product, plan_to_dict
from arcell.planning.recheck import recheck_sequence
from arcell.products import load_product
from tests.unit.test_ga_products import relations


@pytest.fixture(scope="module")
def cs1():
    product = load_product("case_study_1")
    R = relations("case_study_1")
    return product, R, CellModel.from_product(product, R)


def _all_sequences(sp: SequenceProblem):
    """Every interference-free (order, directions) of a small product, as index arrays."""
    for perm in itertools.permutations(range(sp.n)):
        choices = [range(len(DIRECTIONS))] + [feasible_directions(sp, perm[k], perm[:k]) for k in range(1, sp.n)]
        if all(choices):
            for ds in itertools.product(*choices):
                yield np.asarray(perm), np.asarray(ds)


def test_grasp_relation_matches_the_parts_heights(cs1):
    _, _, cm = cs1
    # with the pin's axis up, the 46 mm pin stands 3 mm above the 40 mm block beside the fingers: the fingertips
    # need MIN_GRASP_DEPTH + finger_clearance = 4.5 mm, so no grasp clears the block; alone it is graspable
    ok, why = cm.grasp_free("p4", "+z", ["p5"])
    assert not ok and "3.0 mm above p5" in why and "4.5 mm" in why
    assert cm.grasp_free("p4", "+z", [])[0]
    # the bolt's head stands 1 + 5 mm above the upper plate: the pads fit on it
    assert cm.grasp_free("p1", "+y", ["p5", "p3", "p2"])[0]


def test_keep_posture_keeps_the_block_on_the_jig(cs1):
    product, R, _ = cs1
    ra = relation_arrays(R)
    props = mass_props_from_product(product)
    order, dirs = ["p5", "p3", "p2", "p1", "p4"], ["-z", "-y", "-y", "-y", "-z"]
    removal = [None] + [opposite(d) for d in dirs[1:]]
    default = plan_fixing(order, ra.ids, ra.C, ra.M, props, removal_directions=removal)
    kept = plan_fixing(order, ra.ids, ra.C, ra.M, props, removal_directions=removal, keep_posture=True)
    # Algorithm 1's lowest CoG puts the plate p3 under the block (a new base, -y up); keeping the posture, the
    # block stays on the jig with +y up while the plates and the bolt come down, and the pin needs +z up
    assert default.steps[0].bottom_part == "p3" and default.steps[0].up == "-y"
    assert [s.up for s in kept.steps] == ["+y", "+y", "+y", "+z"]
    assert [s.bottom_part for s in kept.steps[:3]] == ["p5"] * 3
    assert all(s.added_part not in s.fixed_parts for s in kept.steps)


def test_the_planners_default_order_has_three_tilts(cs1):
    _, _, cm = cs1
    issues = cm.issues(["p3", "p2", "p1", "p5", "p4"], ["-y", "-y", "-y", "+y", "+z"])
    assert {(i.part, i.kind) for i in issues} >= {("p1", "tilt"), ("p4", "tilt")}
    assert len({i.index for i in issues}) >= 2


def _best(sp, cm, base_dir=None):
    """(cell cost, -(A + C)) of the best interference-free sequence by the cell model, then A + C; with ``base_dir``
    among those whose first part takes that direction (index)."""
    best = None
    for o, d in _all_sequences(sp):
        if base_dir is not None and d[0] != base_dir:
            continue
        ev = evaluate(sp, o[None], d[None])
        key = (cm.cost(o, d), -(float(ev["A"][0]) + float(ev["Cfit"][0])))
        best = key if best is None or key < best else best
    return best


def test_cell_feasible_plan_is_the_best_of_every_sequence(cs1):
    product, R, cm = cs1
    sp = SequenceProblem.from_relations(R)
    best_cost, _ = _best(sp, cm)
    plan = plan_product(product, GAParams(generations=40, iterations=3, seed=0, cell_feasible=True))
    b = plan.best
    assert b.feasible and recheck_sequence(product, b.order, b.directions) == []
    # the fewest steps the hands cannot do (one: the pin crosses the bolt, so the sub-assembly must tilt a quarter
    # turn before it), no new base; the jig's hold rules out the bolt first on its 14 mm head (the plates and the
    # block pushed onto it would tip it over): the block p5 goes first
    assert b.cell_cost == best_cost == 6  # 1 step x (n + 1) + 0 new bases
    assert b.order == ["p5", "p3", "p2", "p1", "p4"]
    # then the dissertation's best A + C among those, up to the first part's direction, which no step of the cell
    # uses (Algorithm 1 takes none for the base) but A counts: the GA's 5 chromosomes keep +y for the block (34,
    # against 35 with -y, the direction of the plates after it)
    assert (b.cell_cost, -(b.A + b.C)) == _best(sp, cm, DIRECTIONS.index(b.directions[0]))
    cell = plan_to_dict(plan)["cell"]
    assert cell["steps_with_issues"] == 1 and cell["new_bases"] == []
    assert {i["part"] for i in cell["issues"]} == {"p4"} and "tilt" in {i["kind"] for i in cell["issues"]}
    assert b.order[-1] == "p4"


def test_without_the_hold_the_bolt_first_ties_with_the_block_first(cs1):
    """The cell model before the jig's hold (hold=False): the bolt standing on its head ranks with the block first,
    and A + C picks it (the order branch armorder's bench run lost on the jig)."""
    product, R, _ = cs1
    cm = CellModel.from_product(product, R, hold=False)
    sp = dataclasses.replace(SequenceProblem.from_relations(R), cell=cm)
    b = optimise(sp, GAParams(generations=40, iterations=3, seed=0, cell_feasible=True)).best
    assert b.cell_cost == _best(sp, cm)[0] == 6
    assert b.A + b.C == -_best(sp, cm)[1]
    assert b.order[0] == "p1" and b.max_cstd == 16


def test_default_objectives_unchanged_without_the_option():
    R = relations("case_study_1")
    a = optimise(SequenceProblem.from_relations(R), GAParams(generations=40, iterations=3, seed=0))
    assert a.best.cell_cost == 0 and a.best.max_cstd == 16
    assert GAParams().cell_feasible is False
