"""Sequences planned for the built-in products (§3.7): max CSTD 16 for case study 1, feasible belt-drive plans
re-checked by the independent fcl sweep, every variant feasible, the CLI and the plan message."""

from __future__ import annotations

import json

import numpy as np
import pytest

from arcell.frames import DIRECTIONS
from arcell.planning.ga import SequenceProblem, evaluate
from arcell.planning.nsga import GAParams, optimise
from arcell.planning.planner import plan_product, plan_to_dict
from arcell.planning.recheck import SweepChecker, recheck_sequence
from arcell.planning.relations import RelationCache
from arcell.products import list_products, load_product
from tests.unit.test_relations_products import relations

SMALL = GAParams(generations=25, iterations=2)


def test_case_study_1_plan_has_max_cstd_16():
    R = relations("case_study_1")
    res = optimise(SequenceProblem.from_relations(R), GAParams(generations=40, iterations=3, seed=0))
    b = res.best
    assert b.feasible and b.max_cstd == 16  # §3.7.2: from 24 down to 16
    # Fig 3.1 / §3.7.2 on the extracted relations: the bolt last into p2, p3, p5 has CSTD 8 + 8 + 8
    sp = SequenceProblem.from_relations(R)
    ids = list(R.ids)
    bolt_late = np.asarray([[ids.index(p) for p in ("p2", "p3", "p5", "p1", "p4")]])
    ev = evaluate(sp, bolt_late, np.full((1, 5), DIRECTIONS.index("-y")))
    assert int(ev["cstd"][0, 3]) == 24 and int(ev["H"][0]) == 24
    assert recheck_sequence(load_product("case_study_1"), b.order, b.directions) == []
    # the bolt never goes in last into all three of p2, p3, p5
    k = b.order.index("p1")
    assert not {"p2", "p3", "p5"} <= set(b.order[:k])


def test_belt_drive_ten_seeds_all_feasible_and_rechecked():
    product = load_product("belt_drive")
    R = relations("belt_drive")
    sp = SequenceProblem.from_relations(R)
    checker = SweepChecker(product, ring_scale=R.ring_scale)  # the independent fcl sweep
    checked = 0
    for seed in range(10):
        res = optimise(sp, GAParams(generations=15, iterations=1, seed=seed))
        assert res.pareto and res.best in res.pareto
        for s in res.pareto:  # every returned sequence, not only the best
            assert s.feasible, seed
            problems = checker.check(s.order, s.directions)
            assert problems == [], (seed, problems)
            checked += 1
    assert checked >= 10


def test_recheck_catches_an_infeasible_sequence():
    product = load_product("case_study_1")
    # the pin before the bolt: the bolt cannot come through p5 any more
    problems = recheck_sequence(product, ["p5", "p4", "p3", "p2", "p1"], ["-y", "+z", "-y", "-y", "-y"])
    assert problems and "'p1'" in problems[0]


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in list_products() if n not in ("case_study_1", "belt_drive")])
def test_every_variant_plans_a_feasible_sequence(name):
    product = load_product(name)
    R = relations(name)
    res = optimise(SequenceProblem.from_relations(R), SMALL)
    assert res.best.feasible
    checker = SweepChecker(product, ring_scale=R.ring_scale)
    for s in res.pareto:
        assert s.feasible and checker.check(s.order, s.directions) == [], (s.order, s.directions)


def test_replan_after_swap_recomputes_only_touching_pairs():
    cache = RelationCache()
    first = plan_product(load_product("belt_drive"), SMALL, cache=cache)
    swapped = plan_product(load_product("belt_drive_long_shaft"), SMALL, cache=cache,
                           warm_start=first.result.pareto)
    n = len(swapped.relations.ids)
    assert swapped.best.feasible
    assert 0 < swapped.timing_s["pairs_computed"] <= 2 * (n - 1)


def test_plan_payload_round_trips_through_the_schema():
    from arcell_msgs_py.plan import plan_from_msg, plan_markers, plan_to_msg

    data = plan_to_dict(plan_product(load_product("case_study_1"), SMALL))
    back = plan_from_msg(plan_to_msg(data))
    assert back == json.loads(json.dumps(data))
    markers = plan_markers(back, {"p1": [0.0, 0.04, 0.0]})
    assert len(markers.markers) == 1 + 2 * 5


def test_cli_plan_json_and_plots(tmp_path, capsys):
    from arcell.cli.main import main

    out = tmp_path / "plan.json"
    rc = main(["plan", "case_study_1", "--json", str(out), "--plot", str(tmp_path), "--seed", "3",
               "--generations", "20", "--iterations", "2", "--recheck", "--quiet"])
    assert rc == 0
    data = json.loads(out.read_text())
    assert [set(s) >= {"part", "direction"} for s in data["sequence"]] == [True] * 5
    assert data["max_cstd"] == 16 and data["fitness"]["C"] == 32 and data["pareto"] and data["timing_s"]["total"] > 0
    assert (tmp_path / "pareto.png").stat().st_size > 0 and (tmp_path / "convergence.png").stat().st_size > 0
    text = capsys.readouterr().out
    assert "step" in text and "CSTD" in text and "re-check: feasible" in text


def test_cli_plan_bad_product_exits_non_zero(tmp_path, capsys):
    from arcell.cli.main import main

    folder = tmp_path / "broken"
    folder.mkdir()
    (folder / "product.yaml").write_text("name: broken\nunits: mm\nparts:\n  - id: a\n    mesh: missing.stl\n")
    assert main(["plan", str(folder), "--quiet"]) != 0
    err = capsys.readouterr().err
    assert "'a'" in err or "missing.stl" in err
