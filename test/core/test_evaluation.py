"""Evaluators measure what they claim: known transforms, offsets and label errors give known numbers."""

from __future__ import annotations

import numpy as np
import pytest

from wing_inspection.core.evaluation import (
    evaluate_cloud,
    evaluate_findings,
    evaluate_poses,
    mask_iou,
    part_label_agreement,
    sample_surface,
    umeyama,
    views_seeing,
)
from wing_inspection.sim.aircraft import AircraftParams, build_aircraft
from wing_inspection.sim.render import look_at


def _rot(axis, angle):
    import cv2
    return cv2.Rodrigues(np.asarray(axis, float) * angle)[0]


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    R = _rot([0.2, 0.9, 0.1], 0.7)
    dst = 2.5 * src @ R.T + [1.0, -2.0, 0.5]
    s, R_est, t = umeyama(src, dst)
    assert s == pytest.approx(2.5) and np.allclose(R_est, R) and np.allclose(t, [1.0, -2.0, 0.5])


def test_pose_errors_are_invariant_to_similarity_and_see_perturbations():
    rng = np.random.default_rng(1)
    truth = {f"img{k}": look_at(rng.normal(size=3) * 2 + [0, 0, 3], np.zeros(3)) for k in range(20)}
    S = np.eye(4)
    S[:3, :3] = 0.3 * _rot([1, 0, 0], 0.4)
    S[:3, 3] = [5, 1, 2]
    # world_est = S^-1 world_truth: cam_from_world_est = cam_from_world_truth @ S, rescaled
    est = {}
    for k, T in truth.items():
        E = T @ S
        E[:3, :3] /= 0.3  # a rigid pose in the estimate's frame, whose unit is 1/0.3 of the truth's
        E[:3, 3] /= 0.3
        est[k] = E
    e = evaluate_poses(est, truth, span_m=4.0)
    assert e.registered == 20 and e.center_median_m < 1e-9 and e.rotation_max_deg < 1e-5
    assert e.scale == pytest.approx(0.3)
    del est["img3"]
    bad = dict(est)
    shift = np.eye(4)
    shift[:3, 3] = [0.0, 0.0, 0.2]
    bad["img5"] = shift @ est["img5"]
    e2 = evaluate_poses(bad, truth, span_m=4.0)
    assert e2.registered == 19 and e2.total == 20 and e2.center_max_m > 0.03


def test_cloud_accuracy_and_completeness():
    mesh = build_aircraft(AircraftParams(edge_length=1 / 100))
    rng = np.random.default_rng(2)
    pts, faces = sample_surface(mesh, 200000, rng)
    exact = evaluate_cloud(pts, mesh, threshold_m=0.003, rng=rng)
    assert exact.accuracy_median_m < 1e-6 and exact.completeness > 0.97
    normals = mesh.face_normals()[faces]
    off = evaluate_cloud(pts + 0.005 * normals, mesh, threshold_m=0.003, rng=rng)
    assert off.accuracy_median_m == pytest.approx(0.005, rel=0.05) and off.completeness < 0.05
    half = evaluate_cloud(pts[mesh.face_part[faces] != 1], mesh, threshold_m=0.003, rng=rng)
    left_share = (mesh.face_areas()[mesh.face_part == 1]).sum() / mesh.face_areas().sum()
    assert half.completeness == pytest.approx(1 - left_share, abs=0.03)
    labels = mesh.face_part[faces].copy()
    assert part_label_agreement(pts, labels, mesh) > 0.99
    labels[:20000] = 0
    assert part_label_agreement(pts, labels, mesh) == pytest.approx(0.9, abs=0.01)


def test_mask_iou():
    truth = np.zeros((10, 10), np.uint8)
    truth[:5, :5] = 1
    truth[5:, 5:] = 3
    pred = truth.copy()
    pred[:5, 4] = 0  # 5 of 25 left-wing pixels lost
    iou = mask_iou(pred, truth)
    assert iou["left_wing"] == pytest.approx(20 / 25) and iou["fuselage"] == 1.0
    assert iou["mean"] == pytest.approx((0.8 + 1.0) / 2) and "tail" not in iou


def test_findings_matching():
    damages = [{"id": 0, "kind": "dent", "center_m": [0, 1, 0], "radius_m": 0.03, "depth_m": -0.004},
               {"id": 1, "kind": "dent", "center_m": [0, -1, 0], "radius_m": 0.03, "depth_m": -0.003},
               {"id": 2, "kind": "paint", "center_m": [1, 0, 0], "radius_m": 0.03, "depth_m": 0.0}]
    findings = [{"center_m": [0.01, 1.0, 0], "depth_mm": -3.6}, {"center_m": [0.5, 0.5, 0], "depth_mm": -1.0}]
    m = evaluate_findings(findings, damages, match_radius_m=0.02)
    assert m.matched == [(0, 0)] and m.missed == [1] and m.false == [1]
    assert m.position_errors_m[0] == pytest.approx(0.01) and m.depth_errors_mm[0] == pytest.approx(0.4)


def test_views_seeing_counts_depth_matches_and_limits_the_incidence():
    """A plane z = 0 seen by cameras straight above and at 60 and 80 deg from its normal: all see it; with a 70 deg
    limit the grazing one drops out; a point hidden behind the depth map's surface is seen by none. The underside
    of a 5 mm plate (within the depth tolerance of its top) passes the depth test in every view, but faces none."""
    from wing_inspection.core.camera import CameraModel

    cam = CameraModel(640, 480, np.array([[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]]))
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.3]])      # on the plane, and below it (hidden)
    poses, depths = [], []
    for ang in (0.0, 60.0, 80.0):
        a = np.radians(ang)
        eye = np.array([np.sin(a), 0.0, np.cos(a)]) * 2.0
        T = look_at(eye, np.zeros(3), up=np.array([0.0, 1.0, 0.0]))
        poses.append(T)
        depths.append(np.full((480, 640), float((T[:3, :3] @ pts[0] + T[:3, 3])[2]), np.float32))
    normals = np.array([[0.0, 0.0, 1.0]] * 2)
    assert views_seeing(pts, [cam] * 3, poses, depths).tolist() == [3, 0]
    assert views_seeing(pts, [cam] * 3, poses, depths, normals=normals, max_incidence_deg=70.0).tolist() == [2, 0]
    assert views_seeing(pts, [cam] * 3, poses, depths, normals=normals, max_incidence_deg=85.0).tolist() == [3, 0]
    under = np.array([[0.0, 0.0, -0.005]])
    assert views_seeing(under, [cam] * 3, poses, depths).tolist() == [3]
    assert views_seeing(under, [cam] * 3, poses, depths, normals=-normals[:1]).tolist() == [0]
