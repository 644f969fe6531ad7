"""Assembly-sequence chromosomes (§3.5): rearrange initialisation, the four operators, fitness Eq 3.2-3.5.

A chromosome is a part order plus one direction per step (indices into
``relations.DIRECTIONS``; '-z' = the part moves down from above while it is assembled).
Genes are (part, direction) pairs: operators move a part together with its direction.
All kernels are pure functions of their inputs and an injected ``np.random.Generator``;
the population is evaluated at once with array operations.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from arcell.frames import DIRECTIONS
from arcell.planning.relations import Relations

OPERATOR_RATES = {"crossover": 0.2, "mutation": 0.1, "cut_and_paste": 0.35, "break_and_join": 0.35}
"""§3.5.2: each offspring comes from exactly one operator, drawn with these probabilities."""


@dataclass(frozen=True)
class SequenceProblem:
    """What fitness and feasibility need from the relations.

    blocked : (6, n, n) bool, blocked[d, i, j]: part i moving along DIRECTIONS[d] collides with j
    insertion : (n, n) bool, I[i, j]: i (male) is inserted in j (female)
    constraint : (n, n) int, C of Eq 3.1 (symmetric)
    """

    ids: tuple[str, ...]
    blocked: np.ndarray
    insertion: np.ndarray
    constraint: np.ndarray

    @classmethod
    def from_relations(cls, R: Relations) -> SequenceProblem:
        n = len(R.ids)
        blocked = ~R.stacked()
        blocked[:, np.arange(n), np.arange(n)] = False  # a part does not block itself
        return cls(tuple(R.ids), blocked, R.I.astype(bool), R.C.astype(np.int64))

    @property
    def n(self) -> int:
        return len(self.ids)

    @cached_property
    def block_bits(self) -> list[list[int]]:
        """block_bits[d][i]: the parts that block i along d, as a Python-int bit set (fast scalar scans)."""
        weights = [1 << j for j in range(self.n)]
        return [[sum(w for w, b in zip(weights, row.tolist()) if b) for row in self.blocked[d]]
                for d in range(len(DIRECTIONS))]


# ---------------------------------------------------------------------------------------------
# fitness (vectorised over a population)


def evaluate(problem: SequenceProblem, orders: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
    """Fitness of a population.

    orders : (P, n) int, part indices in assembly order
    dirs : (P, n) int, direction index of the part at each step
    Returns (P,) arrays: feasible, A (Eq 3.3), B (Eq 3.4), Cfit (Eq 3.5), H (Eq 3.2), alpha,
    beta, r, and cstd (P, n): the CSTD of each step.
    """
    orders = np.atleast_2d(np.asarray(orders, dtype=np.int64))
    dirs = np.atleast_2d(np.asarray(dirs, dtype=np.int64))
    P, n = orders.shape
    pos = np.empty_like(orders)
    rows = np.arange(P)[:, None]
    pos[rows, orders] = np.arange(n)[None, :]
    steps = np.arange(n)
    placed = pos[:, None, :] < steps[None, :, None]  # (P, k, j): part j placed before step k
    blk = problem.blocked[dirs, orders]  # (P, k, j): the step-k part in its direction is blocked by j
    feasible = ~np.any(blk & placed, axis=(1, 2))
    Crow = problem.constraint[orders]  # (P, k, j)
    cstd = np.where(placed, Crow, 0).sum(axis=2)
    H = cstd.max(axis=1) if n > 1 else np.zeros(P, dtype=np.int64)
    I = problem.insertion  # noqa: E741
    alpha = I[orders[:, 1:], orders[:, :-1]].sum(axis=1) if n > 1 else np.zeros(P, dtype=np.int64)
    mi, fj = np.nonzero(I)
    beta = (pos[:, fj] > pos[:, mi]).sum(axis=1)
    r = (dirs[:, 1:] != dirs[:, :-1]).sum(axis=1)
    eta = float(n)
    A = np.where(feasible, 2 * eta + alpha - beta - r, eta / 2)
    B = np.where(feasible, 2 * eta - r, eta / 2)
    Cfit = np.where(feasible, 12 * (eta - 1) - H, 0.0)
    return {"feasible": feasible, "A": A.astype(float), "B": B.astype(float), "Cfit": Cfit.astype(float),
            "H": H, "alpha": alpha, "beta": beta, "r": r, "cstd": cstd}


def feasible_directions(problem: SequenceProblem, part: int, placed) -> list[int]:
    """Direction indices along which ``part`` can be assembled with parts ``placed`` in place."""
    mask = 0
    for j in np.asarray(placed, dtype=np.int64).tolist():
        mask |= 1 << j
    return _free_dirs(problem.block_bits, part, mask)


def _free_dirs(bits: list[list[int]], part: int, mask: int) -> list[int]:
    return [d for d in range(len(DIRECTIONS)) if not bits[d][part] & mask]


# ---------------------------------------------------------------------------------------------
# initialisation (§3.5.1)


def rearrange(problem: SequenceProblem, order: np.ndarray, dirs: np.ndarray,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Rearrange initialisation (Fig 3.10), scanning the sequence from its start.

    A part blocked by an earlier one in its direction first tries another direction that is
    free with respect to everything placed (the previous step's direction preferred: fewer
    direction changes); failing that it moves to just before the first part that blocks it,
    and the scan resumes there. Bounded by n^2 moves.
    """
    bits = problem.block_bits
    seq = [int(x) for x in order]
    ds = [int(x) for x in dirs]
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
    return np.asarray(seq, dtype=np.int64), np.asarray(ds, dtype=np.int64)


