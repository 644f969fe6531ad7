"""Fixing plans on the built-in products (Fig 4.3, Table 4.2, belt_drive), the schema, the service and the CLI."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from arcell.fixing import planner as fx
from arcell.fixing import service
from arcell.planning import relations
from arcell.products import load_product

IDS = ["motor", "plate", "bolts"]
C_FIG = np.array([[0, 1, 0], [0, 0, 0], [1, 1, 0]])  # Fig 4.3 (b)
M_FIG = {d: np.zeros((3, 3), dtype=int) for d in fx.DIRECTIONS}  # Fig 4.3 (c)
M_FIG["+z"] = np.array([[0, 1, 1], [0, 0, 1], [0, 0, 0]])
M_FIG["-z"] = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]])


@pytest.fixture(scope="module")
def planner():
    from tests.unit.test_relations_products import relations  # extracted once per test session

    return service.JigPlanner(relations=lambda product: service.relation_arrays(relations(product.name)))


def _reorder(ids, A, order):
    idx = [list(ids).index(p) for p in order]
    return np.asarray(A)[np.ix_(idx, idx)]


def test_fig_4_3_matrices_from_relation_extraction():
    rel = service.relation_arrays(relations.extract_relations(load_product("motor_plate_bolts")))
    assert sorted(rel.ids) == sorted(IDS)
    # Fig 4.3 (b) lists each touching pair once; the extraction's contact is symmetric. Eq 4.1 only
    # uses C + Cᵀ, so that is what must agree.
    C = (_reorder(rel.ids, rel.C + rel.C.T, IDS) > 0).astype(int)
    C_sym = ((C_FIG + C_FIG.T) > 0).astype(int)
    diffs = [f"(C+Cᵀ)[{IDS[i]},{IDS[k]}] = {C[i, k]}, Fig 4.3 (b): {C_sym[i, k]}"
             for i in range(3) for k in range(3) if C[i, k] != C_sym[i, k]]
    for d in fx.DIRECTIONS:
        M = (_reorder(rel.ids, rel.M[d], IDS) > 0).astype(int)
        diffs += [f"M[{d}][{IDS[i]},{IDS[k]}] = {M[i, k]}, Fig 4.3 (c): {M_FIG[d][i, k]}"
                  for i in range(3) for k in range(3) if M[i, k] != M_FIG[d][i, k]]
    assert not diffs, "\n".join(diffs)


def test_extract_relations_fails_loudly_without_the_extractor(monkeypatch):
    # no fallback to the product's stored ground-truth relations: the import error is the answer
    monkeypatch.setitem(sys.modules, "arcell.planning.relations", None)  # importing it now raises ModuleNotFoundError
    with pytest.raises(fx.FixingError, match=r"cannot be imported: ModuleNotFoundError: import of arcell\.planning\.relations halted"):
        service.extract_relations(load_product("motor_plate_bolts"))
    # the jig planner's default relations are that function: it refuses too, and says why
    with pytest.raises(fx.FixingError, match="cannot be imported"):
        service.JigPlanner().plan("motor_plate_bolts", ["motor", "plate", "bolts"])


def test_truth_relations_are_fig_4_3():
    rel = service.relations_from_truth(load_product("motor_plate_bolts"))
    assert np.array_equal(_reorder(rel.ids, rel.C, IDS), C_FIG)
    for d in fx.DIRECTIONS:
        assert np.array_equal(_reorder(rel.ids, rel.M[d], IDS), M_FIG[d]), d


@pytest.mark.parametrize("seq,expected", [
    (["motor", "plate", "bolts"], [("+z", "motor"), ("+z", "motor")]),  # Table 4.2 Case 1
    (["plate", "bolts", "motor"], [("+z", "plate"), ("-z", "motor")]),  # Table 4.2 Case 2
])
def test_table_4_2_on_the_product(planner, seq, expected):
    plan = planner.plan("motor_plate_bolts", seq)
    assert plan.complete
    assert [(s.direction, s.bottom_part) for s in plan.steps] == expected
    assert all(s.up == "+z" for s in plan.steps)  # the motor stands on its pins, shaft up (§4.6.2)


def test_cog_from_mesh_mass_properties():
    p = load_product("motor_plate_bolts")
    props = fx.mass_props_from_product(p)
    plate = p.part("plate")
    assert props["plate"].mass == pytest.approx(plate.mesh.volume * 2700.0)
    assert props["motor"].mass == pytest.approx(0.25)
    g = fx.combined_cog([props[i] for i in IDS])
    m = sum(props[i].mass for i in IDS)
    assert g == pytest.approx(sum(props[i].mass * props[i].com for i in IDS) / m)
    assert props["motor"].lowest[fx.DIRECTIONS.index("+z")] == pytest.approx(-0.050)


def test_schema_round_trip(planner):
    from arcell_msgs_py import fixing as fmsg
    from arcell_msgs_py import schemas

    plan = planner.plan("motor_plate_bolts", ["plate", "bolts", "motor"])
    back = fmsg.plan_from_msg(fmsg.plan_to_msg(plan))
    assert back.sequence == plan.sequence and back.product == plan.product
    for a, b in zip(back.steps, plan.steps):
        assert (a.bottom_part, a.direction, a.up, a.fixed_parts, a.moving_parts, a.reachable) == \
               (b.bottom_part, b.direction, b.up, b.fixed_parts, b.moving_parts, b.reachable)
        assert np.allclose(a.rotation, b.rotation) and a.cog_height == pytest.approx(b.cog_height)
    bad = plan.to_dict()
    bad["steps"][0]["posture"] = "up"
    with pytest.raises(schemas.SchemaError, match="posture"):
        schemas.validate(fmsg.FIXING_PLAN, bad)


@pytest.mark.parametrize("data,msg", [
    ({"product": "motor_plate_bolts", "order": []}, "empty"),
    ({"product": "motor_plate_bolts", "order": ["motor", "gear"]}, "unknown"),
    ({"product": "no_such_product", "order": ["motor"]}, "product"),
    ({"order": ["motor"]}, "no product"),
    ({"product": "motor_plate_bolts", "order": ["motor", "plate"], "directions": ["+z"]}, "directions"),
])
def test_bad_assembly_requests(planner, data, msg):
    with pytest.raises(fx.FixingError, match=msg):
        planner.plan_request(service.request_from_assembly_plan(data))


def test_plan_for_another_product_is_refused():
    p = service.JigPlanner(service.JigPlannerParams(product="case_study_1"))
    with pytest.raises(fx.FixingError, match="another|serves"):
        p.plan("motor_plate_bolts", ["motor", "plate", "bolts"])


def test_plan_directions_are_served(planner):
    # the sequence planner says: the plate moves down (-z) onto the motor, the bolts too
    req = service.request_from_assembly_plan(
        {"product": "motor_plate_bolts", "order": ["motor", "plate", "bolts"], "directions": [None, "-z", [0, 0, -1]]})
    assert req.removal_directions == (None, "+z", "+z")
    plan = planner.plan_request(req)
    assert [s.direction for s in plan.steps] == ["+z", "+z"]


def test_params_validation():
    with pytest.raises(ValueError, match="natural_up"):
        service.JigPlannerParams(natural_up="up")
    with pytest.raises(ValueError, match="cog_tolerance"):
        service.JigPlannerParams(cog_tolerance=-1.0)


def test_cli_fix_writes_json(tmp_path, capsys):
    from arcell.cli.main import main

    out = tmp_path / "fix.json"
    assert main(["fix", "motor_plate_bolts", "--sequence", "plate,bolts,motor", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "fixed part plate" in text and "fixed part motor" in text
    data = json.loads(out.read_text())
    assert [(s["fixed_part"], s["posture"]) for s in data["steps"]] == [("plate", "+z"), ("motor", "-z")]
    assert main(["fix", "motor_plate_bolts", "--sequence", "motor,gear"]) == 1
    assert "unknown" in capsys.readouterr().err


def test_belt_drive_every_step_planned_and_reachable(planner):
    from arcell.planning.nsga import GAParams

    product = load_product("belt_drive")
    seq, removal = service.planned_sequence(product, GAParams(generations=5, iterations=1, seed=0))
    plan = planner.plan("belt_drive", seq, removal)
    assert plan.complete, plan.stop_reason
    assert len(plan.steps) == len(seq) - 1 == len(product.parts) - 1
    rel = planner.product_data("belt_drive")[1]
    touch = (rel.C + rel.C.T) > 0
    idx = {p: n for n, p in enumerate(rel.ids)}
    for n, s in enumerate(plan.steps, start=1):
        before = [idx[p] for p in seq[:n]]
        if s.kind == "new":  # touches nothing before it: a subassembly of its own
            assert not touch[idx[s.added_part], before].any(), s.added_part
            continue
        assert s.reachable[fx.DIRECTIONS.index(s.direction)] == 1
        assert s.direction == removal[n], f"step {s.index}: planned {removal[n]}, fixed for {s.direction}"
        # the moving part is lowered from above: up is the direction it leaves the fixed part in
        assert s.up == (s.direction if s.moving_parts == (s.added_part,) else fx.opposite(s.direction))


def test_fixing_events_and_rank_by_fixing(planner):
    # Table 4.2: Case 1 keeps the motor +z up throughout, Case 2 re-fixes (plate, then motor)
    case1 = planner.plan("motor_plate_bolts", ["motor", "plate", "bolts"])
    case2 = planner.plan("motor_plate_bolts", ["plate", "bolts", "motor"])
    assert service.fixing_events(case1) == {"new": 0, "refix": 0, "unplanned": 0, "total": 0}
    assert service.fixing_events(case2)["refix"] == 1
    seqs = [["plate", "bolts", "motor"], [{"part": "motor", "direction": "-z"}, {"part": "plate", "direction": "-z"},
                                          {"part": "bolts", "direction": "-z"}]]
    ranked = service.rank_by_fixing("motor_plate_bolts", seqs, planner)
    assert [n for _, n in ranked] == [0, 1] and ranked[0][0] is seqs[1]
    with pytest.raises(fx.FixingError, match="unknown"):
        service.rank_by_fixing("motor_plate_bolts", [["motor", "gear"]], planner)


def test_rank_by_fixing_on_a_belt_drive_pareto_set(planner):
    from arcell.planning.nsga import GAParams

    data = service.planned_assembly(load_product("belt_drive"), GAParams(generations=10, iterations=2, seed=1))
    ranked = service.rank_by_fixing("belt_drive", data["pareto"], planner)
    counts = [n for _, n in ranked]
    assert len(ranked) == len(data["pareto"]) and counts == sorted(counts)
    best = ranked[0][0]
    plan = planner.plan_request(service.request_from_assembly_plan({"product": "belt_drive", **best}))
    assert plan.complete and service.fixing_events(plan)["total"] == counts[0]
