"""Bag writer/reader without a ROS graph: byte-exact round trips, truncation and corruption recovery."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image
from std_msgs.msg import String

from arcell.recording.bag import (
    BagMessage,
    BagWriter,
    ReadReport,
    bag_info,
    bag_is_closed,
    read_bag,
    repair_bag,
    write_bag,
)
from arcell.recording.recorder import DEFAULT_TOPICS, RecorderParams
from arcell_msgs_py.images import image_to_msg
from arcell_msgs_py.stamps import header


def _messages(n=20):
    out = []
    for i in range(n):
        img = image_to_msg(np.full((12, 16, 3), i, np.uint8), "rgb8", header("cam", i))
        out.append(BagMessage("/t/text", "std_msgs/msg/String", 1000 + 2 * i, serialize_message(String(data=f"m{i}"))))
        out.append(BagMessage("/t/image", "sensor_msgs/msg/Image", 1001 + 2 * i, serialize_message(img)))
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip_byte_exact_metadata_v9(tmp_path, storage):
    msgs = _messages()
    counts = write_bag(tmp_path / "b", msgs, storage)
    assert counts == {"/t/text": 20, "/t/image": 20}
    meta = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == storage and meta["message_count"] == 40
    report = ReadReport()
    back = list(read_bag(tmp_path / "b", report))
    assert report.closed and not report.truncated and report.skipped == 0
    assert back == msgs  # topic, type, time and bytes
    assert deserialize_message(back[1].data, Image).data[0] == 0


def test_mcap_reader_reads_it(tmp_path):
    from mcap.reader import make_reader

    msgs = _messages(5)
    write_bag(tmp_path / "b", msgs)
    with open(tmp_path / "b" / "b.mcap", "rb") as f:
        r = make_reader(f)
        got = [(ch.topic, sch.name, m.data) for sch, ch, m in r.iter_messages()]
    assert got == [(m.topic, m.msgtype, m.data) for m in msgs]


def test_topics_filter_and_unknown_type(tmp_path):
    write_bag(tmp_path / "b", _messages(3))
    assert {m.topic for m in read_bag(tmp_path / "b", topics=["/t/text"])} == {"/t/text"}
    with BagWriter(tmp_path / "c") as w, pytest.raises(ValueError, match="typestore"):
        w.write("/x", "nope_msgs/msg/Nope", 1, b"")
    with pytest.raises(ValueError):
        BagWriter(tmp_path / "d", storage="rosbag1")


def _write_chunked(path, n: int = 30) -> None:
    """n messages, a chunk flushed every 10."""
    with BagWriter(path, flush_period_s=100.0) as w:
        for i, m in enumerate(_messages(n)):
            w.write(m.topic, m.msgtype, m.t_ns, m.data)
            if i % 10 == 9:
                w.flush()


def test_truncated_mcap_keeps_complete_chunks(tmp_path):
    path = tmp_path / "b"
    _write_chunked(path)
    data = (path / "b.mcap").read_bytes()
    (path / "metadata.yaml").unlink()
    # Cut inside the summary and then inside the 4th chunk: what was flushed before survives.
    for cut, at_least in ((len(data) - 50, 60), (len(data) // 2, 20)):
        (path / "b.mcap").write_bytes(data[:cut])
        report = ReadReport()
        got = list(read_bag(path, report))
        assert report.truncated and not report.closed
        assert len(got) >= at_least and got == _messages(30)[: len(got)]
        assert len(got) % 10 == 0  # whole chunks only


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_corrupt_chunk_skipped_and_counted(tmp_path, compression):
    path = tmp_path / "b"
    with BagWriter(path, flush_period_s=100.0, compression=compression) as w:
        for i, m in enumerate(_messages(30)):
            w.write(m.topic, m.msgtype, m.t_ns, m.data)
            if i % 20 == 19:
                w.flush()
    from mcap.reader import make_reader

    with open(path / "b.mcap", "rb") as f:
        chunks = sorted(c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes)
    assert len(chunks) == 3
    raw = bytearray((path / "b.mcap").read_bytes())
    # Overwrite the start of the 2nd chunk's records: the first inner record header when
    # uncompressed (records start 49 bytes in), the zstd frame header when compressed (53 + 8 bytes in).
    at = chunks[1] + (49 if compression == "none" else 61)
    raw[at: at + 9] = b"\xff" * 9
    (path / "b.mcap").write_bytes(bytes(raw))
    report = ReadReport()
    got = list(read_bag(path, report))  # never raises
    assert report.skipped == 1 and not report.closed and report.errors
    everything = _messages(30)
    assert got == everything[:20] + everything[40:]  # the 2nd chunk's 20 messages are gone


def test_garbage_and_empty_bags_never_raise(tmp_path):
    (tmp_path / "g").mkdir()
    (tmp_path / "g" / "g.mcap").write_bytes(b"not an mcap at all" * 100)
    report = ReadReport()
    assert list(read_bag(tmp_path / "g", report)) == [] and report.errors
    (tmp_path / "e").mkdir()
    report = ReadReport()
    assert list(read_bag(tmp_path / "e", report)) == [] and report.errors
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "s.db3").write_bytes(b"\0" * 4096)
    report = ReadReport()
    assert list(read_bag(tmp_path / "s", report)) == []
    with pytest.raises(FileNotFoundError):
        list(read_bag(tmp_path / "missing"))


_KILLED_WRITER = """
import sys, time
from arcell.recording.bag import BagWriter
from rclpy.serialization import serialize_message
from std_msgs.msg import String
w = BagWriter(sys.argv[1], sys.argv[2], flush_period_s=0.3).open()
i = 0
while True:
    w.write('/t', 'std_msgs/msg/String', time.time_ns(), serialize_message(String(data=str(i))))
    print(i, time.time_ns(), flush=True)
    i += 1
    time.sleep(0.005)
