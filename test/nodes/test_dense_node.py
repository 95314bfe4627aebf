"""dense_node in its own process: posed images + masks -> a labelled dense cloud near the truth surface."""

from __future__ import annotations

import subprocess

import numpy as np
from helpers.ros import spin_until, stop_node

from wing_inspection.core.cloud import read_cloud_ply
from wing_inspection.core.evaluation import distance_to_mesh, part_label_agreement, sample_surface
from wing_inspection.io.convert import (
    cam_from_world_to_pose,
    model_to_camera_info,
    numpy_to_image,
    numpy_to_pointcloud2,
    pointcloud2_to_cloud,
    points_to_fields,
)
from wing_inspection.io.kit import RclpyKit, header_dict
from wing_inspection.nodes.common import reliable_qos
from wing_inspection.sim.aircraft import apply_geometric_damage
from wing_inspection.sim.flight import SimConfig, build_flight_scene, render_flight
from wing_inspection.status import parse_status


def test_dense_node_builds_a_labelled_cloud(node, tmp_path, venv_bin):
    kit = RclpyKit()
    ns = "drone1/camera"
    clouds, status = [], []
    node.create_subscription(kit.cls("sensor_msgs/msg/PointCloud2"), "/dense_points", clouds.append,
                             reliable_qos(1, True))
    node.create_subscription(kit.cls("std_msgs/msg/String"), "/dense/status",
                             lambda m: status.append(parse_status(m.data)["text"]),
                             reliable_qos(20, True))
    img_pub = node.create_publisher(kit.cls("sensor_msgs/msg/Image"), f"/{ns}/image_raw", reliable_qos(50))
    mask_pub = node.create_publisher(kit.cls("sensor_msgs/msg/Image"), f"/{ns}/parts/mask", reliable_qos(50))
    info_pub = node.create_publisher(kit.cls("sensor_msgs/msg/CameraInfo"), f"/{ns}/camera_info",
                                     reliable_qos(5, True))
    path_pub = node.create_publisher(kit.cls("nav_msgs/msg/Path"), f"/{ns}/path", reliable_qos(5, True))
    sparse_pub = node.create_publisher(kit.cls("sensor_msgs/msg/PointCloud2"), "/sparse_points", reliable_qos(1, True))

    cfg = SimConfig.from_preset("demo", seed=4, drones=1, images_per_drone=48, width=480, height=360)
    scene, ref, damages = build_flight_scene(cfg)
    truth = apply_geometric_damage(ref, damages)
    # six consecutive views (22.5 deg apart) on each of the two upper orbits
    flight = render_flight(cfg, scene, keep=lambda f: f.orbit < 2 and f.index % 16 < 6)
    assert len(flight) == 12
    out = tmp_path / "dense"
    log = tmp_path / "node.log"
    with open(log, "w") as f:
        proc = subprocess.Popen([str(venv_bin / "dense_node"), "--ros-args", "-p", f"cameras:=['{ns}']",
                                 "-p", "settle_s:=1.0", "-p", f"output_dir:={out}", "-p", "threads:=1",
                                 "-p", "keyframe_angle_deg:=1.0"], stdout=f, stderr=subprocess.STDOUT)
    try:
        ready = lambda: img_pub.get_subscription_count() > 0 and mask_pub.get_subscription_count() > 0  # noqa: E731
        assert spin_until(node, ready, 60), log.read_text()
        spin_until(node, lambda: False, 1.0)
        cam = flight[0][1]
        # malformed inputs of every kind first: each logged and dropped, the node goes on
        bad_info = model_to_camera_info(cam, kit, frame_id=ns)
        bad_info.k = [float("nan")] + list(bad_info.k)[1:]
        info_pub.publish(bad_info)
        pts, _ = sample_surface(truth, 2000, np.random.default_rng(0))
        bad_cloud = numpy_to_pointcloud2(points_to_fields(pts), kit, frame_id="world")
        bad_cloud.fields = [bad_cloud.fields[0], bad_cloud.fields[0], *bad_cloud.fields[2:]]
        sparse_pub.publish(bad_cloud)
        assert spin_until(node, lambda: "NaN or infinite" in log.read_text() and "two fields named" in log.read_text(),
                          60), log.read_text()[-2000:]
        info_pub.publish(model_to_camera_info(cam, kit, frame_id=ns))
        sparse_pub.publish(numpy_to_pointcloud2(points_to_fields(pts), kit, frame_id="world"))
        img_pub.publish(kit.new("sensor_msgs/msg/Image", {"height": 2, "width": 2, "encoding": "yuv9", "step": 2,
                                                          "data": np.zeros(4, np.uint8)}))
        mask_pub.publish(numpy_to_image(np.zeros((4, 4, 3), np.uint8), "rgb8", kit, stamp_ns=1))
        for f_, _, r in flight:
            img_pub.publish(numpy_to_image(r.rgb, "rgb8", kit, stamp_ns=f_.stamp_ns, frame_id=ns))
            mask_pub.publish(numpy_to_image(r.part, "mono8", kit, stamp_ns=f_.stamp_ns, frame_id=ns))
        path_pub.publish(kit.new("nav_msgs/msg/Path", {
            "header": header_dict(flight[-1][0].stamp_ns, "world"),
            "poses": [{"header": header_dict(f_.stamp_ns, "world"), "pose": cam_from_world_to_pose(f_.cam_from_world)}
                      for f_, _, _ in flight]
            + [{"header": header_dict(1, "world"), "pose": {"orientation": {"w": 0.0}}}]}))   # a zero quaternion
        # the first "all fused" must already hold every view: the node may not call a pass final while posed
        # images still wait to become keyframes
        done = lambda: any("all fused" in s for s in status) and clouds  # noqa: E731
        assert spin_until(node, done, 300), log.read_text()[-3000:]
        first = next(s for s in status if "all fused" in s)
        assert "from 12/12 keyframes" in first, status
        spin_until(node, lambda: False, 0.5)
    finally:
        stop_node(proc, log, 60)
    cloud = pointcloud2_to_cloud(clouds[-1])
    span = cfg.aircraft.span_m
    assert len(cloud) > 2000 and cloud.parts is not None and cloud.normals is not None and cloud.colors is not None
    d = distance_to_mesh(cloud.points, truth)
    assert np.median(d) < 0.002 * span and np.mean(d > 0.01 * span) < 0.05
    assert part_label_agreement(cloud.points, cloud.parts, truth) > 0.9
    ply = read_cloud_ply(out / "dense_points.ply")
    assert len(ply) == len(cloud)
    text = log.read_text()
    assert "skipping image" in text and "skipping mask" in text and "unit quaternion" in text
