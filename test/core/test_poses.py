"""Module 3 core on synthetic correspondences with exact truth: the COLMAP database, conventions and mapper."""

from __future__ import annotations

import numpy as np
import pytest

from wing_inspection.core.camera import CameraModel
from wing_inspection.core.evaluation import camera_center, evaluate_poses
from wing_inspection.core.features import Features, Matches
from wing_inspection.core.poses import (
    PoseConfig,
    PoseError,
    reconstruct,
    scale_from_known_length,
    scale_from_pose_priors,
)
from wing_inspection.sim.render import look_at

CAMS = [CameraModel(640, 480, [[520.0, 0, 321.3], [0, 521.0, 238.7], [0, 0, 1]], [-0.1, 0.05, 0.001, -0.0005, 0.0]),
        CameraModel(640, 480, [[560.0, 0, 318.2], [0, 559.0, 241.9], [0, 0, 1]], [-0.06, 0.02, 0.0, 0.0005, 0.0])]


def synthetic_flight(n_per_drone=10, n_points=1500, noise_px=0.3, seed=0):
    """Two drones orbiting a random 3D scene; keypoints are the projections of visible points plus noise."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-1, -0.6, 0], [1, 0.6, 0.5], (n_points, 3))
    feats, poses, cams, seqs = {}, {}, {}, {}
    obs = {}
    for d in range(2):
        for k in range(n_per_drone):
            a = 2 * np.pi * (k + 0.5 * d) / n_per_drone * 0.5  # half an orbit, drones interleaved
            eye = np.array([2.2 * np.cos(a), 2.2 * np.sin(a), 1.2 + 0.2 * d])
            T = look_at(eye, np.array([0.0, 0.0, 0.2]))
            name = f"drone{d + 1}/{k:06d}"
            cam = CAMS[d]
            pc = pts @ T[:3, :3].T + T[:3, 3]
            uv = cam.project(pc)
            vis = np.flatnonzero((pc[:, 2] > 0) & (uv[:, 0] > 0) & (uv[:, 0] < 639) & (uv[:, 1] > 0) & (uv[:, 1] < 479))
            kp = (uv[vis] + rng.normal(0, noise_px, (len(vis), 2))).astype(np.float32)
            feats[name] = Features(kp, np.ones(len(vis), np.float32), np.zeros((len(vis), 8), np.float32), (640, 480))
            obs[name] = {int(p): i for i, p in enumerate(vis)}
            poses[name], cams[name] = T, cam
            seqs.setdefault(f"drone{d + 1}", []).append(name)
    names = sorted(feats)
    matches = {}
    for i, a in enumerate(names):
        for b in names[i + 1:i + 6]:
            common = sorted(set(obs[a]) & set(obs[b]))
            if len(common) > 20:
                idx = np.array([[obs[a][p], obs[b][p]] for p in common], np.int64)
                matches[(a, b)] = Matches(idx, np.ones(len(idx), np.float32))
    return feats, matches, cams, poses, pts


def test_reconstruct_recovers_the_truth(tmp_path):
    feats, matches, cams, truth, _ = synthetic_flight()
    model = reconstruct(feats, matches, cams, tmp_path / "work", PoseConfig())
    assert len(model.registered) == len(feats)
    err = evaluate_poses(model.cam_from_world, truth, span_m=2.0)
    assert err.center_median_frac < 1e-3 and err.rotation_median_deg < 0.05
    assert model.mean_reproj_error_px < 0.6 and model.track_lengths.mean() > 4
    assert all(s.registered and s.num_observations > 50 for s in model.stats.values())
    import pycolmap
    rec = pycolmap.Reconstruction(str(model.model_dir))
    assert rec.num_reg_images() == len(feats) and rec.num_cameras() == 2  # one COLMAP camera per drone


@pytest.mark.parametrize("mapper", ["global", "auto"])
def test_global_mapper_recovers_the_truth_too(tmp_path, mapper):
    """GLOMAP (rotation averaging, global positioning, bundle adjustment) on the same flight: every image, the
    truth within the incremental mapper's tolerance; ``auto`` picks it from ``global_from_images`` on."""
    feats, matches, cams, truth, _ = synthetic_flight()
    cfg = PoseConfig(mapper=mapper, global_from_images=len(feats))
    assert cfg.batch_mapper(len(feats)) == "global" and cfg.batch_mapper(len(feats) - 1) == \
        ("global" if mapper == "global" else "incremental")
    model = reconstruct(feats, matches, cams, tmp_path / "work", cfg)
    assert len(model.registered) == len(feats)
    err = evaluate_poses(model.cam_from_world, truth, span_m=2.0)
    assert err.center_median_frac < 1e-3 and err.rotation_median_deg < 0.05, err
    assert model.mean_reproj_error_px < 0.6


def test_unknown_mapper_is_refused():
    with pytest.raises(ValueError, match="mapper must be one of"):
        PoseConfig(mapper="hierarchical")


