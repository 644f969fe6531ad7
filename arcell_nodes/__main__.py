"""``python -m arcell_nodes NODE [--ros-args ...]``: join the ROS graph first, then import and run the node.

How the supervisor starts the nodes. ``rclpy.init`` creates the process's DDS participant, so its
discovery by the rest of the graph (1-3 s on the 2-core machine, most of a restart when it comes
after the imports) runs while the node module imports its heavy dependencies (torch, PyBullet,
trimesh, cv2). ``python -m arcell_nodes.NODE`` still works, with discovery after the imports.
"""

from __future__ import annotations

import importlib
import sys

from arcell_nodes._starttrace import mark


def main(argv: list[str]) -> int:
    mark("main")
    if len(argv) < 2 or argv[1].startswith("-"):
        print("usage: python -m arcell_nodes NODE [--ros-args ...]", file=sys.stderr)
        return 2
    name = argv[1]
    sys.argv = [f"arcell_nodes.{name}", *argv[2:]]  # what the node's own main() and rclpy read
    import rclpy

    mark("rclpy_imported")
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
