"""A reduced sim validation of the fixing (§4.6.3, §4.6.4): few trials, the qualitative Fig 4.9 finding."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def rig():
    from arcell.fixing import validation as v
    from arcell.products import load_product
    from sim.cell import Cell
    from sim.params import CellParams

    vp = v.ValidationParams(placement_trials=1, holding_trials=1)
    cell = Cell(CellParams(renderer="tiny", real_time=False, gripper_force=vp.gripper_force))
    return cell, load_product("motor_plate_bolts"), vp


def test_placement_keeps_the_postures(rig):
    from arcell.fixing import validation as v

    cell, product, vp = rig
    pz = v.default_postures(product)
    # the tallest, narrowest ones: the motor on its pins, the plate on its edge
    res = v.run_placement(cell, product, [pz["motor"][1], pz["plate"][1]], vp)
    for name, r in res.items():
        assert r["kept"] == r["trials"], (name, r["records"])


def test_holding_low_hold_tall_pushed_high_fail(rig):
    from arcell.fixing import validation as v

    cell, product, vp = rig
    res = v.run_holding(cell, product, v.holding_postures(product), vp, directions=("a",))
    ok, why = v.qualitative_finding(res)
    assert ok, why
    assert res[("motor P2", "a")]["carried_mm"] < vp.carried_min * 1e3


def test_planned_postures_hold(rig):
    from arcell.fixing import validation as v
    from arcell.fixing.service import JigPlanner

    cell, product, vp = rig
    plan = JigPlanner().plan("motor_plate_bolts", ["plate", "bolts", "motor"])  # Table 4.2 Case 2
    for r in v.check_plan(cell, product, plan, vp, trials=1):
        assert r["kept"] == r["trials"] and r["held"] == r["trials"], r


def test_jig_pose_puts_the_lowest_point_on_the_bed():
    from arcell.fixing import validation as v
    from arcell.products import load_product

    product = load_product("motor_plate_bolts")
    mesh, mass = v.merged_mesh(product, ["motor", "plate"])
    T_top = np.eye(4)
    T_top[:3, 3] = [0.5, 0.0, 0.06]
    T = v.jig_pose(mesh, "+x", T_top, height=0.01)
    pts = mesh.vertices @ T[:3, :3].T + T[:3, 3]
    assert pts[:, 2].min() == pytest.approx(0.07)
    assert (pts[:, :2].min(0) + pts[:, :2].max(0)) / 2 == pytest.approx([0.5, 0.0])
    assert mass == pytest.approx(product.part("motor").resolved_mass + product.part("plate").resolved_mass)
