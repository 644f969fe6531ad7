"""The recorder node in its own process: services, SIGINT/SIGTERM close the bag, SIGKILL loses ≤ ~1 s
and leaves a readable bag that a restarted recorder resumes."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
import yaml

from tests.ros.graph import call, start_node, wait_for

pytestmark = pytest.mark.ros

TOPICS = ["/rec_test/text", "/rec_test/image"]


def _params(tmp_path, **kw):
    p = {"topics": "[" + ",".join(TOPICS) + "]", "discovery_period_s": 0.2}
    p.update(kw)
    return p


def _publishers(node):
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    from arcell_msgs_py import names

    return (node.create_publisher(String, TOPICS[0], names.QOS_SENSOR),
            node.create_publisher(Image, TOPICS[1], names.QOS_SENSOR))


def _image(i: int):
    from arcell_msgs_py.images import image_to_msg
    from arcell_msgs_py.stamps import header

    img = np.full((48, 64, 3), i % 256, np.uint8)
    return image_to_msg(img, "rgb8", header("overhead_optical", 1_000_000_000 + i))


def _publish(node, pubs, n, rate_hz=50.0):
    """Publish n text + n image messages; the messages, per topic."""
    import rclpy
    from std_msgs.msg import String

    sent = {t: [] for t in TOPICS}
    for i in range(n):
        for topic, pub, msg in ((TOPICS[0], pubs[0], String(data=f"m{i}")), (TOPICS[1], pubs[1], _image(i))):
            pub.publish(msg)
            sent[topic].append(msg)
        rclpy.spin_once(node, timeout_sec=1.0 / rate_hz)
    return sent


def _wait_matched(node, pubs, timeout=20.0):
    assert wait_for(lambda: all(p.get_subscription_count() > 0 for p in pubs), timeout, node), \
        "recorder never subscribed"


def _recorder_diagnostics(node) -> list:
    """The recorder's diagnostic statuses, as they arrive (it counts per topic what it received and recorded)."""
    from diagnostic_msgs.msg import DiagnosticArray

    from arcell_msgs_py.diagnostics import diagnostics_from_msg

    diags = []
    node.create_subscription(DiagnosticArray, "/diagnostics",
                             lambda m: diags.extend(s for s in diagnostics_from_msg(m) if s.name == "recorder"), 10)
    return diags


def _wait_recorded(node, diags, n: int, timeout=30.0) -> bool:
    """Until the recorder reports n messages recorded on every test topic (not a fixed sleep: a loaded
    machine delivers late)."""
    def done():
        return any(all(d.values.get(f"{t} recorded") == str(n) for t in TOPICS) for d in diags)

    return wait_for(done, timeout, node)


def _stop_with(proc, sig, timeout=15.0) -> int:
    os.killpg(proc.pid, sig) if sig == signal.SIGKILL else proc.send_signal(sig)
    return proc.wait(timeout)


def same_message(wire: bytes, msg) -> bool:
    """What was recorded decodes to what was sent.

    Not a byte comparison with serialize_message: its alignment padding is uninitialised memory,
    while the middleware delivers (and rosbag2 records) zeroed padding and a 4-byte-aligned tail.
    """
    from rclpy.serialization import deserialize_message

    return deserialize_message(wire, type(msg)) == msg


def _assert_closed_bag(path, sent):
    """rosbags and the mcap reader both read it; metadata v9; every message as sent, in order."""
    from rosbags.rosbag2 import Reader

    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9
    with Reader(path) as reader:
        got = {t: [] for t in TOPICS}
        for conn, _, data in reader.messages():
            got[conn.topic].append(bytes(data))
    for t in TOPICS:
        assert len(got[t]) == len(sent[t]), t
        assert all(same_message(a, b) for a, b in zip(got[t], sent[t])), t
    mcaps = list(path.glob("*.mcap"))
    if mcaps:
        from mcap.reader import make_reader

        with open(mcaps[0], "rb") as f:
            r = make_reader(f)
            n = sum(1 for _ in r.iter_messages())
            assert r.get_header().profile == "ros2"
        assert n == sum(len(v) for v in sent.values())


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_signal_closes_bag_readable(ros_node, tmp_path, sig):
    bag = tmp_path / "bag"
    proc = start_node("recorder", tmp_path / "logs", "params/recorder.yaml",
                      _params(tmp_path, output=str(bag), autostart="true"))
    try:
        diags = _recorder_diagnostics(ros_node)
        pubs = _publishers(ros_node)
        _wait_matched(ros_node, pubs)
        time.sleep(0.5)  # discovery on the recorder side settles
        sent = _publish(ros_node, pubs, 40)
        assert _wait_recorded(ros_node, diags, 40), diags[-1:]  # the last ones arrived
        assert _stop_with(proc, sig) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert (bag / "metadata.yaml").exists()
    _assert_closed_bag(bag, sent)


