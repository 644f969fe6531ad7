"""sensor_msgs/JointState and trajectory_msgs/JointTrajectory conversions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Duration
from sensor_msgs.msg import JointState
from std_msgs.msg import Header
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint


@dataclass(frozen=True)
class JointSample:
    """Joint names with positions, velocities, efforts ((n,) float each)."""

    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


def joint_state_to_msg(sample: JointSample, header: Header) -> JointState:
    return JointState(
        header=header,
        name=list(sample.names),
        position=[float(v) for v in sample.position],
        velocity=[float(v) for v in sample.velocity],
        effort=[float(v) for v in sample.effort],
    )


def joint_state_from_msg(msg: JointState) -> JointSample:
    n = len(msg.name)
    pos = np.asarray(msg.position, dtype=np.float64)
    if pos.shape != (n,):
        raise ValueError(f"JointState has {n} names but {pos.size} positions")

    def _opt(values) -> np.ndarray:
        arr = np.asarray(values, dtype=np.float64)
        return arr if arr.shape == (n,) else np.zeros(n)

    return JointSample(tuple(msg.name), pos, _opt(msg.velocity), _opt(msg.effort))


@dataclass(frozen=True)
class Trajectory:
    """Joint-space waypoints: names (n,), positions (k, n), times_from_start (k,) seconds."""

    names: tuple[str, ...]
    positions: np.ndarray
    times: np.ndarray


def _duration(t: float) -> Duration:
    sec = int(np.floor(t))
    return Duration(sec=sec, nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000)


def trajectory_to_msg(traj: Trajectory, header: Header) -> JointTrajectory:
    msg = JointTrajectory(header=header, joint_names=list(traj.names))
    for q, t in zip(np.atleast_2d(traj.positions), np.atleast_1d(traj.times)):
        msg.points.append(
            JointTrajectoryPoint(positions=[float(v) for v in q], time_from_start=_duration(float(t)))
        )
    return msg


def trajectory_from_msg(msg: JointTrajectory, expected_names=None) -> Trajectory:
    """Validate and convert; raise ValueError naming the problem.

    expected_names : optional set of allowed joint names (e.g. one arm's joints).
    """
    names = tuple(msg.joint_names)
    if not names:
        raise ValueError("JointTrajectory has no joint_names")
    if len(set(names)) != len(names):
        raise ValueError("JointTrajectory has duplicate joint names")
    if expected_names is not None:
        unknown = [n for n in names if n not in set(expected_names)]
        if unknown:
            raise ValueError(f"unknown joint names {unknown}")
    if not msg.points:
        raise ValueError("JointTrajectory has no points")
    rows, times = [], []
    for i, p in enumerate(msg.points):
        if len(p.positions) != len(names):
            raise ValueError(f"point {i} has {len(p.positions)} positions for {len(names)} joints")
        q = np.asarray(p.positions, dtype=np.float64)
        if not np.all(np.isfinite(q)):
            raise ValueError(f"point {i} has NaN or inf positions")
        rows.append(q)
        times.append(p.time_from_start.sec + p.time_from_start.nanosec * 1e-9)
    t = np.asarray(times)
    if np.any(np.diff(t) < 0):
        raise ValueError("time_from_start must not decrease")
    return Trajectory(names, np.stack(rows), t)
