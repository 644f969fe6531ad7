"""Sequence optimisation: single-objective GA and NSGA-II over (A, C) (§3.5.4, Fig 3.12).

Thin pymoo classes wrap the pure kernels of :mod:`arcell.planning.ga`: a sampling that does
the rearrange initialisation (plus warm-start seeds), a variation that applies one of the
four operators per mating at the §3.5.2 rates, and a vectorised problem; ``engine='pymoo'``
runs them in pymoo's NSGA2 / GA. The default ``engine='fast'`` is the same NSGA-II
(binary tournament on rank and crowding, duplicate elimination, rank-and-crowding survival
with pymoo's non-dominated sorting) in a lean loop: pymoo's per-generation bookkeeping
costs more than a 33-part generation itself. ``iterations`` independent runs (seeds
spawned from ``seed``) are pooled; the result is the non-dominated set of their final
populations and the sequence with the highest A + C.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from pymoo.algorithms.moo.nsga2 import NSGA2
from pymoo.algorithms.soo.nonconvex.ga import GA
from pymoo.core.callback import Callback
from pymoo.core.crossover import Crossover
from pymoo.core.problem import Problem
from pymoo.core.sampling import Sampling
from pymoo.operators.mutation.nom import NoMutation
from pymoo.optimize import minimize
from pymoo.util.nds.non_dominated_sorting import NonDominatedSorting

from arcell.frames import DIRECTIONS
from arcell.planning.ga import (
    OPERATOR_RATES,
    SequenceProblem,
    cell_penalty,
    decode,
    encode,
    evaluate,
    initial_population,
    vary,
)
from arcell.planning.params import ENGINES, OBJECTIVES, GAParams  # noqa: F401 (re-exported: their old home)

log = logging.getLogger(__name__)

assert set(GAParams().rates) == set(OPERATOR_RATES)


@dataclass
class Solution:
    """One sequence with its fitness values; ids and direction names."""

    order: list[str]
    directions: list[str]
    feasible: bool
    A: float
    B: float
    C: float  # fitness 2, Eq 3.5
    max_cstd: int  # H, Eq 3.2
    cstd: list[int]  # per step
    alpha: int = 0
    beta: int = 0
    r: int = 0
    cell_cost: int = 0  # with a cell model (GAParams.cell_feasible): arcell.planning.cell_feasible.CellModel.cost

    @property
    def sequence(self) -> list[dict]:
        return [{"part": p, "direction": d} for p, d in zip(self.order, self.directions)]


@dataclass
class PlanResult:
    best: Solution
    pareto: list[Solution]
    history: dict  # per generation, averaged over runs: mean_A, mean_C, n_feasible
    timing_s: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# pymoo wrappers


class SequencePymooProblem(Problem):
    """X = [order (n) | direction indices (n)]; minimises -fitness."""

    def __init__(self, sp: SequenceProblem, objective: str = "nsga2"):
        n = sp.n
        self.sp = sp
        self.objective = objective
        xu = np.concatenate([np.full(n, n - 1), np.full(n, len(DIRECTIONS) - 1)])
        super().__init__(n_var=2 * n, n_obj=2 if objective == "nsga2" else 1, xl=0, xu=xu, vtype=int)

    def _evaluate(self, X, out, *args, **kwargs):
        out["F"] = _objectives(self.sp, X, self.objective)[0]


class RearrangeSampling(Sampling):
    def __init__(self, sp: SequenceProblem, method: str = "rearrange", seeds=None):
        super().__init__()
        self.sp, self.method, self.seeds = sp, method, seeds or []

    def _do(self, problem, n_samples, *args, random_state=None, **kwargs):
        return encode(*initial_population(self.sp, n_samples, random_state, self.method, self.seeds))


class AssemblyVariation(Crossover):
    """Every mating yields two offspring through one operator drawn at the §3.5.2 rates."""

    def __init__(self, sp: SequenceProblem, rates: dict[str, float] | None = None):
        super().__init__(n_parents=2, n_offsprings=2, prob=1.0)
        self.sp, self.rates = sp, rates or OPERATOR_RATES

    def _do(self, problem, X, *args, random_state=None, **kwargs):
        n = self.sp.n
        _, n_matings, n_var = X.shape
        out = np.empty((2, n_matings, n_var), dtype=np.int64)
        for k in range(n_matings):
            a = (X[0, k, :n].astype(np.int64), X[0, k, n:].astype(np.int64))
            b = (X[1, k, :n].astype(np.int64), X[1, k, n:].astype(np.int64))
            (co, cd), (do, dd) = vary(self.sp, a, b, random_state, self.rates)
            out[0, k, :n], out[0, k, n:] = co, cd
            out[1, k, :n], out[1, k, n:] = do, dd
        return out


class _History(Callback):
    def __init__(self, sp: SequenceProblem):
        super().__init__()
        self.sp = sp
        self.rows: list[tuple[float, float, int]] = []

    def notify(self, algorithm):
        ev = evaluate(self.sp, *decode(algorithm.pop.get("X"), self.sp.n))
        self.rows.append((float(ev["A"].mean()), float(ev["Cfit"].mean()), int(ev["feasible"].sum())))


# ---------------------------------------------------------------------------------------------
# driver


def _solutions(sp: SequenceProblem, X: np.ndarray) -> tuple[np.ndarray, dict]:
    X = np.unique(np.atleast_2d(X).astype(np.int64), axis=0)
    return X, evaluate(sp, *decode(X, sp.n))


def _solution(sp: SequenceProblem, x: np.ndarray, ev: dict, k: int) -> Solution:
    n = sp.n
    return Solution(order=[sp.ids[i] for i in x[:n]], directions=[DIRECTIONS[d] for d in x[n:]],
                    feasible=bool(ev["feasible"][k]), A=float(ev["A"][k]), B=float(ev["B"][k]),
                    C=float(ev["Cfit"][k]), max_cstd=int(ev["H"][k]), cstd=[int(c) for c in ev["cstd"][k]],
                    alpha=int(ev["alpha"][k]), beta=int(ev["beta"][k]), r=int(ev["r"][k]),
                    cell_cost=int(ev["cell"][k]))


def seeds_from(solutions: list[Solution], sp: SequenceProblem) -> list[tuple[np.ndarray, np.ndarray]]:
    """Warm-start chromosomes from earlier solutions: parts matched by id, new parts appended, gone ones dropped."""
    index = {pid: i for i, pid in enumerate(sp.ids)}
    out = []
    for s in solutions:
        order = [index[p] for p in s.order if p in index]
        dirs = [DIRECTIONS.index(d) for p, d in zip(s.order, s.directions) if p in index]
        missing = [i for i in range(sp.n) if i not in set(order)]
        order += missing
        dirs += [dirs[-1] if dirs else 5] * len(missing)
        out.append((np.asarray(order, dtype=np.int64), np.asarray(dirs, dtype=np.int64)))
    return out


def _run_pymoo(sp, params: GAParams, pop: int, seeds, problem, rng_seed: int):
    sampling = RearrangeSampling(sp, params.init, seeds)
    variation = AssemblyVariation(sp, params.rates)
    cls = NSGA2 if params.objective == "nsga2" else GA
    algo = cls(pop_size=pop, sampling=sampling, crossover=variation, mutation=NoMutation(),
               eliminate_duplicates=True)
    hist = _History(sp)
    res = minimize(problem, algo, ("n_gen", params.generations), seed=rng_seed, callback=hist,
                   verbose=False, copy_algorithm=False)
    return res.pop.get("X"), hist.rows


def _objectives(sp: SequenceProblem, X: np.ndarray, objective: str):
    """(F (P, m) to minimise, evaluate's dict): -fitness, plus the cell cost's penalty (cell_penalty) with a cell model."""
    ev = evaluate(sp, *decode(X, sp.n))
    if objective == "nsga2":
        F = -np.column_stack([ev["A"], ev["Cfit"]])
    else:
        F = -ev[{"A": "A", "B": "B", "C": "Cfit"}[objective]][:, None]
    if sp.cell is not None:
        F = F + cell_penalty(sp) * ev["cell"][:, None]
    return F, ev


def crowding_distance(F: np.ndarray) -> np.ndarray:
    """(k,) NSGA-II crowding distance of one front F (k, m); boundary points get inf."""
    k, m = F.shape
    if k <= 2:
        return np.full(k, np.inf)
    d = np.zeros(k)
    for j in range(m):
        o = np.argsort(F[:, j], kind="stable")
        f = F[o, j]
        span = f[-1] - f[0]
        d[o[0]] = d[o[-1]] = np.inf
        if span > 0:
            d[o[1:-1]] += (f[2:] - f[:-2]) / span
    return d


def rank_and_crowding(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Non-domination rank (0 = best, pymoo's sorting) and crowding distance of each row of F."""
    rank = np.empty(len(F), dtype=np.int64)
    crowd = np.empty(len(F))
    if F.shape[1] == 1:  # single objective: rank by value
        order = np.argsort(F[:, 0], kind="stable")
        rank[order] = np.arange(len(F))
        crowd[:] = 0.0
        return rank, crowd
    for r, front in enumerate(NonDominatedSorting().do(F)):
        rank[front] = r
        crowd[front] = crowding_distance(F[front])
    return rank, crowd


def _first_unique(X: np.ndarray) -> np.ndarray:
    """Indices of the first occurrence of each distinct row, in order."""
    seen: set[bytes] = set()
    keep = []
    for k, row in enumerate(X):
        key = row.tobytes()
        if key not in seen:
            seen.add(key)
            keep.append(k)
    return np.asarray(keep, dtype=np.int64)


def _run_fast(sp, params: GAParams, pop: int, seeds, rng: np.random.Generator,
              on_generation: Callable[[int], None] | None = None):
    n = sp.n
    X = encode(*initial_population(sp, pop, rng, params.init, seeds))
    X = X[_first_unique(X)]
    F, ev = _objectives(sp, X, params.objective)
    rank, crowd = rank_and_crowding(F)
    rows = []
    for g in range(params.generations):
        if on_generation is not None:
            on_generation(g)  # progress, and the point where a cancelled plan stops
        # binary tournament: lower rank, then larger crowding distance
        cand = rng.integers(0, len(X), size=(2 * ((pop + 1) // 2), 2))
        a, b = cand[:, 0], cand[:, 1]
        a_wins = (rank[a] < rank[b]) | ((rank[a] == rank[b]) & (crowd[a] >= crowd[b]))
        parents = np.where(a_wins, a, b).reshape(-1, 2)
        kids = []
        for pa, pb in parents:
            ca, cb = vary(sp, (X[pa, :n], X[pa, n:]), (X[pb, :n], X[pb, n:]), rng, params.rates)
            kids.append(np.concatenate(ca))
            kids.append(np.concatenate(cb))
        Xall = np.concatenate([X, np.asarray(kids, dtype=np.int64)[:pop]])
        Xall = Xall[_first_unique(Xall)]  # drop duplicates, parents first (all of them: they are distinct)
        Fnew, evnew = _objectives(sp, Xall[len(X):], params.objective)  # the parents' fitness is known
        Fall = np.concatenate([F, Fnew])
        evall = {k: np.concatenate([ev[k], evnew[k]]) for k in ev}
        # survival: whole fronts, the last one cut by crowding distance
        rank, crowd = rank_and_crowding(Fall)
        order = np.lexsort((-crowd, rank))[:pop]
        X, F = Xall[order], Fall[order]
        ev = {k: v[order] for k, v in evall.items()}
        rank, crowd = rank[order], crowd[order]  # the survivors keep them for the next tournament (as pymoo)
        rows.append((float(evall["A"][order].mean()), float(evall["Cfit"][order].mean()),
                     int(evall["feasible"][order].sum())))
    return X, rows


def optimise(sp: SequenceProblem, params: GAParams | None = None, warm_start: list[Solution] | None = None,
             progress: Callable[[float, int], None] | None = None) -> PlanResult:
    """Run ``params.iterations`` GA / NSGA-II runs and pool them (see module docstring).

    ``progress(done, total)`` gets the runs done (fractional within a run, per generation with the
    fast engine); an exception it raises stops the optimisation (how a plan is cancelled).
    """
    params = params or GAParams()
    t0 = time.perf_counter()
    n = sp.n
    if n == 0:
        raise ValueError("nothing to plan: zero parts")
    pop = params.pop_size or n
    pop = max(pop, 4)
    seeds = seeds_from(warm_start or [], sp)
    # a warm start cannot do worse: its runs are pooled with one cold run of the same length and with the
    # seeds themselves, so the result's front weakly dominates each of them (and the previous plan)
    runs = params.iterations + (1 if seeds else 0)
    children = np.random.SeedSequence(params.seed).spawn(runs)
    finals, histories = [], []
    problem = SequencePymooProblem(sp, params.objective)
    for it, child in enumerate(children):
        rng_seed = int(child.generate_state(1)[0])
        run_seeds = seeds if it < params.iterations else None  # the last run of a warm start is cold
        if params.engine == "fast":
            def on_generation(g, it=it):
                if progress:
                    progress(it + g / params.generations, runs)

            X, rows = _run_fast(sp, params, pop, run_seeds, np.random.default_rng(rng_seed), on_generation)
        else:
            X, rows = _run_pymoo(sp, params, pop, run_seeds, problem, rng_seed)
        finals.append(X)
        histories.append(rows)
        if progress:
            progress(it + 1, runs)
    if seeds:
        finals.append(encode(np.asarray([o for o, _ in seeds]), np.asarray([d for _, d in seeds])))
    t_opt = time.perf_counter()

    X, ev = _solutions(sp, np.concatenate(finals))
    feas = np.flatnonzero(ev["feasible"])
    if sp.cell is not None and feas.size:  # the sequences the cell can do best, then the dissertation's objectives
        feas = feas[ev["cell"][feas] == ev["cell"][feas].min()]
    if params.objective == "nsga2":
        pool = feas if feas.size else np.arange(len(X))
        F = -np.column_stack([ev["A"][pool], ev["Cfit"][pool]])
        front = pool[NonDominatedSorting().do(F, only_non_dominated_front=True)]
        score = ev["A"] + ev["Cfit"]
    else:
        key = {"A": "A", "B": "B", "C": "Cfit"}[params.objective]
        score = ev[key] + 1e-6 * (ev["A"] + ev["Cfit"])  # ties broken by the other fitness values
        pool = feas if feas.size else np.arange(len(X))
        front = pool[[int(np.argmax(score[pool]))]]
    # deterministic order of the front: by A descending, then C
    front = front[np.lexsort((-ev["Cfit"][front], -ev["A"][front]))]
    best_k = int(front[np.argmax(score[front])])
    pareto = [_solution(sp, X[k], ev, k) for k in front]
    best = _solution(sp, X[best_k], ev, best_k)

    L = min(len(h) for h in histories)
    H = np.asarray([h[:L] for h in histories], dtype=float)  # (runs, gens, 3)
    history = {"mean_A": H[:, :, 0].mean(0).tolist(), "mean_C": H[:, :, 1].mean(0).tolist(),
               "n_feasible": H[:, :, 2].mean(0).tolist(), "pop_size": pop}
    timing = {"optimise": t_opt - t0, "total": time.perf_counter() - t0}
    log.info("planned %d parts: best A=%.1f C=%.1f H=%d feasible=%s in %.2f s", n, best.A, best.C,
             best.max_cstd, best.feasible, timing["total"])
    return PlanResult(best=best, pareto=pareto, history=history, timing_s=timing, params=asdict(params))
