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

import json
import logging
import os
import re
import shutil
import sqlite3
import time
from collections import Counter, defaultdict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

import yaml
from rosbags.interfaces import Connection, ConnectionExtRosbag2, MessageDefinition, MessageDefinitionFormat
from rosbags.rosbag2 import Reader, StoragePlugin
from rosbags.rosbag2.storage_mcap import McapWriter, PendingChunk, write_record, write_string
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer
from rosbags.typesys import Stores, get_typestore

log = logging.getLogger(__name__)

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
BAG_VERSION = 9
COMPRESSIONS = ("zstd", "none")  # MCAP chunk compression; readers decompress transparently
ZSTD_LEVEL = 3
STATE_KEY = "arcell.state"  # custom_data: "recording" while a writer holds the bag, "closed" after close()
GAPS_KEY = "arcell.gaps"  # custom_data: JSON list of the gaps a recorder restart left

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


class _OffsetBuffer(BytesIO):
    """An in-memory stand-in for the MCAP file: records land here with their file offsets.

    rosbags' McapWriter writes chunks and the summary straight to its file; pointed at this
    buffer instead, the bytes can be put into the file with one write, so a kill leaves the
    file as it was before the checkpoint or after it, never in between.
    """

    def __init__(self, base: int):
        super().__init__()
        self.base = base

    def tell(self) -> int:
        return self.base + super().tell()

    def close(self) -> None:  # McapWriter.close() closes its file: keep the buffer readable
        pass


class _McapSplit(McapWriter):
    """One MCAP file of a bag that is a complete, indexed MCAP after every checkpoint().

    Between checkpoints messages live in memory (the open chunk and a buffer of closed chunks);
    checkpoint() writes them with a fresh summary and footer over the previous summary.
    """

    def __init__(self, file: Path, compression: str):
        # McapWriter names its file after the bag folder; a split needs its own name.
        self.path = file
        self._fd = os.open(file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        head = BytesIO()
        head.write(b"\x89MCAP\x30\r\n")
        rec = BytesIO()
        write_string(rec, "ros2")
        write_string(rec, "rosbags-arcell")
        write_record(head, 0x01, rec)
        os.write(self._fd, head.getvalue())
        self._data_end = len(head.getvalue())
        self.bio = _OffsetBuffer(self._data_end)
        self.schemas, self.channels, self.chunks = [], [], []
        self.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))
        self.compression = "zstd" if compression == "zstd" else ""
        self.compressor = _zstd_compress if compression == "zstd" else (lambda x: x)
        self.message_start_time = 2**63 - 1
        self.message_end_time = 0
        self.channel_stats: dict[int, int] = {}

    def checkpoint(self, metadata: str) -> None:
        """Close the open chunk and make the file a complete MCAP (summary, footer) on disk."""
        if self.chunk.bio.tell():
            self.close_chunk()
        data = self.bio.getvalue()
        summary = _OffsetBuffer(self._data_end + len(data))
        self.bio = summary
        super().close(BAG_VERSION, metadata)  # no open chunk: writes only the summary + footer
        blob = data + summary.getvalue()
        os.pwrite(self._fd, blob, self._data_end)
        os.ftruncate(self._fd, self._data_end + len(blob))
        self._data_end += len(data)
        self.bio = _OffsetBuffer(self._data_end)

    def close(self, version: int = BAG_VERSION, metadata: str = "") -> None:
        self.checkpoint(metadata)
        os.close(self._fd)


class _SqliteSplit(Sqlite3Writer):
    """One .db3 file of a bag (rosbags' writer, under a name of its own); commit() is its checkpoint."""

    def __init__(self, file: Path):
        self.path = file
        self.conn = sqlite3.connect(f"file:{file}", uri=True)
        self.conn.executescript(self.SQLITE_SCHEMA)
        self.cursor = self.conn.cursor()

    def checkpoint(self, metadata: str) -> None:
        self.conn.commit()


def _zstd_compress(data: bytes) -> bytes:
    import zstandard

    return zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(data)


@dataclass
class _TopicInfo:
    topic: str
    msgtype: str
    digest: str
    count: int = 0  # over every split


