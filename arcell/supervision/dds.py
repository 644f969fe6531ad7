"""Fast DDS settings for the supervised nodes: a participant id no recently killed node had, fast announcements.

Why (``arcell bench respawn``, README "A killed node serves again"): a node respawned right after a
SIGKILL takes the lowest free participant id, which is the dead one's, and with it the dead one's
ports. Fast DDS's shared-memory transport names a port's segment after the port number, so every
long-lived participant keeps writing the new node's traffic into the dead process's segment until
its SHM watchdog (1 s period, 1 s health timeout) declares that segment dead: the new node got no
request until about 3 s after the kill, however early it existed. UDP-only participants, or a node
started 3 s after the kill, did not wait. So each start gets an id that no live child holds and no
child has left within ``QUARANTINE_S``, written into a Fast DDS XML profile for that process only.
The profile also shortens the participant's announcement period (``ANNOUNCE_S``): an initial
announcement that goes unanswered otherwise waits for the next one, 3 s later.

Ids fix the user-traffic port. Each participant also listens on a second shared-memory port taken
from a machine-wide pool (``fastrtps_port7000``, 7001, ...: the lowest free one, whatever the id),
so a respawned node would take the dead one's again. While a Fast DDS listener is alive it holds
``/dev/shm/fastrtps_port<N>_el`` locked (flock); a new listener that finds it locked takes the next
port. So the supervisor notes the ports a ready child listens on (:func:`listening_port_locks`)
and, when the child is gone, holds those locks itself for ``QUARANTINE_S`` (:class:`PortLocks`).

The long-lived participants that watch the nodes (the supervisor's graph probe, the benches' probes,
the CLI's cell link) announce every ``ANNOUNCE_S`` too (:func:`announce_fast`, a profile with no
participant id for the whole process). A restarted node learns of a participant from that
participant's periodic announcement: at Fast DDS's 3 s period the node waited 1-2.5 s after it was
spinning before the supervisor's or the bench's probe could reach it (``arcell bench faults``'
start trace, README).

Left alone: another RMW than Fast DDS, or a user's own Fast DDS profile file (the environment names
one): the user's settings win.
"""

from __future__ import annotations

import errno
import fcntl
import os
import socket
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path

ANNOUNCE_S = 0.5  # SPDP announcement period of a supervised node (Fast DDS default: 3 s)
LEASE_S = 20  # participant lease (Fast DDS default) of the long-lived watchers (announce_fast)
# A supervised node's own lease: its peers drop a SIGKILLed node, and every match they held with it,
# this long after its last announcement. 5 s was tried (a peer that kept writing to a dead instance's
# shared-memory port fed the new instance nothing until the lease ran out: annotator restarts of 20.4
# and 41.4 s): at load 32-41 cell_sim's first start then never answered the supervisor's ping within
# 120 s, 3 times of 3 (tests/ros/test_cell_sim_state.py), and passed with 20 s at load 40. Kept at 20 s.
NODE_LEASE_S = LEASE_S
# An id (and the SHM ports) a child left is not given again this long. It must outlast the dead
# participant's lease: until that runs out its peers keep it, and with it their mappings of its ports;
# a port reused earlier (Fast DDS resets a dead owner's port segment) may be written into the old one.
QUARANTINE_S = LEASE_S + 5.0
# LOCALHOST discovery (rmw_fastrtps) announces to participant ids 0-31 only (maxInitialPeersRange 32).
# Auto-assigned participants (the supervisor's own, CLIs, benches) take the lowest free ids: hand out
# from the top down.
IDS = tuple(range(31, 3, -1))
PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
OWN_PROFILE_VAR = "ARCELL_DDS_OWN_PROFILE"  # the profile announce_fast() set: ours, not the user's
FASTDDS_RMWS = ("", "rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")

