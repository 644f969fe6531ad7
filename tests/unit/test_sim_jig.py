"""The soft jig's holding model (sim/jig.py) on hand-worked postures, without PyBullet."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sim import jig
from sim.params import CellParams

LIMITS = jig.HoldLimits.from_params(CellParams())  # 18 kPa holding stress, mu = 1.0
MASS = 0.2


def _bar(extents) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents)
    m.apply_translation([0, 0, extents[2] / 2])  # standing on z = 0
    return m


TALL = jig.footprint(_bar([0.03, 0.03, 0.12]), 0.006)
LOW = jig.footprint(_bar([0.03, 0.12, 0.03]), 0.006)


def test_footprint_of_a_standing_and_a_lying_bar():
    assert TALL.area == pytest.approx(0.03 * 0.03, rel=1e-6)
    assert LOW.area == pytest.approx(0.03 * 0.12, rel=1e-6)
    assert TALL.depth == pytest.approx(0.006) and TALL.z_bottom == pytest.approx(0.0)
    np.testing.assert_allclose(TALL.centroid, [0, 0], atol=1e-9)
    assert TALL.support(np.array([1.0, 0.0])) == pytest.approx(0.015)
    assert LOW.width(np.array([1.0, 0.0])) == pytest.approx(0.12)


def test_footprint_of_a_cylinder_on_its_side_is_the_conformed_chord():
    r, depth = 0.02, 0.006
    cyl = trimesh.creation.cylinder(radius=r, height=0.08, sections=64)
    cyl.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    cyl.apply_translation([0, 0, r])
    fp = jig.footprint(cyl, depth)
    chord = 2 * np.sqrt(r**2 - (r - depth) ** 2)
    assert fp.area == pytest.approx(chord * 0.08, rel=0.05)


def _judge(fp, force, point):
    return jig.judge(fp, MASS, np.array([force]), np.array([point]), LIMITS)


def test_no_load_holds():
    v = jig.judge(TALL, MASS, np.zeros((0, 3)), np.zeros((0, 3)), LIMITS)
    assert v.held and v.ratio == 0.0


def test_tall_narrow_posture_tips_where_the_low_wide_one_holds():
    # tipping limit of the standing bar pushed 100 mm up, by hand:
    # (m g + p_h A) * 0.015 + p_h d w d / 2 over the lever 0.100 - 0.006
    resist = (MASS * 9.81 + 18000 * 9e-4) * 0.015 + 18000 * 0.006 * 0.03 * 0.003
    f_tip = resist / (0.1 - 0.006)
    assert _judge(TALL, [0.8 * f_tip, 0, 0], [-0.015, 0, 0.1]).held
    v = _judge(TALL, [1.2 * f_tip, 0, 0], [-0.015, 0, 0.1])
    assert not v.held and v.mode == "tip"
    # the same 1.2 f_tip (and far more) on the lying bar, 20 mm up: held
    assert _judge(LOW, [1.2 * f_tip, 0, 0], [-0.015, 0, 0.02]).held
    assert _judge(LOW, [10 * f_tip, 0, 0], [-0.015, 0, 0.02]).held


def test_a_large_low_push_slides_the_part_out():
    v = _judge(LOW, [200.0, 0, 0], [-0.015, 0, 0.007])
    assert not v.held and v.mode == "slide"


def test_pushing_down_into_the_jig_helps_it_hold():
    # dissertation P2-c: the push presses the part into the jig
    side = [4.0, 0, 0]
    assert not _judge(TALL, side, [-0.015, 0, 0.1]).held
    forces = np.array([side, [0, 0, -20.0]])
    points = np.array([[-0.015, 0, 0.1], [-0.012, 0, 0.12]])
    assert jig.judge(TALL, MASS, forces, points, LIMITS).held