@dataclass
class _FileInfo:
    path: str
    t_min: int = 2**63 - 1
    t_max: int = 0
    count: int = 0

    def add(self, t_ns: int) -> None:
        self.t_min, self.t_max = min(self.t_min, t_ns), max(self.t_max, t_ns)
        self.count += 1


class BagWriter:
    """One rosbag2 folder being written; not thread-safe (call from one thread).

    ``resume=True`` opens an existing bag (one a killed recorder left) and appends a new split
    file to it: the time between its last message and open() is recorded as a gap in
    metadata.yaml (custom_data ``arcell.gaps``, JSON). The bag is readable by rosbags and the
    mcap reader after every flush(): metadata.yaml is written at open() and at every flush.
    """

    def __init__(self, path: str | Path, storage: str = "mcap", flush_period_s: float = 1.0,
                 compression: str | None = None, resume: bool = False):
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
        if flush_period_s <= 0:
            raise ValueError(f"flush_period_s must be > 0, got {flush_period_s}")
        compression = compression or ("zstd" if storage == "mcap" else "none")
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        if storage == "sqlite3" and compression != "none":
            raise ValueError("sqlite3 bags are not compressed: use storage mcap for compression zstd")
        self.path = Path(path)
        self.storage = storage
        self.compression = compression
        self.flush_period_s = float(flush_period_s)
        self.resume = bool(resume)
        self._split = None
        self._conns: dict[tuple[str, str], Connection] = {}
        self._types: set[str] = set()
        self._topics: dict[tuple[str, str], _TopicInfo] = {}
        self._files: list[_FileInfo] = []
        self.gaps: list[dict] = []  # {"split", "last_ns", "resumed_ns", "gap_s"}
        self.counts: Counter[str] = Counter()  # written by this writer
        self.bytes = 0
        self._last_flush = time.monotonic()
        self._dirty = False
        self.is_open = False

    # --- opening ---
    def open(self, now_ns: int | None = None) -> BagWriter:
        """Create the bag, or with ``resume`` add a split to an existing one (FileExistsError otherwise)."""
        if self.is_open or self._files:
            raise RuntimeError(f"bag {self.path} was opened already")
        if self.path.exists():
            if not self.resume:
                raise FileExistsError(f"{self.path} exists already, not overwriting")
            self._load_existing(time.time_ns() if now_ns is None else int(now_ns))
        else:
            self.path.mkdir(parents=True)
        n = len(self._files)
        ext = ".mcap" if self.storage == "mcap" else ".db3"
        name = f"{self.path.name}{ext}" if n == 0 else f"{self.path.name}_{n}{ext}"
        file = self.path / name
        self._split = _McapSplit(file, self.compression) if self.storage == "mcap" else _SqliteSplit(file)
        self._files.append(_FileInfo(name))
        self.is_open = True
        self._checkpoint("recording")
        return self

    def _load_existing(self, now_ns: int) -> None:
        meta = read_metadata(self.path)
        if meta is not None and meta.get("storage_identifier") not in (None, self.storage):
            raise ValueError(f"{self.path} is a {meta.get('storage_identifier')} bag, not {self.storage}")
        custom = (meta or {}).get("custom_data") or {}
        self.gaps = _gaps_from(custom)
        for f in _storage_files(self.path):
            if f.suffix != (".mcap" if self.storage == "mcap" else ".db3"):
                continue
            info, topics = _inventory(f)
            self._files.append(info)
            for (topic, msgtype), (digest, count) in topics.items():
                t = self._topics.setdefault((topic, msgtype), _TopicInfo(topic, msgtype, digest))
                t.count += count
        last = max((f.t_max for f in self._files if f.count), default=0)
        if last:
            self.gaps.append({"split": len(self._files), "last_ns": last, "resumed_ns": now_ns,
                              "gap_s": round(max(0, now_ns - last) / 1e9, 3)})

    # --- writing ---
    def add_topic(self, topic: str, msgtype: str) -> None:
        """Register a connection; ValueError if the Jazzy typestore does not know ``msgtype``."""
        key = (topic, msgtype)
        if key in self._conns:
            return
        if not known_type(msgtype):
            raise ValueError(f"message type {msgtype!r} is not in the ROS 2 Jazzy typestore")
        if not self.is_open:
            raise RuntimeError(f"bag {self.path} is not open")
        ts = typestore()
        msgdef, _ = ts.generate_msgdef(msgtype, ros_version=2)
        conn = Connection(id=len(self._conns) + 1, topic=topic, msgtype=msgtype,
                          msgdef=MessageDefinition(MessageDefinitionFormat.MSG, msgdef),
                          digest=ts.hash_rihs01(msgtype), msgcount=0,
                          ext=ConnectionExtRosbag2(serialization_format="cdr", offered_qos_profiles=[]),
                          owner=self)
        if msgtype not in self._types:
            self._split.add_msgtype(conn)
            self._types.add(msgtype)
        self._split.add_connection(conn, "[]" if self.storage == "mcap" else "")
        self._conns[key] = conn
        self._topics.setdefault(key, _TopicInfo(topic, msgtype, conn.digest))
        self._dirty = True

    def write(self, topic: str, msgtype: str, t_ns: int, data: bytes | memoryview) -> None:
        """Write one CDR-serialised message received at ``t_ns`` (nanoseconds)."""
        if not self.is_open:
            raise RuntimeError(f"bag {self.path} is not open")
        self.add_topic(topic, msgtype)
        t_ns = int(t_ns)
        self._split.write(self._conns[(topic, msgtype)], t_ns, data)
        self._topics[(topic, msgtype)].count += 1
        self._files[-1].add(t_ns)
        self.counts[topic] += 1
        self.bytes += len(data)
        self._dirty = True
        if time.monotonic() - self._last_flush >= self.flush_period_s:
            self.flush()

    def flush(self) -> None:
        """Make everything written so far survive a kill of this process, as a readable bag."""
        self._last_flush = time.monotonic()
        if not self.is_open or not self._dirty:
            return
        self._checkpoint("recording")

    def close(self) -> None:
        """Write the last checkpoint with the bag marked closed; the bag is then complete."""
        if self.is_open:
            self.is_open = False
            text = self._metadata_text("closed")
            self._split.close(BAG_VERSION, text)
            _write_metadata(self.path, text)

    def _checkpoint(self, state: str) -> None:
        text = self._metadata_text(state)
        self._split.checkpoint(text)
        _write_metadata(self.path, text)  # after the file it describes is complete
        self._dirty = False

    def _metadata_text(self, state: str) -> str:
        files = [f for f in self._files]
        t0 = min((f.t_min for f in files if f.count), default=0)
        t1 = max((f.t_max for f in files if f.count), default=0)
        custom = {STATE_KEY: state}
        if self.gaps:
            custom[GAPS_KEY] = json.dumps(self.gaps)
        info = {
            "version": BAG_VERSION,
            "storage_identifier": self.storage,
            "relative_file_paths": [f.path for f in files],
            "duration": {"nanoseconds": max(0, t1 - t0)},
            "starting_time": {"nanoseconds_since_epoch": t0},
            "message_count": sum(f.count for f in files),
            "topics_with_message_count": [
                {"topic_metadata": {"name": t.topic, "type": t.msgtype, "serialization_format": "cdr",
                                    "offered_qos_profiles": [], "type_description_hash": t.digest},
                 "message_count": t.count}
                for t in self._topics.values()],
            "compression_format": "",
            "compression_mode": "",
            "files": [{"path": f.path, "starting_time": {"nanoseconds_since_epoch": f.t_min if f.count else 0},
                       "duration": {"nanoseconds": max(0, f.t_max - f.t_min) if f.count else 0},
                       "message_count": f.count} for f in files],
            "custom_data": custom,
            "ros_distro": "rosbags",
        }
        return yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    @property
    def total_counts(self) -> Counter:
        """Messages per topic in the whole bag (every split, this writer's included)."""
        out: Counter = Counter()
        for t in self._topics.values():
            out[t.topic] += t.count
        return out

    @property
    def splits(self) -> int:
        return len(self._files)

    def __enter__(self) -> BagWriter:
        return self if self.is_open else self.open()

    def __exit__(self, *exc) -> bool:
        self.close()
        return False