# RTPS 2.2 9.6.1.1 well-known ports (Fast DDS defaults)
PORT_BASE, DOMAIN_GAIN, PARTICIPANT_GAIN, D_META_UNICAST, D_USER_UNICAST = 7400, 250, 2, 10, 11


def applies(env: Mapping[str, str]) -> bool:
    """True where the supervisor should set the children's Fast DDS profile (Fast DDS, no user profile:
    the one :func:`announce_fast` set does not count)."""
    own = env.get(OWN_PROFILE_VAR)
    return env.get("RMW_IMPLEMENTATION", "") in FASTDDS_RMWS and not any(
        env.get(v) and env.get(v) != own for v in PROFILE_VARS)


def announce_fast(env=None, folder: Path | None = None, announce_s: float = ANNOUNCE_S) -> Path | None:
    """Have this process's Fast DDS participants announce every ``announce_s`` (no participant id).

    Call it before the process's first participant (``rclpy.init``): Fast DDS reads the profile file
    once, when it creates its first participant; a later call changes nothing. Sets
    ``FASTRTPS_DEFAULT_PROFILES_FILE`` in ``env`` (default ``os.environ``, which the C library reads)
    and returns the profile's path; None, changing nothing, where :func:`applies` says no (another
    RMW, a user's profile). Child processes inherit it; the supervisor gives its children their own.
    """
    env = os.environ if env is None else env
    if not applies(env):
        return None
    if env.get(OWN_PROFILE_VAR) and env.get(PROFILE_VARS[0]) == env[OWN_PROFILE_VAR]:
        return Path(env[OWN_PROFILE_VAR])
    folder = Path(folder) if folder is not None else Path(tempfile.gettempdir()) / f"arcell_dds_{os.getuid()}"
    path = folder / f"announce_{int(round(announce_s * 1000))}ms.xml"
    text = profile_xml(None, announce_s)
    if not path.exists() or path.read_text() != text:
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f".{path.name}.{os.getpid()}"
        tmp.write_text(text)
        tmp.replace(path)  # atomic: another process may read it now
    env[PROFILE_VARS[0]] = env[OWN_PROFILE_VAR] = str(path)
    return path


def domain_of(env: Mapping[str, str]) -> int:
    try:
        return int(env.get("ROS_DOMAIN_ID", "") or 0)
    except ValueError:
        return 0


def unicast_ports(domain_id: int, participant_id: int) -> tuple[int, int]:
    """(metatraffic, user) unicast ports of ``participant_id`` in ``domain_id``."""
    base = PORT_BASE + DOMAIN_GAIN * domain_id + PARTICIPANT_GAIN * participant_id
    return base + D_META_UNICAST, base + D_USER_UNICAST


def udp_port_in_use(port: int) -> bool:
    """True if a process holds UDP ``port`` (Fast DDS binds its unicast ports on 0.0.0.0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def profile_xml(participant_id: int | None, announce_s: float = ANNOUNCE_S, lease_s: int = LEASE_S) -> str:
    """A Fast DDS XML profile (default participant profile) with this id and announcement period."""
    if not 0 < announce_s < lease_s:
        raise ValueError(f"announce_s must be in (0, lease_s={lease_s}), got {announce_s}")
    sec = int(announce_s)
    nanosec = int(round((announce_s - sec) * 1e9))
    pid = "" if participant_id is None else f"\n      <participantID>{int(participant_id)}</participantID>"
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<!-- written by the arcell supervisor for one node process (arcell/supervision/dds.py) -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="arcell_supervised_node" is_default_profile="true">
    <rtps>{pid}
      <builtin>
        <discovery_config>
          <leaseDuration><sec>{int(lease_s)}</sec></leaseDuration>
          <leaseAnnouncement><sec>{sec}</sec><nanosec>{nanosec}</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
"""


