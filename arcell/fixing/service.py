"""The jig planner's ROS-free core: params, products and relations in, a fixing plan out.

Used by the jig_planner node and the `arcell fix` command. Relations (C, M) come from the
sequence planner's extraction (arcell.planning); they are computed once per product and cached.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arcell.cache import folder_stamp, key_of, read_json, write_json
from arcell.fixing.planner import (
    FixingError,
    FixingPlan,
    MassProps,
    Tolerances,
    mass_props_from_product,
    plan_fixing,
)
from arcell.frames import DIRECTIONS, check_direction, opposite
from arcell.params import doc

log = logging.getLogger(__name__)

NODE_NAME = "jig_planner"


@dataclass(frozen=True)
class JigPlannerParams:
    """Parameters of the jig_planner node (and the defaults of `arcell fix`)."""

    product: str = doc("only accept assembly plans for this product (built-in name or folder); empty: any", default="")
    natural_up: str = doc("product axis that is up as the product is modelled (Table 4.2 keeps it up); 'none': CoG picks both signs", default="+z")
    follow_plan_directions: bool = doc("serve the assembly direction the sequence planner chose for each step", default=True)
    cog_tolerance: float = doc("m: CoG heights closer than this tie (earlier candidate wins)", default=1e-6)
    keep_posture: bool = doc("for hands that turn the assembly about the vertical only: keep the previous step's up "
                             "axis and the parts on the jig where a posture allows (false: the lowest CoG, Table 4.2)",
                             default=False)
    plan_cache_dir: str = doc("folder of the fixing plan of each assembly plan seen: a restarted node serves it "
                              "at once for the same assembly plan (empty: no cache)", default="runs/plan_cache")

    def __post_init__(self) -> None:
        if self.natural_up != "none" and self.natural_up not in DIRECTIONS:
            raise ValueError(f"natural_up must be one of {', '.join(DIRECTIONS)} or 'none', got {self.natural_up!r}")
        if not (np.isfinite(self.cog_tolerance) and self.cog_tolerance >= 0):
            raise ValueError(f"cog_tolerance must be >= 0, got {self.cog_tolerance}")

    @property
    def up(self) -> str | None:
        return None if self.natural_up == "none" else self.natural_up


@dataclass(frozen=True)
class RelationArrays:
    """What Algorithm 1 needs from relation extraction: ids, C (n, n), M direction -> (n, n)."""

    ids: tuple[str, ...]
    C: np.ndarray
    M: Mapping[str, np.ndarray]


def relation_arrays(rel) -> RelationArrays:
    """What Algorithm 1 reads from the sequence planner's Relations (arcell.planning.relations).

    ``rel.contact`` (bool, symmetric) is the contact matrix of Eq 4.1 (``rel.C`` is Eq 3.1's degree
    of constraint, a different quantity); ``rel.free_to_leave(d)`` is Fig 4.3 (c)'s M[d]: [i, k] iff
    part k leaves part i along d. Relations are stored once; this only casts them to int8.
    """
    ids = tuple(rel.ids)
    C = (np.asarray(rel.contact) > 0).astype(np.int8)
    M = {d: np.asarray(rel.free_to_leave(d)).astype(np.int8) for d in DIRECTIONS}
    return RelationArrays(ids, C, M)


def extract_relations(product) -> RelationArrays:
    """C and M of a product from the sequence planner's extraction; FixingError if it cannot be imported.

    There is no fallback: a product's stored ground-truth relations (``relations_from_truth``) are for
    tests to compare against, never a silent substitute for the extraction.
    """
    try:
        from arcell.planning.relations import extract_relations as _extract  # heavy; only when needed
    except ImportError as exc:
        raise FixingError(f"relation extraction (arcell.planning.relations.extract_relations) cannot be "
                          f"imported: {type(exc).__name__}: {exc}") from exc
    return relation_arrays(_extract(product))


def relations_from_truth(product) -> RelationArrays:
    """C and M from a built-in product's truth['contacts'] and truth['interference_free'] (Fig 4.3 layout)."""
    ids = tuple(product.ids)
    index = {p: n for n, p in enumerate(ids)}
    n = len(ids)
    C = np.zeros((n, n), dtype=np.int8)
    for a, b in product.truth["contacts"]:
        C[index[a], index[b]] = 1
    M = {d: np.zeros((n, n), dtype=np.int8) for d in DIRECTIONS}
    for d, pairs in product.truth["interference_free"].items():
        for a, b in pairs:
            M[check_direction(d)][index[a], index[b]] = 1
    return RelationArrays(ids, C, M)


@dataclass(frozen=True)
class AssemblyRequest:
    """What a fixing plan is planned from: product, order and (optional) per-step removal directions."""

    product: str
    sequence: tuple[str, ...]
    removal_directions: tuple[str | None, ...] | None = None


