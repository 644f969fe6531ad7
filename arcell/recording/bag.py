"""rosbag2 folders written with rosbags from CDR bytes, flushed so a killed writer loses ~1 s at most.

Writing: ``BagWriter(path, storage="mcap"|"sqlite3")`` takes ``(topic, msgtype, t_ns, cdr)``
and adds connections lazily; metadata version 9 (what Jazzy writes). Every
``flush_period_s`` the pending MCAP chunk is closed and the file flushed (sqlite3:
the transaction is committed), so after SIGKILL everything written before the
last flush is on disk.

Reading: ``read_bag(path, report)`` yields messages from a closed bag through
rosbags; a bag without metadata.yaml or MCAP footer (killed writer) or with a
corrupt chunk falls back to a streaming scan that keeps every complete chunk and
counts what it skipped. ``repair_bag`` rewrites such a bag into a closed one.
"""

from __future__ import annotations

import logging
import shutil
import sqlite3
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

log = logging.getLogger(__name__)

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
BAG_VERSION = 9

_TYPESTORE = None


def typestore():
    """The ROS 2 Jazzy typestore (built once)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def known_type(msgtype: str) -> bool:
    """Whether the Jazzy typestore can describe ``msgtype`` ('pkg/msg/Type')."""
    return msgtype in typestore().fielddefs


@dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    t_ns: int
    data: bytes


class BagWriter:
    """One rosbag2 folder being written; not thread-safe (call from one thread)."""

    def __init__(self, path: str | Path, storage: str = "mcap", flush_period_s: float = 1.0):
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
        if flush_period_s <= 0:
            raise ValueError(f"flush_period_s must be > 0, got {flush_period_s}")
        self.path = Path(path)
        self.storage = storage
        self.flush_period_s = float(flush_period_s)
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=STORAGES[storage])
        self._conns: dict[tuple[str, str], object] = {}
        self.counts: Counter[str] = Counter()
        self.bytes = 0
        self._last_flush = time.monotonic()
        self._dirty = False
        self.is_open = False

    def open(self) -> BagWriter:
        self._writer.open()
        self.is_open = True
        return self

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Register a connection; ValueError if the Jazzy typestore does not know ``msgtype``."""
        key = (topic, msgtype)
        if key in self._conns:
            return
        if not known_type(msgtype):
            raise ValueError(f"message type {msgtype!r} is not in the ROS 2 Jazzy typestore")
        self._conns[key] = self._writer.add_connection(
            topic, msgtype, typestore=typestore(), serialization_format="cdr")

    def write(self, topic: str, msgtype: str, t_ns: int, data: bytes | memoryview) -> None:
        """Write one CDR-serialised message received at ``t_ns`` (nanoseconds)."""
        if not self.is_open:
            raise RuntimeError(f"bag {self.path} is not open")
        self.add_topic(topic, msgtype)
        self._writer.write(self._conns[(topic, msgtype)], int(t_ns), data)
        self.counts[topic] += 1
        self.bytes += len(data)
        self._dirty = True
        if time.monotonic() - self._last_flush >= self.flush_period_s:
            self.flush()

    def flush(self) -> None:
        """Make everything written so far survive a kill of this process."""
        self._last_flush = time.monotonic()
        if not self.is_open or not self._dirty:
            return
        storage = self._writer.storage
        # rosbags has no public flush: close the pending MCAP chunk (its messages become a
        # complete, indexed record) / commit the sqlite3 transaction.
        if self.storage == "mcap":
            if storage.chunk.bio.tell():
                storage.close_chunk()
            storage.bio.flush()
        else:
            storage.conn.commit()
        self._dirty = False

    def close(self) -> None:
        """Write the summary/index and metadata.yaml; the bag is then complete."""
        if self.is_open:
            self.is_open = False
            self._writer.close()

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, *exc) -> bool:
        self.close()
        return False


def write_bag(path: str | Path, messages: Iterable[BagMessage], storage: str = "mcap") -> Counter:
    """Write ``messages`` to a new bag; the per-topic counts."""
    with BagWriter(path, storage) as w:
        for m in messages:
            w.write(m.topic, m.msgtype, m.t_ns, m.data)
        return Counter(w.counts)


@dataclass
class ReadReport:
    """What a read recovered and what it skipped."""

    counts: Counter = field(default_factory=Counter)  # topic -> messages read
    skipped: int = 0  # messages or chunks that could not be read
    truncated: bool = False  # the file ends inside a record (killed writer)
    closed: bool = True  # metadata.yaml + complete storage file
    errors: list[str] = field(default_factory=list)

    @property
    def messages(self) -> int:
        return sum(self.counts.values())

    def note(self, text: str) -> None:
        log.warning(text)
        self.errors.append(text)


