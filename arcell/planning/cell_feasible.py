"""Which steps of a sequence the cell's two-finger hands cannot do, from its fixing plan (ROS-free).

The cell builds a sequence on one jig with Algorithm 1's fixing plan (arcell.fixing.planner, the parameters the
jig planner runs with: the product's +z kept up, the planned directions served): each part comes down from above
onto the parts on the jig, or, at a new base (Table 4.2, Case 2), the part lies on the jig and the sub-assembly is
lowered onto it. What one hand grasping from above cannot do, and the executor therefore scripts
(arcell.cell.executor), is an *issue* of the step:

- ``tilt``: a re-fix or new base that tips the sub-assembly (the fixing plan's up axis changes: a quarter or a half
  turn about a horizontal axis); one hand turns it about the vertical only;
- ``grasp``: no top-down grasp of the part at its seat whose fingers clear the parts placed before it (§3.7.6, by the
  executor's rule, arcell.cell.clearance: the fingertips ``finger_clearance`` above the mates beside the pads with ``MIN_GRASP_DEPTH`` of
  the part between them, across either extent of the part's footprint within the stroke); at a new base, no grasp
  of the sub-assembly's base part clear of its other parts and of the new base, or a new base wider than the stroke;
  the first part wider than the stroke;
- ``new``: a part that touches nothing placed before it (a second subassembly: the cell has one jig);
- ``down``: the part does not move down in its posture (Algorithm 1 could not serve its planned direction);
- ``below``: the part reaches more than ``below_tol`` below the assembly, into the bed (an arm must hold the
  assembly up: a fixed constraint);
- ``hold``: the jig does not hold the sub-assembly under the step's insertion (dissertation §4.6.3-4.6.4, the
  simulator's holding model ``sim.jig``: the membrane wraps the parts' lowest ``jig_conform_depth``, their
  footprint's area, levers and embedded walls resist; a head-down bolt on its 14 mm head is not held). The load is
  the insertion skill's seat force (arcell.cell.skills.InsertParams ``seat_force``; a new base: the executor's
  ``REBASE_SEAT_FORCE``) along the insertion, plus the friction it can bring across it (``part_friction`` times
  that force, the worst of 16 horizontal directions: the part sliding on a rim or a chamfer during the search),
  applied where the part first meets its mates: above the middle of its footprint, at the highest point of the
  mates under it (the executor's planned entry); at a new base, on the new base's top above its middle. The
  members held are those that touch the bed (their lowest point within ``below_tol`` of the assembly's), taken as
  one body with their footprint, mass and centre of gravity (the parts above press on them through the mates);
- ``unplanned``: a step after Algorithm 1 stopped (no free direction).

The grasp test is pairwise: a placed part blocks a grasp axis when its highest point inside the finger pads' prisms
stands too high, whatever else is placed, so it is computed once per (part, posture, axis, other part) and a
sequence's steps are looked up. ``CellModel.cost`` (the number of steps with an issue) is what the sequence
planner's ``cell_feasible`` option minimises before the dissertation's objectives.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from arcell.frames import DIRECTIONS, direction_index, opposite

BELOW_TOL = 0.001  # m: the executor lets an arm hold the assembly up when the part reaches further into the bed


@dataclass(frozen=True)
class StepIssue:
    """Why the cell's hands cannot do step ``index`` (0 = the first part onto the jig) of a sequence."""

    index: int
    part: str
    kind: str  # tilt, grasp, new, down, below, hold, unplanned
    detail: str

    def to_dict(self) -> dict:
        return {"index": self.index, "part": self.part, "kind": self.kind, "detail": self.detail}


@dataclass
class _Axis:
    """One top-down grasp of a part in a posture: feasible width, the part's top, the others' tops in the pads."""

    width: float
    top: float
    tops: dict[int, float] = field(default_factory=dict)  # other part -> its highest point inside the pads' prisms


