"""Algorithm 1 on the hand-entered matrices of Fig 4.3 (b), (c): Table 4.2 and the Eq 4.1-4.3 kernels."""

from __future__ import annotations

import numpy as np
import pytest

from arcell.fixing import planner as fx

IDS = ["motor", "plate", "bolts"]
# Fig 4.3 (b): contact matrix
C_FIG = np.array([[0, 1, 0], [0, 0, 0], [1, 1, 0]])
# Fig 4.3 (c): interference-free matrices (all others zero)
M_FIG = {d: np.zeros((3, 3), dtype=int) for d in fx.DIRECTIONS}
M_FIG["+z"] = np.array([[0, 1, 1], [0, 0, 1], [0, 0, 0]])
M_FIG["-z"] = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]])


def _box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def _props():
    """A motor below (shaft up through the plate), a 3 mm plate, bolts whose shanks reach into the motor."""
    motor = fx.MassProps.from_points(0.30, [0, 0, -0.020], np.vstack([_box([-0.021] * 2 + [-0.040], [0.021, 0.021, 0.0]),
                                                                      _box([-0.003, -0.003, 0], [0.003, 0.003, 0.020])]))
    plate = fx.MassProps.from_points(0.06, [0, 0, 0.0015], _box([-0.03, -0.03, 0.0], [0.03, 0.03, 0.003]))
    bolts = fx.MassProps.from_points(0.008, [0, 0, 0.002], _box([-0.016, -0.016, -0.007], [0.016, 0.016, 0.006]))
    return dict(zip(IDS, (motor, plate, bolts)))


def test_eq_4_1_reachable_direction_matrices():
    W = fx.reachable_matrices(C_FIG, M_FIG)
    sym = np.ones((3, 3)) - np.eye(3)
    assert np.array_equal(W["+z"], M_FIG["+z"] * sym)
    assert np.array_equal(W["-z"], M_FIG["-z"])
    for d in ("+x", "-x", "+y", "-y"):
        assert not W[d].any()


def test_eq_4_2_lists_of_table_4_2():
    # Case 1, iteration 1 and 2; Case 2, iteration 1 and 2
    assert fx.reachable_list(C_FIG, M_FIG, [0], 1).tolist() == [0, 0, 0, 0, 1, 0]
    assert fx.reachable_list(C_FIG, M_FIG, [0, 1], 2).tolist() == [0, 0, 0, 0, 1, 0]
    assert fx.reachable_list(C_FIG, M_FIG, [1], 2).tolist() == [0, 0, 0, 0, 1, 0]
    assert fx.reachable_list(C_FIG, M_FIG, [1, 2], 0).tolist() == [0, 0, 0, 0, 0, 1]


def test_eq_4_3_cog_is_mass_weighted():
    p = _props()
    g = fx.combined_cog([p["motor"], p["plate"]])
    assert g == pytest.approx((0.3 * np.array([0, 0, -0.02]) + 0.06 * np.array([0, 0, 0.0015])) / 0.36)


def test_table_4_2_case_1():
    plan = fx.plan_fixing(["motor", "plate", "bolts"], IDS, C_FIG, M_FIG, _props())
    assert plan.complete
    assert [(s.direction, s.bottom_part) for s in plan.steps] == [("+z", "motor"), ("+z", "motor")]
    assert plan.steps[1].fixed_parts == ("motor", "plate")
    assert plan.steps[1].moving_parts == ("bolts",)
    assert all(s.up == "+z" for s in plan.steps)


def test_table_4_2_case_2():
    plan = fx.plan_fixing(["plate", "bolts", "motor"], IDS, C_FIG, M_FIG, _props())
    assert [(s.direction, s.bottom_part) for s in plan.steps] == [("+z", "plate"), ("-z", "motor")]
    # the plate with the bolts is lowered onto the fixed motor (§4.6.2), shaft up
    assert plan.steps[1].moving_parts == ("plate", "bolts")
    assert plan.steps[1].up == "+z"


def test_lowest_cog_picks_among_several_directions():
    # a block k that can leave a wide, flat base b sideways (+x) or upwards (+z)
    ids = ["b", "k"]
    C = np.array([[0, 1], [0, 0]])
    M = {d: np.zeros((2, 2), int) for d in fx.DIRECTIONS}
    M["+z"][0, 1] = M["+x"][0, 1] = 1
    M["-z"][1, 0] = M["-x"][1, 0] = 1
    props = {
        "b": fx.MassProps.from_points(1.0, [0, 0, 0.005], _box([-0.1, -0.1, 0], [0.1, 0.1, 0.01])),
        "k": fx.MassProps.from_points(0.1, [0, 0, 0.02], _box([-0.01, -0.01, 0.01], [0.01, 0.01, 0.03])),
    }
    plan = fx.plan_fixing(["b", "k"], ids, C, M, props)
    s = plan.steps[0]
    assert s.reachable == (1, 0, 0, 0, 1, 0)
    assert (s.direction, s.bottom_part, s.up) == ("+z", "b", "+z")
    # +z keeps the product upright (one candidate); +x may stand on either end (two)
    assert [(c.direction, c.up) for c in s.candidates] == [("+x", "+x"), ("+x", "-x"), ("+z", "+z")]
    assert s.cog_height == min(c.cog_height for c in s.candidates)
    # the planned direction restricts the choice: +x served by standing the base on its edge or on k
    plan = fx.plan_fixing(["b", "k"], ids, C, M, props, removal_directions=[None, "+x"])
    assert plan.steps[0].direction == "+x"


