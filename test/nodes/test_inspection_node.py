"""inspection_node in its own process: findings as a MarkerArray for RViz/Foxglove, /diagnostics into the report."""

from __future__ import annotations

import json
import subprocess

import numpy as np
from helpers.ros import spin_until, stop_node

from wing_inspection.core.cloud import LabelledCloud
from wing_inspection.core.evaluation import sample_surface
from wing_inspection.core.mesh import write_ply
from wing_inspection.io.convert import cloud_to_pointcloud2
from wing_inspection.io.kit import RclpyKit
from wing_inspection.nodes.common import reliable_qos
from wing_inspection.sim.aircraft import AircraftParams, apply_geometric_damage, build_aircraft, default_damage, place_damage


def test_inspection_node_publishes_findings_markers_tf_and_reports_its_inputs(node, tmp_path, venv_bin):
    """A metric cloud in the pose node's frame ("world"): the findings as markers, /tf_static aircraft -> world
    (tf2_msgs/TFMessage built from its definition: the same RIHS01 type hash as ROS's), the upstream
    diagnostics in the report."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    params = AircraftParams(edge_length=1 / 150)
    ref = build_aircraft(params)
    damaged = apply_geometric_damage(ref, place_damage(ref, default_damage(params)))
    write_ply(tmp_path / "reference.ply", ref)
    rng = np.random.default_rng(0)
    pts, faces = sample_surface(damaged, 200_000, rng)
    nrm = damaged.face_normals()[faces]
    n = len(pts)
    cloud = LabelledCloud(pts + rng.normal(0, 0.0003, (n, 1)) * nrm, np.full((n, 3), 200, np.uint8), nrm,
                          damaged.face_part[faces], np.full(n, 6), np.full(n, 0.9, np.float32))
    kit = RclpyKit()
    markers, reports, tfs = [], [], []
    node.create_subscription(kit.cls("tf2_msgs/msg/TFMessage"), "/tf_static", tfs.append,
                             reliable_qos(1, transient_local=True))
    node.create_subscription(kit.cls("visualization_msgs/msg/MarkerArray"), "/inspection/findings", markers.append,
                             reliable_qos(1, transient_local=True))
    node.create_subscription(kit.cls("wing_inspection_msgs/msg/InspectionReport"), "/inspection/report",
                             reports.append, reliable_qos(5, transient_local=True))
    pub_cloud = node.create_publisher(kit.cls("sensor_msgs/msg/PointCloud2"), "/dense_points", reliable_qos(1, True))
    pub_diag = node.create_publisher(DiagnosticArray, "/diagnostics", reliable_qos(10))
    log = tmp_path / "node.log"
    out = tmp_path / "report"
    with open(log, "w") as f:
        proc = subprocess.Popen([str(venv_bin / "inspection_node"), "--ros-args", "-p", f"output_dir:={out}",
                                 "-p", f"reference_path:={tmp_path / 'reference.ply'}", "-p", "settle_s:=2.0",
                                 "-p", "frame_id:=aircraft"], stdout=f, stderr=subprocess.STDOUT)
    try:
        assert spin_until(node, lambda: pub_diag.get_subscription_count() > 0 and pub_cloud.get_subscription_count() > 0,
                          60), log.read_text()
        for k in range(3):   # an upstream node's counts, the last one wins
            pub_diag.publish(DiagnosticArray(status=[DiagnosticStatus(
                level=bytes([1]), name="/drone7/camera/segmentation_node: segmentation", message=f"{k} images",
                values=[KeyValue(key="received", value=str(10 + k)), KeyValue(key="dropped", value="1")])]))
            spin_until(node, lambda: False, 0.3)
        # a malformed cloud first (two fields named x): logged and dropped, the node goes on
        bad = cloud_to_pointcloud2(cloud, kit, stamp_ns=6 * 10**9, frame_id="world")
        bad.fields = [bad.fields[0], bad.fields[0], *bad.fields[2:]]
        pub_cloud.publish(bad)
        assert spin_until(node, lambda: "two fields named 'x'" in log.read_text(), 60), log.read_text()[-2000:]
        pub_cloud.publish(cloud_to_pointcloud2(cloud, kit, stamp_ns=7 * 10**9, frame_id="world"))
        assert spin_until(node, lambda: markers and reports and tfs, 300), log.read_text()[-3000:]
        hashes = {str(i.topic_type_hash) for i in node.get_publishers_info_by_topic("/tf_static")}
    finally:
        stop_node(proc, log, 60)
    from wing_inspection.io.typestore import typestore

    assert hashes == {typestore().hash_rihs01("tf2_msgs/msg/TFMessage")}, hashes
    (tf,) = tfs[-1].transforms
    assert tf.header.frame_id == "aircraft" and tf.child_frame_id == "world"
    t, q = tf.transform.translation, tf.transform.rotation
    assert np.linalg.norm([t.x, t.y, t.z]) < 0.002 and abs(abs(q.w) - 1) < 1e-4   # the cloud was in the reference frame
    report = json.loads((out / "report.json").read_text())
    findings = report["findings"]
    assert len(findings) >= 2 and len(reports[-1].findings) == len(findings)
    inputs = report["sections"]["inputs"]["/drone7/camera/segmentation_node: segmentation"]
    assert inputs["received"] == "12" and inputs["dropped"] == "1" and inputs["level"] == 1, inputs
    arr = markers[-1].markers
    assert arr[0].action == 3   # DELETEALL first: a shorter list leaves no stale markers
    discs = [m for m in arr if m.ns == "findings" and m.action == 0]
    labels = [m for m in arr if m.ns == "labels"]
    assert len(discs) == len(labels) == len(findings)
    for m, lab, f in zip(discs, labels, findings):
        assert m.header.frame_id == "aircraft" and m.type == 3 and lab.type == 9   # the report's frame
        assert np.allclose([m.pose.position.x, m.pose.position.y, m.pose.position.z], f["center_m"], atol=1e-6)
        assert abs(m.scale.x - f["extent_mm"] / 1000) < 1e-6 and f["kind"] in lab.text and f["part"] in lab.text
        assert (m.color.r > m.color.b) == (f["kind"] == "dent")
