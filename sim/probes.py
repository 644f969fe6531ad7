"""Clearance probes: a pin and a plate with a through bore, the shapes that show whether a part's collision
geometry keeps its holes open (tests/unit/test_sim_collision.py, `arcell bench collision`)."""

from __future__ import annotations

import manifold3d as mf
import numpy as np
import trimesh

PIN_D, PIN_L, PLATE_T = 0.010, 0.030, 0.010  # m


def bored_plate(bore_d: float, size: float = 0.040, thickness: float = PLATE_T,
                depth: float | None = None) -> trimesh.Trimesh:
    """A size x size x thickness plate (or block), frame at its bottom centre, with a bore of diameter
    ``bore_d`` (a 128-gon, as CAD tessellates) from the top: through, or blind ``depth`` deep. Metres."""
    mm = 1e3
    t, r = thickness * mm, bore_d * mm / 2
    box = mf.Manifold.cube([size * mm, size * mm, t], center=True).translate([0, 0, t / 2])
    z0 = -1.0 if depth is None else t - depth * mm  # a through bore starts 1 mm below the bottom
    hole = mf.Manifold.cylinder(t + 1.0 - z0, r, r, 128).translate([0, 0, z0])
    m = (box - hole).to_mesh()
    return trimesh.Trimesh(np.asarray(m.vert_properties)[:, :3] / mm, np.asarray(m.tri_verts))


def pin(d: float = PIN_D, length: float = PIN_L) -> trimesh.Trimesh:
    """A cylinder of diameter ``d``, frame at its bottom face. Metres."""
    m = trimesh.creation.cylinder(radius=d / 2, height=length, sections=64)
    m.apply_translation([0, 0, length / 2])
    return m
