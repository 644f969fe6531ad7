"""diagnostic_msgs conversions: plain status records <-> DiagnosticArray."""

from __future__ import annotations

from dataclasses import dataclass, field

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Header

OK, WARN, ERROR, STALE = 0, 1, 2, 3
_LEVELS = {OK: DiagnosticStatus.OK, WARN: DiagnosticStatus.WARN, ERROR: DiagnosticStatus.ERROR,
           STALE: DiagnosticStatus.STALE}


@dataclass(frozen=True)
class Status:
    name: str
    level: int = OK
    message: str = ""
    hardware_id: str = ""
    values: dict[str, str] = field(default_factory=dict)


def status_to_msg(s: Status) -> DiagnosticStatus:
    if s.level not in _LEVELS:
        raise ValueError(f"unknown diagnostic level {s.level}")
    return DiagnosticStatus(
        level=_LEVELS[s.level], name=s.name, message=s.message, hardware_id=s.hardware_id,
        values=[KeyValue(key=str(k), value=str(v)) for k, v in s.values.items()],
    )


def status_from_msg(msg: DiagnosticStatus) -> Status:
    level = msg.level if isinstance(msg.level, int) else int.from_bytes(msg.level, "little")
    return Status(msg.name, level, msg.message, msg.hardware_id, {kv.key: kv.value for kv in msg.values})


def diagnostics_to_msg(statuses, header: Header) -> DiagnosticArray:
    return DiagnosticArray(header=header, status=[status_to_msg(s) for s in statuses])


def diagnostics_from_msg(msg: DiagnosticArray) -> list[Status]:
    return [status_from_msg(s) for s in msg.status]
