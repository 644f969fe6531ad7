"""Recorder node parameters and the ROS-free helpers behind it (default topics, output paths)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from arcell.params import doc
from arcell.recording.bag import STORAGES

# Spelled as in arcell_msgs_py.names (which imports rclpy, so the core cannot); a unit test
# keeps the two in step.
DEFAULT_TOPICS: tuple[str, ...] = (
    "/cell/overhead/image_raw",
    "/cell/overhead/camera_info",
    "/cell/hand_eye/image_raw",
    "/cell/hand_eye/camera_info",
    "/cell/joint_states",
    "/perception/annotations",
    "/perception/masked_image",
    "/cell/ground_truth/part_poses",
    "/cell/part_poses",
    "/cell/part_ids",
    "/clock",
    "/diagnostics",
    "/recording/progress",
)

DEFAULT_BAG_DIR = Path("runs") / "bags"


@dataclasses.dataclass(frozen=True)
class RecorderParams:
    topics: tuple[str, ...] = doc("topics recorded (types are resolved from the graph)",
                                  default=DEFAULT_TOPICS)
    output: str = doc("bag folder the next ~/start writes; empty: runs/bags/session-<UTC time>", default="")
    storage: str = doc("rosbag2 storage plugin: mcap (Jazzy default) or sqlite3", default="mcap")
    flush_period_s: float = doc("at most this much is lost when the recorder is killed (s)", default=1.0)
    autostart: bool = doc("start recording to `output` as soon as the node is up", default=False)
    discovery_period_s: float = doc("how often the graph is polled for new recorded topics (s)", default=0.5)
    diagnostics_period_s: float = doc("period of the recorder's DiagnosticArray on /diagnostics (s)",
                                      default=1.0)

    def __post_init__(self):
        if self.storage not in STORAGES:
            raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {self.storage!r}")
        for name in ("flush_period_s", "discovery_period_s", "diagnostics_period_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        bad = [t for t in self.topics if not t.startswith("/")]
        if bad:
            raise ValueError(f"topics must be absolute names, got {bad}")
        if len(set(self.topics)) != len(self.topics):
            raise ValueError("topics has duplicates")


def default_output(now: float | None = None, base: Path = DEFAULT_BAG_DIR) -> Path:
    """runs/bags/session-YYYYmmdd-HHMMSS (UTC); a suffix keeps it unused."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(time.time() if now is None else now))
    path = base / f"session-{stamp}"
    n = 1
    while path.exists():
        n += 1
        path = base / f"session-{stamp}-{n}"
    return path