class ParticipantIds:
    """Hands out participant ids: none a live child holds, none a child left within ``quarantine_s``,
    none whose ports another process holds. Not thread-safe (the supervisor calls it under its lock)."""

    def __init__(self, domain_id: int, ids: Iterable[int] = IDS, quarantine_s: float = QUARANTINE_S,
                 in_use=None):
        self.domain_id = int(domain_id)
        self.ids = tuple(ids)
        if not self.ids:
            raise ValueError("no participant ids to hand out")
        self.quarantine_s = float(quarantine_s)
        self._in_use = in_use if in_use is not None else self._ports_in_use
        self._held: set[int] = set()
        self._left: dict[int, float] = {}  # id -> when its holder was seen gone
        self._next = 0  # round robin: the id after the last one given comes first

    def _ports_in_use(self, participant_id: int) -> bool:
        return any(udp_port_in_use(p) for p in unicast_ports(self.domain_id, participant_id))

    def take(self, now: float, live: Iterable[int]) -> int | None:
        """An id for a new child, or None if none is free. ``live``: the ids live children hold now."""
        live = set(live)
        for gone in self._held - live:
            self._left[gone] = now
        self._held &= live
        for pid, t in list(self._left.items()):
            if now - t >= self.quarantine_s:
                del self._left[pid]
        n = len(self.ids)
        for k in range(n):
            pid = self.ids[(self._next + k) % n]
            if pid in live or pid in self._left or self._in_use(pid):
                continue
            self._next = (self._next + k + 1) % n
            self._held.add(pid)
            return pid
        return None

    def quarantined(self) -> dict[int, float]:
        return dict(self._left)


SHM = Path("/dev/shm")


def shm_lock_files(pid: int) -> list[Path]:
    """The ``/dev/shm/fastrtps_*_el`` lock files the live process ``pid`` holds open: one beside its own
    data segment (``fastrtps_<id>``) and one beside each port it listens on (``fastrtps_port<N>``)."""
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return []
    found = set()
    for fd in fds:
        try:
            target = Path(os.readlink(f"/proc/{pid}/fd/{fd}"))
        except OSError:
            continue
        if target.parent == SHM and target.name.startswith("fastrtps_") and target.name.endswith("_el"):
            found.add(target)
    return sorted(found)


def listening_port_locks(pid: int) -> list[Path]:
    """The ``fastrtps_port<N>_el`` lock files the live process ``pid`` holds open: its listening ports."""
    return [p for p in shm_lock_files(pid) if p.name.startswith("fastrtps_port")]


class PortLocks:
    """Holds the shared-memory port locks of dead children for ``quarantine_s`` (see the module doc)."""

    def __init__(self, quarantine_s: float = QUARANTINE_S):
        self.quarantine_s = float(quarantine_s)
        self._held: list[tuple[float, int, Path]] = []  # (release at, fd, path)

    def hold(self, paths: Iterable[Path], now: float) -> list[Path]:
        """Lock each of ``paths`` (skipped: gone, or locked by a live listener); returns those held."""
        got = []
        for path in paths:
            try:
                fd = os.open(path, os.O_RDWR)
            except OSError:
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:  # a live listener has the port: nothing stale to guard
                os.close(fd)
                continue
            self._held.append((now + self.quarantine_s, fd, path))
            got.append(path)
        return got

    def release_due(self, now: float) -> None:
        keep = []
        for item in self._held:
            if now >= item[0]:
                os.close(item[1])  # closing the file drops the flock
            else:
                keep.append(item)
        self._held = keep

    def held(self) -> list[Path]:
        return [p for _, _, p in self._held]

    def close(self) -> None:
        for _, fd, _ in self._held:
            os.close(fd)
        self._held = []


def write_profile(folder: Path, name: str, participant_id: int | None, announce_s: float = ANNOUNCE_S,
                  lease_s: int = NODE_LEASE_S) -> Path:
    """A supervised node's profile: its participant id, announcement period and (short) lease."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.xml"
    path.write_text(profile_xml(participant_id, announce_s, lease_s))
    return path
