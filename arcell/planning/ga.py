"""Assembly-sequence chromosomes (§3.5): rearrange initialisation, the four operators, fitness Eq 3.2-3.5.

A chromosome is a part order plus one direction per step (indices into
``relations.DIRECTIONS``; '-z' = the part moves down from above while it is assembled).
Genes are (part, direction) pairs: operators move a part together with its direction.
All kernels are pure functions of their inputs and an injected ``np.random.Generator``;
the population is evaluated at once with array operations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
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
    cell: object | None = field(default=None, compare=False)
    """arcell.planning.cell_feasible.CellModel, or None: with one, ``evaluate`` gives each sequence's cell cost
    (steps the cell's hands cannot do, then new bases) and the optimiser minimises it first (GAParams.cell_feasible)."""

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


    @cached_property
    def blocked_by(self) -> np.ndarray:
        """(n, 6, n) int32: blocked_by[j, d, i] = 1 where j blocks i along d (what removing j frees)."""
        return np.ascontiguousarray(self.blocked.transpose(2, 0, 1), dtype=np.int32)

    @cached_property
    def block_words(self) -> np.ndarray:
        """(6, n, w) uint64: block_words[d, i] is the bit set of the parts that block i along d (w = ceil(n/64)).

        Fitness tests "is a blocker placed already" on 64 parts per word: O(P n w) per population
        instead of O(P n^2) booleans (a tiled product's part is blocked by a whole row of copies).
        """
        return _bit_words(self.blocked)

    @cached_property
    def constraint_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(m,) int i, j and C[i, j] of the nonzero constraints (both orders of each pair: C is symmetric)."""
        i, j = np.nonzero(self.constraint)
        return i, j, self.constraint[i, j]


def _bit_words(mask: np.ndarray) -> np.ndarray:
    """(..., w) uint64 little-endian bit sets of the last axis of a bool array."""
    n = mask.shape[-1]
    w = max(1, -(-n // 64))
    packed = np.packbits(mask, axis=-1, bitorder="little")
    out = np.zeros((*mask.shape[:-1], 8 * w), dtype=np.uint8)
    out[..., : packed.shape[-1]] = packed
    return out.view(np.uint64)


# ---------------------------------------------------------------------------------------------
# fitness (vectorised over a population)


def evaluate(problem: SequenceProblem, orders: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
    """Fitness of a population.

    orders : (P, n) int, part indices in assembly order
    dirs : (P, n) int, direction index of the part at each step
    Returns (P,) arrays: feasible, A (Eq 3.3), B (Eq 3.4), Cfit (Eq 3.5), H (Eq 3.2), alpha,
    beta, r, cell (the cell cost, ``problem.cell``'s; 0 without a cell model or for an infeasible
    sequence), and cstd (P, n): the CSTD of each step.
    """
    orders = np.atleast_2d(np.asarray(orders, dtype=np.int64))
    dirs = np.atleast_2d(np.asarray(dirs, dtype=np.int64))
    P, n = orders.shape
    rows = np.arange(P)[:, None]
    pos = np.empty_like(orders)  # pos[:, j]: the step of part j
    pos[rows, orders] = np.arange(n)[None, :]
    # placed before step k, as bit sets (P, k, w): the parts of steps 0..k-1
    words = problem.block_words
    w = words.shape[-1]
    parts = np.arange(n)
    onehot = np.zeros((P, n + 1, w), dtype=np.uint64)
    bit = np.left_shift(np.uint64(1), (parts % 64).astype(np.uint64))
    onehot[rows, parts[None, :] + 1, (parts // 64)[orders]] = bit[orders]
    before = np.bitwise_or.accumulate(onehot, axis=1)[:, :n]
    blk = np.take(words.reshape(-1, w), dirs * n + orders, axis=0)  # (P, k, w): who blocks the step-k part
    feasible = ~np.any(blk & before, axis=(1, 2))  # no step's part is blocked by one placed before it
    # CSTD of step k: C[i, j] summed over the constraint pairs whose i is the step-k part and j came before
    ci, cj, cc = problem.constraint_pairs
    pi, pj = pos[:, ci], pos[:, cj]  # (P, m)
    weights = np.where(pj < pi, cc, 0).ravel().astype(np.float64)  # integers, exact in float64
    cstd = np.bincount((rows * n + pi).ravel(), weights, minlength=P * n).reshape(P, n).astype(np.int64)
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
    cell = problem.cell.costs(orders, dirs, feasible) if problem.cell is not None else np.zeros(P, dtype=np.int64)
    return {"feasible": feasible, "A": A.astype(float), "B": B.astype(float), "Cfit": Cfit.astype(float),
            "H": H, "alpha": alpha, "beta": beta, "r": r, "cell": cell, "cstd": cstd}


def cell_penalty(problem: SequenceProblem) -> float:
    """What one unit of cell cost weighs against the fitness values: more than any difference of A (at most
    2.5 n) or of C (at most 12 (n - 1)), so a sequence the cell can do better always dominates."""
    return 15.0 * problem.n + 1.0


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


def _rearrange(problem: SequenceProblem, order: np.ndarray, dirs: np.ndarray,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, bool]:
    """Rearrange initialisation (Fig 3.10), scanning the sequence from its start.

    A part blocked by an earlier one in its direction first tries another direction that is
    free with respect to everything placed (the previous step's direction preferred: fewer
    direction changes); failing that it moves to just before the first part that blocks it,
    and the scan resumes there. Bounded by n^2 moves. Returns the order, the directions and whether
    the scan settled (reached the end); one whose moves cycle stays as it stood after the last move.

    The moves can cycle (parts that block each other in the scan's directions keep swapping):
    every random chromosome of 40 x case_study_1 does, and ran to the n^2 bound (O(n^3) each).
    A cycle with no random draw in it is deterministic, so it is found (Brent's method on the
    state after each move, restarted at every draw) and its whole laps are skipped: the result
    and the generator's state are the same as running the moves out.
    """
    bits = problem.block_bits
    seq = [int(x) for x in order]
    ds = [int(x) for x in dirs]
    n = len(seq)
    limit = n * n
    k, moves = 1, 0
    prefix = [0, 1 << seq[0]] if n else [0]  # prefix[i]: bit set of seq[:i]; len(prefix) == k + 1
    snap: tuple | None = None  # (k, seq, ds) after some move, no draw since
    power = lap = 1
    detect = True
    while k < n and moves <= limit:
        p = seq[k]
        mask = prefix[k]
        blockers = bits[ds[k]][p] & mask
        if not blockers:
            prefix.append(mask | 1 << p)
            k += 1
            continue
        ok = _free_dirs(bits, p, mask)
        if ok:
            if ds[k - 1] in ok:
                ds[k] = ds[k - 1]
            else:
                ds[k] = ok[int(rng.integers(len(ok)))]
                snap = None  # a draw: what follows is not a repeat of what came before
            prefix.append(mask | 1 << p)
            k += 1
            continue
        j = next(i for i in range(k) if (blockers >> seq[i]) & 1)
        seq.insert(j, seq.pop(k))
        ds.insert(j, ds.pop(k))
        moves += 1
        k = max(j, 1)
        del prefix[k + 1:]
        if j == 0:
            prefix[1] = 1 << seq[0]
        if not detect:
            continue
        if snap is not None and k == snap[0] and seq == snap[1] and ds == snap[2]:
            moves += (limit + 1 - moves) // lap * lap  # whole laps of the cycle end where they began
            detect = False
        elif snap is None or lap == power:
            power = 1 if snap is None else 2 * power
            snap, lap = (k, list(seq), list(ds)), 1
        else:
            lap += 1
    return np.asarray(seq, dtype=np.int64), np.asarray(ds, dtype=np.int64), k >= n


def rearrange(problem: SequenceProblem, order: np.ndarray, dirs: np.ndarray,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Rearrange initialisation (Fig 3.10): see :func:`_rearrange`."""
    seq, ds, _settled = _rearrange(problem, order, dirs, rng)
    return seq, ds


def repair_by_disassembly(problem: SequenceProblem, order: np.ndarray, dirs: np.ndarray,
                          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A feasible chromosome close to ``order``: take the assembly apart, each time removing, among the
    parts that can leave the rest along some direction, the one latest in ``order``; the reversed
    removals are the sequence. Taking a part away never blocks another, so this never dead-ends on a
    product that has a feasible sequence (arcell.planning.explain); on one that has none, the parts
    that cannot leave follow in their given order with their given directions. Each part keeps its
    own direction where it is free, else a free one. Counts of the blockers left per part and
    direction, updated per removal: O(n) array work per part, O(n^2) per chromosome.
    """
    import heapq

    n = problem.n
    order = [int(x) for x in order]
    gene_dir = {p: int(d) for p, d in zip(order, dirs)}
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    by = problem.blocked_by  # (n, 6, n): by[p, d, i] p blocks i along d
    left = problem.blocked.sum(axis=2, dtype=np.int32)  # (6, n): parts still in place that block i along d
    alive = np.ones(n, dtype=bool)
    waiting = (left != 0).all(axis=0)  # in place and not free yet
    heap = [(-int(rank[p]), int(p)) for p in np.flatnonzero(~waiting)]
    heapq.heapify(heap)
    removed: list[tuple[int, int]] = []
    while heap:
        _, p = heapq.heappop(heap)
        ok = [d for d, c in enumerate(left[:, p].tolist()) if c == 0]  # still free: removals only free parts
        d = gene_dir[p] if gene_dir[p] in ok else ok[int(rng.integers(len(ok)))]
        removed.append((p, d))
        alive[p] = False
        left -= by[p]
        freed = (waiting & (left.min(axis=0) == 0)).nonzero()[0]
        waiting[freed] = False
        for q in freed.tolist():
            heapq.heappush(heap, (-int(rank[q]), q))
    stuck = [p for p in order if alive[p]]
    seq = stuck + [p for p, _ in reversed(removed)]
    ds = [gene_dir[p] for p in stuck] + [d for _, d in reversed(removed)]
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
    n_seeds = len(orders)
    unsettled = []  # (index, random chromosome) of those whose rearrange moves cycled
    while len(orders) < size:
        o, d = random_chromosome(n, rng)
        if method == "rearrange":
            r_o, r_d, settled = _rearrange(problem, o, d, rng)
            if not settled:
                unsettled.append((len(orders), o, d))
            o, d = r_o, r_d
        orders.append(o)
        dirs.append(d)
    out_o, out_d = np.stack(orders), np.stack(dirs)
    # Fig 3.10's moves can cycle: up to a quarter of the built-in products' random chromosomes do,
    # over half of 4 x case_study_1's, all of 8 x and 40 x case_study_1's. Such a population gave
    # the GA next to nothing to build on (200 parts ended infeasible), so where most of the
    # rearranged chromosomes cycled, or none of the population is feasible, the cycled ones are
    # repaired by disassembly; otherwise the population stays exactly as Fig 3.10 makes it.
    if unsettled and (2 * len(unsettled) > size - n_seeds or not evaluate(problem, out_o, out_d)["feasible"].any()):
        for k, o, d in unsettled:
            out_o[k], out_d[k] = repair_by_disassembly(problem, o, d, rng)
    return out_o, out_d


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