def test_services_and_sqlite3(ros_node, tmp_path):
    from std_srvs.srv import Trigger

    bag = tmp_path / "bag_sqlite"
    proc = start_node("recorder", tmp_path / "logs", "params/recorder.yaml",
                      _params(tmp_path, output=str(bag), storage="sqlite3"))
    try:
        start = ros_node.create_client(Trigger, "/recorder/start")
        stop = ros_node.create_client(Trigger, "/recorder/stop")
        assert not call(ros_node, stop, Trigger.Request()).success  # not recording yet
        diags = _recorder_diagnostics(ros_node)
        pubs = _publishers(ros_node)
        _wait_matched(ros_node, pubs)
        r = call(ros_node, start, Trigger.Request())
        assert r.success, r.message
        assert not call(ros_node, start, Trigger.Request()).success  # already recording
        sent = _publish(ros_node, pubs, 20)
        # Diagnostics count, per topic, what arrived, what was written and what the middleware lost.
        assert _wait_recorded(ros_node, diags, 20), diags[-1:]
        last = [d for d in diags if all(d.values.get(f"{t} recorded") == "20" for t in TOPICS)][-1]
        assert last.values[f"{TOPICS[1]} received"] == "20" and last.values[f"{TOPICS[1]} lost"] == "0"
        assert last.values["recording"] == "True" and last.level == 0
        r = call(ros_node, stop, Trigger.Request())
        assert r.success and "40 message" in r.message, r.message
        # The same output again: refused with the reason, node keeps serving.
        r = call(ros_node, start, Trigger.Request())
        assert not r.success and "exists" in r.message
        assert call(ros_node, stop, Trigger.Request()).success is False
    finally:
        assert _stop_with(proc, signal.SIGINT) == 0
    assert list(bag.glob("*.db3"))
    _assert_closed_bag(bag, sent)


def test_sigkill_leaves_a_readable_bag_and_a_restart_resumes_it(ros_node, tmp_path):
    import rclpy
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader
    from std_msgs.msg import String

    from arcell.recording.bag import bag_info, bag_is_closed

    bag = tmp_path / "bag_killed"
    params = _params(tmp_path, output=str(bag), autostart="true", flush_period_s=0.5)
    proc = start_node("recorder", tmp_path / "logs", "params/recorder.yaml", params)
    try:
        pubs = _publishers(ros_node)
        _wait_matched(ros_node, pubs)
        time.sleep(0.5)
        sent_at = []  # (monotonic time, text) of each text message
        t_end = time.monotonic() + 3.0
        i = 0
        while time.monotonic() < t_end:
            msg = String(data=f"k{i}")
            pubs[0].publish(msg)
            pubs[1].publish(_image(i))
            sent_at.append((time.monotonic(), msg.data))
            i += 1
            rclpy.spin_once(ros_node, timeout_sec=1 / 30)
        killed_at = time.monotonic()
        assert _stop_with(proc, signal.SIGKILL) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
    # Readable as it is, by rosbags and the mcap reader: no repair needed.
    assert bag_is_closed(bag)
    with Reader(bag) as reader:
        got = {deserialize_message(bytes(d), String).data for c, _t, d in reader.messages() if c.topic == TOPICS[0]}
    must_have = [text for t, text in sent_at if t < killed_at - 1.5]  # flush period + delivery margin
    assert len(must_have) > 30
    assert all(text in got for text in must_have), (len(got), len(must_have))
    assert bag_info(bag).state == "recording"
    # The same recorder started again (as the supervisor restarts it) resumes into a new split.
    proc = start_node("recorder", tmp_path / "logs2", "params/recorder.yaml", params)
    new: set[str] = set()

    def split_has(n):
        from arcell.recording.bag import read_metadata

        files = (read_metadata(bag) or {}).get("files", [])
        return len(files) == 2 and files[1]["message_count"] >= n

    try:
        # Publish until the new split holds messages: the killed instance's subscription may stay
        # matched until its DDS lease ends, so when the new one matches is not known here.
        deadline = time.monotonic() + 30
        j = 0
        while time.monotonic() < deadline and not (j % 15 == 0 and split_has(20)):
            msg = String(data=f"n{j}")
            pubs[0].publish(msg)
            pubs[1].publish(_image(j))
            new.add(msg.data)
            j += 1
            rclpy.spin_once(ros_node, timeout_sec=1 / 30)
        assert split_has(20), "the restarted recorder recorded nothing"
        assert _stop_with(proc, signal.SIGINT) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    info = bag_info(bag)
    assert info.readable and info.state == "closed" and info.files == ["bag_killed.mcap", "bag_killed_1.mcap"]
    assert len(info.gaps) == 1 and info.gaps[0]["gap_s"] > 0
    with Reader(bag) as reader:
        texts = [deserialize_message(bytes(d), String).data for c, _t, d in reader.messages() if c.topic == TOPICS[0]]
    assert got <= set(texts) and set(texts) <= got | new, (set(texts) - got - new, got - set(texts))
    assert len(texts) == len(set(texts)) == info.counts[TOPICS[0]]
