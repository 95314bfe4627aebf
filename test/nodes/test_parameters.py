"""A running node's parameters: readable, and `ros2 param set` refused with the reason (they are read at start-up)."""

from __future__ import annotations

import subprocess

from helpers.ros import spin_until, stop_node
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters


def test_param_set_on_a_running_node_is_refused_with_the_reason(node, tmp_path, venv_bin):
    log = tmp_path / "node.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([str(venv_bin / "pose_node"), "--ros-args", "-r", "__ns:=/fleet7",
                                 "-p", "update_every:=9", "-p", f"output_dir:={tmp_path}"],
                                stdout=out, stderr=subprocess.STDOUT)
    try:
        get = node.create_client(GetParameters, "/fleet7/pose_node/get_parameters")
        put = node.create_client(SetParameters, "/fleet7/pose_node/set_parameters")
        assert get.wait_for_service(timeout_sec=60) and put.wait_for_service(timeout_sec=60), log.read_text()
        fut = get.call_async(GetParameters.Request(names=["update_every", "qos_overrides./fleet7/poses.publisher.depth"]))
        assert spin_until(node, fut.done, 30)
        values = fut.result().values
        assert values[0].integer_value == 9 and values[1].integer_value == 5   # the QoS override parameter too
        req = SetParameters.Request(parameters=[Parameter(name="update_every", value=ParameterValue(
            type=ParameterType.PARAMETER_INTEGER, integer_value=3))])
        fut = put.call_async(req)
        assert spin_until(node, fut.done, 30)
        (res,) = fut.result().results
        assert not res.successful and "read once at start-up" in res.reason and "/fleet7/pose_node" in res.reason
        fut = get.call_async(GetParameters.Request(names=["update_every"]))
        assert spin_until(node, fut.done, 30) and fut.result().values[0].integer_value == 9
        assert proc.poll() is None
    finally:
        stop_node(proc, log, 30)