def _write_metadata(path: Path, text: str) -> None:
    tmp = path / "metadata.yaml.tmp"
    tmp.write_text(text)
    tmp.replace(path / "metadata.yaml")


def read_metadata(path: Path) -> dict | None:
    """The rosbag2_bagfile_information of ``path``'s metadata.yaml; None if missing or unreadable."""
    try:
        return yaml.safe_load((Path(path) / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return None


def _gaps_from(custom: dict) -> list[dict]:
    try:
        gaps = json.loads(custom.get(GAPS_KEY) or "[]")
        return [g for g in gaps if isinstance(g, dict)]
    except (TypeError, ValueError):
        return []


def _split_index(f: Path) -> int:
    m = re.search(r"_(\d+)$", f.stem)
    return int(m.group(1)) if m and f.stem != f.parent.name else 0


def _storage_files(path: Path) -> list[Path]:
    """The bag's .mcap / .db3 files in split order (<name>.mcap, <name>_1.mcap, ...)."""
    files = [*path.glob("*.mcap"), *path.glob("*.db3")]
    return sorted(files, key=lambda f: (_split_index(f), f.name))


def _inventory(f: Path) -> tuple[_FileInfo, dict[tuple[str, str], tuple[str, int]]]:
    """What one split file holds: times and count, and per (topic, type) its hash and count.

    An MCAP file without a readable summary (cut short) is rewritten in place first, keeping
    every complete chunk.
    """
    info = _FileInfo(f.name)
    topics: dict[tuple[str, str], tuple[str, int]] = {}
    if f.suffix == ".db3":
        for m in _scan_sqlite(f, ReadReport()):
            info.add(m.t_ns)
            digest, n = topics.get((m.topic, m.msgtype), ("", 0))
            topics[(m.topic, m.msgtype)] = (digest or _digest(m.msgtype), n + 1)
        return info, topics
    summary = _mcap_summary(f)
    if summary is None:
        _rewrite_mcap(f)
        summary = _mcap_summary(f)
    if summary is None or summary.statistics is None:
        return info, topics
    st = summary.statistics
    if st.message_count:
        info.t_min, info.t_max, info.count = st.message_start_time, st.message_end_time, st.message_count
    for cid, n in st.channel_message_counts.items():
        ch = summary.channels.get(cid)
        if ch is None or ch.schema_id not in summary.schemas:
            continue
        msgtype = summary.schemas[ch.schema_id].name
        digest, m = topics.get((ch.topic, msgtype), ("", 0))
        topics[(ch.topic, msgtype)] = (digest or _digest(msgtype), m + n)
    return info, topics


def _digest(msgtype: str) -> str:
    return typestore().hash_rihs01(msgtype) if known_type(msgtype) else ""


def _mcap_summary(f: Path):
    from mcap.reader import make_reader

    try:
        with open(f, "rb") as fh:
            return make_reader(fh).get_summary()
    except Exception:  # no footer / bad magic: cut short
        return None


def _rewrite_mcap(f: Path, compression: str = "zstd") -> ReadReport:
    """Rewrite a cut-short MCAP file in place from its complete chunks (the original kept as .damaged)."""
    report = ReadReport()
    tmp = f.with_name(f.name + ".tmp")
    tmp.unlink(missing_ok=True)
    split = _McapSplit(tmp, compression)
    conns: dict[tuple[str, str], Connection] = {}
    types: set[str] = set()
    ts = typestore()
    for m in _scan_mcap(f, report):
        key = (m.topic, m.msgtype)
        if key not in conns:
            if not known_type(m.msgtype):
                report.skipped += 1
                continue
            msgdef, _ = ts.generate_msgdef(m.msgtype, ros_version=2)
            conns[key] = Connection(len(conns) + 1, m.topic, m.msgtype,
                                    MessageDefinition(MessageDefinitionFormat.MSG, msgdef),
                                    ts.hash_rihs01(m.msgtype), 0, ConnectionExtRosbag2("cdr", []), None)
            if m.msgtype not in types:
                split.add_msgtype(conns[key])
                types.add(m.msgtype)
            split.add_connection(conns[key], "[]")
        split.write(conns[key], m.t_ns, m.data)
        report.counts[m.topic] += 1
    split.close(BAG_VERSION, "")
    f.replace(f.with_name(f.name + ".damaged"))
    tmp.replace(f)
    return report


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
    """Whether rosbags opens the bag (metadata.yaml and every file it lists, each with its footer)."""
    try:
        with Reader(Path(path)):
            return True
    except Exception:
        return False


@dataclass
class BagInfo:
    """What a bag folder holds, from metadata.yaml and the files' summaries (no message is read)."""

    path: Path
    readable: bool  # rosbags opens it as it is
    state: str  # "recording" (a writer holds it or was killed), "closed", or "" (not written by arcell)
    files: list[str]
    counts: Counter
    gaps: list[dict]
    duration_s: float

    @property
    def messages(self) -> int:
        return sum(self.counts.values())

    def describe(self) -> str:
        lines = [f"{self.path}: {self.messages} message(s) in {len(self.files)} file(s), "
                 f"{self.duration_s:.1f} s, {'readable' if self.readable else 'NOT readable (arcell bag repair)'}"
                 + (f", {self.state}" if self.state else "")]
        lines += [f"  {t}: {n}" for t, n in sorted(self.counts.items())]
        lines += [f"  gap of {g.get('gap_s', 0):.2f} s before split {g.get('split')} "
                  + (f"(standby {g['takeover']} took over: {g.get('from_buffer', 0)} message(s) from its buffer, "
                     f"{g.get('deduplicated', 0)} already in the bag)" if g.get("takeover") else "(recorder restart)")
                  for g in self.gaps]
        return "\n".join(lines)


def bag_info(path: str | Path) -> BagInfo:
    """Counts, files, gaps and state of a bag; FileNotFoundError if there is none."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"no bag folder at {path}")
    meta = read_metadata(path) or {}
    custom = meta.get("custom_data") or {}
    counts: Counter = Counter()
    readable = bag_is_closed(path)
    if readable:
        for t in meta.get("topics_with_message_count", []):
            counts[t["topic_metadata"]["name"]] += int(t["message_count"])
    else:  # what the files themselves hold
        for f in _storage_files(path):
            if f.suffix == ".mcap" and _mcap_summary(f) is None:
                report = ReadReport()
                for m in _scan_mcap(f, report):
                    counts[m.topic] += 1
                continue
            for (topic, _t), (_d, n) in _inventory(f)[1].items():
                counts[topic] += n
    return BagInfo(path, readable, str(custom.get(STATE_KEY, "")),
                   [f.name for f in _storage_files(path)], counts, _gaps_from(custom),
                   float(meta.get("duration", {}).get("nanoseconds", 0)) / 1e9)


def repair_bag(path: str | Path, storage: str | None = None) -> ReadReport:
    """Rewrite a bag a killed writer left (no metadata.yaml / footer) into a closed one, in place.

    The damaged original is kept beside it as ``<name>.damaged``. A readable bag is left alone
    (one still marked recording, which a killed recorder leaves, is marked closed so no
    recorder resumes it). Types unknown to the Jazzy typestore are dropped (counted). Gaps
    recorded in the old metadata are kept.
    """
    path = Path(path)
    report = ReadReport()
    if not path.is_dir():
        raise FileNotFoundError(f"no bag folder at {path}")
    meta = read_metadata(path)
    if bag_is_closed(path):
        if meta and (meta.get("custom_data") or {}).get(STATE_KEY) == "recording":
            meta["custom_data"][STATE_KEY] = "closed"
            _write_metadata(path, yaml.safe_dump({"rosbag2_bagfile_information": meta}, sort_keys=False))
            report.note(f"{path}: readable; marked closed (its recorder was killed)")
        return report
    report.closed = False
    if storage is None:
        storage = "sqlite3" if any(path.glob("*.db3")) else "mcap"
    damaged = path.with_name(path.name + ".damaged")
    if damaged.exists():
        shutil.rmtree(damaged)
    path.rename(damaged)
    gaps = _gaps_from((meta or {}).get("custom_data") or {})
    with BagWriter(path, storage) as w:
        w.gaps = gaps
        for m in read_bag(damaged, report):
            if not known_type(m.msgtype):
                report.skipped += 1
                continue
            w.write(m.topic, m.msgtype, m.t_ns, m.data)
    return report
