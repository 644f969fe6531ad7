"""Why a product has no feasible assembly sequence: the parts that cannot leave, what blocks them, and why.

Disassembly is monotone (taking a part away never blocks another), so removing every part that
can leave the rest along one of the six directions, until none can, ends in one set: the
stuck parts. It is empty iff a feasible sequence exists. For each stuck part the smallest set
of other stuck parts whose removal frees it along some direction is a minimal blocking set.
"""

from __future__ import annotations

import numpy as np

from arcell.frames import DIRECTIONS
from arcell.planning.relations import Relations


def stuck_parts(R: Relations) -> list[int]:
    """Indices of the parts left when every part that can leave the others has been removed."""
    n = len(R.ids)
    blocked = ~R.stacked()  # (6, n, n): [d, i, j] part i moving along d collides with j
    blocked[:, np.arange(n), np.arange(n)] = False
    left = np.ones(n, bool)
    changed = True
    while changed and left.any():
        changed = False
        for i in np.flatnonzero(left):
            if any(not np.any(blocked[d, i] & left) for d in range(len(DIRECTIONS))):
                left[i] = False
                changed = True
    return [int(i) for i in np.flatnonzero(left)]


def _cause(R: Relations, a: str, b: str, both_ways: bool) -> str:
    for o in R.overlaps:
        if set(o["parts"]) == {a, b}:
            return (f"they overlap in the assembled pose ({o['volume_mm3']:.3g} mm^3, {o['treatment']}: "
                    f"{o['reason']})")
    i, j = R.index(a), R.index(b)
    if both_ways:
        return ("it is enclosed by it: it blocks all 6 directions on its own (a closed cavity with no opening, a "
                "part modelled inside another, or a ring / snap part not marked deformable)")
    if R.contact[i, j]:
        return "no clearance: they touch and it blocks the directions the others leave free"
    return "it lies in the way of the directions the others leave free (a missing clearance or opening)"


def explain_infeasible(R: Relations) -> dict | None:
    """None when a feasible sequence exists, else {"stuck": [{part, blockers: [...], direction, cause}], "text"}."""
    stuck = stuck_parts(R)
    if not stuck:
        return None
    n = len(R.ids)
    blocked = ~R.stacked()
    blocked[:, np.arange(n), np.arange(n)] = False
    inset = np.zeros(n, bool)
    inset[stuck] = True
    rows = []
    for i in stuck:
        best = None
        for d in range(len(DIRECTIONS)):
            bl = np.flatnonzero(blocked[d, i] & inset)
            if best is None or len(bl) < len(best[1]):
                best = (d, bl)
        d, bl = best
        names = [R.ids[j] for j in bl]
        causes = {}
        for j in bl:
            both = all(blocked[k, i, j] for k in range(len(DIRECTIONS)))
            causes[R.ids[j]] = _cause(R, R.ids[i], R.ids[j], both)
        rows.append({"part": R.ids[i], "direction": DIRECTIONS[d], "blockers": names, "causes": causes})
    lines = [f"no feasible sequence: {len(stuck)} parts cannot leave in any of the 6 directions"]
    for r in rows:
        cause = "; ".join(f"{b}: {c}" for b, c in r["causes"].items())
        lines.append(f"{r['part']!r} is held by {', '.join(repr(b) for b in r['blockers'])} (removing them frees "
                     f"it along {r['direction']}): {cause}")
    return {"stuck": rows, "text": "; ".join(lines)}
