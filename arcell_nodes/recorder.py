"""Recorder node: records topics as CDR bytes into a rosbag2 folder (rosbags; MCAP or sqlite3).

Services ``~/start`` / ``~/stop`` (std_srvs/Trigger); ``~/start`` writes to the ``output``
parameter (set it beforehand) or to runs/bags/session-<UTC time>. Subscriptions are raw
(no deserialisation) with the type resolved from the graph. On SIGINT/SIGTERM the bag is
closed; a SIGKILL loses at most ``flush_period_s``. With ``standby`` (a second recorder process beside it), the
recorder that does not hold the bag's writer lock buffers and takes over when the writer dies
(arcell.recording.standby). Diagnostics on /diagnostics count,
per topic, what was received, recorded (by this writer; "in bag": every split of the session) and
reported lost by the middleware.
"""

from __future__ import annotations

import importlib
import os
import sys
import time
from collections import Counter
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile
from std_srvs.srv import Trigger

from arcell.recording.bag import STATE_KEY, BagWriter, bag_info, known_type, read_metadata, typestore
from arcell.recording.recorder import (
    RecorderParams,
    bag_compression,
    default_output,
    resume_target,
    write_state,
)
from arcell.recording.standby import RingBuffer, WriterLock, lock_holder, take_over, writer_alive
from arcell_msgs_py import names
from arcell_msgs_py.diagnostics import WARN, Status, diagnostics_to_msg
from arcell_msgs_py.params import ParamBinding
from arcell_msgs_py.stamps import header
from arcell_nodes._main import run_node

PARAMS_CLASS = RecorderParams
STOP_REQUEST = "stop.request"  # a standby asked to stop: the writer closes the bag when it sees this
STOP_WAIT_S = 10.0
LOOKUP_S = 0.5  # how often a standby with no known session looks for one


