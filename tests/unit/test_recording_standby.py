"""Hot-standby recording core: writer lock, ring buffer bounds, takeover dedup and gap metadata."""

from __future__ import annotations

import multiprocessing as mp

from arcell.recording.bag import BagWriter, bag_info, read_bag, read_metadata
from arcell.recording.standby import RingBuffer, WriterLock, lock_holder, take_over, writer_alive

TYPE = "std_msgs/msg/String"


def cdr(text: str) -> bytes:
    body = text.encode() + b"\0"
    n = len(body)
    return b"\x00\x01\x00\x00" + n.to_bytes(4, "little") + body + b"\0" * (-n % 4)


def _hold(path, ready, done):
    lock = WriterLock(path)
    assert lock.try_acquire("other")
    ready.set()
    done.wait(10)


def test_lock_excludes_a_second_process_and_is_freed_when_it_dies(tmp_path):
    ctx = mp.get_context("fork")
    ready, done = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold, args=(tmp_path, ready, done))
    p.start()
    assert ready.wait(10)
    assert writer_alive(tmp_path)
    assert lock_holder(tmp_path) == "other"
    assert not WriterLock(tmp_path).try_acquire("me")
    p.kill()  # SIGKILL: the kernel drops the flock
    p.join()
    mine = WriterLock(tmp_path)
    assert mine.try_acquire("me") and lock_holder(tmp_path) == "me"
    mine.release()
    assert not writer_alive(tmp_path)


def test_ring_buffer_bounded_by_seconds_and_bytes():
    b = RingBuffer(max_s=1.0, max_bytes=10_000)
    for i in range(100):  # 10 ms apart: 1.0 s holds 101 stamps, so all 100 stay
        b.append("/t", TYPE, i * 10_000_000, b"x" * 10)
    assert len(b) == 100 and b.bytes == 1000
    for i in range(100, 300):
        b.append("/t", TYPE, i * 10_000_000, b"x" * 10)
    assert len(b) == 101 and b.oldest_ns == 199 * 10_000_000  # newest - oldest <= 1 s
    assert b.dropped == 0
    small = RingBuffer(max_s=10.0, max_bytes=100)
    for i in range(50):
        small.append("/t", TYPE, i, b"y" * 10)
    assert len(small) == 10 and small.bytes == 100 and small.dropped == 40


def test_takeover_writes_only_what_the_dead_writer_lacked(tmp_path):
    bag = tmp_path / "bag"
    ms = 1_000_000
    primary = BagWriter(bag, flush_period_s=1e9).open(now_ns=0)
    for i in range(50):  # durable: ticks 0..49 (the primary received each at i ms + 3 ms)
        primary.write("/tick", TYPE, i * 10 * ms + 3 * ms, cdr(str(i)))
    primary.flush()
    for i in range(50, 60):  # written, never checkpointed: lost with the primary
        primary.write("/tick", TYPE, i * 10 * ms + 3 * ms, cdr(str(i)))
    del primary  # SIGKILL stand-in: no close, the file holds the last checkpoint
    buf = RingBuffer(max_s=0.5, max_bytes=1 << 20)
    for i in range(30, 70):  # the standby saw 30..69 (its own receive times)
        buf.append("/tick", TYPE, i * 10 * ms, cdr(str(i)))
    w = BagWriter(bag, flush_period_s=1e9, resume=True).open(now_ns=700 * ms)
    t = take_over(w, buf, "recorder_standby")
    assert (t.written, t.duplicates, t.gap_s) == (20, 20, 0.0)
    w.close()
    ticks = sorted(int(bytes(m.data[8:]).rstrip(b"\0")) for m in read_bag(bag))
    assert ticks == list(range(70))  # nothing lost, nothing twice
    gap = bag_info(bag).gaps[-1]
    assert gap["takeover"] == "recorder_standby" and gap["from_buffer"] == 20 and gap["deduplicated"] == 20
    assert read_metadata(bag)["message_count"] == 70
    assert "standby recorder_standby took over: 20 message(s) from its buffer, 20 already in the bag" \
        in bag_info(bag).describe()


def test_takeover_records_the_uncovered_gap(tmp_path):
    bag = tmp_path / "bag"
    ms = 1_000_000
    with BagWriter(bag) as w:
        w.write("/tick", TYPE, 100 * ms, cdr("0"))
    buf = RingBuffer(max_s=10.0, max_bytes=1 << 20)
    buf.append("/tick", TYPE, 600 * ms, cdr("50"))  # the buffer starts 0.5 s after the last durable one
    w = BagWriter(bag, resume=True).open(now_ns=700 * ms)
    t = take_over(w, buf, "standby")
    w.close()
    assert t.written == 1 and t.gap_s == 0.5 and bag_info(bag).gaps[-1]["gap_s"] == 0.5


def test_supervisor_adds_a_standby_twin_only_when_asked_as_params_recorder_yaml_does(tmp_path):
    import pytest
    import yaml

    from arcell.recording.recorder import RecorderParams
    from arcell.supervision import load_config, specs_from_config, with_recorder_standby

    specs = specs_from_config(load_config(), ["recorder"])
    # params/recorder.yaml asks for it (standby: true, the default since a recorder kill lost 1.2-4.3 s)
    assert [s.name for s in with_recorder_standby(specs, tmp_path / "default")] == ["recorder", "recorder_standby"]
    doc = yaml.safe_load(open(specs[0].params_file))
    doc["recorder"]["ros__parameters"]["standby"] = False
    off = tmp_path / "off.yaml"
    off.write_text(yaml.safe_dump(doc))
    from arcell.supervision.spec import replace

    assert [s.name for s in with_recorder_standby([replace(specs[0], params_file=str(off))], tmp_path)] == ["recorder"]
    doc["recorder"]["ros__parameters"]["standby"] = True
    pf = tmp_path / "recorder.yaml"
    pf.write_text(yaml.safe_dump(doc))
    rec = replace(specs[0], params_file=str(pf), ros_args=("-p", "output:=/x"))
    out = with_recorder_standby([rec], tmp_path / "run")
    assert [s.name for s in out] == ["recorder", "recorder_standby"]
    twin = out[1]
    assert twin.ros_args == rec.ros_args and twin.module_name == "arcell_nodes.recorder"
    assert "__node:=recorder_standby" in twin.command()
    # its parameters under its own node name (a params file is keyed by node name)
    assert yaml.safe_load(open(twin.params_file)) == {"recorder_standby": doc["recorder"]}
    assert twin.readiness.services == ("/recorder_standby/start", "/recorder_standby/stop")
    with pytest.raises(ValueError, match="standby_buffer_s"):
        RecorderParams(standby=True, flush_period_s=1.0, standby_buffer_s=1.0)
