"""What the supervisor runs: node process specs, readiness probes, restart policy, and their config file.

``params/supervisor.yaml`` is in ROS 2 params form (section ``supervisor``). Top-level keys are the
defaults for every node; ``node.<name>.<key>`` overrides one node (same keys, plus ``topics``,
``services``, ``module``, ``params_file``, ``ros_args``, ``log_pattern``, ``settle_s``). ``nodes`` is the
start order; shutdown runs in reverse.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from arcell.params import PARAMS_DIR, coerce, doc
from arcell.params import load as load_params


def default_run_dir() -> Path:
    """``runs/<UTC timestamp>``: where ``arcell up`` and the scenario write a run when told nowhere."""
    return Path("runs") / datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")

REPO = PARAMS_DIR.parent
DEFAULT_CONFIG = PARAMS_DIR / "supervisor.yaml"


@dataclass(frozen=True)
class RestartPolicy:
    """Bounded restarts with exponential backoff; a node up ``stable_after_s`` gets its budget back,
    and its next restart has no delay (``delay`` applies after a short run: a crash loop)."""

    max_restarts: int = 3
    backoff_initial_s: float = 0.5
    backoff_factor: float = 2.0
    backoff_max_s: float = 10.0
    stable_after_s: float = 30.0
    start_retries: int = 0

    def __post_init__(self):
        if self.max_restarts < 0 or self.start_retries < 0:
            raise ValueError("max_restarts and start_retries must be >= 0")
        if self.backoff_initial_s < 0 or self.backoff_max_s < self.backoff_initial_s:
            raise ValueError("need 0 <= backoff_initial_s <= backoff_max_s")
        if self.backoff_factor < 1.0:
            raise ValueError("backoff_factor must be >= 1")
        if self.stable_after_s <= 0:
            raise ValueError("stable_after_s must be > 0")

    def delay(self, attempt: int) -> float:
        """Seconds to wait before restart number ``attempt`` (1-based)."""
        if attempt < 1:
            raise ValueError("attempt is 1-based")
        return min(self.backoff_max_s, self.backoff_initial_s * self.backoff_factor ** (attempt - 1))


@dataclass(frozen=True)
class Readiness:
    """When a started node counts as ready.

    ``topics``/``services`` must appear in the ROS graph for this node and, with ``ping``, the node
    must answer its ``~/list_parameters`` service (this instance is alive, not a stale graph entry);
    these need a graph probe. ``log_pattern`` (regex over this start's log) and ``settle_s`` (alive
    that long) are checked without ROS. All given conditions must hold.
    """

    topics: tuple[str, ...] = ()
    services: tuple[str, ...] = ()
    ping: bool = False
    log_pattern: str = ""
    settle_s: float = 0.0
    timeout_s: float = 60.0

    def __post_init__(self):
        if self.timeout_s <= 0:
            raise ValueError("ready timeout_s must be > 0")
        if self.settle_s < 0:
            raise ValueError("settle_s must be >= 0")
        for name in (*self.topics, *self.services):
            if not name.startswith("/"):
                raise ValueError(f"readiness names must be fully qualified, got {name!r}")

    @property
    def needs_graph(self) -> bool:
        return bool(self.topics or self.services or self.ping)


@dataclass(frozen=True)
class NodeSpec:
    """One supervised OS process.

    ``liveness_timeout_s`` > 0: a ready node that answers no heartbeat (the graph probe's ping) for
    that long counts as hung and is killed and restarted. 0 (off) for a bare spec; params/supervisor.yaml
    turns it on for every node, with a longer timeout for nodes that run long callbacks on a
    single-threaded executor (they do not answer while in one).

    ``spare``: once the graph is up, keep a spare process of this node waiting (Python started, the
    node module imported, no DDS participant yet); a restart hands it the go instead of starting a
    new process (``arcell_nodes.__main__``). Only for ``python -m arcell_nodes NODE`` nodes.

    With an empty ``cmd`` the command is
    ``python -m <module> --ros-args --params-file <params_file> -r __node:=<name> <ros_args...>``,
    and for a module of arcell_nodes ``python -m arcell_nodes <node module> --ros-args ...``, which
    joins the ROS graph before it imports the node (discovery runs during the imports).
    """

    name: str
    cmd: tuple[str, ...] = ()
    module: str = ""
    params_file: str = ""
    ros_args: tuple[str, ...] = ()
    readiness: Readiness = field(default_factory=Readiness)
    restart: RestartPolicy = field(default_factory=RestartPolicy)
    grace_s: float = 5.0
    env: Mapping[str, str] = field(default_factory=dict)
    liveness_timeout_s: float = 0.0
    spare: bool = False

    def __post_init__(self):
        if not self.name or not self.name.replace("_", "").isalnum():
            raise ValueError(f"node name must be an identifier, got {self.name!r}")
        if self.grace_s < 0:
            raise ValueError("grace_s must be >= 0")
        if self.liveness_timeout_s < 0:
            raise ValueError("liveness_timeout_s must be >= 0 (0: off)")

    @property
    def module_name(self) -> str:
        return self.module or f"arcell_nodes.{self.name}"

    @property
    def spare_capable(self) -> bool:
        """Run as ``python -m arcell_nodes NODE``, which can wait as a spare (imported, not yet in the graph)."""
        package, _, node = self.module_name.partition(".")
        return not self.cmd and package == "arcell_nodes" and bool(node) and "." not in node

    def command(self) -> list[str]:
        if self.cmd:
            return list(self.cmd)
        package, _, node = self.module_name.partition(".")
        if package == "arcell_nodes" and node and "." not in node:
            out = [sys.executable, "-m", "arcell_nodes", node, "--ros-args"]
        else:
            out = [sys.executable, "-m", self.module_name, "--ros-args"]
        if self.params_file:
            out += ["--params-file", str(self.params_file)]
        return out + ["-r", f"__node:={self.name}", *self.ros_args]


@dataclass(frozen=True)
class SupervisorParams:
    """``params/supervisor.yaml``: which nodes, in which order, how to tell they are ready, restart policy."""

    nodes: list[str] = doc("start order; shutdown runs in reverse",
                           default_factory=lambda: ["cell_sim"])
    ready_timeout_s: float = doc("seconds a starting node may take to become ready", default=60.0)
    grace_s: float = doc("seconds after SIGINT before SIGTERM (then SIGKILL) at shutdown", default=5.0)
    max_restarts: int = doc("restarts of a crashed node before the supervisor gives up", default=3)
    backoff_initial_s: float = doc("delay before the first restart after a short run (a node up "
                                   "stable_after_s restarts at once)", default=0.5)
    backoff_factor: float = doc("delay multiplier per further restart", default=2.0)
    backoff_max_s: float = doc("upper bound of the restart delay", default=10.0)
    stable_after_s: float = doc("a node up this long gets its restart budget back and restarts "
                                "without delay", default=30.0)
    start_retries: int = doc("retries of a node that fails its very first start", default=0)
    ping: bool = doc("ready only once the node answers ~/list_parameters", default=True)
    liveness_timeout_s: float = doc("restart a ready node that answers no ping this long (0: off; "
                                 "one ping a second, so use >= 3)", default=0.0)
    spare: bool = doc("keep a spare process of each node waiting, imported, for its next restart "
                      "(the restart skips Python's start and the node's imports)", default=False)
    poll_period_s: float = doc("how often processes and probes are checked", default=0.05)
    chaos_targets: list[str] = doc("nodes --chaos SIGKILLs, once each", default_factory=list)
    chaos_first_after_s: float = doc("seconds after bring-up of the first chaos kill", default=5.0)
    chaos_interval_s: float = doc("seconds between chaos kills (after the last recovery)", default=5.0)
    node: dict = doc("per-node overrides: node.<name>.<key> (topics, services, module, ...)",
                     default_factory=dict)

    def __post_init__(self):
        if not self.nodes:
            raise ValueError("nodes must list at least one node")
        if len(set(self.nodes)) != len(self.nodes):
            raise ValueError(f"nodes lists a node twice: {self.nodes}")
        if self.poll_period_s <= 0:
            raise ValueError("poll_period_s must be > 0")
        if not isinstance(self.node, dict):
            raise ValueError("node must be a mapping node name -> overrides")
        for name, over in self.node.items():
            if not isinstance(over, dict):
                raise ValueError(f"node.{name} must be a mapping")
            unknown = sorted(set(over) - set(_NODE_KEYS))
            if unknown:
                raise ValueError(f"node.{name}: unknown key(s) {unknown}; known: {sorted(_NODE_KEYS)}")
            for key, value in over.items():
                coerce(f"node.{name}.{key}", _NODE_KEYS[key], value)
        # Build every spec once so a bad value fails here, at load, naming the node.
        for name in set(self.nodes) | set(self.node):
            node_spec(self, name)


_NODE_KEYS: dict[str, type] = {
    "topics": list[str], "services": list[str], "module": str, "params_file": str,
    "ros_args": list[str], "log_pattern": str, "settle_s": float, "ping": bool,
    "ready_timeout_s": float, "grace_s": float, "max_restarts": int, "backoff_initial_s": float,
    "backoff_factor": float, "backoff_max_s": float, "stable_after_s": float, "start_retries": int,
    "liveness_timeout_s": float, "spare": bool,
}


def node_spec(cfg: SupervisorParams, name: str, params_dir: str | Path | None = None) -> NodeSpec:
    """The NodeSpec of ``name``: top-level defaults, then ``node.<name>`` overrides.

    The params file is ``<params_dir>/<name>.yaml`` (default ``params/``) unless overridden; a
    relative override is taken from the repository root.
    """
    over = {k: coerce(f"node.{name}.{k}", _NODE_KEYS[k], v) for k, v in (cfg.node.get(name) or {}).items()}

    def get(key):
        return over.get(key, getattr(cfg, key, None))

    params_dir = Path(params_dir) if params_dir is not None else PARAMS_DIR
    if "params_file" in over:
        pf = Path(over["params_file"])
        pf = pf if pf.is_absolute() else REPO / pf
    else:
        pf = params_dir / f"{name}.yaml"
    return NodeSpec(
        name=name,
        module=over.get("module", ""),
        params_file=str(pf),
        ros_args=tuple(over.get("ros_args", ())),
        readiness=Readiness(
            topics=tuple(over.get("topics", ())), services=tuple(over.get("services", ())),
            ping=bool(get("ping")), log_pattern=over.get("log_pattern", ""),
            settle_s=float(over.get("settle_s", 0.0)), timeout_s=float(get("ready_timeout_s")),
        ),
        restart=RestartPolicy(
            max_restarts=get("max_restarts"), backoff_initial_s=get("backoff_initial_s"),
            backoff_factor=get("backoff_factor"), backoff_max_s=get("backoff_max_s"),
            stable_after_s=get("stable_after_s"), start_retries=get("start_retries"),
        ),
        grace_s=float(get("grace_s")),
        liveness_timeout_s=float(get("liveness_timeout_s")),
        spare=bool(get("spare")),
    )


def load_config(path: str | Path | None = None) -> SupervisorParams:
    """Read ``params/supervisor.yaml`` (or ``path``) into SupervisorParams; ValueError on bad content."""
    return load_params(SupervisorParams, "supervisor", path if path is not None else DEFAULT_CONFIG)


def specs_from_config(cfg: SupervisorParams, only: Sequence[str] | None = None,
                      params_dir: str | Path | None = None) -> list[NodeSpec]:
    """NodeSpecs in start order; ``only`` picks a subset (kept in config order, unknown names allowed)."""
    names = list(cfg.nodes)
    if only:
        extra = [n for n in only if n not in names]
        names = [n for n in names if n in only] + extra
    return [node_spec(cfg, n, params_dir) for n in names]


def missing_modules(specs: Sequence[NodeSpec], cwd: str | Path = REPO) -> list[str]:
    """Names of nodes whose module ``python -m`` could not find from ``cwd`` (``cmd`` specs are not checked)."""
    out = []
    added = str(cwd) not in sys.path
    if added:  # children run `python -m` in cwd, which puts cwd first on their path
        sys.path.insert(0, str(cwd))
    try:
        for s in specs:
            if s.cmd:
                continue
            try:
                found = importlib.util.find_spec(s.module_name) is not None
            except (ImportError, ValueError):
                found = False
            if not found:
                out.append(s.name)
    finally:
        if added:
            sys.path.remove(str(cwd))
    return out


def replace(spec: NodeSpec, **changes) -> NodeSpec:
    """A copy of ``spec`` with fields changed (e.g. another params_file for a swapped product)."""
    return dataclasses.replace(spec, **changes)


STANDBY = "recorder_standby"


def with_recorder_standby(specs: Sequence[NodeSpec], run_dir: str | Path) -> list[NodeSpec]:
    """When the recorder's params file sets ``standby: true``, a second recorder process
    ``recorder_standby`` (same module, arguments, and the same parameters, in
    ``run_dir/recorder_standby.yaml`` under its own node name) follows the recorder: whichever of the
    two does not hold the bag's writer lock buffers and takes over when the writer dies."""
    import yaml

    out = list(specs)
    rec = next((s for s in out if s.name == "recorder"), None)
    if rec is None or any(s.name == STANDBY for s in out):
        return out
    try:
        doc = yaml.safe_load(Path(rec.params_file).read_text()) or {}
        params = (doc.get("recorder") or {}).get("ros__parameters") or {}
    except (OSError, yaml.YAMLError, AttributeError):
        params = {}
    if not params.get("standby", False):
        return out
    pf = Path(run_dir) / f"{STANDBY}.yaml"
    pf.parent.mkdir(parents=True, exist_ok=True)
    pf.write_text(yaml.safe_dump({STANDBY: {"ros__parameters": params}}))
    twin = replace(rec, name=STANDBY, module=rec.module or "arcell_nodes.recorder", params_file=str(pf),
                   readiness=dataclasses.replace(
                       rec.readiness, services=tuple(f"/{STANDBY}/{op}" for op in ("start", "stop"))))
    out.insert(out.index(rec) + 1, twin)
    return out


def _with_state_file(specs: Sequence[NodeSpec], node: str, path: Path) -> list[NodeSpec]:
    arg = ("-p", f"state_file:={path}")
    return [replace(s, ros_args=tuple(s.ros_args) + arg) if s.name == node else s for s in specs]


def with_recorder_state(specs: Sequence[NodeSpec], run_dir: str | Path) -> list[NodeSpec]:
    """Give the recorder a ``state_file`` in ``run_dir``, so that after a restart it finds and resumes
    the bag its killed predecessor was recording (one started through ~/start with no ``output``)."""
    return _with_state_file(specs, "recorder", Path(run_dir) / "recorder.state")


CELL_STATE = "cell_sim.state.json"


def with_cell_state(specs: Sequence[NodeSpec], run_dir: str | Path) -> list[NodeSpec]:
    """Give cell_sim a ``state_file`` in ``run_dir`` (sim/state.py): it keeps its scene there, and a
    restarted cell_sim comes back with the parts, the jig's vacuum, the stage and the arms where they were.
    A file left there by an earlier supervision (a reused run folder) is removed: a new graph starts with
    an empty cell, as before; only a restart within this one restores."""
    path = Path(run_dir).resolve() / CELL_STATE
    if any(s.name == "cell_sim" for s in specs):
        path.unlink(missing_ok=True)
    return _with_state_file(specs, "cell_sim", path)


def with_run_state(specs: Sequence[NodeSpec], run_dir: str | Path) -> list[NodeSpec]:
    """Every node's state file in ``run_dir``: the recorder's and cell_sim's."""
    return with_cell_state(with_recorder_state(specs, run_dir), run_dir)
