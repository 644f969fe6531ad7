"""GA kernels on hand-worked sequences, fitness Eq 3.2-3.5 on the dissertation's examples, reproducibility."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from arcell.frames import DIRECTIONS
from arcell.planning.ga import (
    SequenceProblem,
    break_and_join,
    crossover,
    cut_and_paste,
    evaluate,
    mutation,
    rearrange,
    vary,
)
from arcell.planning.nsga import GAParams, crowding_distance, optimise

D = {d: k for k, d in enumerate(DIRECTIONS)}


def _arr(*xs):
    return np.asarray(xs, dtype=np.int64)


def case_study_1_problem() -> SequenceProblem:
    """Fig 3.13's insertion matrix and §3.7.2's constraints (cylindrical fit 8, planar seat 5), by hand.

    Parts 0..4 = P1..P5. Interference: the bolt P1 moves along -y into P2, P3, P5 (and nothing
    else); the pin P4 along ±z through P1 and P5; the plates stack along y.
    """
    n = 5
    free = np.ones((6, n, n), dtype=bool)
    # P1 (bolt) can only come along -y once any of P2, P3, P5 is there; P4 blocks it in every direction
    for j in (1, 2, 4):
        free[:, 0, j] = False
        free[D["-y"], 0, j] = True
    free[:, 0, 3] = False
    # P2, P3, P5 cannot come sideways onto the bolt; only along ±y
    for i in (1, 2, 4):
        free[:, i, 0] = False
        free[D["-y"], i, 0] = free[D["+y"], i, 0] = True
    # the pin P4 only along ±z past P1 and P5, and P1/P5 not at all once the pin is in
    for j in (0, 4):
        free[:, 3, j] = False
        free[D["+z"], 3, j] = free[D["-z"], 3, j] = True
    free[:, 4, 3] = False
    blocked = ~free
    blocked[:, np.arange(n), np.arange(n)] = False
    I = np.zeros((n, n), dtype=bool)  # noqa: E741
    for male, female in ((0, 1), (0, 2), (0, 4), (3, 0), (3, 4)):
        I[male, female] = True
    C = np.zeros((n, n), dtype=int)
    for (i, j), c in {(0, 1): 8, (0, 2): 8, (0, 4): 8, (1, 2): 5, (2, 4): 5, (0, 3): 8, (3, 4): 8}.items():
        C[i, j] = C[j, i] = c
    return SequenceProblem(tuple(f"p{k + 1}" for k in range(n)), blocked, I, C)


def test_fitness_of_table_3_2_sequence():
    sp = case_study_1_problem()
    # rearrange + function (A): (5,3,2,1,4), (+z,+z,+z,+y,+z) -> 10.0 / 8.0 in Table 3.2
    # (our P1 comes along -y; the fitness only sees direction changes)
    o = _arr(4, 2, 1, 0, 3)
    d = _arr(D["-y"], D["-y"], D["-y"], D["-y"], D["+z"])
    ev = evaluate(sp, o[None], d[None])
    assert ev["feasible"][0]
    assert (ev["alpha"][0], ev["beta"][0], ev["r"][0]) == (2, 0, 1)
    assert ev["A"][0] == 2 * 5 + 2 - 0 - 1
    assert ev["B"][0] == 2 * 5 - 1
    # the bolt last into P2, P3, P5: CSTD 24 = 8 + 8 + 8 (Fig 3.1); fitness 2 = 12 (n-1) - H
    assert ev["cstd"][0].tolist() == [0, 5, 5, 24, 16]
    assert ev["H"][0] == 24 and ev["Cfit"][0] == 48 - 24


def test_infeasible_fitness_values():
    sp = case_study_1_problem()
    o = _arr(3, 0, 1, 2, 4)  # the pin first, then the bolt cannot come
    d = np.full(5, D["-y"])
    ev = evaluate(sp, o[None], d[None])
    assert not ev["feasible"][0]
    assert ev["A"][0] == 2.5 and ev["B"][0] == 2.5 and ev["Cfit"][0] == 0.0


def test_crossover_by_hand():
    rng = np.random.default_rng(0)
    a = (_arr(0, 1, 2, 3, 4), _arr(0, 0, 0, 0, 0))
    b = (_arr(4, 3, 2, 1, 0), _arr(1, 1, 1, 1, 1))
    (co, cd), (do, dd) = crossover(a, b, rng, point=2)
    assert co.tolist() == [0, 1, 4, 3, 2] and cd.tolist() == [0, 0, 1, 1, 1]
    assert do.tolist() == [4, 3, 0, 1, 2] and dd.tolist() == [1, 1, 0, 0, 0]


def test_mutation_swaps_genes():
    rng = np.random.default_rng(0)
    o, d = mutation(_arr(0, 1, 2, 3), _arr(0, 1, 2, 3), rng, positions=(0, 3))
    assert o.tolist() == [3, 1, 2, 0] and d.tolist() == [3, 1, 2, 0]


def test_cut_and_paste_moves_same_direction_group():
    rng = np.random.default_rng(0)
    o, d = cut_and_paste(_arr(0, 1, 2, 3, 4), _arr(5, 4, 4, 5, 5), rng, cut=1, paste=3)
    # genes 1 and 2 share direction 4: they move together behind the remaining [0, 3, 4]
    assert o.tolist() == [0, 3, 4, 1, 2] and d.tolist() == [5, 5, 5, 4, 4]


def test_break_and_join():
    rng = np.random.default_rng(0)
    o, d = break_and_join(_arr(0, 1, 2, 3, 4), _arr(0, 1, 2, 3, 4), rng, point=2)
    assert o.tolist() == [2, 3, 4, 0, 1] and d.tolist() == [2, 3, 4, 0, 1]


def test_operators_keep_permutations():
    sp = case_study_1_problem()
    rng = np.random.default_rng(3)
    for _ in range(300):
        a = (rng.permutation(5), rng.integers(0, 6, 5))
        b = (rng.permutation(5), rng.integers(0, 6, 5))
        for o, d in vary(sp, a, b, rng):
            assert sorted(o.tolist()) == list(range(5)) and len(d) == 5


def test_rearrange_moves_blocked_part_before_its_blocker():
    sp = case_study_1_problem()
    rng = np.random.default_rng(0)
    # the pin first makes the bolt (in -y) infeasible in every direction: the bolt moves before it
    o, d = rearrange(sp, _arr(3, 1, 0, 2, 4), np.full(5, D["-y"]), rng)
    assert o.tolist().index(0) < o.tolist().index(3)
    assert evaluate(sp, o[None], d[None])["feasible"][0]


def test_crowding_distance():
    F = np.array([[0.0, 3.0], [1.0, 2.0], [2.0, 0.0]])
    cd = crowding_distance(F)
    assert np.isinf(cd[0]) and np.isinf(cd[2]) and cd[1] == pytest.approx(2.0)


@pytest.mark.parametrize("engine", ["fast", "pymoo"])
def test_optimise_reproduces_max_cstd_16_and_is_seeded(engine):
    sp = case_study_1_problem()
    p = GAParams(generations=30, iterations=3, seed=7, engine=engine)
    r1 = optimise(sp, p)
    assert r1.best.feasible and r1.best.max_cstd == 16  # §3.7.2: 24 reduced to 16
    r2 = optimise(sp, p)
    assert r1.best == r2.best and r1.pareto == r2.pareto
    assert len(r1.history["mean_A"]) == 30


def test_single_objective_ga_and_warm_start():
    sp = case_study_1_problem()
    rA = optimise(sp, GAParams(generations=50, iterations=3, objective="A", seed=0))
    # Table 3.2 reports 10 with two direction changes; all insertions kept and one change gives 11
    assert rA.best.feasible and rA.best.A >= 10.0 and rA.best.beta == 0
    assert rA.best.order[3:] == ["p1", "p4"]  # the bolt after the parts it goes into, the pin last
    rB = optimise(sp, GAParams(generations=50, iterations=3, objective="B", seed=0))
    assert rB.best.B >= 2 * 5 - 1
    warm = optimise(sp, GAParams(generations=1, iterations=1, seed=2, init="random"), warm_start=rA.pareto)
    assert warm.best.feasible


def test_pinned_result_for_seed_0():
    sp = case_study_1_problem()
    r = optimise(sp, dataclasses.replace(GAParams(), generations=10, iterations=2, seed=0))
    assert (r.best.A, r.best.C, r.best.max_cstd) == (9.0, 32.0, 16)
    assert r.best.order == ["p2", "p1", "p3", "p5", "p4"]  # pinned: a regression guard


def test_params_validation():
    with pytest.raises(ValueError):
        GAParams(generations=0)
    with pytest.raises(ValueError):
        GAParams(objective="D")
    with pytest.raises(ValueError):
        GAParams(mutation_rate=-1.0)


@pytest.mark.parametrize("engine", ["fast", "pymoo"])
def test_a_warm_start_cannot_do_worse_than_its_seeds_or_a_cold_run(engine):
    """A short warm-started replan of belt_drive (its seeds: a short cold plan's Pareto set) pools its runs with
    one cold run and the seeds themselves, so every earlier Pareto point is weakly dominated by a new one, and
    the best A + C is at least the earlier best's. Exact: the same product evaluates the same sequences alike."""
    from arcell.planning.relations import extract_relations
    from arcell.products import load_product

    sp = SequenceProblem.from_relations(extract_relations(load_product("belt_drive")))
    cold = optimise(sp, GAParams(generations=40, iterations=2, seed=1, engine=engine))
    warm = optimise(sp, GAParams(generations=2, iterations=1, seed=5, engine=engine), warm_start=cold.pareto)
    pts = [(s.A, s.C) for s in warm.pareto]
    for s in cold.pareto:
        assert any(a >= s.A and c >= s.C for a, c in pts), (s.A, s.C, pts)
    assert warm.best.A + warm.best.C >= cold.best.A + cold.best.C
    assert warm.best.feasible or not cold.best.feasible
