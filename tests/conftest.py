"""Test session set-up: an own ROS_DOMAIN_ID per session and localhost-only discovery."""

from __future__ import annotations

import os
import random
import socket


def _pick_domain_id() -> int:
    """A domain id no other concurrent test session holds (a bound UDP port is the lock)."""
    rng = random.Random(os.getpid() ^ int.from_bytes(os.urandom(4), "little"))
    ids = list(range(1, 200))
    rng.shuffle(ids)
    for d in ids:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(("127.0.0.1", 40000 + d))
        except OSError:
            sock.close()
            continue
        _LOCKS.append(sock)  # held for the whole session
        return d
    raise RuntimeError("no free ROS_DOMAIN_ID")


_LOCKS: list[socket.socket] = []

if "ARCELL_TEST_DOMAIN_SET" not in os.environ:
    os.environ["ROS_DOMAIN_ID"] = str(_pick_domain_id())
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ARCELL_TEST_DOMAIN_SET"] = "1"
