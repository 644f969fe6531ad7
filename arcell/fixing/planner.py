"""Parts-fixing configuration on the soft jig (dissertation §4.5, Algorithm 1, Eq 4.1-4.3).

Conventions (product frame, the frame the parts are assembled in):

* ``DIRECTIONS`` is the order of Eq 4.2: +x, -x, +y, -y, +z, -z.
* ``C[i, k] = 1``: parts i and k touch in the assembled product (Fig 4.3 (b); C + Cᵀ is used).
* ``M[j][i, k] = 1``: part k can be translated along direction j away from part i without
  interference (Fig 4.3 (c): M[+z][motor, plate] = 1 because the plate leaves the motor upwards).
  This is the sequence planner's interference-free matrix under its one meaning, read through
  ``Relations.free_to_leave(j)`` (arcell.planning.relations); nothing is transposed or flipped.
* ``W[j] = (C + Cᵀ) ⊙ M[j]`` (Eq 4.1); ``A(P_t, P_i)`` is the 6-vector of W[j](P_t, P_i) (Eq 4.2).
  For a combined part P_t the entry is 1 when P_i touches some member of P_t and leaves every
  member along j (pairwise translation sweeps: free from the union iff free from each member).

A reachable direction j can be served in two ways, both with the moving part lowered from above:
fix P_t with j pointing up and lower P_i onto it, or fix P_i with -j pointing up and lower P_t.
Algorithm 1 says "set P̂ to the bottom part in the posture Â" without saying which of the two;
Table 4.2 shows that the product stays upright (+z up, the product model's convention): Case 1
+z / motor (P_t at the bottom), Case 2 iteration 2 -z / motor (P_i at the bottom, the plate with the
bolts lowered onto it, §4.6.2). So a direction along the product's natural up axis keeps the
product upright; for the other axes both signs are candidates and the lower CoG of the combined
model (Eq 4.3, requirement 3 of §4.1) decides, measured above the combined model's lowest point in
that posture. When two or more directions remain (Algorithm 1 line 11) the same lowest-CoG rule
picks among them; ties go to the earlier candidate (Eq 4.2 order).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from arcell.frames import AXES, DIRECTIONS, check_direction, direction_index, opposite

log = logging.getLogger(__name__)

class FixingError(ValueError):
    """Input the planner cannot use (unknown parts, empty sequence, bad matrices)."""


@dataclass(frozen=True)
class Tolerances:
    cog: float = 1e-6
    """m: CoG heights closer than this tie; the earlier candidate (Eq 4.2 order, P_t first) wins."""
    protrusion: float = 0.010
    """m: how far the moving part may reach below the fixed part's lowest point (into the soft
    membrane, as the bolts' shanks through the plate in Table 4.2 Case 2); postures needing more are
    only taken when every posture does (then the least protruding)."""


@dataclass(frozen=True)
class MassProps:
    """Mass properties of one part in the product frame.

    mass : kg
    com : (3,) float, centre of mass in the product frame, m
    lowest : (6,) float, ``min over the part's points of p · AXES[d]`` for d in DIRECTIONS, m
    """

    mass: float
    com: np.ndarray
    lowest: np.ndarray

    @staticmethod
    def from_points(mass: float, com, points) -> MassProps:
        """points : (k, 3) float, the part's (hull) vertices in the product frame."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            raise FixingError("a part needs at least one point")
        axes = np.stack([AXES[d] for d in DIRECTIONS])  # (6, 3)
        return MassProps(float(mass), np.asarray(com, dtype=np.float64).reshape(3), (pts @ axes.T).min(axis=0))


def mass_props_from_product(product) -> dict[str, MassProps]:
    """Mass properties of every part of an arcell Product from its mesh and density (or mass)."""
    out = {}
    for part in product.parts:
        mesh = part.mesh
        pose = np.asarray(part.pose, dtype=np.float64)
        com_local = mesh.center_mass if mesh.is_volume else mesh.centroid
        com = (pose @ np.append(com_local, 1.0))[:3]
        try:
            pts = mesh.convex_hull.vertices
        except Exception:  # degenerate meshes (flat strings): their own vertices will do
            pts = mesh.vertices
        pts = pts @ pose[:3, :3].T + pose[:3, 3]
        mass = part.resolved_mass
        if not mass > 0:
            mass = 1e-6  # a massless part still has a place; it just does not move the CoG
        out[part.id] = MassProps.from_points(mass, com, pts)
    return out


