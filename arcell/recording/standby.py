"""Hot-standby recording, ROS-free: the writer lock, the standby's ring buffer, and the takeover.

Two recorder processes subscribe the same topics. The one that writes the bag holds an exclusive
``flock`` on ``<bag>/writer.lock``; the kernel drops it the moment that process dies (SIGKILL
included), so the standby, which polls the lock, learns of the death within one poll and never
while the writer lives (no heartbeat timeout to tune, no false takeover on a loaded machine).

Until then the standby keeps the last ``max_s`` seconds (and at most ``max_bytes``) of what it
received in a ring buffer. At takeover it resumes the bag into a new split and first writes the
buffered messages that the dead writer had not made durable: those whose (topic, CDR bytes) are not
in the tail of the bag's last readable splits (the writer checkpoints every ``flush_period_s``, so
that tail reaches back at most ``flush_period_s`` plus a poll). Messages are matched on content, not
on receive time (the two processes stamp one message differently); identical payloads on one
topic within the tail are taken as one (a topic whose messages carry a header stamp or a sequence
never repeats its bytes). The takeover is recorded in the gap entry of metadata.yaml.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from arcell.recording.bag import BagMessage, BagWriter, ReadReport, _scan_mcap, _storage_files

LOCK_NAME = "writer.lock"
TAIL_MARGIN_NS = 2_000_000_000  # the durable tail is read from this long before the oldest buffered message


class WriterLock:
    """Exclusive flock on ``<bag>/writer.lock``; held by the process writing the bag."""

    def __init__(self, bag: str | Path):
        self.path = Path(bag) / LOCK_NAME
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def try_acquire(self, owner: str = "") -> bool:
        """Take the lock if no live process holds it (True); never blocks."""
        if self._fd is not None:
            return True
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            return False
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{owner} {os.getpid()}\n".encode(), 0)
        self._fd = fd
        return True

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def lock_holder(bag: str | Path) -> str:
    """The owner name the current (or last) writer put in the lock file; '' if none."""
    try:
        return (Path(bag) / LOCK_NAME).read_text().split()[0]
    except (OSError, IndexError):
        return ""


def writer_alive(bag: str | Path) -> bool:
    """Whether some process holds ``bag``'s writer lock (probed without keeping it)."""
    lock = WriterLock(bag)
    if not lock.path.exists():
        return False
    if lock.try_acquire():
        lock.release()
        return False
    return True


def _key(topic: str, data: bytes | memoryview) -> tuple[str, bytes]:
    return topic, hashlib.blake2b(data, digest_size=16).digest()


class RingBuffer:
    """The last ``max_s`` seconds of messages, and no more than ``max_bytes`` of payload."""

    def __init__(self, max_s: float, max_bytes: int):
        if max_s <= 0 or max_bytes <= 0:
            raise ValueError(f"the buffer needs max_s > 0 and max_bytes > 0, got {max_s}, {max_bytes}")
        self.max_ns = int(max_s * 1e9)
        self.max_bytes = int(max_bytes)
        self._q: deque[BagMessage] = deque()
        self.bytes = 0
        self.dropped = 0  # pushed out by the byte bound before they were max_s old

    def append(self, topic: str, msgtype: str, t_ns: int, data: bytes | memoryview) -> None:
        m = BagMessage(topic, msgtype, int(t_ns), bytes(data))
        self._q.append(m)
        self.bytes += len(m.data)
        while self._q and (m.t_ns - self._q[0].t_ns > self.max_ns or self.bytes > self.max_bytes):
            old = self._q.popleft()
            self.bytes -= len(old.data)
            if m.t_ns - old.t_ns <= self.max_ns:
                self.dropped += 1

    def __len__(self) -> int:
        return len(self._q)

    def __iter__(self) -> Iterator[BagMessage]:
        return iter(self._q)

    @property
    def oldest_ns(self) -> int | None:
        return self._q[0].t_ns if self._q else None

    def clear(self) -> None:
        self._q.clear()
        self.bytes = 0


def durable_tail(f: Path, since_ns: int) -> set[tuple[str, bytes]]:
    """(topic, payload digest) of the messages received at or after ``since_ns`` in split file ``f``.
    Only the indexed chunks that reach ``since_ns`` are read; a file without a summary (cut short) is
    streamed."""
    keys: set[tuple[str, bytes]] = set()
    try:
        from mcap.reader import make_reader

        with open(f, "rb") as fh:
            reader = make_reader(fh)
            if reader.get_summary() is None:
                raise ValueError("no summary")
            for _schema, channel, msg in reader.iter_messages(starting_at=max(0, since_ns)):
                keys.add(_key(channel.topic, msg.data))
    except Exception:  # cut short or damaged: what is complete
        keys.clear()
        for m in _scan_mcap(f, ReadReport()):
            if m.t_ns >= since_ns:
                keys.add(_key(m.topic, m.data))
    return keys


@dataclass(frozen=True)
class Takeover:
    written: int  # buffered messages written into the new split
    duplicates: int  # buffered messages the dead writer had made durable already
    last_durable_ns: int
    gap_s: float  # time neither the dead writer's bag nor the buffer covers


def take_over(writer: BagWriter, buffer: RingBuffer, owner: str) -> Takeover:
    """Write into ``writer`` (the bag, reopened with resume into a new split) the buffered messages the
    dead writer had not made durable, and record the takeover in its last gap entry."""
    oldest = buffer.oldest_ns
    since = (oldest - TAIL_MARGIN_NS) if oldest is not None else 0
    # the split ``writer`` just opened is empty: the dead writer's last split is the one before it
    files = [f for f in _storage_files(Path(writer.path)) if f.suffix == ".mcap"][:-1]
    keys: set[tuple[str, bytes]] = set()
    for f in files[-2:]:  # the last split may be younger than the buffer
        keys |= durable_tail(f, since)
    entry_now = writer.gaps[-1] if writer.gaps and writer.gaps[-1].get("split") == writer.splits - 1 else None
    last = int(entry_now["last_ns"]) if entry_now else 0
    first = min((f.t_min for f in writer._files if f.count), default=0)
    written = dups = 0
    for m in buffer:
        if m.t_ns < first:  # received before the session began
            continue
        if _key(m.topic, m.data) in keys:
            dups += 1
            continue
        writer.write(m.topic, m.msgtype, m.t_ns, m.data)
        written += 1
    if oldest is None or last == 0:
        gap = 0.0
    else:
        gap = max(0.0, (oldest - last) / 1e9)
    entry = {"takeover": owner, "from_buffer": written, "deduplicated": dups, "buffer_dropped": buffer.dropped}
    if entry_now is not None:
        entry_now.update(entry, gap_s=round(gap, 3))
    else:
        writer.gaps.append({"split": writer.splits - 1, "last_ns": last, "resumed_ns": oldest or 0,
                            "gap_s": round(gap, 3), **entry})
    writer.flush()
    buffer.clear()
    return Takeover(written, dups, last, round(gap, 3))
