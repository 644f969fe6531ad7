"""The ros2/demos ``main()`` idiom, once: init, build the node, spin until Ctrl-C / SIGTERM, tidy up."""

from __future__ import annotations

import sys
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException

from arcell_nodes._starttrace import mark


def run_node(factory: Callable[[], object], name: str, args=None,
             start_errors: tuple[type[BaseException], ...] = (ValueError,), exit_code: int = 1,
             executor: Callable[[], object] | None = None) -> int:
    """Run one node; returns the process exit code.

    An error of ``start_errors`` while the node is built (invalid parameters, an unreadable file)
    prints ``name: reason`` and returns ``exit_code``. After SIGINT/SIGTERM a callback may still fail
    against the closing context: that is no error. ``executor`` builds the executor to spin
    (default: rclpy.spin's single-threaded one).
    """
    if not rclpy.ok():  # python -m arcell_nodes NODE has joined the graph before the imports
        rclpy.init(args=args)
    node = None
    try:
        mark("construct")
        try:
            node = factory()
        except start_errors as exc:
            print(f"{name}: {exc}", file=sys.stderr)
            return exit_code
        mark("spin")
        rclpy.spin(node, executor() if executor is not None else None)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():  # a real failure: let the supervisor see the crash
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