def test_horizontal_direction_stands_on_the_lower_cog_end():
    # a heavy bar k leaves a light stub b along +x: k standing on its far end (-x up) has the lower CoG
    ids = ["b", "k"]
    C = np.array([[0, 1], [0, 0]])
    M = {d: np.zeros((2, 2), int) for d in fx.DIRECTIONS}
    M["+x"][0, 1] = 1
    M["-x"][1, 0] = 1
    props = {
        "b": fx.MassProps.from_points(0.01, [0.0, 0, 0], _box([-0.01, -0.01, -0.01], [0.01, 0.01, 0.01])),
        "k": fx.MassProps.from_points(1.0, [0.105, 0, 0], _box([0.01, -0.01, -0.01], [0.2, 0.01, 0.01])),
    }
    s = fx.plan_fixing(["b", "k"], ids, C, M, props).steps[0]
    assert (s.direction, s.up, s.bottom_part, s.moving_parts) == ("+x", "-x", "k", ("b",))
    # without the upright rule a z step would also compete by CoG
    s = fx.plan_fixing(["motor", "plate"], IDS, C_FIG, M_FIG, _props(), natural_up=None).steps[0]
    assert {c.up for c in s.candidates} == {"+z", "-z"}


def test_part_touching_nothing_before_it():
    C = np.zeros((3, 3), int)
    C[0, 1] = 1  # only motor-plate touch: the bolts float
    plan = fx.plan_fixing(["motor", "plate", "bolts"], IDS, C, M_FIG, _props(), disconnected="stop")
    assert not plan.complete and len(plan.steps) == 1 and "touches no part" in plan.stop_reason
    # two feet a, c side by side, a bridge b on both: in the order a, c, b the foot c touches nothing
    # before it and starts a subassembly of its own; the bridge then joins both (P_t = a + c)
    ids = ["a", "b", "c"]
    C = np.array([[0, 1, 0], [0, 0, 1], [0, 0, 0]])
    M = {d: np.zeros((3, 3), int) for d in fx.DIRECTIONS}
    M["+z"][0, 1] = M["+z"][2, 1] = M["-z"][1, 0] = M["-z"][1, 2] = 1
    M["+x"][0, 2] = M["-x"][2, 0] = 1
    props = {
        "a": fx.MassProps.from_points(0.1, [-0.03, 0, 0.01], _box([-0.04, -0.01, 0], [-0.02, 0.01, 0.02])),
        "c": fx.MassProps.from_points(0.1, [0.03, 0, 0.01], _box([0.02, -0.01, 0], [0.04, 0.01, 0.02])),
        "b": fx.MassProps.from_points(0.1, [0, 0, 0.025], _box([-0.04, -0.01, 0.02], [0.04, 0.01, 0.03])),
    }
    plan = fx.plan_fixing(["a", "c", "b"], ids, C, M, props)
    assert plan.complete
    new, join = plan.steps
    assert (new.kind, new.fixed_parts, new.moving_parts) == ("new", ("c",), ())
    assert new.cog_height == pytest.approx(0.01)  # a 20 mm cube on any face
    assert (join.kind, join.fixed_parts, join.moving_parts, join.up) == ("assemble", ("a", "c"), ("b",), "+z")


def test_blocked_step_ends_the_loop():
    M = {d: np.zeros((3, 3), int) for d in fx.DIRECTIONS}  # touching, but nothing can move
    plan = fx.plan_fixing(["motor", "plate", "bolts"], IDS, C_FIG, M, _props())
    assert not plan.complete and not plan.steps and "no direction is free" in plan.stop_reason


@pytest.mark.parametrize("seq,msg", [([], "empty"), (["motor", "gear"], "unknown"), (["motor", "motor"], "repeats")])
def test_bad_sequences(seq, msg):
    with pytest.raises(fx.FixingError, match=msg):
        fx.plan_fixing(seq, IDS, C_FIG, M_FIG, _props())


def test_rotation_up_is_proper_and_turns_up_to_z():
    for d in fx.DIRECTIONS:
        R = fx.rotation_up(d)
        assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(R @ fx.AXES[d], [0, 0, 1])


def test_combined_part_needs_contact_with_one_member_only():
    # a stack a < b < c: c touches only b, but must leave a and b upwards (Eq 4.2 on P_t = a+b)
    ids = ["a", "b", "c"]
    C = np.array([[0, 1, 0], [0, 0, 1], [0, 0, 0]])
    M = {d: np.zeros((3, 3), int) for d in fx.DIRECTIONS}
    for i, k in ((0, 1), (0, 2), (1, 2)):
        M["+z"][i, k] = M["-z"][k, i] = 1
    props = {p: fx.MassProps.from_points(0.1, [0, 0, 0.01 * n + 0.005], _box([-0.02, -0.02, 0.01 * n], [0.02, 0.02, 0.01 * (n + 1)]))
             for n, p in enumerate(ids)}
    plan = fx.plan_fixing(ids, ids, C, M, props)
    assert plan.complete and [s.bottom_part for s in plan.steps] == ["a", "a"]
    M["+z"][0, 2] = M["-z"][2, 0] = 0  # c cannot pass a: not reachable from the combined part
    assert fx.reachable_list(C, M, [0, 1], 2).tolist() == [0] * 6