def request_from_assembly_plan(data: Mapping) -> AssemblyRequest:
    """Read an arcell.assembly_plan/1 payload ``data`` (already schema-validated by the sender's module).

    Fields used: product, order (part ids in assembly order) and, when present, directions: one per
    part of ``order``, the direction the part moves in when it is assembled (entry 0 may be None);
    Algorithm 1 works with the opposite one, the direction it leaves the parts before it.
    """
    if not isinstance(data, Mapping):
        raise FixingError("assembly plan payload is not an object")
    product = data.get("product")
    if not isinstance(product, str) or not product:
        raise FixingError("assembly plan names no product")
    order = data.get("order", data.get("sequence"))
    if not isinstance(order, (list, tuple)) or not all(isinstance(p, str) for p in order):
        raise FixingError("assembly plan has no order (list of part ids)")
    dirs = data.get("directions")
    removal = None
    if dirs is not None:
        if not isinstance(dirs, (list, tuple)) or len(dirs) != len(order):
            raise FixingError(f"assembly plan has {len(dirs) if isinstance(dirs, (list, tuple)) else 'no list of'} "
                              f"directions for {len(order)} parts")
        removal = tuple(None if d in (None, "") else opposite(_direction(d)) for d in dirs)
    return AssemblyRequest(product, tuple(order), removal)


def _direction(d) -> str:
    if isinstance(d, str):
        try:
            return check_direction(d)
        except ValueError as exc:
            raise FixingError(str(exc)) from None
    v = np.asarray(d, dtype=float).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
        raise FixingError(f"direction must be a label or a 3-vector, got {d!r}")
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] > 0 else "-") + "xyz"[k]


class JigPlanner:
    """Plans fixing for assembly sequences of products; caches products, relations, mass properties.

    load_product(name) -> Product and relations(product) -> RelationArrays are injectable (tests).
    """

    def __init__(self, params: JigPlannerParams = JigPlannerParams(),
                 load_product: Callable | None = None, relations: Callable | None = None):
        self.params = params
        self._load_product = load_product
        self._relations = relations or extract_relations
        self._cache: dict[str, tuple[object, RelationArrays, dict[str, MassProps]]] = {}

    def with_params(self, params: JigPlannerParams) -> JigPlanner:
        """A planner with other params sharing this one's caches (they do not depend on params)."""
        other = JigPlanner(params, self._load_product, self._relations)
        other._cache = self._cache
        return other

    def product_data(self, name: str):
        """(product, relations, mass props) of a product, computed once."""
        if name not in self._cache:
            load = self._load_product
            if load is None:
                from arcell.products import load_product as load
            try:
                product = load(name)
            except FileNotFoundError as exc:
                raise FixingError(f"unknown product {name!r}: {exc}") from None
            except (KeyError, ValueError) as exc:
                raise FixingError(f"cannot load product {name!r}: {exc}") from None
            try:
                rel = self._relations(product)
            except FixingError:
                raise
            except ValueError as exc:  # the relation extraction's ProductError names the part
                raise FixingError(f"relations of {name!r}: {exc}") from None
            self._cache[name] = (product, rel, mass_props_from_product(product))
        return self._cache[name]

    def plan(self, product: str, sequence: Sequence[str],
             removal_directions: Sequence[str | None] | None = None) -> FixingPlan:
        """Algorithm 1 for ``sequence`` of ``product``; FixingError on bad input."""
        if self.params.product and product != self.params.product:
            raise FixingError(f"plan is for product {product!r}, this planner serves {self.params.product!r}")
        _, rel, props = self.product_data(product)
        dirs = removal_directions if self.params.follow_plan_directions else None
        return plan_fixing(sequence, rel.ids, rel.C, rel.M, props, product=product, removal_directions=dirs,
                           natural_up=self.params.up, keep_posture=self.params.keep_posture,
                           tol=Tolerances(cog=self.params.cog_tolerance))

    def plan_request(self, req: AssemblyRequest) -> FixingPlan:
        return self.plan(req.product, req.sequence, req.removal_directions)


def planned_assembly(product, ga_params=None) -> dict:
    """The sequence planner's arcell.assembly_plan/1 payload for ``product`` (order, directions, pareto, ...).

    ga_params : arcell.planning GAParams; default: those of params/sequence_planner.yaml.
    """
    from arcell.planning.planner import SequencePlannerParams, plan_product, plan_to_dict

    if ga_params is None:
        from arcell.params import load

        ga_params = load(SequencePlannerParams, "sequence_planner").ga()
    try:
        return plan_to_dict(plan_product(product, ga_params))
    except ValueError as exc:  # the sequence planner's ProductError
        raise FixingError(f"sequence planning failed: {exc}") from None


