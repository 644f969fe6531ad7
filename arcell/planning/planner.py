"""Plan an assembly sequence from a product: relations (§3.4) then GA / NSGA-II (§3.5); the plan as plain data."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from arcell.cache import folder_stamp
from arcell.planning.explain import explain_infeasible
from arcell.planning.ga import SequenceProblem
from arcell.planning.nsga import GAParams, PlanResult, Solution, optimise
from arcell.planning.params import SequencePlannerParams
from arcell.planning.relations import RelationCache, Relations, Tolerances, extract_relations
from arcell.products.model import Product


@dataclass
class Plan:
    product: str
    relations: Relations
    result: PlanResult
    timing_s: dict
    infeasibility: dict | None = None  # explain_infeasible's answer when the best sequence is infeasible
    cell: dict | None = None  # cell_feasible: what the cell's hands cannot do in the best sequence (CellModel.report)

    @property
    def best(self) -> Solution:
        return self.result.best


def plan_product(product: Product, params: GAParams | None = None, tol: Tolerances | None = None,
                 cache: RelationCache | None = None, warm_start: list[Solution] | None = None,
                 progress: Callable[[str, float], None] | None = None) -> Plan:
    """Relations, then the optimiser; ``cache`` and ``warm_start`` make a replan incremental.

    Raises relations.ProductError on bad input (the message names the part and the problem).
    """
    params = params or GAParams()
    t0 = time.perf_counter()
    R = extract_relations(product, tol=tol, cache=cache, progress=progress)
    t1 = time.perf_counter()
    sp = SequenceProblem.from_relations(R)
    if params.cell_feasible:
        from arcell.planning.cell_feasible import CellModel

        sp = dataclasses.replace(sp, cell=CellModel.from_product(product, R))

    def on_run(done: int, total: int) -> None:
        if progress:
            progress("optimise", done / total)

    result = optimise(sp, params, warm_start=warm_start, progress=on_run)
    t2 = time.perf_counter()
    timing = {"relations": t1 - t0, "optimise": t2 - t1, "total": t2 - t0,
              "pairs_computed": R.stats["pairs_computed"], "pairs": R.stats["pairs"]}
    why = None
    if not result.best.feasible:
        why = explain_infeasible(R) or {
            "stuck": [], "text": "a feasible sequence exists (every part can be taken away in turn) but the optimiser "
                                 "did not find one: raise generations or iterations"}
    cell = sp.cell.report(result.best.order, result.best.directions) if sp.cell is not None else None
    return Plan(product=product.name, relations=R, result=result, timing_s=timing, infeasibility=why, cell=cell)


def _solution_dict(s: Solution) -> dict:
    return {"order": list(s.order), "directions": list(s.directions), "feasible": s.feasible,
            "A": s.A, "B": s.B, "C": s.C, "max_cstd": s.max_cstd, "cell_cost": s.cell_cost}


def plan_to_dict(plan: Plan, history: bool = False) -> dict:
    """The plan as JSON-able data (the ``arcell.assembly_plan/1`` payload; ``history`` adds convergence)."""
    b = plan.best
    out = {
        "product": plan.product,
        "parts": list(plan.relations.ids),
        "sequence": [{"part": p, "direction": d, "cstd": int(c)} for p, d, c in zip(b.order, b.directions, b.cstd)],
        "order": list(b.order),
        "directions": list(b.directions),
        "feasible": b.feasible,
        "fitness": {"A": b.A, "B": b.B, "C": b.C},
        "max_cstd": b.max_cstd,
        "cstd": [int(c) for c in b.cstd],
        "pareto": [_solution_dict(s) for s in plan.result.pareto],
        "timing_s": {k: float(v) for k, v in plan.timing_s.items() if k in ("relations", "optimise", "total")},
        "relations": {"pairs": int(plan.timing_s["pairs"]), "pairs_computed": int(plan.timing_s["pairs_computed"]),
                      "ring_scale": dict(plan.relations.ring_scale),
                      "overlaps": [_plain_overlap(o) for o in plan.relations.overlaps]},
        "params": dict(plan.result.params),
    }
    if plan.infeasibility is not None:
        out["infeasibility"] = plan.infeasibility
    if plan.cell is not None:
        out["cell"] = plan.cell
    if history:
        out["history"] = dict(plan.result.history)
    return out


def _plain_overlap(o: dict) -> dict:
    return {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in o.items()}


def overlap_lines(overlaps: list[dict]) -> list[str]:
    """One line per assembled-pose overlap: the pair, how much, and how it was treated."""
    out = []
    for o in overlaps:
        a, b = o["parts"]
        note = f"; {o['note']}" if o.get("note") else ""
        out.append(f"{a} / {b}: {o.get('volume_mm3', 0.0):.3g} mm^3 ({100 * o.get('frac', 0.0):.2g} % of the smaller "
                   f"part) -> {o['treatment']}: {o['reason']}{note}")
    return out


def solutions_from_dict(data: dict) -> list[Solution]:
    """Warm-start solutions from a plan payload's Pareto set (fitness values are recomputed anyway)."""
    out = []
    for s in data.get("pareto", []):
        out.append(Solution(order=list(s["order"]), directions=list(s["directions"]), feasible=bool(s["feasible"]),
                            A=float(s["A"]), B=float(s["B"]), C=float(s["C"]), max_cstd=int(s["max_cstd"]), cstd=[]))
    return out