"""


def _run_and_kill(path, storage, run_s=1.5):
    """Start the writer script, SIGKILL it after ``run_s`` of writing; {index: time_ns} it wrote."""
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path), storage],
                            stdout=subprocess.PIPE, text=True)
    # kill once it has been writing for run_s (its start-up time varies with the machine's load)
    written: dict[int, int] = {}
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        parts = proc.stdout.readline().split()
        if len(parts) == 2:
            written[int(parts[0])] = int(parts[1])
            if max(written.values()) - min(written.values()) > run_s * 1e9:
                break
    proc.kill()
    proc.wait()
    for line in proc.stdout.read().splitlines():  # what it printed before the kill landed
        parts = line.split()
        if len(parts) == 2 and len(parts[1]) == 19:  # a whole time_ns, not a line cut short
            written[int(parts[0])] = int(parts[1])
    return written


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_sigkill_leaves_a_readable_bag_losing_only_the_unflushed_tail(tmp_path, storage):
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    path = tmp_path / "k"
    written = _run_and_kill(path, storage)
    last_ns = max(written.values())
    # rosbags opens it as it is: metadata.yaml was written at start and at every flush, and the
    # MCAP file got its summary and footer at every flush.
    assert bag_is_closed(path)
    with Reader(path) as reader:
        got = {int(deserialize_message(bytes(d), String).data) for _c, _t, d in reader.messages()}
    older = [i for i, t in written.items() if t < last_ns - 600_000_000]  # 2 x flush period
    assert older and set(older) <= got
    if storage == "mcap":
        with open(path / "k.mcap", "rb") as f:
            assert sum(1 for _ in make_reader(f).iter_messages()) == len(got)
    info = bag_info(path)
    assert info.readable and info.state == "recording" and info.counts["/t"] == len(got)
    rep = repair_bag(path)  # readable: only marked closed
    assert rep.messages == 0 and bag_info(path).state == "closed"


def test_repair_rebuilds_a_cut_short_bag(tmp_path):
    path = tmp_path / "k"
    _write_chunked(path)
    data = (path / "k.mcap").read_bytes()
    (path / "k.mcap").write_bytes(data[: len(data) - 50])  # no footer
    (path / "metadata.yaml").unlink()
    assert not bag_is_closed(path) and not bag_info(path).readable
    rep = repair_bag(path)
    assert bag_is_closed(path) and rep.messages == 60 and (tmp_path / "k.damaged").exists()
    assert list(read_bag(path)) == _messages(30)
    assert repair_bag(path).messages == 0  # closed: left alone


def test_resume_appends_a_split_and_records_the_gap(tmp_path):
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    path = tmp_path / "k"
    written = _run_and_kill(path, "mcap", run_s=0.8)
    before = bag_info(path).counts["/t"]
    assert before >= 1
    # A killed writer's last chunk may be cut short too: the resume rewrites it first.
    raw = (path / "k.mcap").read_bytes()
    (path / "k.mcap").write_bytes(raw[:-10])
    resumed_ns = max(written.values()) + 2_000_000_000
    with BagWriter(path, resume=True).open(now_ns=resumed_ns) as w:
        for i in range(5):
            w.write("/t", "std_msgs/msg/String", resumed_ns + i, serialize_message(String(data=str(10_000 + i))))
    info = bag_info(path)
    assert info.files == ["k.mcap", "k_1.mcap"] and info.state == "closed" and info.readable
    assert len(info.gaps) == 1 and info.gaps[0]["split"] == 1 and info.gaps[0]["resumed_ns"] == resumed_ns
    assert info.gaps[0]["gap_s"] >= 2.0
    with Reader(path) as reader:
        got = [int(deserialize_message(bytes(d), String).data) for _c, _t, d in reader.messages()]
    assert got[-5:] == list(range(10_000, 10_005)) and len(got) == info.counts["/t"]
    assert len(got) >= before - 1 + 5  # at most the cut-short chunk is gone
    with open(path / "k_1.mcap", "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == 5
    with pytest.raises(FileExistsError):
        BagWriter(path).open()  # without resume an existing bag is never touched


def test_images_are_compressed(tmp_path):
    rng = np.random.default_rng(0)
    scene = np.zeros((120, 160, 3), np.uint8)
    scene[40:80, 50:110] = (200, 30, 30)  # flat regions, like a rendered scene
    msgs = []
    for i in range(20):
        img = scene.copy()
        img[rng.integers(0, 120), :] = i
        msgs.append(BagMessage("/img", "sensor_msgs/msg/Image", i, serialize_message(
            image_to_msg(img, "rgb8", header("cam", i)))))
    sizes = {}
    for comp in ("none", "zstd"):
        with BagWriter(tmp_path / comp, compression=comp) as w:
            for m in msgs:
                w.write(m.topic, m.msgtype, m.t_ns, m.data)
        sizes[comp] = (tmp_path / comp / f"{comp}.mcap").stat().st_size
        assert list(read_bag(tmp_path / comp)) == msgs  # lossless
    assert sizes["zstd"] < sizes["none"] / 10
    with pytest.raises(ValueError, match="sqlite3"):
        BagWriter(tmp_path / "s", storage="sqlite3", compression="zstd")


def test_recorder_params_defaults_match_names():
    from arcell_msgs_py import names

    expected = {names.image_topic("overhead"), names.camera_info_topic("overhead"),
                names.image_topic("hand_eye"), names.camera_info_topic("hand_eye"), names.JOINT_STATES,
                names.ANNOTATIONS, names.MASKED_IMAGE, names.GT_PART_POSES, names.PART_IDS,
                names.CLOCK, names.SIM_DIAGNOSTICS, names.COLLECTION_PROGRESS}
    assert set(DEFAULT_TOPICS) == expected
    for bad in ({"storage": "bag1"}, {"compression": "lz5"}, {"flush_period_s": 0.0}, {"topics": ("relative",)}, {"topics": ("/a", "/a")}):
        with pytest.raises(ValueError):
            RecorderParams(**bad)
