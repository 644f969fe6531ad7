"""arcell.supervision.dds: participant ids for supervised nodes, their Fast DDS profile, port locks."""

from __future__ import annotations

import fcntl
import os
import xml.etree.ElementTree as ET

import pytest

from arcell.supervision import dds

NS = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def ids(domain=5, pool=(9, 8, 7), busy=()):
    return dds.ParticipantIds(domain, pool, quarantine_s=10.0, in_use=lambda i: i in busy)


def test_live_ids_are_never_given_twice_and_a_full_pool_gives_none():
    a = ids()
    first = a.take(0.0, [])
    second = a.take(0.0, [first])
    third = a.take(0.0, [first, second])
    assert len({first, second, third}) == 3 and {first, second, third} == {7, 8, 9}
    assert a.take(0.0, [first, second, third]) is None


def test_an_id_a_child_left_waits_out_the_quarantine():
    a = ids(pool=(9, 8))
    gone = a.take(0.0, [])
    other = a.take(1.0, [])  # the first holder is not live any more: quarantined from t=1
    assert other != gone
    assert a.quarantined() == {gone: 1.0}
    assert a.take(5.0, [other]) is None  # gone is quarantined, other is live
    assert a.take(11.0, [other]) == gone  # 10 s after it was seen gone


def test_ids_whose_ports_another_process_holds_are_skipped():
    a = ids(busy={9, 8})
    assert a.take(0.0, []) == 7
    assert a.take(0.0, [7]) is None


def test_round_robin_does_not_hand_the_same_free_id_back_first():
    a = dds.ParticipantIds(0, (3, 2, 1), quarantine_s=0.0, in_use=lambda i: False)
    got = [a.take(float(t), []) for t in range(4)]
    assert got == [3, 2, 1, 3]


def test_ports_follow_the_rtps_well_known_port_rule():
    assert dds.unicast_ports(0, 0) == (7410, 7411)
    assert dds.unicast_ports(178, 25) == (7400 + 250 * 178 + 50 + 10, 7400 + 250 * 178 + 50 + 11)
    # the highest id in the highest domain still fits a port number
    assert max(dds.unicast_ports(232, max(dds.IDS))) < 65536


def test_default_pool_stays_within_localhost_discovery_range():
    assert max(dds.IDS) < 32 and min(dds.IDS) > 0 and len(set(dds.IDS)) == len(dds.IDS)


def test_profile_sets_the_id_and_the_announcement_period():
    root = ET.fromstring(dds.profile_xml(17, announce_s=0.5))
    part = root.find("f:participant", NS)
    assert part.get("is_default_profile") == "true"
    assert part.find("f:rtps/f:participantID", NS).text == "17"
    disc = part.find("f:rtps/f:builtin/f:discovery_config", NS)
    ann = disc.find("f:leaseAnnouncement", NS)
    assert (ann.find("f:sec", NS).text, ann.find("f:nanosec", NS).text) == ("0", "500000000")
    assert disc.find("f:leaseDuration/f:sec", NS).text == str(dds.LEASE_S)
    no_id = ET.fromstring(dds.profile_xml(None, announce_s=1.25))
    assert no_id.find("f:participant/f:rtps/f:participantID", NS) is None
    ann = no_id.find("f:participant/f:rtps/f:builtin/f:discovery_config/f:leaseAnnouncement", NS)
    assert (ann.find("f:sec", NS).text, ann.find("f:nanosec", NS).text) == ("1", "250000000")
    node = ET.fromstring(dds.profile_xml(17, 0.5, dds.NODE_LEASE_S))
    lease = node.find("f:participant/f:rtps/f:builtin/f:discovery_config/f:leaseDuration/f:sec", NS).text
    assert lease == str(dds.NODE_LEASE_S)
    for bad in (0.0, -1.0, float(dds.LEASE_S)):
        with pytest.raises(ValueError, match="announce_s"):
            dds.profile_xml(1, announce_s=bad)


