"""The compliant insertion skill (arcell/cell/skills.py): its kernels, its reading of the force, and
peg-in-hole by physics in the simulated cell (bench/insert.py's trial: friction grasp, pieces collision)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arcell.cell.skills import InsertParams, insert, spiral_offset


def test_the_spiral_grows_by_one_pitch_per_turn_and_covers_its_disc():
    pitch = 0.0006
    s = np.linspace(0, 0.06, 20001)
    pts = np.array([spiral_offset(x, pitch) for x in s])
    r = np.linalg.norm(pts, axis=1)
    assert np.all(np.diff(r) >= 0) and r[0] == 0
    theta = np.unwrap(np.arctan2(pts[:, 1], pts[:, 0]))
    turn = np.searchsorted(theta, theta[5000] + 2 * math.pi)
    assert r[turn] - r[5000] == pytest.approx(pitch, rel=1e-3)
    # every point of the disc it has swept lies within half a pitch (plus the sampling step) of the path
    rng = np.random.default_rng(0)
    probe = rng.uniform(-1, 1, (300, 2)) * r[-1] * 0.7
    probe = probe[np.linalg.norm(probe, axis=1) < r[-1] - pitch]
    d = np.min(np.linalg.norm(probe[:, None, :] - pts[None, ::4], axis=2), axis=1)
    assert d.max() <= pitch / 2 + 1e-5


class _FreeSpace:
    """A ForceArm in empty space: it moves where it is told and never feels anything."""

    def __init__(self):
        self.T, self.t = np.eye(4), 0.0

    def ee_pose(self):
        return self.T.copy()

    def wrench_world(self):
        return np.zeros(6)

    def gripper_width(self):
        return 0.01

    def servo(self, T):
        self.T = np.array(T)

    def wait(self, s):
        self.t += s

    def now(self):
        return self.t


def test_nothing_met_along_the_axis_is_reported_not_pushed_through():
    arm = _FreeSpace()
    p = InsertParams()
    r = insert(arm, np.array([0.0, 0.0, -0.02]), np.array([0.0, 0.0, -1.0]), 0.0, p)
    assert r.outcome == "no_contact" and not r.success
    # it went the planned distance, the seat depth and the overrun, and no further
    assert -arm.T[2, 3] == pytest.approx(0.02 + p.depth + p.approach_overrun, abs=2 * p.approach_speed * p.dt)
    arm.gripper_width = lambda: 0.0  # closed on nothing
    assert insert(arm, np.zeros(3), np.array([0.0, 0.0, -1.0]), 0.0).outcome == "not_held"
    with pytest.raises(ValueError):
        insert(arm, np.zeros(3), np.zeros(3), 0.0)
    with pytest.raises(ValueError):
        InsertParams(seat_force=50.0, max_force=30.0)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("collision"))


@pytest.mark.slow  # minutes: cutting the block into collision pieces, then 2.5 s of 500 Hz physics a trial
@pytest.mark.parametrize("seed", [0, 1])
def test_a_peg_held_by_friction_is_inserted_with_1_mm_clearance(cache, seed):
    from bench.insert import trial

    r = trial(1.0, np.random.default_rng([seed, 1000]), cache)
    assert r["outcome"] == "seated", r
    # judged by the simulator's truth: tip on the bore bottom, upright within the bore's play, in contact,
    # no interpenetration beyond the slop, and the peg still in the hand (friction only)
    assert r["success"] and r["truth"]["ok"] and r["still_held"], r


@pytest.mark.slow
def test_an_interference_fit_fails_on_force_not_by_timeout(cache):
    from bench.insert import trial

    # a 9.8 mm bore for the 10 mm peg, the peg held true over it (the search is not under test here:
    # off-centre, the lead-in dips less than drop_detect and the search ends 'not_found'): the 9 mm tip
    # enters 0.4 mm, then the push stalls at the seat force
    r = trial(-0.2, np.random.default_rng(0), cache, pos_err=0.0, tilt_err_deg=0.0)
    assert r["outcome"] == "jammed" and not r["success"], r
    assert r["depth_mm"] < 2.0 and r["truth"]["tip_above_bottom_mm"] > 10.0, r
    assert r["time_s"] < InsertParams().timeout
