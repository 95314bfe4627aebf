"""Two feature_node instances sharing one flight (shard_count 2) give what one instance gives: every image's
features once, the same pairs, the same refined keypoints and matches, and the same registered images."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from helpers.ros import spin_until, stop_node

from wing_inspection.core.poses import reconstruct
from wing_inspection.io.convert import numpy_to_image
from wing_inspection.io.feature_msgs import msg_to_features, msg_to_matches
from wing_inspection.io.kit import RclpyKit
from wing_inspection.nodes.common import reliable_qos
from wing_inspection.nodes.feature_node import shard_of
from wing_inspection.sim.flight import SimConfig, render_flight

SMALL = SimConfig.from_preset("demo", width=480, height=360)
N_IMAGES = 12
PARAMS = ["-p", "window:=2", "-p", "retrieval_k:=1", "-p", "max_keypoints:=1024"]   # ALIKED + LightGlue
# window 2 + retrieval 1: image k is paired with min(k, 2) previous images and, from the fourth on, one older
N_PAIRS = sum(min(k, 2) + (1 if k > 2 else 0) for k in range(N_IMAGES))


@pytest.fixture(scope="module")
def flight():
    """Half of the second orbit, both drones' images in time order (15 deg apart) as one stream."""
    return render_flight(SMALL, keep=lambda f: f.orbit == 1)[:N_IMAGES]


def _run(node, flight, tmp_path, venv_bin, shards: int, tag: str):
    """Start ``shards`` feature nodes on /drone1/camera, publish ``images``; the Features and Matches seen."""
    kit = RclpyKit()
    feats, matches = [], []
    subs = [node.create_subscription(kit.cls("wing_inspection_msgs/msg/Features"), "/drone1/camera/features",
                                     feats.append, reliable_qos(100)),
            node.create_subscription(kit.cls("wing_inspection_msgs/msg/Matches"), "/drone1/camera/matches",
                                     matches.append, reliable_qos(200))]
    pub = node.create_publisher(kit.cls("sensor_msgs/msg/Image"), "/drone1/camera/image_raw", reliable_qos(50))
    procs, logs = [], []
    for k in range(shards):
        log = tmp_path / f"{tag}_{k}.log"
        shard = ["-r", f"__node:=feature_node_{k}", "-p", f"shard_index:={k}", "-p", f"shard_count:={shards}"] \
            if shards > 1 else []
        with open(log, "w") as out:
            procs.append(subprocess.Popen(
                [str(venv_bin / "feature_node"), "--ros-args", "-r", "__ns:=/drone1/camera", *shard, *PARAMS,
                 "-p", f"output_dir:={tmp_path / tag}"], stdout=out, stderr=subprocess.STDOUT))
        logs.append(log)
    text = lambda: "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in logs)  # noqa: E731
    try:
        ready = lambda: (pub.get_subscription_count() >= shards  # noqa: E731
                         and node.count_publishers("/drone1/camera/features") >= shards
                         and node.count_publishers("/drone1/camera/matches") >= shards
                         and (shards == 1 or node.count_subscribers("/drone1/camera/features/detected") >= shards))
        assert spin_until(node, ready, 90), text()
        spin_until(node, lambda: False, 2.0)   # the instances discover each other's topics too
        for k, (_, _, r) in enumerate(flight):
            pub.publish(numpy_to_image(r.rgb, "rgb8", kit, stamp_ns=(20 + k) * 10**9, frame_id="drone1/camera"))
            spin_until(node, lambda: False, 0.3)   # the nodes' camera subscriptions are best effort
        assert spin_until(node, lambda: len(feats) >= len(flight) and len(matches) >= N_PAIRS, 240), \
            f"{len(feats)} features, {len(matches)} matches\n{text()}"
        spin_until(node, lambda: False, 1.0)   # nothing more should come
    finally:
        for p, log in zip(procs, logs):
            stop_node(p, log, 30)
        for s in subs:
            node.destroy_subscription(s)
        node.destroy_publisher(pub)
    features = {}
    for f in feats:
        image_id, _, fe = msg_to_features(f)
        assert image_id not in features, f"{image_id} published twice"
        features[image_id] = fe
    pairs = {}
    for m in matches:
        a, b, mm = msg_to_matches(m)
        assert (a, b) not in pairs, f"pair {a} {b} published twice"
        pairs[(a, b)] = mm
    return features, pairs, [log.read_text() for log in logs]


def test_two_feature_nodes_share_a_flight_as_one(node, flight, tmp_path, venv_bin):
    ids = [f"drone1/camera/{(20 + k) * 10**9}" for k in range(N_IMAGES)]
    owner = [shard_of(i, 2) for i in ids]
    assert 0 < sum(owner) < N_IMAGES, "the ids should give both instances a share"

    one_f, one_m, _ = _run(node, flight, tmp_path, venv_bin, 1, "one")
    two_f, two_m, logs = _run(node, flight, tmp_path, venv_bin, 2, "two")

    assert sorted(one_f) == sorted(two_f) == sorted(ids)
    assert len(one_m) == N_PAIRS and set(two_m) == set(one_m)
    # the same refined keypoints and matches: each image was paired and refined against the same earlier images,
    # whichever instance had computed them
    for i in ids:
        np.testing.assert_allclose(two_f[i].keypoints, one_f[i].keypoints, atol=1e-3, err_msg=i)
        np.testing.assert_array_equal(two_f[i].descriptors, one_f[i].descriptors, err_msg=i)
    for pair, m in one_m.items():
        np.testing.assert_array_equal(two_m[pair].indices, m.indices, err_msg=str(pair))
    assert sum(len(m) for m in one_m.values()) > 30 * N_PAIRS

    # each instance computed its share and published nothing twice; the rest it took from the other
    for k, text in enumerate(logs):
        assert f"share {k} of 2" in text and "goes on without it" not in text
        stats = json.loads((tmp_path / "two" / f"feature_stats.{k}.json").read_text())
        assert sorted(stats["images"]) == sorted(i for i, o in zip(ids, owner) if o == k)
        assert stats["shard"] == [k, 2]

    # and the sparse model: the same images registered from either stream
    cams = {i: cam for i, (_, cam, _) in zip(ids, flight)}
    reg_one = reconstruct(one_f, one_m, cams, tmp_path / "sfm_one").registered
    reg_two = reconstruct(two_f, two_m, cams, tmp_path / "sfm_two").registered
    assert set(reg_one) == set(reg_two) == set(ids)
