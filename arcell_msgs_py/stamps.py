"""Headers and time conversions."""

from __future__ import annotations

from builtin_interfaces.msg import Time
from std_msgs.msg import Header


def time_to_msg(t_ns: int) -> Time:
    return Time(sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))


def time_from_msg(msg: Time) -> int:
    """Nanoseconds."""
    return int(msg.sec) * 1_000_000_000 + int(msg.nanosec)


def header(frame_id: str, t_ns: int) -> Header:
    return Header(frame_id=frame_id, stamp=time_to_msg(t_ns))
