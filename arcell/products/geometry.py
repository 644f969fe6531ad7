"""Solid-modelling helpers for the built-in product generators (manifold3d booleans, millimetres).

Contact convention shared with relation extraction (arcell.planning):

In every built-in product, in its assembled pose,

1. parts never overlap: the pairwise intersection volume is zero up to float noise;
2. designed contacts are either coincident planar faces (gap exactly 0: seats, stacked
   plates, bolt heads on plates, flanges on panels) or round fits with a radial clearance of
   ``FIT_CLEARANCE`` = 0.1 mm (pins, shafts, screws, bearings in holes and bores; a belt or
   chain sits ``BELT_GAP`` = 0.05 mm off its groove bottoms);
3. surfaces that are not meant to touch are at least ``MIN_GAP`` = 0.5 mm apart.

So two parts are in contact iff their distance is <= ``CONTACT_TOL`` (0.2 mm); a sweep that
collides by less than ``CONTACT_TOL`` is touching, not blocked; and the "infinitesimal
displacement" of Eq 3.1 should move the contact surface by more than ``FIT_CLEARANCE`` and
less than ``MIN_GAP`` (e.g. 0.3 mm) so that a pin in its hole is constrained laterally.

All round features use ``SEGMENTS`` facets with the same angular phase, so a pin and its hole
are concentric polygons (the polygon error at r = 20 mm is 0.04 mm, below the clearance).
Helpers here take and return millimetres; ``to_trimesh`` converts to metres.
"""

from __future__ import annotations

import math

import manifold3d as mf
import numpy as np
import trimesh

FIT_CLEARANCE = 0.1  # mm, radial clearance of round fits
BELT_GAP = 0.05  # mm, belt/chain inner surface off the groove bottom
MIN_GAP = 0.5  # mm, least gap between surfaces not meant to touch
CONTACT_TOL = 0.2  # mm, distance at or below which two parts are in contact
SEGMENTS = 48

# metre versions for consumers working in product units (metres)
FIT_CLEARANCE_M = FIT_CLEARANCE * 1e-3
BELT_GAP_M = BELT_GAP * 1e-3
MIN_GAP_M = MIN_GAP * 1e-3
CONTACT_TOL_M = CONTACT_TOL * 1e-3

_AXES = {"x": 0, "y": 1, "z": 2}


def box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> mf.Manifold:
    """Axis-aligned box spanning [x0, x1] x [y0, y1] x [z0, z1]."""
    return mf.Manifold.cube([x1 - x0, y1 - y0, z1 - z0]).translate([x0, y0, z0])


def _along(m: mf.Manifold, axis: str) -> mf.Manifold:
    # m is built along +z; turn it so that +z maps to +axis
    if axis == "z":
        return m
    if axis == "y":
        return m.rotate([-90.0, 0.0, 0.0])
    if axis == "x":
        return m.rotate([0.0, 90.0, 0.0])
    raise ValueError(f"axis must be x, y or z, got {axis!r}")


def cyl(r: float, a0: float, a1: float, axis: str = "z", at: tuple[float, float] = (0.0, 0.0),
        segments: int = SEGMENTS) -> mf.Manifold:
    """Cylinder of radius r along ``axis`` from coordinate a0 to a1, its axis through ``at``.

    at : the two other coordinates in (x, y, z) order without the axis one
         (axis z: (x, y); axis y: (x, z); axis x: (y, z)).
    """
    if a1 <= a0:
        raise ValueError(f"cylinder needs a1 > a0, got {a0}..{a1}")
    m = mf.Manifold.cylinder(a1 - a0, r, r, segments).translate([0.0, 0.0, a0])
    m = _along(m, axis)
    off = [0.0, 0.0, 0.0]
    others = [i for i in range(3) if i != _AXES[axis]]
    off[others[0]], off[others[1]] = at
    return m.translate(off)


def tube(r_in: float, r_out: float, a0: float, a1: float, axis: str = "z",
         at: tuple[float, float] = (0.0, 0.0)) -> mf.Manifold:
    """Hollow cylinder (spacer, washer, bearing ring)."""
    return cyl(r_out, a0, a1, axis, at) - cyl(r_in, a0 - 1.0, a1 + 1.0, axis, at)


def hex_prism(across_flats: float, a0: float, a1: float, axis: str = "z",
              at: tuple[float, float] = (0.0, 0.0)) -> mf.Manifold:
    """Hexagonal prism (nut, bolt head) with the given width across flats."""
    r = across_flats / (2.0 * math.cos(math.pi / 6.0))
    return cyl(r, a0, a1, axis, at, segments=6)


def union(*parts: mf.Manifold) -> mf.Manifold:
    return mf.Manifold.batch_boolean(list(parts), mf.OpType.Add)


def to_trimesh(m: mf.Manifold, scale: float = 1e-3) -> trimesh.Trimesh:
    """Convert a manifold (mm) to a watertight trimesh (metres by default)."""
    mesh = m.to_mesh()
    verts = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3] * scale
    faces = np.asarray(mesh.tri_verts, dtype=np.int64)
    tm = trimesh.Trimesh(vertices=verts, faces=faces, process=True)
    if len(tm.faces) == 0:
        raise ValueError("empty solid")
    return tm


def frame(origin: tuple[float, float, float], z_axis: str = "+z", x_axis: str | None = None) -> np.ndarray:
    """(4, 4) pose whose local +z points along a signed world axis ('+x', '-y', ...), origin in mm.

    Rotations are exact permutation matrices so assembled poses carry no float noise.
    """
    def unit(s: str) -> np.ndarray:
        v = np.zeros(3)
        v[_AXES[s[1]]] = 1.0 if s[0] == "+" else -1.0
        return v

    z = unit(z_axis)
    if x_axis is None:
        x = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.5 else np.array([0.0, 0.0, 1.0])
    else:
        x = unit(x_axis)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, y, z
    T[:3, 3] = origin
    return T


def place(m: mf.Manifold, T: np.ndarray) -> mf.Manifold:
    """Move a local-frame solid by the (4, 4) pose T (mm)."""
    return m.transform(np.asarray(T, dtype=np.float64)[:3, :4])


def localize(m: mf.Manifold, T: np.ndarray) -> mf.Manifold:
    """Express a product-frame solid in the local frame of pose T (mm)."""
    return place(m, np.linalg.inv(np.asarray(T, dtype=np.float64)))
