"""A client rclpy node per test module (rclpy.init in the pytest process, shut down after the module)."""

from __future__ import annotations

import pytest
import rclpy

from wing_inspection.nodes.common import configure_ros_environment


@pytest.fixture(scope="module")
def node(request):
    configure_ros_environment()
    rclpy.init()
    n = rclpy.create_node(f"test_client_{request.module.__name__.rsplit('.', 1)[-1]}")
    yield n
    n.destroy_node()
    rclpy.try_shutdown()