def test_online_extension_matches_batch(tmp_path):
    from wing_inspection.core.evaluation import umeyama
    from wing_inspection.core.poses import extend
    feats, matches, cams, truth, _ = synthetic_flight(seed=2)
    batch = reconstruct(feats, matches, cams, tmp_path / "batch", PoseConfig())
    names = sorted(feats, key=lambda n: (int(n.split("/")[1]), n))  # arrival order: drones interleaved
    first = set(names[:8])
    model = reconstruct({k: feats[k] for k in first}, {p: m for p, m in matches.items() if set(p) <= first},
                        cams, tmp_path / "online0", PoseConfig())
    for step, end in enumerate((12, 16, len(names))):
        have = set(names[:end])
        model = extend(model, {k: feats[k] for k in have}, {p: m for p, m in matches.items() if set(p) <= have},
                       cams, tmp_path / f"online{step + 1}", PoseConfig())
        assert set(model.registered) == have
    ids = sorted(feats)
    a = np.array([camera_center(model.cam_from_world[i]) for i in ids])
    b = np.array([camera_center(batch.cam_from_world[i]) for i in ids])
    s, R, t = umeyama(a, b)
    diff = np.linalg.norm((s * (R @ a.T)).T + t - b, axis=1)
    span = np.ptp(b, axis=0).max()
    assert diff.max() < 0.002 * span


def test_metric_scale_from_priors_and_known_length(tmp_path):
    feats, matches, cams, truth, pts = synthetic_flight(seed=1)
    model = reconstruct(feats, matches, cams, tmp_path / "work", PoseConfig())
    rng = np.random.default_rng(3)
    priors = {k: camera_center(T) + rng.normal(0, 0.02, 3) for k, T in truth.items()}  # RTK-grade centres
    scale, (s, R, t) = scale_from_pose_priors(model, priors)
    metric = model.transformed(s, R, t)
    err = evaluate_poses(metric.cam_from_world, truth, span_m=2.0, with_scale=False)
    assert err.center_median_m < 0.03 and scale.std / scale.metres_per_unit < 0.01
    # the same scale from a known length: the distance between two registered cameras
    a, b = sorted(truth)[0], sorted(truth)[-1]
    known = np.linalg.norm(camera_center(truth[a]) - camera_center(truth[b]))
    s2 = scale_from_known_length(camera_center(model.cam_from_world[a]), camera_center(model.cam_from_world[b]), known)
    assert s2.metres_per_unit == pytest.approx(scale.metres_per_unit, rel=0.01)
    with pytest.raises(PoseError, match="at least 3"):
        scale_from_pose_priors(model, dict(list(priors.items())[:2]))


def test_to_metric_puts_the_model_in_metres(tmp_path):
    from wing_inspection.core.poses import read_pose_priors, to_metric
    feats, matches, cams, truth, _ = synthetic_flight(seed=1)
    model = reconstruct(feats, matches, cams, tmp_path / "work", PoseConfig())
    assert to_metric(model) == (model, None)
    rng = np.random.default_rng(4)
    priors = {k: camera_center(T) + rng.normal(0, 0.01, 3) for k, T in truth.items()}
    # the priors from a CSV file, as wing-inspect sparse --pose-priors reads them
    (tmp_path / "priors.csv").write_text("# image,x,y,z\n" + "".join(f"{k},{c[0]},{c[1]},{c[2]}\n" for k, c in priors.items()))
    read = read_pose_priors(tmp_path / "priors.csv")
    assert set(read) == set(priors) and np.allclose(read[sorted(priors)[0]], priors[sorted(priors)[0]])
    metric, (s, R, t) = to_metric(model, read)
    err = evaluate_poses(metric.cam_from_world, truth, span_m=2.0, with_scale=False)  # no scale left to fit
    assert err.center_median_m < 0.01 and metric.scale.metres_per_unit == pytest.approx(1.0)
    assert 0 < metric.scale.std < 0.01 and "pose priors" in metric.scale.source
    assert np.allclose(metric.points, s * model.points @ R.T + t)
    # a known baseline between two cameras: the same scale, the model's own frame
    a, b = sorted(truth)[0], sorted(truth)[-1]
    length = float(np.linalg.norm(camera_center(truth[a]) - camera_center(truth[b])))
    by_length, (s2, R2, _) = to_metric(model, known_length=(a, b, length, 0.01))
    assert s2 == pytest.approx(s, rel=0.01) and np.allclose(R2, np.eye(3))
    d = np.linalg.norm(camera_center(by_length.cam_from_world[a]) - camera_center(by_length.cam_from_world[b]))
    assert d == pytest.approx(length, rel=1e-9) and by_length.scale.std == pytest.approx(0.01 / length)
    with pytest.raises(PoseError, match="not registered"):
        to_metric(model, known_length=(a, "drone9/000000", 1.0, 0.0))
    (tmp_path / "bad.json").write_text('{"drone1/000000": [1, 2]}')
    with pytest.raises(PoseError, match="not 3 finite numbers"):
        read_pose_priors(tmp_path / "bad.json")


def test_bad_input(tmp_path):
    feats, matches, cams, _, _ = synthetic_flight(n_per_drone=4)
    with pytest.raises(PoseError, match="no camera_info"):
        reconstruct(feats, matches, {}, tmp_path / "a", PoseConfig())
    with pytest.raises(PoseError, match="no model could be initialised"):
        reconstruct(feats, {}, cams, tmp_path / "b", PoseConfig())