def test_a_users_profile_or_another_rmw_is_left_alone():
    assert dds.applies({})
    assert dds.applies({"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"})
    assert not dds.applies({"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"})
    assert not dds.applies({"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"})
    assert not dds.applies({"FASTDDS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"})
    assert dds.domain_of({"ROS_DOMAIN_ID": "42"}) == 42 and dds.domain_of({}) == 0


def _locked_elsewhere(path) -> bool:
    fd = os.open(path, os.O_RDWR)  # a new open file description: flock conflicts with ours
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)
    return False


def test_port_locks_are_held_for_the_quarantine_and_a_live_listeners_port_is_skipped(tmp_path):
    free, taken = tmp_path / "fastrtps_port1_el", tmp_path / "fastrtps_port2_el"
    free.touch()
    taken.touch()
    live = os.open(taken, os.O_RDWR)
    fcntl.flock(live, fcntl.LOCK_EX | fcntl.LOCK_NB)  # a live listener's lock
    locks = dds.PortLocks(quarantine_s=10.0)
    try:
        assert locks.hold([free, taken, tmp_path / "gone_el"], now=0.0) == [free]
        assert _locked_elsewhere(free)
        locks.release_due(9.9)
        assert _locked_elsewhere(free)
        locks.release_due(10.0)
        assert not _locked_elsewhere(free) and locks.held() == []
    finally:
        locks.close()
        os.close(live)


def test_listening_port_locks_names_the_port_lock_files_a_process_has_open():
    path = dds.SHM / f"fastrtps_port9{os.getpid()}_el"
    other = dds.SHM / f"fastrtps_{os.getpid():016x}_el"  # a data segment's lock: not a port
    fds = []
    try:
        for p in (path, other):
            fds.append(os.open(p, os.O_RDWR | os.O_CREAT))
        found = dds.listening_port_locks(os.getpid())
        assert path in found and other not in found
    finally:
        for fd in fds:
            os.close(fd)
        path.unlink(missing_ok=True)
        other.unlink(missing_ok=True)


def test_announce_fast_gives_this_process_a_fast_profile_that_the_supervisor_does_not_take_for_the_users(tmp_path):
    env: dict[str, str] = {}
    path = dds.announce_fast(env, folder=tmp_path)
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(path) and path.parent == tmp_path
    root = ET.fromstring(path.read_text())
    assert root.find("f:participant/f:rtps/f:participantID", NS) is None  # several participants share it
    ann = root.find("f:participant/f:rtps/f:builtin/f:discovery_config/f:leaseAnnouncement", NS)
    assert float(ann.find("f:sec", NS).text) + int(ann.find("f:nanosec", NS).text) / 1e9 == dds.ANNOUNCE_S
    assert dds.applies(env)  # the supervisor still writes its children their own profile
    assert dds.announce_fast(env, folder=tmp_path / "elsewhere") == path  # once per process
    # a user's profile (or one set after ours) wins: nothing is changed
    user = {"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"}
    assert dds.announce_fast(user, folder=tmp_path) is None and user == {"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"}
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = "/etc/mine.xml"
    assert not dds.applies(env)
    other_rmw = {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}
    assert dds.announce_fast(other_rmw, folder=tmp_path) is None and "FASTRTPS_DEFAULT_PROFILES_FILE" not in other_rmw


def test_the_quarantine_outlasts_the_dead_participants_lease():
    # its peers drop a dead participant (and their hold on its ports) only when its lease runs out,
    # up to one announcement period after its last announcement
    assert dds.QUARANTINE_S > max(dds.LEASE_S, dds.NODE_LEASE_S) + dds.ANNOUNCE_S
    # a node's lease covers several announcements: a node slowed down is not dropped for one late one
    assert dds.NODE_LEASE_S >= 8 * dds.ANNOUNCE_S
    assert dds.ParticipantIds(0).quarantine_s == dds.PortLocks().quarantine_s == dds.QUARANTINE_S