# ---------------------------------------------------------------------------------------------
# the sequence planner service core (what the ROS node wraps)


def summarise(data: dict, limit: int = 12) -> str:
    """One line: product, fitness, max CSTD, timing and the first steps of the sequence."""
    steps = " ".join(f"{s['part']}({s['direction']})" for s in data["sequence"][:limit])
    more = f" ... (+{len(data['sequence']) - limit})" if len(data["sequence"]) > limit else ""
    rel = data.get("relations", {})
    cell = data.get("cell")
    if cell is not None:
        more += (f"; cell: {cell['steps_with_issues']} step(s) the hands cannot do "
                 f"({', '.join(sorted({i['part'] + ' ' + i['kind'] for i in cell['issues']})) or 'none'}), "
                 f"{len(cell['new_bases'])} new base(s)")
    return (f"{data['product']}: {len(data['order'])} parts, {'feasible' if data['feasible'] else 'INFEASIBLE'}, "
            f"A={data['fitness']['A']:g} C={data['fitness']['C']:g} max CSTD {data['max_cstd']}, "
            f"{len(data['pareto'])} Pareto, {data['timing_s']['total']:.2f} s "
            f"({rel.get('pairs_computed', '?')}/{rel.get('pairs', '?')} pairs computed): {steps}{more}")


class SequencePlanner:
    """Plans, keeps the last good plan, and replans incrementally (relation cache + warm start)."""

    def __init__(self, params: SequencePlannerParams, tol: Tolerances | None = None):
        self.params = params
        self.tol = tol
        self.cache = RelationCache()
        self.data: dict | None = None  # the last good plan payload
        self.product: Product | None = None
        self._planned_spec: str | None = None
        self._stamp: tuple | None = None
        self._failed: tuple | None = None  # (spec, stamp) that failed last: not retried until it changes

    def set_params(self, params: SequencePlannerParams) -> None:
        self.params = params

    @property
    def stale(self) -> bool:
        """Does the current product parameter differ from what was planned, or its folder on disk?"""
        spec = self.params.product
        stamp = folder_stamp(spec)
        if self._failed == (spec, stamp):
            return False
        return self._planned_spec != spec or stamp != self._stamp

    def plan(self, warm_start: bool = False, progress=None) -> tuple[bool, str]:
        """Plan ``params.product``; on success keep it as the last good plan. (ok, one-line message)."""
        from arcell.products import load_product

        spec = self.params.product
        mark = self.cache.mark()
        try:
            stamp = folder_stamp(spec)
            product = load_product(spec, repair=self.params.repair())
            warm = None
            ga = self.params.ga()
            prev = set(self.data["order"]) if self.data else set()
            same = len(prev & set(product.ids)) / max(len(product.ids), 1)
            if warm_start and self.data is not None and same >= 0.5:  # a variant, not another product
                warm = solutions_from_dict(self.data)
                ga = dataclasses.replace(ga, generations=self.params.replan_generations,
                                         iterations=self.params.replan_iterations)
            p = plan_product(product, ga, tol=self.params.tolerances(self.tol), cache=self.cache,
                             warm_start=warm, progress=progress)
            data = plan_to_dict(p)
            data["product"] = spec
            data["product_name"] = product.name
            if p.infeasibility is not None:
                raise ValueError(f"INFEASIBLE: {p.infeasibility['text']}")
        except Exception as exc:  # bad input of any kind: report it, keep the last good plan
            self._failed = (spec, folder_stamp(spec))
            self.cache.rollback(mark)  # a failed product's ray layers are not kept (memory returns to its start)
            kept = f"; keeping the last good plan ({self.data['product']})" if self.data else ""
            return False, f"cannot plan {spec!r}: {exc}{kept}"
        except BaseException:  # cancelled (worker.PlanCancelled) or stopping: its ray layers go too
            self.cache.rollback(mark)
            raise
        self.data, self.product = data, product
        self._planned_spec, self._stamp, self._failed = spec, stamp, None
        return True, summarise(data)

    def adopt(self, data: dict, product: Product | None = None) -> None:
        """Serve ``data`` (a cached plan of ``params.product``) as the last good plan until the next plan."""
        self.data, self.product = data, product
        self._planned_spec, self._stamp = data.get("product"), None

    def positions(self) -> dict[str, np.ndarray]:
        """Assembled positions (part-frame origins in the product frame) of the planned product's parts."""
        if self.product is None:
            return {}
        return {p.id: np.asarray(p.pose, dtype=float)[:3, 3] for p in self.product.parts}
