"""From a planned sequence to one the cell can execute on a single jig (ROS-free).

A sequence of ch. 3 only has to be interference-free: it may start several subassemblies (a part
that touches nothing placed before it), which a cell with one jig and no buffer cannot build,
and it may change the assembly direction at every step (a re-fix each time). The cell therefore
executes the planner's sequence *repaired*: starting from the planned base part, it repeatedly
takes the earliest part of the planned order that

1. touches the parts already assembled (contact in the relation matrices), and
2. can be brought to its place along some direction without colliding with any of them (M),

preferring the planned direction when it is free, else the direction the previous part came
along (no re-fix needed), else any free direction. A part that no rule admits waits; when
nothing is admissible the planned order resumes unchanged (reported). The repaired sequence is
interference-free by construction (every step is checked against every placed part).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from arcell.frames import DIRECTIONS
from arcell.planning.relations import Relations


@dataclass
class Repaired:
    order: list[str]
    directions: list[str]
    moved: list[str] = field(default_factory=list)  # parts taken out of their planned place
    disconnected: list[str] = field(default_factory=list)  # parts that had to start a subassembly
    base: str = ""

    @property
    def changed(self) -> bool:
        return bool(self.moved or self.disconnected)

    def as_plan(self) -> list[dict]:
        return [{"part": p, "direction": d} for p, d in zip(self.order, self.directions)]


def _free_dirs(rel: Relations, i: int, placed: list[int]) -> list[str]:
    return [d for d in DIRECTIONS if all(rel.M[d][i, j] for j in placed)]


def executable_order(rel: Relations, order: Sequence[str], directions: Sequence[str],
                     base: str | None = None) -> Repaired:
    """Repair ``order`` (with its planned ``directions``) so that every part joins the assembly.

    base : the part to start from; None: the planned first part; 'auto': the part with most contacts.
    """
    ids = list(rel.ids)
    planned_dir = dict(zip(order, directions))
    if set(order) != set(ids):
        raise ValueError("the sequence must name every part of the relations exactly once")
    touch = np.asarray(rel.contact, dtype=bool) | (np.asarray(rel.C) > 0)
    if base == "auto":  # the part most others touch (a base plate, a housing)
        degree = touch.sum(axis=1)
        base = max(order, key=lambda p: (int(degree[ids.index(p)]), -list(order).index(p)))
    base = base or order[0]
    placed = [ids.index(base)]
    out = Repaired(order=[base], directions=[planned_dir.get(base) or "-z"], base=base)
    remaining = [p for p in order if p != base]
    last_dir = out.directions[0]
    while remaining:
        pick = None
        for p in remaining:
            i = ids.index(p)
            if not touch[i, placed].any():
                continue
            free = _free_dirs(rel, i, placed)
            if not free:
                continue
            after = placed + [i]  # look ahead: no remaining part may be locked out by this one
            if any(not _free_dirs(rel, ids.index(q), after) for q in remaining if q != p):
                continue
            d = planned_dir.get(p)
            pick = (p, d if d in free else (last_dir if last_dir in free else free[0]))
            break
        if pick is None:  # nothing touches and fits: continue with the plan as it is
            p = remaining[0]
            i = ids.index(p)
            free = _free_dirs(rel, i, placed)
            d = planned_dir.get(p)
            pick = (p, d if (d in free or not free) else free[0])
            out.disconnected.append(p)
        p, d = pick
        if p != remaining[0]:
            out.moved.append(p)
        remaining.remove(p)
        placed.append(ids.index(p))
        out.order.append(p)
        out.directions.append(d)
        last_dir = d
    return out
