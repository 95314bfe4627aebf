"""The inspection graph under ``ros2 launch`` (a system ROS 2 Jazzy with launch_ros).

    ros2 launch wing_inspection inspection.launch.py drones:=drone1,drone2 out:=/data/run1 \
        reference:=/data/a320_reference.ply calibrate:=false

starts the nodes that ``wing-inspect graph --live`` starts, with the same namespaces, remappings and parameter
files (written into ``out/params``): both take them from :func:`wing_inspection.graph.launch_plan`, so they
cannot drift apart. Feed it from drivers or ``ros2 bag play``; ``bag:=FILE`` instead adds our bag player.
The inspection node writes ``out/report`` once the cloud has settled and whenever
``/inspection/request`` (std_msgs/Empty) asks.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

ARGUMENTS = {
    "drones": ("drone1,drone2", "drones whose /<drone>/camera/image_raw[/compressed] and camera_info feed the graph"),
    "out": ("wing_inspection_run", "output folder (params, report, poses, dense cloud)"),
    "reference": ("", "reference mesh (PLY) for the deviation and the findings"),
    "calibrate": ("false", "true: a calibration node per drone on /<drone>/calibration/image_raw; false: the "
                           "drivers' camera_info"),
    "bag": ("", "play this bag with our bag player instead of listening to live topics"),
    "params": ("", "a ROS 2 parameter YAML over the shipped config/*.yaml (sections per node or /**)"),
    "aircraft_id": ("aircraft", "name in the report"),
    "feature_nodes": ("1", "feature_node instances sharing the flight, each computing its share of the images"),
    "enclaves": ("", "DDS security: run each node in the SROS2 enclave <enclaves><namespace>/<executable> of the "
                     "keystore in ROS_SECURITY_KEYSTORE (e.g. /wing_inspection); empty: none"),
}


def plan(values: dict) -> list[dict]:
    """``launch_ros.actions.Node`` keyword arguments for the launch arguments ``values``."""
    from wing_inspection.graph import GraphConfig, launch_plan

    drones = tuple(d.strip() for d in values["drones"].split(",") if d.strip())
    cfg = GraphConfig(live=drones, reference_path=values["reference"],
                      calibrate=values["calibrate"].lower() in ("true", "1", "yes"),
                      params_file=values["params"], aircraft_id=values["aircraft_id"],
                      feature_nodes=_count(values["feature_nodes"], "feature_nodes"))
    return launch_plan(values["bag"] or None, values["out"], cfg, enclaves=values["enclaves"])


def _count(text: str, name: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{name}:={text!r}: need a whole number >= 1")
    return n


def _nodes(context, *args, **kwargs):
    values = {k: LaunchConfiguration(k).perform(context) for k in ARGUMENTS}
    return [Node(**kw) for kw in plan(values)]


def generate_launch_description():
    return LaunchDescription([DeclareLaunchArgument(k, default_value=v, description=d)
                              for k, (v, d) in ARGUMENTS.items()] + [OpaqueFunction(function=_nodes)])
