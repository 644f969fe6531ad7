"""A tiny real rclpy node for supervisor tests: publishes its pid, serves SetBool, validates its params."""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger

from arcell.params import doc
from arcell_msgs_py.params import ParamBinding

TOPIC = "/tiny/heartbeat"  # Float64: the process id, so a test tells instances apart
SERVICE = "/tiny/toggle"
HANG = "/tiny/hang"  # Trigger: the callback never returns, so the node stops answering (a hung node)


@dataclass(frozen=True)
class TinyParams:
    rate_hz: float = doc("heartbeat publish rate", default=20.0)

    def __post_init__(self):
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")


class TinyNode(Node):
    def __init__(self):
        super().__init__("tiny_node")
        self.binding = ParamBinding(self, TinyParams)
        self.flag = False
        self.pub = self.create_publisher(Float64, TOPIC, 10)
        self.srv = self.create_service(SetBool, SERVICE, self.on_toggle)
        self.hang = self.create_service(Trigger, HANG, self.on_hang)
        self.timer = self.create_timer(1.0 / self.binding.params.rate_hz, self.tick)
        self.get_logger().info("tiny node up")

    def tick(self):
        self.pub.publish(Float64(data=float(os.getpid())))

    def on_hang(self, req, resp):
        self.get_logger().warn("hanging on purpose")
        while True:
            time.sleep(1.0)

    def on_toggle(self, req, resp):
        self.flag = bool(req.data)
        resp.success, resp.message = True, f"flag={self.flag}"
        return resp


def main(args=None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        node = TinyNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:  # invalid params at start: say why, exit non-zero
        print(f"tiny_node: cannot start: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