class CellModel:
    """The fixing plan and the grasp relation of one product, for judging sequences (see the module doc).

    ids, C (n, n), M direction -> (n, n): the relation arrays Algorithm 1 reads (arcell.fixing.service.relation_arrays)
    props : part id -> arcell.fixing.planner.MassProps
    vertices : part id -> (k, 3) float, the part's mesh vertices in the product frame (its assembled pose), m
    faces : part id -> (m, 3) int
    """

    def __init__(self, ids: Sequence[str], C, M, props, vertices: dict[str, np.ndarray], faces: dict[str, np.ndarray],
                 natural_up: str | None = "+z", keep_posture: bool = True, finger_clearance: float | None = None,
                 below_tol: float = BELOW_TOL, hold: bool = True, jig=None):
        """``hold``: judge the jig's hold under each insertion (the ``hold`` issue); ``jig``: the sim.params.CellParams
        whose jig and friction it is judged with (None: the defaults)."""
        from arcell.cell.executor import REBASE_SEAT_FORCE, ExecParams
        from arcell.cell.skills import InsertParams
        from sim.jig import HoldLimits
        from sim.params import CellParams

        self.ids = tuple(ids)
        self.index = {p: k for k, p in enumerate(self.ids)}
        self.C, self.M, self.props = np.asarray(C), M, props
        self.vertices, self.faces = vertices, faces
        self.natural_up, self.keep_posture = natural_up, keep_posture
        self.finger_clearance = ExecParams().finger_clearance if finger_clearance is None else finger_clearance
        self.below_tol = below_tol
        self._axes: dict[tuple[int, str], list[_Axis]] = {}
        self._costs: dict[bytes, int] = {}
        jig = jig if jig is not None else CellParams()
        self.hold = hold
        self.conform_depth, self.limits = jig.jig_conform_depth, HoldLimits.from_params(jig)
        self.contact_friction = jig.part_friction
        self.seat_force, self.rebase_force = InsertParams().seat_force, REBASE_SEAT_FORCE
        self._beds: dict[tuple[frozenset, str], object] = {}  # (bed parts, up) -> sim.jig.Footprint
        self._entry_tops: dict[tuple[int, int, str], float | None] = {}
        self._holds: dict[tuple, tuple[bool, str]] = {}

    @classmethod
    def from_product(cls, product, relations, **kw) -> CellModel:
        """From an arcell Product and its Relations (arcell.planning.relations.extract_relations)."""
        from arcell.fixing.planner import mass_props_from_product
        from arcell.fixing.service import relation_arrays

        ra = relation_arrays(relations)
        verts, faces = {}, {}
        for part in product.parts:
            T = np.asarray(part.pose, dtype=np.float64)
            verts[part.id] = np.asarray(part.mesh.vertices, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
            faces[part.id] = np.asarray(part.mesh.faces, dtype=np.int64)
        return cls(ra.ids, ra.C, ra.M, mass_props_from_product(product), verts, faces, **kw)

    # ------------------------------------------------------------------ grasps
    def _grasp_axes(self, i: int, up: str) -> list[_Axis]:
        """The two top-down grasps of part i in the posture with product axis ``up`` pointing up (as the executor
        plans them: across the footprint's narrower extent, and turned a quarter, across its wider one)."""
        key = (i, up)
        if key in self._axes:
            return self._axes[key]
        import trimesh

        from arcell.cell import assembly as asm
        from arcell.cell import clearance
        from arcell.fixing.planner import rotation_up

        R = rotation_up(up)
        pid = self.ids[i]
        v = self.vertices[pid] @ R.T
        meshes = {}
        out = []
        for axis in (0, 1):
            g = asm.top_grasp(v)
            T = g.T_world_ee if axis == 0 else g.T_world_ee @ asm.rot_z(np.pi / 2)
            width = float(np.ptp((v - T[:3, 3]) @ T[:3, 1]))
            ax = _Axis(width, float(v[:, 2].max()))
            out.append(ax)
            if width > asm.GRIPPER_MAX_OPENING:
                continue
            for normals, offsets in clearance.finger_prisms(T[:2, 3], T[:2, 0], T[:2, 1], width):
                for j, other in enumerate(self.ids):
                    if j == i:
                        continue
                    w = self.vertices[other] @ R.T
                    if np.any((w[:, :2] @ normals.T + offsets).min(axis=0) > 0):
                        continue  # every vertex outside one side of the prism: the part is wholly outside
                    if other not in meshes:
                        meshes[other] = trimesh.Trimesh(w, self.faces[other], process=False)
                    top = clearance.top_inside(meshes[other], normals, offsets)
                    if top is not None:
                        ax.tops[j] = max(top, ax.tops.get(j, -np.inf))
        self._axes[key] = out
        return out

    def grasp_free(self, part: str, up: str, placed: Sequence[str]) -> tuple[bool, str]:
        """Whether ``part`` has a top-down grasp in posture ``up`` whose fingers clear ``placed``; (ok, why not)."""
        from arcell.cell import assembly as asm
        from arcell.cell.executor import MIN_GRASP_DEPTH

        i = self.index[part]
        near = [self.index[p] for p in placed]
        why = ""
        for ax in self._grasp_axes(i, up):
            if ax.width > asm.GRIPPER_MAX_OPENING:
                why = why or f"{part} is {ax.width * 1000:.0f} mm wide across the pads"
                continue
            tops = [(ax.tops[j], j) for j in near if j in ax.tops]
            if not tops:
                return True, ""
            top, j = max(tops)
            if top + self.finger_clearance <= ax.top - MIN_GRASP_DEPTH:
                return True, ""
            why = (f"{part} stands {(ax.top - top) * 1000:.1f} mm above {self.ids[j]} beside the fingers, which need "
                   f"{(MIN_GRASP_DEPTH + self.finger_clearance) * 1000:.1f} mm")
        return False, why

    # ------------------------------------------------------------------ the jig's hold
    def _posture_mesh(self, pid: str, up: str):
        import trimesh

        from arcell.fixing.planner import rotation_up

        return trimesh.Trimesh(self.vertices[pid] @ rotation_up(up).T, self.faces[pid], process=False)

    def _bed(self, members: Sequence[str], up: str):
        """The sim.jig.Footprint of the members in the bed in posture ``up`` (the posture frame: product frame turned
        by rotation_up(up)): those that touch it, their lowest point within ``below_tol`` of the assembly's (a plate
        1 mm above a head-down bolt's 5 mm head is not in the bed, though within the membrane's conform depth)."""
        import trimesh

        from sim.jig import footprint

        k = direction_index(up)
        low = min(self.props[m].lowest[k] for m in members)
        bed = frozenset(m for m in members if self.props[m].lowest[k] <= low + self.below_tol)
        key = (bed, up)
        if key not in self._beds:
            mesh = trimesh.util.concatenate([self._posture_mesh(m, up) for m in sorted(bed)])
            self._beds[key] = footprint(mesh, self.conform_depth, cog=np.zeros(3))  # the cog is the caller's
        return sorted(bed), self._beds[key]

    def _entry_top(self, i: int, j: int, up: str) -> float | None:
        """The highest point of part j inside the vertical prism of part i's footprint grown 1 mm (posture ``up``),
        or None: where i's tip meets j on the way down (the executor's Executor._entry)."""
        key = (i, j, up)
        if key not in self._entry_tops:
            from scipy.spatial import ConvexHull

            from arcell.cell import clearance
            from arcell.fixing.planner import rotation_up

            R = rotation_up(up)
            eq = ConvexHull((self.vertices[self.ids[i]] @ R.T)[:, :2]).equations
            w = self.vertices[self.ids[j]] @ R.T
            if np.any((w[:, :2] @ eq[:, :2].T + eq[:, 2] - 0.001).min(axis=0) > 0):
                self._entry_tops[key] = None  # wholly outside one side of the prism
            else:
                self._entry_tops[key] = clearance.top_inside(self._posture_mesh(self.ids[j], up), eq[:, :2],
                                                             eq[:, 2] - 0.001)
        return self._entry_tops[key]

    def held(self, part: str, up: str, members: Sequence[str], new_base: bool = False) -> tuple[bool, str]:
        """Whether the jig holds ``members`` (on it in posture ``up``) while ``part`` is inserted from above, or, with
        ``new_base``, the new base ``part`` alone on the bed while ``members`` are lowered onto it; (held, why not).
        The load and where it acts: the module doc (``hold``). The sub-assembly is one body on the parts in the bed:
        its whole mass and centre of gravity, their footprint (sim.jig.judge)."""
        from arcell.fixing.planner import rotation_up
        from sim.jig import directions, judge

        key = (part, up, frozenset(members), new_base)
        if key in self._holds:
            return self._holds[key]
        R = rotation_up(up)
        held_parts = [part] if new_base else list(members)
        bed, fp = self._bed(held_parts, up)
        mass = sum(self.props[m].mass for m in held_parts)
        cog = sum(self.props[m].mass * self.props[m].com for m in held_parts) / mass @ R.T
        fp = type(fp)(fp.hull, fp.area, fp.centroid, cog, fp.z_bottom, fp.depth)
        v = self.vertices[part] @ R.T
        xy = (v[:, :2].min(axis=0) + v[:, :2].max(axis=0)) / 2
        if new_base:
            force, z = self.rebase_force, float(v[:, 2].max())
        else:
            force = self.seat_force
            tops = [t for t in (self._entry_top(self.index[part], self.index[m], up) for m in members)
                    if t is not None]
            z = max(tops) if tops else float(v[:, 2].min())
        across = self.contact_friction * force
        verdicts = [judge(fp, mass, np.array([[across * u[0], across * u[1], -force]]), np.array([[xy[0], xy[1], z]]),
                          self.limits) for u in directions()]
        worst = max(verdicts, key=lambda vd: vd.ratio)
        ok = all(vd.held for vd in verdicts)
        load = "the sub-assembly lowered onto it" if new_base else f"the insertion of {part}"
        why = "" if ok else (
            f"the jig does not hold {' '.join(bed)} ({fp.area * 1e4:.1f} cm2 in the bed) under "
            f"{load}: {force:.0f} N down and "
            f"{across:.1f} N across {(z - fp.z_bottom) * 1000:.0f} mm above the bed "
            f"({worst.mode}, {worst.ratio:.1f} x the limit)")
        self._holds[key] = (ok, why)
        return ok, why

    def _below(self, part: str, up: str, members: Sequence[str]) -> float:
        """How far (m) ``part`` reaches below the lowest point of ``members`` in posture ``up``."""
        k = direction_index(up)
        low = min(self.props[m].lowest[k] for m in members)
        return float(low - self.props[part].lowest[k])

    # ------------------------------------------------------------------ sequences
    def fixing_plan(self, order: Sequence[str], directions: Sequence[str]):
        """Algorithm 1 on the sequence as the jig planner serves it (the planned directions, +z kept up)."""
        from arcell.fixing.planner import plan_fixing

        removal = [None] + [opposite(d) for d in list(directions)[1:]]
        with _quiet("arcell.fixing.planner"):  # an unreachable planned direction is an issue here, not a warning
            return plan_fixing(order, self.ids, self.C, self.M, self.props, removal_directions=removal,
                               natural_up=self.natural_up, keep_posture=self.keep_posture)

    def issues(self, order: Sequence[str], directions: Sequence[str]) -> list[StepIssue]:
        """What the hands cannot do in the sequence ``order`` with assembly ``directions`` (one per part)."""
        return self._walk(order, directions)[0]

    def report(self, order: Sequence[str], directions: Sequence[str]) -> dict:
        """The sequence's issues (StepIssue.to_dict), its new bases (parts the sub-assembly is lowered onto) and the
        steps with an issue, as plain data."""
        issues, bases = self._walk(order, directions)
        return {"issues": [i.to_dict() for i in issues], "new_bases": bases,
                "steps_with_issues": len({i.index for i in issues}), "keep_posture": self.keep_posture}

    def _walk(self, order: Sequence[str], directions: Sequence[str]) -> tuple[list[StepIssue], list[str]]:
        from arcell.cell import assembly as asm

        order, directions = list(order), list(directions)
        out: list[StepIssue] = []
        bases: list[str] = []
        if not order:
            return out, bases
        plan = self.fixing_plan(order, directions)
        up = plan.steps[0].up if plan.steps else (self.natural_up or "+z")  # the first part goes on in step 2's posture
        members = [order[0]]
        ax = self._grasp_axes(self.index[order[0]], up)
        if min(a.width for a in ax) > asm.GRIPPER_MAX_OPENING:
            out.append(StepIssue(0, order[0], "grasp", f"{order[0]} is wider than the stroke"))
        for k, s in enumerate(plan.steps, start=1):
            part, d = order[k], directions[k]
            found = []
            if s.kind == "new":
                found.append(("new", f"{part} touches no part placed before it"))
            if s.up != up:
                tilt = 180 if s.up == opposite(up) else 90
                found.append(("tilt", f"the sub-assembly tilts {tilt} deg ({up} up to {s.up} up)"))
            if part in s.fixed_parts and s.kind != "new":  # a new base: the sub-assembly is lowered onto the part
                carry = members[0]
                if min(a.width for a in self._grasp_axes(self.index[part], s.up)) > asm.GRIPPER_MAX_OPENING:
                    found.append(("grasp", f"the new base {part} is wider than the stroke"))
                ok, why = self.grasp_free(carry, s.up, [*members[1:], part])
                if not ok:
                    found.append(("grasp", f"no grasp of {carry} carrying the sub-assembly: {why}"))
                if self.hold:
                    ok, why = self.held(part, s.up, members, new_base=True)
                    if not ok:
                        found.append(("hold", why))
                members = [part, *members]
                bases.append(part)
            else:
                if d != opposite(s.up):
                    found.append(("down", f"{part} moves {d} with {s.up} up"))
                ok, why = self.grasp_free(part, s.up, members)
                if not ok:
                    found.append(("grasp", why))
                below = self._below(part, s.up, members)
                if below > self.below_tol:
                    found.append(("below", f"{part} reaches {below * 1000:.0f} mm below the assembly into the bed"))
                elif self.hold:  # below: an arm holds the assembly up anyway
                    ok, why = self.held(part, s.up, members)
                    if not ok:
                        found.append(("hold", why))
                members.append(part)
            up = s.up
            out += [StepIssue(k, part, kind, detail) for kind, detail in found]
        for k in range(len(plan.steps) + 1, len(order)):
            out.append(StepIssue(k, order[k], "unplanned", plan.stop_reason))
        return out, bases

    def cost(self, order: np.ndarray, dirs: np.ndarray) -> int:
        """Of a chromosome (part and direction indices, (n,) int each): the steps with an issue times (n + 1), plus
        the new bases (each a lift and lowering of the whole sub-assembly by an arm): fewer issues always win, then
        fewer new bases. Memoised."""
        key = np.concatenate([order, dirs]).astype(np.int16).tobytes()
        c = self._costs.get(key)
        if c is None:
            issues, bases = self._walk([self.ids[i] for i in order], [DIRECTIONS[d] for d in dirs])
            c = self._costs[key] = len({s.index for s in issues}) * (len(self.ids) + 1) + len(bases)
        return c

    def costs(self, orders: np.ndarray, dirs: np.ndarray, feasible: np.ndarray) -> np.ndarray:
        """(P,) int: ``cost`` of each interference-free chromosome of a population (P, n); for the others more than
        any cost (every step with an issue and a new base)."""
        n = len(self.ids)
        out = np.full(len(orders), n * (n + 2) + 1, dtype=np.int64)  # worse than any sequence without interference
        for k in np.flatnonzero(feasible):
            out[k] = self.cost(orders[k], dirs[k])
        return out


@contextlib.contextmanager
def _quiet(name: str):
    logger = logging.getLogger(name)
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


__all__ = ["BELOW_TOL", "CellModel", "StepIssue"]