def message_class(msgtype: str):
    """The rclpy message class of 'pkg/msg/Type'; ImportError/AttributeError if not installed."""
    pkg, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def rss_mb() -> float:
    """Current resident set size of this process (MiB)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class RecorderNode(Node):
    def __init__(self):
        super().__init__(names.RECORDER)
        self.binding = ParamBinding(self, RecorderParams)
        self._bag: BagWriter | None = None
        self._subs: dict[str, tuple[object, str]] = {}  # topic -> (subscription, msgtype)
        self._warned: set[str] = set()
        self.received: Counter[str] = Counter()  # while recording
        self.lost: Counter[str] = Counter()  # middleware-reported losses
        self.failed: Counter[str] = Counter()  # bag write errors
        self.create_service(Trigger, "~/start", self._on_start)
        self.create_service(Trigger, "~/stop", self._on_stop)
        self._diag_pub = self.create_publisher(DiagnosticArray, names.SIM_DIAGNOSTICS, 10)
        p = self.binding.params
        self._lock: WriterLock | None = None
        self._target: Path | None = None  # the session a standby watches
        self._next_lookup = 0.0
        self._buffer = RingBuffer(p.standby_buffer_s, int(p.standby_buffer_mb * 2**20)) if p.standby else None
        self.create_timer(p.discovery_period_s, self._discover)
        self.create_timer(min(p.flush_period_s, 0.5), self._flush)
        self.create_timer(p.diagnostics_period_s, self._publish_diagnostics)
        if p.standby:
            self.create_timer(0.05, self._watch)
        self._discover()
        resume = resume_target(p)
        if resume is not None and p.standby and writer_alive(resume):
            self.get_logger().info(f"standing by: {lock_holder(resume)} records {resume}")
        elif resume is not None:  # this recorder restarts after a kill: carry on with its session
            ok, why = self.start(str(resume), resume=True)
            if not ok:
                raise RuntimeError(why)
        elif p.autostart:
            ok, why = self.start()
            if not ok:
                raise RuntimeError(why)

    # --- recording ---
    def start(self, output: str | None = None, resume: bool = False) -> tuple[bool, str]:
        if self._bag is not None:
            return False, f"already recording to {self._bag.path}"
        p = self.binding.params
        path = Path(output or p.output) if (output or p.output) else default_output()
        if p.standby and resume_target(p) is not None and writer_alive(resume_target(p)) and not resume:
            target = resume_target(p)
            return False, f"already recording to {target} (by {lock_holder(target)})"
        lock = WriterLock(path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            if resume and not lock.try_acquire(self.get_name()):
                return False, f"cannot resume {path}: {lock_holder(path)} still writes it"
            if resume and ((read_metadata(path) or {}).get("custom_data") or {}).get(STATE_KEY) != "recording":
                lock.release()  # its writer closed it between our look and the lock
                return False, f"{path} was closed by its writer"
            bag = BagWriter(path, p.storage, p.flush_period_s, bag_compression(p), resume=resume)
            bag.open(now_ns=self.get_clock().now().nanoseconds)
            if not lock.try_acquire(self.get_name()):  # a new bag: nobody else can know it yet
                bag.close()
                return False, f"cannot lock {path}: {lock_holder(path)} writes it"
            for topic, (_, msgtype) in self._subs.items():
                bag.add_topic(topic, msgtype)
            taken = take_over(bag, self._buffer, self.get_name()) if resume and self._buffer else None
        except Exception as exc:  # exists already, unwritable, a damaged bag to resume, ...
            lock.release()
            return False, f"cannot record to {path}: {exc}"
        self._lock = lock
        self.received.clear()
        self.lost.clear()
        self.failed.clear()
        self._bag = bag
        try:
            write_state(p.state_file, path)
        except OSError as exc:  # recording works; only a restart would not find this bag
            self.get_logger().error(f"cannot write state_file {p.state_file}: {exc}")
        if resume:
            gap = bag.gaps[-1]["gap_s"] if bag.gaps else 0.0
            took = (f"; took over with {taken.written} buffered message(s) ({taken.duplicates} already in "
                    f"the bag)") if taken else ""
            self.get_logger().warning(f"resumed recording to {path} (split {bag.splits - 1}) after a gap of "
                                      f"{gap:.2f} s{took}")
        else:
            self.get_logger().info(f"recording {len(p.topics)} topic(s) to {path} ({p.storage}, "
                                   f"compression {bag.compression})")
        return True, str(path)

    def stop(self) -> tuple[bool, str]:
        bag, self._bag = self._bag, None
        if bag is None:
            return False, "not recording"
        try:
            bag.close()
        except Exception as exc:
            return False, f"closing {bag.path} failed: {exc}"
        finally:
            if self._lock is not None:
                self._lock.release()
                self._lock = None
        (bag.path / STOP_REQUEST).unlink(missing_ok=True)
        write_state(self.binding.params.state_file, None)
        total = bag.total_counts
        counts = ", ".join(f"{t}: {n}" for t, n in sorted(total.items()))
        text = f"recorded {sum(total.values())} message(s) to {bag.path} ({counts})"
        if bag.gaps:
            text += (f"; {len(bag.gaps)} gap(s) from recorder restarts: "
                     + ", ".join(f"{g['gap_s']:.2f} s" for g in bag.gaps))
        self.get_logger().info(text)
        return True, text

    def _on_start(self, request, response):
        response.success, response.message = self.start()
        return response

    def _on_stop(self, request, response):
        if self._bag is None and self._buffer is not None:
            response.success, response.message = self._stop_other()
        else:
            response.success, response.message = self.stop()
        return response

    # --- hot standby ---
    def _watch(self) -> None:
        """Standby: take the session over when its writer died; writer: honour a standby's stop request."""
        if self._bag is not None:
            if (self._bag.path / STOP_REQUEST).exists():
                ok, text = self.stop()
                (self.get_logger().info if ok else self.get_logger().error)(f"stop asked through the standby: {text}")
            return
        # While the session's writer lives only its lock is probed (cheap); metadata.yaml and the state
        # file are parsed at most every LOOKUP_S while no session is known, and at once when its writer died.
        if self._target is not None and writer_alive(self._target):
            return
        now = time.monotonic()
        if self._target is None and now < self._next_lookup:
            return
        self._next_lookup = now + LOOKUP_S
        target = self._target = resume_target(self.binding.params)
        if target is None or writer_alive(target):
            return
        self._target = None
        ok, why = self.start(str(target), resume=True)
        if not ok:
            self.get_logger().error(f"taking over {target} failed: {why}")

    def _stop_other(self) -> tuple[bool, str]:
        """~/stop on the standby: ask the writer (through a file in the bag) to close, wait until it has."""
        target = resume_target(self.binding.params)
        if target is None:
            return False, "not recording"
        (target / STOP_REQUEST).touch()
        deadline = time.monotonic() + STOP_WAIT_S
        while time.monotonic() < deadline:
            if not writer_alive(target) and resume_target(self.binding.params) is not None:
                # the writer died and this standby, busy here, has not taken over yet: do it, then stop
                (target / STOP_REQUEST).unlink(missing_ok=True)
                ok, why = self.start(str(target), resume=True)
                return self.stop() if ok else (False, why)
            meta = read_metadata(target) or {}
            if (meta.get("custom_data") or {}).get(STATE_KEY) == "closed" and not writer_alive(target):
                info = bag_info(target)
                counts = ", ".join(f"{t}: {n}" for t, n in sorted(info.counts.items()))
                text = f"recorded {info.messages} message(s) to {target} ({counts})"
                if info.gaps:
                    text += (f"; {len(info.gaps)} gap(s) from recorder restarts: "
                             + ", ".join(f"{g.get('gap_s', 0):.2f} s" for g in info.gaps))
                return True, text
            time.sleep(0.05)
        return False, f"{lock_holder(target)} did not close {target} within {STOP_WAIT_S:.0f} s"

    def _write(self, topic: str, msgtype: str, data: bytes) -> None:
        bag = self._bag
        if bag is None:
            if self._buffer is not None:
                self._buffer.append(topic, msgtype, self.get_clock().now().nanoseconds, data)
            return
        self.received[topic] += 1
        try:
            bag.write(topic, msgtype, self.get_clock().now().nanoseconds, data)
        except Exception as exc:  # a bad write must not stop the recording
            self.failed[topic] += 1
            if self.failed[topic] == 1:
                self.get_logger().error(f"writing {topic} failed: {exc}")

    def _flush(self) -> None:
        if self._bag is not None:
            try:
                self._bag.flush()
            except Exception as exc:
                self.get_logger().error(f"flushing {self._bag.path} failed: {exc}")

    # --- generic subscriptions ---
    def _discover(self) -> None:
        wanted = set(self.binding.params.topics)
        for topic in list(self._subs):
            if topic not in wanted:
                self.destroy_subscription(self._subs.pop(topic)[0])
        graph = dict(self.get_topic_names_and_types())
        for topic in sorted(wanted - set(self._subs)):
            types = graph.get(topic)
            if not types:
                continue
            msgtype = types[0]
            if len(types) > 1 and topic not in self._warned:
                self.get_logger().warning(f"{topic} has several types {types}; recording {msgtype}")
            try:
                cls = message_class(msgtype)
                if not known_type(msgtype):
                    raise ValueError("not in the ROS 2 Jazzy typestore")
            except (ImportError, AttributeError, ValueError) as exc:
                if topic not in self._warned:
                    self._warned.add(topic)
                    self.get_logger().warning(f"cannot record {topic} [{msgtype}]: {exc}")
                continue
            self._subs[topic] = (self._subscribe(topic, msgtype, cls), msgtype)
            if self._bag is not None:
                self._bag.add_topic(topic, msgtype)
            self.get_logger().info(f"subscribed {topic} [{msgtype}]")

    def _subscribe(self, topic: str, msgtype: str, cls):
        qos = names.QOS_RECORD
        # Latched publishers keep their last message for late joiners: ask for it.
        infos = self.get_publishers_info_by_topic(topic)
        if infos and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos):
            qos = QoSProfile(history=qos.history, depth=qos.depth, reliability=qos.reliability,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)

        def on_lost(status, topic=topic):
            self.lost[topic] += int(status.total_count_change)

        def on_msg(data: bytes, topic=topic, msgtype=msgtype):
            self._write(topic, msgtype, data)

        events = SubscriptionEventCallbacks(message_lost=on_lost)
        try:
            return self.create_subscription(cls, topic, on_msg, qos, raw=True, event_callbacks=events)
        except Exception:  # message_lost unsupported by this rmw
            return self.create_subscription(cls, topic, on_msg, qos, raw=True)

    # --- diagnostics ---
    def _publish_diagnostics(self) -> None:
        bag = self._bag
        values = {"recording": str(bag is not None), "output": str(bag.path) if bag else "",
                  "subscribed": str(len(self._subs)),
                  "rss_mb": f"{rss_mb():.1f}"}
        if bag is not None:
            values["recorded_total"] = str(bag.message_count)
            values["bytes"] = str(bag.bytes)
        in_bag = bag.total_counts if bag else {}
        for topic in sorted(self._subs):
            rec = bag.counts[topic] if bag else 0
            values[f"{topic} received"] = str(self.received[topic])
            values[f"{topic} recorded"] = str(rec)  # by this writer
            values[f"{topic} in bag"] = str(in_bag.get(topic, 0))  # every split of the session
            values[f"{topic} lost"] = str(self.lost[topic])
        missing = sorted(set(self.binding.params.topics) - set(self._subs))
        values["not_yet_seen"] = " ".join(missing)
        dropped = sum(self.lost.values()) + sum(self.failed.values())
        level = WARN if dropped else 0
        idle = "standby" if self._buffer is not None else "idle"
        message = f"{dropped} message(s) dropped" if dropped else ("recording" if bag else idle)
        status = Status(names.RECORDER, level, message, hardware_id=names.RECORDER, values=values)
        self._diag_pub.publish(diagnostics_to_msg([status], header("", self.get_clock().now().nanoseconds)))

    def destroy_node(self):
        if self._bag is not None:
            ok, text = self.stop()
            (self.get_logger().info if ok else self.get_logger().error)(text)
        return super().destroy_node()


def prepare(argv: list[str]) -> None:
    """Called by a spare (arcell_nodes.__main__) before it waits: build the Jazzy typestore now (0.5-1 s
    at load 10-20, which a restarted recorder otherwise spent in its first _discover or resume)."""
    typestore()


def main(args=None):
    return run_node(RecorderNode, names.RECORDER, args, start_errors=(ValueError, RuntimeError), exit_code=1)


if __name__ == "__main__":
    sys.exit(main())