def read_bag(path: str | Path, report: ReadReport | None = None,
             topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
    """Messages of a bag in file order (time order for closed bags); never raises on bad data.

    Missing folder raises FileNotFoundError. Everything unreadable is counted in ``report``.
    """
    path = Path(path)
    report = report if report is not None else ReadReport()
    wanted = set(topics) if topics is not None else None
    if not path.exists():
        raise FileNotFoundError(f"no bag at {path}")
    if path.is_file():  # a bare .mcap / .db3 file
        files, path_is_file = [path], True
    else:
        files = sorted([*path.glob("*.mcap"), *path.glob("*.db3")])
        path_is_file = False
    seen: set[tuple[str, int, int]] = set()
    if not path_is_file and (path / "metadata.yaml").exists():
        try:
            with Reader(path) as reader:
                conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
                for conn, t_ns, data in reader.messages(connections=conns):
                    seen.add((conn.topic, t_ns, len(data)))
                    report.counts[conn.topic] += 1
                    yield BagMessage(conn.topic, conn.msgtype, t_ns, bytes(data))
            return
        except Exception as exc:  # rosbags raises many types on damaged files
            report.note(f"{path}: not a readable closed bag ({type(exc).__name__}: {exc}); "
                        f"scanning what is recoverable")
    report.closed = False
    if not files:
        report.note(f"{path}: no .mcap or .db3 file")
        return
    for f in files:
        scan = _scan_mcap if f.suffix == ".mcap" else _scan_sqlite
        for m in scan(f, report):
            if (m.topic, m.t_ns, len(m.data)) in seen:
                continue  # already yielded before the closed-bag read failed
            if wanted is None or m.topic in wanted:
                report.counts[m.topic] += 1
                yield m


def _scan_mcap(path: Path, report: ReadReport) -> Iterator[BagMessage]:
    """Stream the records of a possibly truncated/corrupt MCAP file, skipping bad chunks."""
    from mcap.reader import breakup_chunk
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, int]] = {}

    def handle(rec) -> BagMessage | None:
        if isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            channels[rec.id] = (rec.topic, rec.schema_id)
        elif isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None or ch[1] not in schemas:
                report.skipped += 1
                return None
            return BagMessage(ch[0], schemas[ch[1]], rec.log_time, bytes(rec.data))
        return None

    with open(path, "rb") as fh:
        size = fh.seek(0, 2)
        fh.seek(0)
        try:
            stream = StreamReader(fh, emit_chunks=True, record_size_limit=max(size, 1))
            for rec in stream.records:
                if isinstance(rec, Chunk):
                    try:
                        inner = breakup_chunk(rec, validate_crc=True)
                    except Exception as exc:
                        report.skipped += 1
                        report.note(f"{path.name}: corrupt chunk skipped ({exc})")
                        continue
                    for r in inner:
                        m = handle(r)
                        if m is not None:
                            yield m
                else:
                    m = handle(rec)
                    if m is not None:
                        yield m
        except Exception as exc:  # EndOfFile, bad opcode/length: the rest is unreadable
            report.truncated = True
            report.note(f"{path.name}: unreadable from byte {fh.tell()} of {size} ({type(exc).__name__})")


def _scan_sqlite(path: Path, report: ReadReport) -> Iterator[BagMessage]:
    """Committed rows of a rosbag2 sqlite3 file (a killed writer loses only its open transaction)."""
    try:
        conn = sqlite3.connect(str(path))  # rolls back a hot journal a killed writer left
        topics = {tid: (name, typ) for tid, name, typ in conn.execute("SELECT id, name, type FROM topics")}
        rows = conn.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id")
        for tid, t_ns, data in rows:
            if tid not in topics:
                report.skipped += 1
                continue
            name, typ = topics[tid]
            yield BagMessage(name, typ, int(t_ns), bytes(data))
        conn.close()
    except sqlite3.Error as exc:
        report.truncated = True
        report.note(f"{path.name}: sqlite3 read failed ({exc})")


def bag_is_closed(path: str | Path) -> bool:
    """Whether rosbags opens the bag as a complete one."""
    try:
        with Reader(Path(path)):
            return True
    except Exception:
        return False


def repair_bag(path: str | Path, storage: str | None = None) -> ReadReport:
    """Rewrite a bag a killed writer left (no metadata.yaml / footer) into a closed one, in place.

    The damaged original is kept beside it as ``<name>.damaged``. A bag that is already
    closed is left alone. Types unknown to the Jazzy typestore are dropped (counted).
    """
    path = Path(path)
    report = ReadReport()
    if bag_is_closed(path):
        return report
    if storage is None:
        storage = "sqlite3" if any(path.glob("*.db3")) else "mcap"
    damaged = path.with_name(path.name + ".damaged")
    if damaged.exists():
        shutil.rmtree(damaged)
    path.rename(damaged)
    with BagWriter(path, storage) as w:
        for m in read_bag(damaged, report):
            if not known_type(m.msgtype):
                report.skipped += 1
                continue
            w.write(m.topic, m.msgtype, m.t_ns, m.data)
    return report
