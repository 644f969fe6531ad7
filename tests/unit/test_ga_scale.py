"""The GA at scale: fast kernels that give the plain ones' results, and a start for products whose rearrange cycles."""

from __future__ import annotations

import numpy as np
import pytest

from arcell.planning.ga import (
    SequenceProblem,
    _free_dirs,
    evaluate,
    initial_population,
    random_chromosome,
    rearrange,
    repair_by_disassembly,
)


def plain_rearrange(problem: SequenceProblem, order, dirs, rng):
    """Fig 3.10 written plainly (the kernel before cycle skipping): rescans the prefix after every move."""
    bits = problem.block_bits
    seq, ds = [int(x) for x in order], [int(x) for x in dirs]
    n = len(seq)
    k, moves = 1, 0
    mask = 1 << seq[0] if n else 0
    while k < n and moves <= n * n:
        p = seq[k]
        blockers = bits[ds[k]][p] & mask
        if not blockers:
            mask |= 1 << p
            k += 1
            continue
        ok = _free_dirs(bits, p, mask)
        if ok:
            ds[k] = ds[k - 1] if ds[k - 1] in ok else ok[int(rng.integers(len(ok)))]
            mask |= 1 << p
            k += 1
            continue
        j = next(i for i in range(k) if (blockers >> seq[i]) & 1)
        seq.insert(j, seq.pop(k))
        ds.insert(j, ds.pop(k))
        moves += 1
        k = max(j, 1)
        mask = 0
        for q in seq[:k]:
            mask |= 1 << q
    return np.asarray(seq), np.asarray(ds)


def dense_fitness(problem: SequenceProblem, orders, dirs):
    """Feasibility and CSTD per step from the full (P, n, n) 'placed before' cube."""
    P, n = orders.shape
    pos = np.empty_like(orders)
    pos[np.arange(P)[:, None], orders] = np.arange(n)[None, :]
    placed = pos[:, None, :] < np.arange(n)[None, :, None]
    feasible = ~np.any(problem.blocked[dirs, orders] & placed, axis=(1, 2))
    return feasible, np.where(placed, problem.constraint[orders], 0).sum(axis=2)


def random_problem(g: np.random.Generator, n: int, density: float) -> SequenceProblem:
    blocked = g.random((6, n, n)) < density
    blocked[:, np.arange(n), np.arange(n)] = False
    C = np.triu((g.random((n, n)) < density) * g.integers(1, 9, (n, n)), 1)
    return SequenceProblem(tuple(f"p{i}" for i in range(n)), blocked, g.random((n, n)) < 0.1, (C + C.T).astype(np.int64))


def test_rearrange_gives_the_plain_kernels_result_and_generator_state():
    g = np.random.default_rng(7)
    cycled = 0
    for trial in range(600):
        sp = random_problem(g, int(g.integers(2, 20)), float(g.random() * 0.6))
        o, d = random_chromosome(sp.n, g)
        r1, r2 = np.random.default_rng(trial), np.random.default_rng(trial)
        a_o, a_d = plain_rearrange(sp, o, d, r1)
        b_o, b_d = rearrange(sp, o, d, r2)
        assert a_o.tolist() == b_o.tolist() and a_d.tolist() == b_d.tolist(), trial
        assert r1.integers(1 << 62) == r2.integers(1 << 62), trial  # the same draws, so the same later chromosomes
        cycled += not evaluate(sp, b_o[None], b_d[None])["feasible"][0]
    assert cycled > 50  # the cycle skipping was exercised (moves that never settle end infeasible)


def test_fitness_equals_the_dense_computation():
    g = np.random.default_rng(3)
    for n in (1, 2, 5, 17, 64, 65, 130):
        sp = random_problem(g, n, float(g.random()))
        orders = np.stack([g.permutation(n) for _ in range(9)])
        dirs = g.integers(0, 6, (9, n))
        feasible, cstd = dense_fitness(sp, orders, dirs)
        ev = evaluate(sp, orders, dirs)
        assert ev["feasible"].tolist() == feasible.tolist()
        assert ev["cstd"].tolist() == cstd.tolist() and ev["cstd"].dtype == cstd.dtype


def test_repair_of_an_infeasible_product_puts_the_stuck_parts_first():
    n = 3  # parts 0 and 1 block each other in every direction; 2 is free
    blocked = np.zeros((6, n, n), bool)
    blocked[:, 0, 1] = blocked[:, 1, 0] = True
    sp = SequenceProblem(("a", "b", "c"), blocked, np.zeros((n, n), bool), np.zeros((n, n), np.int64))
    o, d = repair_by_disassembly(sp, np.array([2, 1, 0]), np.zeros(n, np.int64), np.random.default_rng(0))
    assert o.tolist() == [1, 0, 2]  # the stuck pair in the given order, then what can be assembled


@pytest.fixture(scope="module")
def tiled_case_study():
    from arcell.planning.relations import extract_relations
    from arcell.products import load_product
    from arcell.products.builtin import replicate

    return SequenceProblem.from_relations(extract_relations(replicate(load_product("case_study_1"), 8)))


def test_a_population_whose_rearrange_moves_cycle_is_repaired_feasible(tiled_case_study):
    sp = tiled_case_study
    rng = np.random.default_rng(0)
    plain = [rearrange(sp, *random_chromosome(sp.n, rng), rng) for _ in range(40)]
    assert not evaluate(sp, np.stack([o for o, _ in plain]), np.stack([d for _, d in plain]))["feasible"].any()
    orders, dirs = initial_population(sp, 40, np.random.default_rng(0))
    assert evaluate(sp, orders, dirs)["feasible"].all()
    assert all(sorted(o) == list(range(sp.n)) for o in orders.tolist())