def planned_sequence(product, ga_params=None) -> tuple[list[str], list[str | None]]:
    """An assembly order and per-step removal directions from the sequence planner (its best-sum sequence)."""
    data = planned_assembly(product, ga_params)
    req = request_from_assembly_plan({**data, "product": product.name})
    return list(req.sequence), list(req.removal_directions or [None] * len(req.sequence))


# ---------------------------------------------------------------------------------------------
# ranking assembly sequences by the fixing work they cause (for executing plans in the cell)


def fixing_events(plan: FixingPlan) -> dict[str, int]:
    """How often the jig setup changes during ``plan``.

    new : steps that start a subassembly on an empty jig place (the part touches nothing placed)
    refix : assembling steps whose fixed configuration (part on the jig, up axis) differs from the
        previous step's: the (sub)assembly is taken off and put back in another posture
    unplanned : steps after an incomplete plan's stop (Algorithm 1 lines 6-7)
    """
    new = sum(s.kind == "new" for s in plan.steps)
    refix = sum(1 for a, b in zip(plan.steps, plan.steps[1:])
                if b.kind != "new" and (a.bottom_part, a.up) != (b.bottom_part, b.up))
    unplanned = max(0, len(plan.sequence) - 1 - len(plan.steps))
    return {"new": new, "refix": refix, "unplanned": unplanned, "total": new + refix + unplanned}


def _order_and_removal(seq) -> tuple[list[str], list[str | None] | None]:
    """(order, removal directions) of a Solution, a Pareto entry {order, directions}, [{part, direction}] or [ids]."""
    if hasattr(seq, "order"):
        seq = {"order": list(seq.order), "directions": list(getattr(seq, "directions", []) or []) or None}
    if isinstance(seq, Mapping):
        order = seq.get("order")
        dirs = seq.get("directions")
        if order is None and "sequence" in seq:
            return _order_and_removal(seq["sequence"])
    elif seq and all(isinstance(s, Mapping) for s in seq):
        order, dirs = [s["part"] for s in seq], [s.get("direction") for s in seq]
    else:
        order, dirs = list(seq), None
    req = request_from_assembly_plan({"product": "_", "order": list(order or []),
                                      **({"directions": list(dirs)} if dirs else {})})
    return list(req.sequence), (list(req.removal_directions) if req.removal_directions else None)


def rank_by_fixing(product, sequences, planner: JigPlanner | None = None) -> list[tuple[object, int]]:
    """Sequences (e.g. a Pareto set) ranked by how few jig re-fix / new-base events their fixing plans need.

    product : a built-in product name or folder, or a Product
    sequences : Solutions, Pareto entries {order, directions}, lists of {part, direction} or of part ids
    Returns [(sequence as given, n_events)] ascending, ties in the given order (for a Pareto set from
    the planner: by A then C). n_events = fixing_events(plan)['total']. Raises FixingError for a
    sequence that names unknown parts or repeats one.
    """
    if isinstance(product, str):
        name = product
        planner = planner or JigPlanner()
    else:
        name = product.name
        planner = planner or JigPlanner(load_product=lambda _: product)
    scored = []
    for k, seq in enumerate(sequences):
        order, removal = _order_and_removal(seq)
        plan = planner.plan(name, order, removal)
        scored.append((fixing_events(plan)["total"], k, seq))
    scored.sort(key=lambda x: (x[0], x[1]))
    return [(seq, n) for n, _, seq in scored]


# ---------------------------------------------------------------------------------------------
# the fixing plan cache: a restarted jig planner serves the plan of a request it already planned


def cache_file(params: JigPlannerParams, req: AssemblyRequest) -> Path | None:
    """Where the fixing plan of ``req`` under ``params`` is kept; None without a cache. The key is what
    the plan is planned from: the request (product, order, directions), the planning parameters and,
    for a product folder, its files' names, sizes and times (an edited part is planned afresh)."""
    if not params.plan_cache_dir:
        return None
    planning = {k: v for k, v in dataclasses.asdict(params).items() if k != "plan_cache_dir"}
    key = key_of(dataclasses.asdict(req), planning, folder_stamp(req.product))
    return Path(params.plan_cache_dir) / f"fixing-{key}.json"


def save_fixing(params: JigPlannerParams, req: AssemblyRequest, data: dict) -> Path | None:
    """Keep ``data`` (an arcell.fixing_plan/1 payload) as the fixing plan of ``req``."""
    f = cache_file(params, req)
    return None if f is None else write_json(f, {"fixing_plan": data})


def load_fixing(params: JigPlannerParams, req: AssemblyRequest) -> dict | None:
    """The cached arcell.fixing_plan/1 payload of ``req``, or None."""
    f = cache_file(params, req)
    doc = read_json(f) if f is not None else None
    data = (doc or {}).get("fixing_plan")
    return data if isinstance(data, dict) else None
