"""Recorder node parameters and the ROS-free helpers behind it (default topics, output paths)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from arcell.params import doc
from arcell.recording.bag import COMPRESSIONS, STATE_KEY, STORAGES, read_metadata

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
    compression: str = doc("MCAP chunk compression: zstd (lossless, images shrink ~10x) or none; "
                           "sqlite3 bags are never compressed", default="zstd")
    resume: bool = doc("at start, resume a bag a killed recorder left (still marked recording) into a "
                       "new split: `output`, or the bag `state_file` names", default=True)
    state_file: str = doc("file that names the bag being recorded, so a restarted recorder finds it "
                          "when `output` is empty; empty: none", default="")
    flush_period_s: float = doc("at most this much is lost when the recorder is killed (s)", default=1.0)
    standby: bool = doc("hot standby (the supervisor then runs a second recorder, recorder_standby): the "
                        "recorder that does not hold the bag's writer.lock buffers what it receives and, "
                        "when the writer dies, takes the session over into a new split", default=False)
    standby_buffer_s: float = doc("seconds of messages a standby keeps (must exceed flush_period_s)", default=3.0)
    standby_buffer_mb: float = doc("at most this much payload a standby keeps (MiB)", default=64.0)
    autostart: bool = doc("start recording to `output` as soon as the node is up", default=False)
    discovery_period_s: float = doc("how often the graph is polled for new recorded topics (s)", default=0.5)
    diagnostics_period_s: float = doc("period of the recorder's DiagnosticArray on /diagnostics (s)",
                                      default=1.0)

    def __post_init__(self):
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {self.compression!r}")
        if self.storage not in STORAGES:
            raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {self.storage!r}")
        for name in ("flush_period_s", "discovery_period_s", "diagnostics_period_s", "standby_buffer_s",
                     "standby_buffer_mb"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.standby and self.standby_buffer_s <= self.flush_period_s:
            raise ValueError(f"standby_buffer_s ({self.standby_buffer_s}) must exceed flush_period_s "
                             f"({self.flush_period_s}): the buffer must reach back past the last checkpoint")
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


def bag_compression(params: RecorderParams) -> str:
    """The compression a bag of ``params`` gets (sqlite3 storage has none)."""
    return params.compression if params.storage == "mcap" else "none"


def resume_target(params: RecorderParams) -> Path | None:
    """The bag a (re)starting recorder should resume, or None.

    That is ``output`` or the bag ``state_file`` names, when its metadata says a writer still
    holds it (a recorder killed mid-session leaves it so; a stopped one marks it closed).
    """
    if not params.resume:
        return None
    candidates = [params.output] if params.output else []
    if params.state_file:
        try:
            named = Path(params.state_file).read_text().strip()
        except OSError:
            named = ""
        if named:
            candidates.append(named)
    for c in candidates:
        meta = read_metadata(Path(c))
        if meta is not None and (meta.get("custom_data") or {}).get(STATE_KEY) == "recording":
            return Path(c)
    return None


def write_state(state_file: str, bag: Path | None) -> None:
    """Name ``bag`` in ``state_file`` (None: clear it); nothing when ``state_file`` is empty."""
    if not state_file:
        return
    f = Path(state_file)
    if bag is None:
        f.unlink(missing_ok=True)
        return
    f.parent.mkdir(parents=True, exist_ok=True)
    tmp = f.with_name(f.name + ".tmp")
    tmp.write_text(str(Path(bag).resolve()) + "\n")
    tmp.replace(f)
