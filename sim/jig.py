"""Holding model of the vacuum (jamming) soft jig, after dissertation section 4.6.3-4.6.4 and Fig 4.9.

Vented, the glass-bead bed under the silicone membrane is compliant: the simulator gives the bed a low
contact stiffness (``jig_bed_stiffness`` N/m per contact point, ``jig_bed_damping``), so a placed part
sinks a few millimetres and settles. Evacuating it (``set_vacuum(True)``, ~90 kPa confining pressure)
jams the beads: every part then touching the bed is frozen to it by a rigid constraint, and the bed is
made stiff. The constraint holds only while the external load on the part stays inside the limits below;
past them the grip breaks (the constraint is removed) and the part is free to slide or tip over.

Footprint. The membrane wraps the part up to a depth ``d = min(jig_conform_depth, part height)``
(default 6 mm) above its lowest point. The part's mesh below that plane, projected on the bed, gives the
convex footprint F: area ``A``, centroid ``c_A``; ``s(u) = max_{x in F} x.u`` is its support function
in a horizontal direction u, and ``w(u) = s(v) + s(-v)`` (v = z x u) its width across u. ``g`` is the
centre of gravity, ``h_g`` its height above the footprint.

Holding stress. ``p_h = eta * p_vac`` (defaults eta = 0.2, p_vac = 90 kPa -> 18 kPa): the part of the
confining pressure that presses the jammed membrane onto the footprint and against the embedded side
walls (the "datum planes" of Fig 4.1(d)).

External load. Every contact force on the part from bodies other than the jig (gripper fingers, other
parts) and every probe force of ``Cell.push``, averaged over ``jig_filter_steps`` physics steps:
net force ``F`` and, for each of 16 horizontal directions u, the overturning moment about the
footprint's edge line in direction u (pivot q_u = c_A + (s(u) - c_A.u) u at the bed surface, tipping
axis a_u = z x u): ``M_u = sum_i ((p_i - q_u) x F_i) . a_u``.

Limits (m = part mass, g0 = 9.81 m/s^2, mu = ``jig_friction``):

    normal load     N   = m g0 + p_h A + max(0, -F_z)
    sliding         |F_xy| <= mu N + p_h d w(u_F)                           (u_F = F_xy / |F_xy|)
    tipping         M_u   <= m g0 (s(u) - g.u) + p_h A (s(u) - c_A.u) + p_h d w(u) d / 2   for all u

The first term of the tipping limit is the part's own weight about the edge, the second the holding
stress on the footprint, the third the embedded wall on the trailing side. A low, wide posture (large A,
large lever s(u) - c_A.u, contact low on the part) holds; a tall, narrow one pushed high (small A, short
lever, long moment arm) tips out - the qualitative finding of Fig 4.9 (P2-a fails, P1-a/b hold). A push
with a downward component adds to N and to the resisting side, as for plate P2-c.

Defaults give, for a 0.2 kg 30x30x120 mm bar: standing (A = 9 cm^2) and pushed sideways 100 mm above
its base it tips at ~3.0 N; lying (A = 36 cm^2) and pushed 20 mm above its base it holds up to ~74 N
(tipping) / ~80 N (sliding) - see tests/unit/test_sim_jig.py.

Fig 4.9 in the simulator (tests/unit/test_sim_cell.py): with ``jig_fixed: false`` the jig (1.2 kg,
base friction 0.5) slides on the table like the unfixed jig on the force plate, needing ~7 N to move.
``Cell.gripper_push`` drives the closed fingertips 70 mm through the part: the standing bar pushed
100 mm up tips out and the jig stays (0 mm, a failure by the dissertation's >= 63 mm criterion); the
lying bar pushed 20 mm up holds and the jig travels with it (~80 mm, a success).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

G0 = 9.81
N_DIRECTIONS = 16


@dataclass(frozen=True)
class Footprint:
    """Where and how a part sits in the jig, in the jig frame (z up, bed surface at z = 0 nominally).

    hull : (k, 2) footprint polygon; area m^2; centroid (2,); cog (3,); z_bottom: lowest point of the part;
    depth: conformed depth d in metres.
    """

    hull: np.ndarray
    area: float
    centroid: np.ndarray
    cog: np.ndarray
    z_bottom: float
    depth: float

    def support(self, u: np.ndarray) -> float:
        return float(np.max(self.hull @ u))

    def width(self, u: np.ndarray) -> float:
        v = np.array([-u[1], u[0]])
        return self.support(v) + self.support(-v)


@dataclass(frozen=True)
class HoldLimits:
    """Holding stress p_h (Pa) and membrane friction mu."""

    hold_pressure: float
    friction: float

    @classmethod
    def from_params(cls, params) -> HoldLimits:
        return cls(params.jig_vacuum_pressure * params.jig_hold_efficiency, params.jig_friction)


@dataclass(frozen=True)
class Verdict:
    """held: True while inside the limits; mode 'slide' / 'tip' when not; ratio = max load / limit."""

    held: bool
    mode: str | None
    ratio: float
    slide_limit: float
    tip_margin: float


def footprint(mesh_in_jig: trimesh.Trimesh, conform_depth: float, cog: np.ndarray | None = None) -> Footprint:
    """Footprint of a part whose mesh is given in the jig frame (z up)."""
    verts = np.asarray(mesh_in_jig.vertices, dtype=np.float64)
    if len(verts) == 0:
        raise ValueError("empty mesh")
    z0 = float(verts[:, 2].min())
    height = float(verts[:, 2].max()) - z0
    d = float(min(conform_depth, height))
    zc = z0 + max(d, 1e-4)
    below = verts[verts[:, 2] <= zc]
    # where the edges cross the conform plane (the section of the part at depth d)
    e = np.asarray(mesh_in_jig.edges_unique)
    za, zb = verts[e[:, 0], 2], verts[e[:, 1], 2]
    cross = (za - zc) * (zb - zc) < 0
    s = ((zc - za[cross]) / (zb[cross] - za[cross]))[:, None]
    cut = verts[e[cross, 0]] + s * (verts[e[cross, 1]] - verts[e[cross, 0]])
    pts = np.vstack([below, cut])[:, :2]
    hull, area, centroid = _hull(pts)
    if cog is None:
        cog = mesh_in_jig.center_mass if mesh_in_jig.is_watertight else mesh_in_jig.centroid
    return Footprint(hull, area, centroid, np.asarray(cog, dtype=np.float64), z0, d)


def _hull(pts: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    from scipy.spatial import ConvexHull, QhullError

    pts = np.unique(np.round(pts, 9), axis=0)
    if len(pts) >= 3:
        try:
            h = ConvexHull(pts)
            poly = pts[h.vertices]
            x, y = poly[:, 0], poly[:, 1]
            xn, yn = np.roll(x, -1), np.roll(y, -1)
            cross = x * yn - xn * y
            area = 0.5 * cross.sum()
            if area > 1e-12:
                cx = ((x + xn) * cross).sum() / (6 * area)
                cy = ((y + yn) * cross).sum() / (6 * area)
                return poly, float(area), np.array([cx, cy])
        except QhullError:
            pass
    # line or point contact: no area, the extreme points still give levers
    return pts, 0.0, pts.mean(axis=0)


def directions(n: int = N_DIRECTIONS) -> np.ndarray:
    a = np.arange(n) * 2 * np.pi / n
    return np.stack([np.cos(a), np.sin(a)], axis=1)


def judge(fp: Footprint, mass: float, forces: np.ndarray, points: np.ndarray, limits: HoldLimits) -> Verdict:
    """Is a jammed part still held under external forces (n, 3) applied at points (n, 3), jig frame?"""
    F = np.asarray(forces, dtype=np.float64).reshape(-1, 3)
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ph, d = limits.hold_pressure, fp.depth
    Ftot = F.sum(axis=0) if len(F) else np.zeros(3)
    normal = mass * G0 + ph * fp.area + max(0.0, -Ftot[2])
    fh = float(np.hypot(Ftot[0], Ftot[1]))
    u_f = Ftot[:2] / fh if fh > 1e-9 else np.array([1.0, 0.0])
    slide_limit = limits.friction * normal + ph * d * fp.width(u_f)
    ratio = fh / slide_limit if slide_limit > 0 else np.inf
    mode = "slide" if fh > slide_limit else None
    tip_margin = np.inf
    for u2 in directions():
        s = fp.support(u2)
        lever_g = s - float(fp.cog[:2] @ u2)
        lever_a = s - float(fp.centroid @ u2)
        resist = mass * G0 * lever_g + ph * fp.area * lever_a + ph * d * fp.width(u2) * d / 2
        q = np.array([fp.centroid[0] + lever_a * u2[0], fp.centroid[1] + lever_a * u2[1], fp.z_bottom + d])
        axis = np.array([-u2[1], u2[0], 0.0])  # z x u
        overturn = float(np.sum(np.cross(P - q, F) @ axis)) if len(F) else 0.0
        tip_margin = min(tip_margin, resist - overturn)
        if resist > 0:
            ratio = max(ratio, overturn / resist)
        elif overturn > 0:
            ratio = np.inf
    if mode is None and tip_margin < 0:
        mode = "tip"
    return Verdict(mode is None, mode, float(ratio), float(slide_limit), float(tip_margin))
