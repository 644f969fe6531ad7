"""``python -m arcell_nodes NODE [--ros-args ...]``: join the ROS graph first, then import and run the node.

How the supervisor starts the nodes. ``rclpy.init`` creates the process's DDS participant, so its
discovery by the rest of the graph (1-3 s on the 2-core machine, most of a restart when it comes
after the imports) runs while the node module imports its heavy dependencies (torch, PyBullet,
trimesh, cv2). ``python -m arcell_nodes.NODE`` still works, with discovery after the imports.

As a spare (``ARCELL_SPARE_FD`` set, by the supervisor: arcell.supervision.supervisor): import the
node module (and call its ``prepare(argv)``, if it has one), say ``ready`` on that file descriptor and wait, with no DDS participant, for one JSON
line on stdin, ``{"env": {...}}`` (the variables to set first: the Fast DDS profile of this start),
then join the graph and run the node. The supervisor hands that line to a spare when the node dies,
so the restart skips Python's start and the imports. End of stdin before the line: exit 0.
"""

from __future__ import annotations

import importlib
import json
import os
import sys

from arcell_nodes._starttrace import mark

SPARE_FD_ENV = "ARCELL_SPARE_FD"


def wait_for_go(fd: int) -> dict | None:
    """Tell the supervisor this spare is ready (on ``fd``), then block until it says go (stdin)."""
    try:
        os.write(fd, b"ready\n")
    finally:
        os.close(fd)
    line = sys.stdin.readline()
    if not line.strip():
        return None
    go = json.loads(line)
    if not isinstance(go, dict) or not isinstance(go.get("env", {}), dict):
        raise ValueError(f"spare: bad go line {line!r}")
    return go


def main(argv: list[str]) -> int:
    mark("main")
    if len(argv) < 2 or argv[1].startswith("-"):
        print("usage: python -m arcell_nodes NODE [--ros-args ...]", file=sys.stderr)
        return 2
    name = argv[1]
    sys.argv = [f"arcell_nodes.{name}", *argv[2:]]  # what the node's own main() and rclpy read
    spare_fd = os.environ.pop(SPARE_FD_ENV, "")  # popped: not for the node's own children
    import rclpy

    mark("rclpy_imported")
    if spare_fd:
        module = importlib.import_module(f"arcell_nodes.{name}")
        mark("module_imported")
        if hasattr(module, "prepare"):  # what the node can start ahead without ROS (cell_sim: render workers)
            module.prepare(sys.argv)
            mark("prepared")
        go = wait_for_go(int(spare_fd))
        if go is None:
            return 0
        os.environ.update({str(k): str(v) for k, v in go.get("env", {}).items()})  # before the participant
        mark("go")
        rclpy.init(args=sys.argv)
        mark("rclpy_init")
        return module.main()
    rclpy.init(args=sys.argv)  # run_node finds the context up and does not init again
    mark("rclpy_init")
    try:
        module = importlib.import_module(f"arcell_nodes.{name}")
        mark("module_imported")
    except BaseException:
        rclpy.try_shutdown()
        raise
    if not rclpy.ok():  # SIGINT/SIGTERM while it imported: rclpy's handler shut the context down
        return 0
    return module.main()


if __name__ == "__main__":
    sys.exit(main(sys.argv))
