"""Hot-standby recording with real processes: SIGKILL of the writing recorder loses nothing that the
standby's buffer holds, and the bag stays readable, each message once."""

from __future__ import annotations

import signal
import time

import pytest

from tests.ros.graph import start_node, wait_for
from tests.ros.test_recorder import TOPICS, _image, _params, _stop_with

pytestmark = pytest.mark.ros

FLUSH_S = 0.5
BUFFER_S = 3.0
RATE_HZ = 30.0


def _reliable_publishers(node):
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    from arcell_msgs_py import names

    # the recorders' own QoS (reliable, deep): what the middleware delivers is not in question here
    return (node.create_publisher(String, TOPICS[0], names.QOS_RECORD),
            node.create_publisher(Image, TOPICS[1], names.QOS_RECORD))


def _publish_for(node, pubs, seconds: float, prefix: str, first: int = 0) -> list[str]:
    """Text ``<prefix><i>`` and image i (its pixels and stamp from i) at RATE_HZ; i from ``first``, so two
    calls' images differ (identical payloads on one topic count as one message at a takeover)."""
    import rclpy
    from std_msgs.msg import String

    sent, i = [], first
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        pubs[0].publish(String(data=f"{prefix}{i}"))
        pubs[1].publish(_image(i))
        sent.append(f"{prefix}{i}")
        i += 1
        rclpy.spin_once(node, timeout_sec=1 / RATE_HZ)
    return sent


def _stop(node, service: str, timeout: float = 60.0):
    """Call ``service`` (Trigger), asking again every 3 s: a request sent before the new server matched is
    lost (the killed recorder's service may still be in the graph until its DDS lease ends)."""
    import rclpy
    from std_srvs.srv import Trigger

    client = node.create_client(Trigger, service)
    assert client.wait_for_service(timeout_sec=timeout)
    futures = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        futures.append(client.call_async(Trigger.Request()))
        t_next = time.monotonic() + 3.0
        while time.monotonic() < t_next:
            done = [f for f in futures if f.done()]
            if done:
                return done[0].result()
            rclpy.spin_once(node, timeout_sec=0.05)
    raise TimeoutError(f"{service} did not answer")


def test_standby_takes_over_a_killed_writer_without_loss(ros_node, tmp_path):
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader
    from std_msgs.msg import String

    from arcell.recording.bag import bag_info, bag_is_closed
    from arcell.recording.standby import lock_holder

    bag = tmp_path / "bag"
    common = dict(output=str(bag), flush_period_s=FLUSH_S, standby="true", standby_buffer_s=BUFFER_S)
    primary = start_node("recorder", tmp_path / "logs", "params/recorder.yaml",
                         _params(tmp_path, autostart="true", **common), name="recorder")
    standby = restarted = None
    try:
        pubs = _reliable_publishers(ros_node)
        assert wait_for(lambda: (bag / "metadata.yaml").exists(), 30, ros_node), "the writer never opened the bag"
        standby = start_node("recorder", tmp_path / "logs", "params/recorder.yaml",
                             _params(tmp_path, **common), name="recorder_standby")
        assert wait_for(lambda: all(p.get_subscription_count() >= 2 for p in pubs), 30, ros_node), \
            "both recorders never subscribed"
        time.sleep(0.5)
        before = _publish_for(ros_node, pubs, 3.0, "a")
        assert _stop_with(primary, signal.SIGKILL) == -signal.SIGKILL
        after = _publish_for(ros_node, pubs, 3.0, "b", first=100_000)
        assert wait_for(lambda: lock_holder(bag) == "recorder_standby", 10, ros_node), "no takeover"
        # the killed recorder comes back (as the supervisor restarts it): it stands by, and its ~/stop
        # has the writer close the bag
        restarted = start_node("recorder", tmp_path / "logs2", "params/recorder.yaml",
                               _params(tmp_path, **common), name="recorder")
        log = tmp_path / "logs2" / "recorder.log"
        assert wait_for(lambda: "standing by" in log.read_text(), 60, ros_node), "the restarted recorder did not stand by"
        answer = _stop(ros_node, "/recorder/stop")
        assert answer.success, answer.message
        assert standby.poll() is None and restarted.poll() is None  # both keep serving
    finally:
        for p in (primary, standby, restarted):
            if p is not None and p.poll() is None:
                _stop_with(p, signal.SIGINT)
    assert bag_is_closed(bag)
    info = bag_info(bag)
    assert info.state == "closed" and len(info.files) == 2
    gap = info.gaps[-1]
    assert gap["takeover"] == "recorder_standby" and gap["gap_s"] == 0.0
    with Reader(bag) as reader:
        texts = [deserialize_message(bytes(d), String).data for c, _t, d in reader.messages() if c.topic == TOPICS[0]]
    assert len(texts) == len(set(texts)) == info.counts[TOPICS[0]], "a message recorded twice"
    # The writer made durable all but its last <= FLUSH_S (+ one 50 ms lock poll); the standby held the last
    # BUFFER_S > FLUSH_S + 0.05 s of what it received, over reliable subscriptions: nothing may be missing.
    missing = [t for t in before + after if t not in set(texts)]
    assert not missing, (len(missing), missing[:10])
    assert info.counts[TOPICS[1]] == len(texts)  # the images likewise, once each