def random_chromosome(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    return rng.permutation(n).astype(np.int64), rng.integers(0, len(DIRECTIONS), n).astype(np.int64)


def initial_population(problem: SequenceProblem, size: int, rng: np.random.Generator, method: str = "rearrange",
                       seeds: list[tuple[np.ndarray, np.ndarray]] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(size, n) orders and dirs: warm-start ``seeds`` first (at most half), the rest random or rearranged."""
    if method not in ("rearrange", "random"):
        raise ValueError(f"initialisation must be 'rearrange' or 'random', got {method!r}")
    n = problem.n
    orders, dirs = [], []
    for o, d in (seeds or [])[: max(1, size // 2)]:
        orders.append(np.asarray(o, dtype=np.int64))
        dirs.append(np.asarray(d, dtype=np.int64))
    while len(orders) < size:
        o, d = random_chromosome(n, rng)
        if method == "rearrange":
            o, d = rearrange(problem, o, d, rng)
        orders.append(o)
        dirs.append(d)
    return np.stack(orders), np.stack(dirs)


# ---------------------------------------------------------------------------------------------
# operators (§3.5.2, Fig 3.11)


def crossover(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray],
              rng: np.random.Generator, point: int | None = None):
    """Fig 3.11 (a): each child keeps its parent's genes before the point, the rest in the other parent's order."""
    (ao, ad), (bo, bd) = a, b
    n = len(ao)
    c = int(rng.integers(1, n)) if point is None else int(point)

    def child(ho, hd, oo, od):
        head = set(ho[:c].tolist())
        keep = np.array([x not in head for x in oo.tolist()], dtype=bool)
        return np.concatenate([ho[:c], oo[keep]]), np.concatenate([hd[:c], od[keep]])

    if n < 2:
        return (ao.copy(), ad.copy()), (bo.copy(), bd.copy())
    return child(ao, ad, bo, bd), child(bo, bd, ao, ad)


def mutation(order: np.ndarray, dirs: np.ndarray, rng: np.random.Generator,
             problem: SequenceProblem | None = None, positions: tuple[int, int] | None = None):
    """Fig 3.11 (b): swap two genes; then (given ``problem``, with probability 1/2) re-draw one gene's
    direction among those free at its step, so that directions evolve too."""
    o, d = order.copy(), dirs.copy()
    n = len(o)
    if n < 2:
        return o, d
    i, j = positions if positions is not None else rng.choice(n, 2, replace=False)
    o[[i, j]] = o[[j, i]]
    d[[i, j]] = d[[j, i]]
    if problem is not None and rng.random() < 0.5:
        k = int(rng.integers(0, n))
        ok = feasible_directions(problem, int(o[k]), o[:k])
        if ok:
            d[k] = ok[int(rng.integers(len(ok)))]
    return o, d


def cut_and_paste(order: np.ndarray, dirs: np.ndarray, rng: np.random.Generator,
                  cut: int | None = None, paste: int | None = None):
    """Fig 3.11 (c): move the gene at ``cut``, with its neighbours of the same direction, to ``paste``.

    ``paste`` indexes the sequence with the group removed (0 = front).
    """
    n = len(order)
    if n < 2:
        return order.copy(), dirs.copy()
    c = int(rng.integers(0, n)) if cut is None else int(cut)
    lo, hi = c, c + 1
    while lo > 0 and dirs[lo - 1] == dirs[c]:
        lo -= 1
    while hi < n and dirs[hi] == dirs[c]:
        hi += 1
    go, gd = order[lo:hi], dirs[lo:hi]
    ro, rd = np.concatenate([order[:lo], order[hi:]]), np.concatenate([dirs[:lo], dirs[hi:]])
    p = int(rng.integers(0, len(ro) + 1)) if paste is None else int(paste)
    return np.concatenate([ro[:p], go, ro[p:]]), np.concatenate([rd[:p], gd, rd[p:]])


def break_and_join(order: np.ndarray, dirs: np.ndarray, rng: np.random.Generator, point: int | None = None):
    """Fig 3.11 (d): break the sequence at ``point`` and join the two pieces in swapped order."""
    n = len(order)
    if n < 2:
        return order.copy(), dirs.copy()
    b = int(rng.integers(1, n)) if point is None else int(point)
    return np.concatenate([order[b:], order[:b]]), np.concatenate([dirs[b:], dirs[:b]])


def vary(problem: SequenceProblem, a, b, rng: np.random.Generator, rates: dict[str, float] | None = None):
    """Two offspring of parents a and b, each mating using one operator drawn with ``rates``."""
    rates = rates or OPERATOR_RATES
    u = rng.random() * sum(rates.values())
    acc = 0.0
    op = "break_and_join"
    for name, rate in rates.items():
        acc += rate
        if u < acc:
            op = name
            break
    if op == "crossover":
        return crossover(a, b, rng)
    if op == "mutation":
        return mutation(*a, rng, problem), mutation(*b, rng, problem)
    fn = cut_and_paste if op == "cut_and_paste" else break_and_join
    return fn(*a, rng), fn(*b, rng)


# ---------------------------------------------------------------------------------------------
# encoding for array-based optimisers: X = [order | dirs]


def encode(orders: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    return np.concatenate([np.atleast_2d(orders), np.atleast_2d(dirs)], axis=1).astype(np.int64)


def decode(X: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    X = np.atleast_2d(np.asarray(X)).astype(np.int64)
    return X[:, :n], X[:, n:]