def reachable_matrices(C, M: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Eq 4.1: W_j = (C + Cᵀ) ⊙ M_j for each j in DIRECTIONS, as (n, n) int arrays."""
    C = _square(C, "C")
    contact = ((C + C.T) > 0).astype(np.int8)
    out = {}
    for d in DIRECTIONS:
        if d not in M:
            raise FixingError(f"interference-free matrix for {d} missing")
        Mj = _square(M[d], f"M[{d}]")
        if Mj.shape != C.shape:
            raise FixingError(f"M[{d}] is {Mj.shape}, C is {C.shape}")
        out[d] = contact * (Mj > 0).astype(np.int8)
    return out


def _square(a, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise FixingError(f"{name} must be a square matrix, got shape {a.shape}")
    return a


def reachable_list(C, M: Mapping[str, np.ndarray], fixed: Sequence[int], k: int) -> np.ndarray:
    """Eq 4.2: A(P_t, P_k) as a (6,) int array in DIRECTIONS order.

    fixed : indices of the parts of P_t (one index for a single part, several for a combined part)
    """
    fixed = list(fixed)
    C = _square(C, "C")
    touches = bool(np.any((C[fixed, k] + C[k, fixed]) > 0))
    if not touches:
        return np.zeros(len(DIRECTIONS), dtype=np.int8)
    # P_k leaves P_t along d: M[d][t, k], or in the moving part's own row M[-d][k, t]. They agree for
    # rigid pairs; a ring's row is computed with its stretched shape (§3.4.4), so either view frees it.
    return np.array([int(np.all((np.asarray(M[d])[fixed, k] > 0) | (np.asarray(M[opposite(d)])[k, fixed] > 0)))
                     for d in DIRECTIONS], dtype=np.int8)


def combined_cog(props: Sequence[MassProps]) -> np.ndarray:
    """Eq 4.3: p_G = Σ m_i p_G,i / Σ m_i, (3,) float."""
    m = np.array([p.mass for p in props])
    if m.sum() <= 0:
        raise FixingError("combined part has no mass")
    return (m[:, None] * np.stack([p.com for p in props])).sum(axis=0) / m.sum()


def rotation_up(up: str) -> np.ndarray:
    """(3, 3) rotation from the product frame to the jig frame that turns ``up`` to jig +z.

    Rows are the product-frame vectors that become jig x, y, z: z = up, x = the first positive
    product axis perpendicular to it, y = z × x.
    """
    u = AXES[check_direction(up)]
    x = next(AXES[d] for d in ("+x", "+y", "+z") if abs(AXES[d] @ u) < 0.5)
    return np.stack([x, np.cross(u, x), u])


@dataclass(frozen=True)
class Candidate:
    """One way to serve a reachable direction: which parts lie on the jig, which axis is up.

    protrusion : m, how far the moving parts reach below the fixed parts' lowest point
    """

    direction: str
    fixed: tuple[str, ...]
    moving: tuple[str, ...]
    up: str
    bottom_part: str
    cog_height: float
    protrusion: float = 0.0


@dataclass(frozen=True)
class FixingStep:
    """One iteration of Algorithm 1 (i = 2..η): the assembly of ``added_part`` onto P_t.

    kind : 'assemble' (Algorithm 1), or 'new' when ``added_part`` touches no part placed before it
        (a sequence from ch. 3 only has to be interference-free): it starts a subassembly of its own,
        lying on the jig alone in its lowest-CoG posture (``direction`` = ``up``, ``moving_parts`` empty).

    direction : Â, the chosen direction of A(P_t, P_i) (P_i leaves P_t along it), as in Table 4.2
    bottom_part : P̂, the part that lies on the jig
    fixed_parts : every part on the jig during this step (P̂ and what is already fixed to it)
    moving_parts : the part(s) lowered onto the fixed ones (from above, along jig -z)
    up : the product-frame axis that points up (jig +z); ``opposite(up)`` faces down into the jig
    rotation : (3, 3) product frame -> jig frame
    """

    index: int
    added_part: str
    reachable: tuple[int, ...]
    direction: str
    bottom_part: str
    fixed_parts: tuple[str, ...]
    moving_parts: tuple[str, ...]
    up: str
    cog_height: float
    rotation: np.ndarray = field(compare=False)
    candidates: tuple[Candidate, ...] = ()
    kind: str = "assemble"

    @property
    def down(self) -> str:
        return opposite(self.up)

    def to_dict(self) -> dict:
        return {
            "index": self.index,
            "kind": self.kind,
            "added_part": self.added_part,
            "reachable": dict(zip(DIRECTIONS, (int(v) for v in self.reachable))),
            "posture": self.direction,
            "fixed_part": self.bottom_part,
            "fixed_parts": list(self.fixed_parts),
            "moving_parts": list(self.moving_parts),
            "up": self.up,
            "down": self.down,
            "cog_height": float(self.cog_height),
            "rotation": np.asarray(self.rotation, dtype=float).tolist(),
            "candidates": [
                {
                    "posture": c.direction,
                    "fixed_part": c.bottom_part,
                    "fixed_parts": list(c.fixed),
                    "up": c.up,
                    "cog_height": float(c.cog_height),
                }
                for c in self.candidates
            ],
        }


@dataclass(frozen=True)
class FixingPlan:
    """Algorithm 1's output P̂*, Â* with the context of each step.

    complete : False when A(P_t, P_i) was all zero at some step (Algorithm 1 line 6-7: the loop
    ends there); ``stop_reason`` then names the step.
    """

    product: str
    sequence: tuple[str, ...]
    steps: tuple[FixingStep, ...]
    complete: bool = True
    stop_reason: str = ""

    @property
    def fixed_parts(self) -> list[str]:
        """P̂*."""
        return [s.bottom_part for s in self.steps]

    @property
    def postures(self) -> list[str]:
        """Â*."""
        return [s.direction for s in self.steps]

    def to_dict(self) -> dict:
        return {
            "product": self.product,
            "sequence": list(self.sequence),
            "complete": self.complete,
            "stop_reason": self.stop_reason,
            "steps": [s.to_dict() for s in self.steps],
        }

    @staticmethod
    def from_dict(data: Mapping) -> FixingPlan:
        """Inverse of to_dict (of a schema-validated arcell.fixing_plan/1 payload)."""
        steps = []
        for n, s in enumerate(data["steps"]):
            up = check_direction(s["up"])
            reach = s.get("reachable", {})
            steps.append(FixingStep(
                index=int(s.get("index", n + 2)),
                added_part=s.get("added_part", ""),
                reachable=tuple(int(reach.get(d, 0)) for d in DIRECTIONS),
                direction=check_direction(s["posture"]),
                bottom_part=s["fixed_part"],
                fixed_parts=tuple(s["fixed_parts"]),
                moving_parts=tuple(s["moving_parts"]),
                up=up,
                cog_height=float(s.get("cog_height", float("nan"))),
                rotation=np.asarray(s["rotation"], dtype=np.float64) if "rotation" in s else rotation_up(up),
                kind=s.get("kind", "assemble"),
                candidates=tuple(
                    Candidate(c["posture"], tuple(c["fixed_parts"]), (), c["up"], c["fixed_part"],
                              float(c["cog_height"]))
                    for c in s.get("candidates", [])
                ),
            ))
        return FixingPlan(data.get("product", ""), tuple(data["sequence"]), tuple(steps),
                          bool(data.get("complete", True)), data.get("stop_reason", ""))


def check_sequence(sequence: Sequence[str], ids: Sequence[str]) -> tuple[str, ...]:
    """The sequence as a tuple; FixingError naming the problem if it is empty, repeats or names unknown parts."""
    seq = tuple(sequence)
    if not seq:
        raise FixingError("empty assembly sequence")
    known = set(ids)
    unknown = [p for p in seq if p not in known]
    if unknown:
        raise FixingError(f"sequence names unknown part(s) {unknown}; known: {sorted(known)}")
    seen: set[str] = set()
    dups = sorted({p for p in seq if p in seen or seen.add(p)})
    if dups:
        raise FixingError(f"sequence repeats part(s) {dups}")
    return seq


def plan_fixing(
    sequence: Sequence[str],
    ids: Sequence[str],
    C,
    M: Mapping[str, np.ndarray],
    props: Mapping[str, MassProps],
    *,
    product: str = "",
    removal_directions: Sequence[str | None] | None = None,
    natural_up: str | None = "+z",
    disconnected: str = "new",
    keep_posture: bool = False,
    tol: Tolerances = Tolerances(),
) -> FixingPlan:
    """Algorithm 1 on an assembly order.

    sequence : part ids in assembly order {P_1, ..., P_η}
    ids : the row/column order of C and M
    C : (n, n) contact matrix; M : direction -> (n, n) interference-free matrix (module docstring)
    props : part id -> MassProps (mass_props_from_product)
    removal_directions : optional, aligned with ``sequence``: the direction the sequence planner found
        for P_i to leave the parts before it (entry 0 is ignored). When given and reachable, the
        fixing serves that direction, so the robot's planned motion becomes a vertical lowering.
    natural_up : the product-frame axis that is up when the product stands as modelled; a direction
        along its axis keeps it up (Table 4.2). None: both signs of every axis compete by CoG.
    disconnected : a part that touches nothing placed before it: 'new' starts a subassembly of its
        own (kind 'new'; later parts touching several subassemblies join them all, P_t being their
        union), 'stop' ends the plan there as Algorithm 1 line 6-7 does.
    keep_posture : for a cell whose hands turn the (sub)assembly about the vertical only: among the
        postures the membrane can take, those with the previous step's up axis come first (no tilt),
        then those that keep P_t on the jig (no new base), then the lowest CoG. False: the lowest CoG
        (Algorithm 1, Table 4.2).
    """
    ids = list(ids)
    seq = check_sequence(sequence, ids)
    W = reachable_matrices(C, M)  # validates the shapes (Eq 4.1)
    if len(ids) != W["+x"].shape[0]:
        raise FixingError(f"{len(ids)} ids for {W['+x'].shape[0]}x{W['+x'].shape[0]} matrices")
    missing = [p for p in seq if p not in props]
    if missing:
        raise FixingError(f"no mass properties for part(s) {missing}")
    if removal_directions is not None:
        removal_directions = list(removal_directions)
        if len(removal_directions) != len(seq):
            raise FixingError(f"{len(removal_directions)} directions for a sequence of {len(seq)}")
        for d in removal_directions[1:]:
            if d is not None:
                check_direction(d)
    if natural_up is not None:
        check_direction(natural_up)
    if disconnected not in ("new", "stop"):
        raise FixingError(f"disconnected must be 'new' or 'stop', got {disconnected!r}")
    index = {p: n for n, p in enumerate(ids)}
    C = np.asarray(C)

    touch = (C + C.T) > 0
    groups: list[list[str]] = [[seq[0]]]  # subassemblies, each in assembly order
    steps: list[FixingStep] = []
    for i in range(1, len(seq)):
        added = seq[i]
        k = index[added]
        touched = [g for g in groups if any(touch[index[p], k] for p in g)]
        if not touched and disconnected == "new":
            steps.append(_new_subassembly(i + 1, added, props[added], tol))
            groups.append([added])
            continue
        if touched:
            target = [p for p in seq[:i] if any(p in g for g in touched)]  # P_t
        else:
            target = list(groups[0]) if len(groups) == 1 else [p for p in seq[:i]]
        A = reachable_list(C, M, [index[p] for p in target], k)
        if not A.any():
            why = "touches no part before it" if not touched else "no direction is free"
            reason = f"A({'+'.join(target)}, {added}) is all 0 at step {i + 1}: {why}"
            log.info("fixing plan of %s stops: %s", product or "product", reason)
            return FixingPlan(product, seq, tuple(steps), complete=False, stop_reason=reason)
        dirs = [d for d, a in zip(DIRECTIONS, A) if a]
        wanted = removal_directions[i] if removal_directions is not None else None
        if wanted is not None:
            if wanted in dirs:
                dirs = [wanted]
            else:
                log.warning("planned direction %s of %s is not in A = %s; choosing among those",
                            wanted, added, dirs)
        combined = [*target, added]
        cog = combined_cog([props[p] for p in combined])
        cands = []
        for d in dirs:
            for up in _ups(d, natural_up):
                fixed, moving = (tuple(target), (added,)) if up == d else ((added,), tuple(target))
                cands.append(_candidate(d, fixed, moving, up, cog, combined, props))
        prev_up = next((st.up for st in reversed(steps) if st.kind != "new"), None)
        best = _choose(cands, tol, prev_up if keep_posture else None, keep_posture)
        steps.append(
            FixingStep(
                index=i + 1,
                added_part=added,
                reachable=tuple(int(a) for a in A),
                direction=best.direction,
                bottom_part=best.bottom_part,
                fixed_parts=best.fixed,
                moving_parts=best.moving,
                up=best.up,
                cog_height=best.cog_height,
                rotation=rotation_up(best.up),
                candidates=tuple(cands),
            )
        )
        groups = [g for g in groups if not any(g is t for t in touched)] + [combined]  # P_t <- P_c
    return FixingPlan(product, seq, tuple(steps))


def _new_subassembly(index: int, part: str, prop: MassProps, tol: Tolerances) -> FixingStep:
    """A part touching nothing placed before it, alone on the jig in its lowest-CoG posture."""
    heights = [(float(prop.com @ AXES[d] - prop.lowest[n]), d) for n, d in enumerate(DIRECTIONS)]
    best_h, best_up = heights[0]
    for h, d in heights[1:]:
        if h < best_h - tol.cog:
            best_h, best_up = h, d
    return FixingStep(index=index, added_part=part, reachable=(0,) * len(DIRECTIONS), direction=best_up,
                      bottom_part=part, fixed_parts=(part,), moving_parts=(), up=best_up, cog_height=best_h,
                      rotation=rotation_up(best_up), kind="new")


def _choose(cands: list[Candidate], tol: Tolerances, up: str | None = None, no_new_base: bool = False
            ) -> Candidate:
    """Lowest CoG among the postures the membrane can take (first on ties); with ``up``, among those with that up
    axis if any; with ``no_new_base``, among those that keep P_t on the jig if any (plan_fixing's keep_posture)."""
    ok = [c for c in cands if c.protrusion <= tol.protrusion]
    if not ok:
        least = min(c.protrusion for c in cands)
        ok = [c for c in cands if c.protrusion <= least + tol.cog]
    if up is not None:
        ok = [c for c in ok if c.up == up] or ok
    if no_new_base:
        ok = [c for c in ok if c.up == c.direction] or ok  # P_t fixed: the added part is lowered onto it
    best = ok[0]
    for c in ok[1:]:
        if c.cog_height < best.cog_height - tol.cog:
            best = c
    return best


def _ups(direction: str, natural_up: str | None) -> tuple[str, ...]:
    """The up axes a direction can be served with: its own (P_t fixed) and the opposite (P_i fixed)."""
    if natural_up is not None and direction[1] == natural_up[1]:
        return (natural_up,)
    return (direction, opposite(direction))


def _candidate(direction, fixed, moving, up, cog, combined, props) -> Candidate:
    k = direction_index(up)
    lows = [props[p].lowest[k] for p in fixed]
    n = int(np.argmin(lows))
    ground = min(props[p].lowest[k] for p in combined)
    return Candidate(direction, tuple(fixed), tuple(moving), up, fixed[n], float(cog @ AXES[up] - ground),
                     float(lows[n] - ground))
