"""Recorder throughput: 30 Hz 640x480 rgb8 through the real recorder node; dropped messages and RSS.

`arcell bench record [--seconds 120] [--rate 30] [--storage mcap] [--json OUT]`
Publishes from this process, the recorder runs in its own process; afterwards the
bag is read back and published vs recorded counted per topic. RSS of the recorder
is sampled from /proc every few seconds (flat memory: the bag is streamed to disk).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TOPIC = "/bench_record/image_raw"
INFO_TOPIC = "/bench_record/camera_info"


def _rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return float("nan")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench record", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0, help="how long to publish (default 120)")
    ap.add_argument("--rate", type=float, default=30.0, help="image rate in Hz (default 30)")
    ap.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"))
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)

    import rclpy
    from sensor_msgs.msg import CameraInfo

    from arcell.recording.bag import ReadReport, read_bag
    from arcell_msgs_py import names
    from arcell_msgs_py.images import image_to_msg
    from arcell_msgs_py.stamps import header

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(200 + os.getpid() % 30))
    tmp = Path(tempfile.mkdtemp(prefix="arcell-bench-record-"))
    bag = tmp / "bag"
    cmd = [sys.executable, "-m", "arcell_nodes.recorder", "--ros-args",
           "--params-file", str(REPO / "params" / "recorder.yaml"),
           "-p", f"topics:=[{TOPIC},{INFO_TOPIC}]", "-p", f"output:={bag}",
           "-p", f"storage:={args.storage}", "-p", "autostart:=true", "-p", "discovery_period_s:=0.2"]
    log = open(tmp / "recorder.log", "w")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy(), cwd=REPO,
                            start_new_session=True)
    rclpy.init()
    node = rclpy.create_node("bench_record_publisher")
    pub = node.create_publisher(type(image_to_msg(np.zeros((1, 1, 3), np.uint8), "rgb8", header("", 0))),
                                TOPIC, names.QOS_SENSOR)
    info_pub = node.create_publisher(CameraInfo, INFO_TOPIC, names.QOS_SENSOR)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(4)]
    published = 0
    rss: list[tuple[float, float]] = []
    late = 0
    try:
        deadline = time.monotonic() + 30
        while pub.get_subscription_count() == 0 or info_pub.get_subscription_count() == 0:
            rclpy.spin_once(node, timeout_sec=0.05)
            if time.monotonic() > deadline or proc.poll() is not None:
                print(f"recorder did not subscribe; log: {tmp / 'recorder.log'}", file=sys.stderr)
                return 1
        time.sleep(0.5)
        period = 1.0 / args.rate
        t0 = time.monotonic()
        next_rss = t0
        n_total = int(round(args.seconds * args.rate))
        for i in range(n_total):
            t_due = t0 + i * period
            now = time.monotonic()
            if now < t_due:
                rclpy.spin_once(node, timeout_sec=0)
                time.sleep(max(0.0, t_due - time.monotonic()))
            elif now - t_due > period:
                late += 1
            msg = image_to_msg(frames[i % len(frames)], "rgb8", header("bench_optical", time.time_ns()))
            pub.publish(msg)
            info_pub.publish(CameraInfo(header=msg.header, width=640, height=480))
            published += 1
            if time.monotonic() >= next_rss:
                rss.append((time.monotonic() - t0, _rss_mb(proc.pid)))
                print(f"  t={rss[-1][0]:6.1f} s  published={published:5d}  recorder RSS {rss[-1][1]:7.1f} MiB",
                      flush=True)
                next_rss += max(1.0, args.seconds / 12)
        wall = time.monotonic() - t0
        time.sleep(2.0)  # the last messages arrive
        rss.append((time.monotonic() - t0, _rss_mb(proc.pid)))
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
        node.destroy_node()
        rclpy.try_shutdown()
    report = ReadReport()
    counts = {TOPIC: 0, INFO_TOPIC: 0}
    size = 0
    for m in read_bag(bag, report):
        counts[m.topic] = counts.get(m.topic, 0) + 1
        size += len(m.data)
    dropped = {t: published - n for t, n in counts.items()}
    steady = [r for t, r in rss if t > min(5.0, args.seconds / 4)]
    growth = (max(steady) - min(steady)) if len(steady) >= 2 else 0.0
    figures = {
        "seconds": round(wall, 2), "rate_hz_target": args.rate, "rate_hz_achieved": round(published / wall, 2),
        "storage": args.storage, "published_per_topic": published, "recorded": counts, "dropped": dropped,
        "publisher_late_frames": late, "bag_closed": report.closed, "recorder_exit": rc,
        "bag_mib": round(size / 2**20, 1), "throughput_mib_s": round(size / 2**20 / wall, 1),
        "recorder_rss_mib": [[round(t, 1), round(r, 1)] for t, r in rss],
        "rss_growth_after_warmup_mib": round(growth, 1),
    }
    print(f"published {published} images + {published} camera_info at {figures['rate_hz_achieved']} Hz "
          f"over {wall:.1f} s ({args.storage})")
    for t in counts:
        print(f"  {t}: recorded {counts[t]}, dropped {dropped[t]}")
    print(f"bag {figures['bag_mib']} MiB ({figures['throughput_mib_s']} MiB/s), closed={report.closed}, "
          f"recorder exit {rc}")
    print(f"recorder RSS {min(r for _, r in rss):.1f}..{max(r for _, r in rss):.1f} MiB, "
          f"growth after warm-up {growth:.1f} MiB")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    shutil.rmtree(tmp, ignore_errors=True)
    ok = all(v == 0 for v in dropped.values()) and report.closed and rc == 0
    print("PASS" if ok else "FAIL: messages dropped or bag not closed")
    return 0 if ok else 1
