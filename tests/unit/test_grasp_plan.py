"""The physics path's grasp plan (Executor._grasp_depth): where the pads close on a part, without a cell."""

from __future__ import annotations

import numpy as np
import pytest

from arcell.cell import assembly as asm
from arcell.cell.executor import FINGERTIP_BELOW, PAD_ABOVE, ExecParams, Executor
from arcell.products.registry import builtin_product


@pytest.fixture(scope="module")
def ex():
    product = builtin_product("motor_plate_bolts")
    return Executor(None, product, {}, ExecParams(insertion="skill"))  # nothing on the jig: no port call


def _frame_z(ex, part_id, depth):
    """The grasp frame's height in the product frame (part at its assembled pose, product frame = world)."""
    T = ex.product.part(part_id).pose
    v = ex._vertices(part_id, T)
    return float(v[:, 2].max()) - depth, v


def test_the_motor_is_grasped_by_its_body_not_its_shaft(ex):
    """The motor's top 20 mm are a 6 mm shaft and a boss over its 36 mm body (top face at z = 0): 12 mm down
    from the top (the default grasp depth) the pads closed on the shaft and the 0.25 kg motor hung from it. The
    18 mm pads now lie wholly on the body (their top PAD_ABOVE over the frame at most at z = 0), 36 mm apart."""
    depth, why = ex._grasp_depth("motor", ex.product.part("motor").pose)
    assert depth is not None, why
    z, v = _frame_z(ex, "motor", depth)
    assert z + PAD_ABOVE <= 1e-9 and z - FINGERTIP_BELOW >= float(v[:, 2].min())
    g = ex._top_grasp(v, depth, ex._grasp_axis)
    assert g.width == pytest.approx(0.036, abs=5e-4)


@pytest.mark.parametrize("part_id, frame_z", [("plate", 0.0), ("bolts", 0.005)])
def test_a_part_whose_widest_section_is_its_top_keeps_its_grasp(ex, part_id, frame_z):
    """The plate (5 mm thick, on the motor's face at z 0..5) and the bolts' heads (z 5..8) are widest at their top:
    the frame stays at the section's bottom, as before (the pads from 7.4 mm below it up over the whole section)."""
    depth, why = ex._grasp_depth(part_id, ex.product.part(part_id).pose)
    assert depth is not None, why
    z, _ = _frame_z(ex, part_id, depth)
    assert z == pytest.approx(frame_z, abs=1e-6)


def test_no_grasp_deeper_than_the_palm_allows(ex):
    """A tall part widest at its bottom (a 36 mm cylinder under a 60 mm thin post): the frame at most 40 mm down
    (the palm, about 46 mm above the frame, stays off the part's top)."""
    import trimesh

    from arcell.cell.executor import MAX_GRASP_DEPTH

    post = trimesh.creation.cylinder(radius=0.003, height=0.06)
    post.apply_translation([0, 0, 0.03])
    body = trimesh.creation.cylinder(radius=0.018, height=0.05)
    body.apply_translation([0, 0, -0.025])
    v = np.vstack([post.vertices, body.vertices])
    g = asm.top_grasp(v)
    assert g.feasible
    top = float(v[:, 2].max())
    ex2 = Executor(None, ex.product, {}, ExecParams(insertion="skill"))
    ex2._vertices = lambda part_id, T: v  # the tall part in place of a product part
    depth, why = ex2._grasp_depth("motor", np.eye(4))
    assert depth == pytest.approx(MAX_GRASP_DEPTH) and top - depth > 0.0, why
