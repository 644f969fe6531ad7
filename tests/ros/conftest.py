"""Fixtures for tests with real rclpy nodes."""

from __future__ import annotations

import pytest


@pytest.fixture
def ros_node(request):
    """An rclpy node in the test process (rclpy initialised for this test only)."""
    import rclpy

    rclpy.init()
    node = rclpy.create_node(f"test_{request.node.name[:40].replace('[', '_').replace(']', '_').replace('-', '_')}")
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
