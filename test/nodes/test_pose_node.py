"""pose_node in its own process: two drones' features and matches over ROS 2 -> one model close to the truth."""

from __future__ import annotations

import importlib.util
import json
import subprocess
from pathlib import Path

import numpy as np
from helpers.ros import spin_until, stop_node

from wing_inspection.core.evaluation import evaluate_poses
from wing_inspection.core.features import Matches
from wing_inspection.io.convert import model_to_camera_info
from wing_inspection.io.feature_msgs import features_to_msg, matches_to_msg
from wing_inspection.io.kit import RclpyKit
from wing_inspection.nodes.common import reliable_qos
from wing_inspection.status import parse_status

_spec = importlib.util.spec_from_file_location("poses_fixture", Path(__file__).parents[1] / "core" / "test_poses.py")
_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_mod)
synthetic_flight = _mod.synthetic_flight


def test_pose_node_builds_one_model_from_two_drones(node, tmp_path, venv_bin):
    feats, matches, cams, truth, _ = synthetic_flight(seed=4)
    kit = RclpyKit()
    got, status = [], []
    node.create_subscription(kit.cls("geometry_msgs/msg/PoseArray"), "/poses", got.append, reliable_qos(5, True))
    node.create_subscription(kit.cls("std_msgs/msg/String"), "/poses/status",
                             lambda m: status.append(parse_status(m.data)["text"]),
                             reliable_qos(20, True))
    pubs = {}
    for ns in ("drone1/camera", "drone2/camera"):
        pubs[ns] = (node.create_publisher(kit.cls("wing_inspection_msgs/msg/Features"), f"/{ns}/features", reliable_qos(200)),
                    node.create_publisher(kit.cls("wing_inspection_msgs/msg/Matches"), f"/{ns}/matches", reliable_qos(500)),
                    node.create_publisher(kit.cls("sensor_msgs/msg/CameraInfo"), f"/{ns}/camera_info", reliable_qos(5, True)))
    out = tmp_path / "poses"
    log = tmp_path / "node.log"
    # RTK-grade centres (1 cm) for drone1's images only: the metric frame comes once 3 of them are registered
    rng = np.random.default_rng(5)
    priors = {f"{n.split('/')[0]}/camera/{n.split('/')[1]}": (-T[:3, :3].T @ T[:3, 3] + rng.normal(0, 0.01, 3)).tolist()
              for n, T in truth.items() if n.startswith("drone1")}
    (tmp_path / "priors.json").write_text(json.dumps(priors))
    with open(log, "w") as f:
        proc = subprocess.Popen([str(venv_bin / "pose_node"), "--ros-args", "-p", "min_images:=20",
                                 "-p", f"output_dir:={out}", "-p", f"pose_priors_file:={tmp_path / 'priors.json'}"],
                                stdout=f, stderr=subprocess.STDOUT)
    try:
        assert spin_until(node, lambda: all(p[0].get_subscription_count() > 0 for p in pubs.values()), 60), log.read_text()
        order = sorted(feats, key=lambda n: (int(n.split("/")[1]), n))
        # malformed inputs of every kind first: each logged and dropped, the node goes on
        bad_info = model_to_camera_info(cams[order[0]], kit)
        bad_info.k = [-1.0] + list(bad_info.k)[1:]
        pubs["drone1/camera"][2].publish(bad_info)
        bad = features_to_msg(feats[order[0]], kit, image_id="drone1/camera/bad", stamp_ns=1)
        bad.scores = bad.scores[:-1]
        pubs["drone1/camera"][0].publish(bad)
        nan = features_to_msg(feats[order[0]], kit, image_id="drone1/camera/nan", stamp_ns=2)
        nan.keypoints[0] = float("nan")
        pubs["drone1/camera"][0].publish(nan)
        first, last = order[-1].split("/"), order[0].split("/")   # (last, first): no real pair has that order
        wild = Matches(np.array([[0, 10**6]]), np.array([0.9], np.float32))   # an index past every keypoint
        pubs["drone1/camera"][1].publish(matches_to_msg(wild, kit, image_id0=f"{first[0]}/camera/{first[1]}",
                                                        image_id1=f"{last[0]}/camera/{last[1]}", stamp0_ns=0,
                                                        stamp1_ns=0, matcher="synthetic"))
        assert spin_until(node, lambda: "focal lengths must be positive" in log.read_text(), 30), log.read_text()
        # drone1's camera_info arrives, drone2's only later: its images wait, the node says so
        pubs["drone1/camera"][2].publish(model_to_camera_info(cams[order[0]], kit))
        ids = {}
        for k, name in enumerate(order):
            drone, idx = name.split("/")
            image_id = f"{drone}/camera/{idx}"
            ids[image_id] = name
            pubs[f"{drone}/camera"][0].publish(features_to_msg(feats[name], kit, image_id=image_id, stamp_ns=(k + 1) * 10**9))
        for (a, b), m in matches.items():
            da, ia = a.split("/")
            db, ib = b.split("/")
            pubs[f"{da}/camera"][1].publish(matches_to_msg(m, kit, image_id0=f"{da}/camera/{ia}", image_id1=f"{db}/camera/{ib}",
                                                           stamp0_ns=0, stamp1_ns=0, matcher="synthetic"))
        spin_until(node, lambda: any("no camera_info yet for drone2/camera" in s for s in status), 30)
        drone2 = next(n for n in order if n.startswith("drone2"))
        pubs["drone2/camera"][2].publish(model_to_camera_info(cams[drone2], kit))
        # the waiting images join the model at the next update
        assert spin_until(node, lambda: bool(got) and len(got[-1].poses) >= len(feats), 120), log.read_text()
        spin_until(node, lambda: any(s.startswith("registered") for s in status), 10)
    finally:
        stop_node(proc, log, 30)
    assert any("no camera_info yet for drone2/camera" in s for s in status), status
    text = log.read_text()
    assert any("bad features message" in s and "do not agree" in s for s in status), status
    assert any("NaN or infinite" in s for s in status) and "index keypoints those images do not have" in text
    assert any(s.startswith("registered 20/20 images") for s in status), status
    assert (out / "sparse").is_dir() and (out / "poses.json").is_file()
    written = json.loads((out / "poses.json").read_text())
    est = {ids[k]: np.array(v) for k, v in written["cam_from_world"].items() if k in ids}
    err = evaluate_poses(est, truth, span_m=2.0)
    assert err.registered == len(truth) and err.center_median_frac < 1e-3 and err.rotation_median_deg < 0.1
    # in the priors' frame, in metres: no similarity left to fit
    assert written["frame"] == "metric" and written["scale"]["relative_std"] < 0.01
    assert evaluate_poses(est, truth, span_m=2.0, with_scale=False).center_median_m < 0.01
