"""Module 5: plane-sweep MVS on simulated views with truth poses, hole filling, fusion, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from wing_inspection.core.camera import CameraModel
from wing_inspection.core.cloud import LabelledCloud, read_cloud_ply, voxel_fuse, write_cloud_ply
from wing_inspection.core.dense import (
    DenseConfig,
    DenseError,
    DenseReconstructor,
    DenseView,
    dense_reconstruct,
    fill_depth_holes,
    prepare_view,
)
from wing_inspection.core.evaluation import part_label_agreement
from wing_inspection.core.geometry import closest_face, distance_to_mesh, sample_surface
from wing_inspection.sim.aircraft import apply_geometric_damage
from wing_inspection.sim.flight import SimConfig, build_flight_scene, render_flight


@pytest.fixture(scope="module")
def flight():
    cfg = SimConfig.from_preset("demo", seed=3, drones=1, images_per_drone=48, width=480, height=360)
    scene, ref, damages = build_flight_scene(cfg)
    truth = apply_geometric_damage(ref, damages)
    views = render_flight(cfg, scene, keep=lambda f: f.orbit == 1 and f.index % 16 < 7)
    return cfg, truth, views


def test_dense_cloud_lies_on_the_truth_surface(flight):
    cfg, truth, fl = flight
    views = [prepare_view(f.image_id, r.rgb, cam, f.cam_from_world, r.part) for f, cam, r in fl]
    sparse, _ = sample_surface(truth, 2000, np.random.default_rng(0))
    res = dense_reconstruct(views, sparse, DenseConfig(threads=2))
    span = cfg.aircraft.span_m
    c = res.cloud
    # min_detail_snr drops ramp-only windows (their depth is a guess): ~3600 points here, 5700 without it
    assert not res.skipped and len(c) > 3000
    d = distance_to_mesh(c.points, truth)
    # 480 px views from one orbit (22.5 deg apart): one pixel is ~2.3 mm on the surface
    print(f"median {1000 * np.median(d):.2f} mm, p90 {1000 * np.percentile(d, 90):.2f} mm, off {np.mean(d > 0.01):.3f}")
    assert np.median(d) < 0.0025 * span and np.percentile(d, 90) < 0.008 * span
    assert np.mean(d > 0.01 * span) < 0.03
    assert part_label_agreement(c.points, c.parts, truth) > 0.93
    assert c.views.min() >= 3 and np.all(np.abs(np.linalg.norm(c.normals, axis=1) - 1) < 1e-3)
    # normals face the cameras that saw the points: up on the wings' upper skin
    wing = c.parts == 2
    assert np.median(c.normals[wing, 2]) > 0.8
    # without masks the floor and clutter come in too
    un = dense_reconstruct(views[:4], sparse, DenseConfig(use_masks=False, threads=2))
    du = distance_to_mesh(un.cloud.points, truth)
    assert np.mean(du > 0.01 * span) > 0.3


def test_bad_views_are_skipped_with_a_reason(flight):
    cfg, truth, fl = flight
    views = [prepare_view(f.image_id, r.rgb, cam, f.cam_from_world, r.part) for f, cam, r in fl[:3]]
    empty = prepare_view("empty", fl[3][2].rgb, fl[3][1], fl[3][0].cam_from_world, np.zeros_like(fl[3][2].part))
    # a lone view far from the others: no source within the triangulation angles
    T = fl[3][0].cam_from_world.copy()
    lone_T = np.eye(4)
    lone_T[:3, :3] = T[:3, :3] @ np.array([[-1.0, 0, 0], [0, -1, 0], [0, 0, 1]])
    lone_T[:3, 3] = T[:3, 3]
    lone = prepare_view("lone", fl[3][2].rgb, fl[3][1], lone_T, fl[3][2].part)
    sparse, _ = sample_surface(truth, 2000, np.random.default_rng(0))
    rec = DenseReconstructor(DenseConfig(threads=2))
    for v in [*views, empty, lone]:
        rec.add_view(v)
    rec.set_points(sparse)
    res = rec.run()
    assert "mask pixels" in res.skipped["empty"]
    assert "source view" in res.skipped["lone"] or "depth range" in res.skipped["lone"]
    assert set(res.per_view) == {v.name for v in views}
    with pytest.raises(DenseError, match="no mask"):
        DenseReconstructor(DenseConfig()).add_view(prepare_view("x", fl[0][2].rgb, fl[0][1], T))
    with pytest.raises(DenseError, match="camera is"):
        prepare_view("y", fl[0][2].rgb[:100], fl[0][1], T)
    with pytest.raises(DenseError, match="no views"):
        dense_reconstruct([], None)


def test_prepare_view_undistorts_to_the_pinhole_model():
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    cam = CameraModel(320, 240, K, np.array([-0.2, 0.05, 0, 0, 0]))
    pt = np.array([[0.2, -0.15, 1.0]])
    uv = cam.project(pt)[0]
    img = np.zeros((240, 320, 3), np.uint8)
    img[int(round(uv[1])) - 1:int(round(uv[1])) + 2, int(round(uv[0])) - 1:int(round(uv[0])) + 2] = 255
    v = prepare_view("v", img, cam, np.eye(4))
    ys, xs = np.nonzero(v.image[:, :, 0] > 60)
    expect = (v.K @ pt[0])[:2] / pt[0, 2]
    assert abs(xs.mean() - expect[0]) < 0.6 and abs(ys.mean() - expect[1]) < 0.6
    half = prepare_view("h", img, cam, np.eye(4), max_image_size=160)
    assert half.image.shape == (120, 160, 3) and half.K[0, 0] == pytest.approx(150.0)


def test_hole_filling_is_exact_on_a_plane_and_stays_inside_its_part():
    h, w = 80, 100
    ys, xs = np.mgrid[0:h, 0:w].astype(float)
    inv = 0.5 + 0.002 * xs - 0.001 * ys            # a plane: inverse depth linear in the pixel
    depth = 1.0 / inv
    label = np.ones((h, w), np.uint8)
    label[:, 70:] = 3
    holey = depth.copy()
    holey[20:40, 20:45] = np.nan                     # a textureless patch
    holey[:, 70:] = np.nan                           # another part with nothing measured
    filled = fill_depth_holes(holey, label, radius_px=16)
    assert np.allclose(filled[20:40, 20:45], depth[20:40, 20:45], rtol=1e-6)
    assert np.isnan(filled[:, 70:]).all()


def test_voxel_fusion_and_ply_round_trip(tmp_path):
    pts = np.array([[0.0001, 0, 0], [0.0004, 0.0002, 0], [0.01, 0, 0]])
    c = LabelledCloud(pts, np.array([[0, 0, 0], [200, 100, 50], [9, 9, 9]], np.uint8),
                      np.array([[0, 0, 1.0], [0, 0, 1.0], [1.0, 0, 0]]), np.array([2, 2, 3], np.uint8),
                      np.array([3, 5, 2]), np.array([0.5, 0.7, 0.9], np.float32))
    f = voxel_fuse(c, 0.001)
    assert len(f) == 2
    i = int(np.argmin(f.points[:, 0]))
    assert np.allclose(f.points[i], [0.00025, 0.0001, 0]) and list(f.colors[i]) == [100, 50, 25]
    assert f.parts[i] == 2 and f.views[i] == 5
    p = write_cloud_ply(tmp_path / "c.ply", f)
    back = read_cloud_ply(p)
    assert np.allclose(back.points, f.points, atol=1e-7) and np.array_equal(back.parts, f.parts)
    assert np.array_equal(back.views, f.views) and np.array_equal(back.colors, f.colors)


def test_voxel_fusion_prefers_measured_points_over_fills():
    """A voxel holding a measured point is that point alone (a fill does not pull it flat nor lower its
    confidence); a voxel with fills only is their mean."""
    meas = [[0.0002, 0.0002, 0.0025]]                                     # a bump's crest, measured once
    fills = [[0.0003, 0.0001, 0.0010], [0.0006, 0.0004, 0.0011], [0.0004, 0.0008, 0.0009]]   # filled flat
    lone = [[0.0052, 0.0001, 0.0001], [0.0058, 0.0003, 0.0003]]          # a hole nothing measured
    pts = np.array(meas + fills + lone)
    conf = np.array([0.8, 0.125, 0.125, 0.125, 0.125, 0.125], np.float32)
    c = LabelledCloud(pts, None, None, None, np.array([4, 2, 2, 2, 3, 3]), conf)
    f = voxel_fuse(c, 0.004, prefer_confidence=0.25)
    assert len(f) == 2
    i, j = np.argsort(f.points[:, 0])
    assert np.allclose(f.points[i], meas[0]) and f.confidence[i] == np.float32(0.8) and f.views[i] == 4
    assert np.allclose(f.points[j], np.mean(lone, 0)) and f.confidence[j] == np.float32(0.125)
    plain = voxel_fuse(c, 0.004)                                         # all averaged: the crest at 1.4 mm
    k = int(np.argmin(plain.points[:, 0]))
    assert plain.points[k, 2] < 0.0015 and plain.confidence[k] < 0.3


def test_voxel_fusion_equals_a_plain_per_voxel_loop():
    rng = np.random.default_rng(4)
    n = 3000
    pts = rng.normal(0, 0.02, (n, 3)) - [0.3, 0, 0.1]                # negative coordinates included
    c = LabelledCloud(pts, rng.integers(0, 256, (n, 3)).astype(np.uint8), rng.normal(size=(n, 3)),
                      rng.integers(0, 5, n).astype(np.uint8), rng.integers(1, 9, n), rng.random(n).astype(np.float32))
    vox = 0.004
    f = voxel_fuse(c, vox)
    groups: dict = {}
    for i, k in enumerate(map(tuple, np.floor(pts / vox).astype(int))):
        groups.setdefault(k, []).append(i)
    assert len(f) == len(groups)
    for row, k in enumerate(sorted(groups)):                           # voxels in the order of their indices
        g = groups[k]
        assert np.allclose(f.points[row], pts[g].mean(0), atol=1e-12)
        assert np.array_equal(f.colors[row], np.round(c.colors[g].astype(float).mean(0)).astype(np.uint8))
        nm = c.normals[g].mean(0)
        assert np.allclose(f.normals[row], nm / np.linalg.norm(nm), atol=1e-9)
        votes = np.bincount(c.parts[g], minlength=5)
        assert f.parts[row] == int(np.argmax(votes))                   # a tie goes to the lowest label
        assert f.views[row] == c.views[g].max()
        assert abs(f.confidence[row] - c.confidence[g].mean()) < 1e-6


def test_batched_cholesky_solves_and_flags_what_is_not_positive_definite():
    from wing_inspection.core.dense.holes import batched_cholesky_solve as _batched_cholesky_solve

    rng = np.random.default_rng(5)
    N, n = 200, 6
    M = rng.normal(size=(N, n, n))
    A = M @ M.transpose(0, 2, 1) + 0.1 * np.eye(n)
    A[:20, 3, 3] = -1.0                                              # 20 indefinite systems
    b = rng.normal(size=(N, n))
    x, det, pd = _batched_cholesky_solve({(i, j): A[:, i, j] for i in range(n) for j in range(i + 1)},
                                         [b[:, i] for i in range(n)], n)
    assert not pd[:20].any() and pd[20:].all()
    assert np.allclose(np.stack(x, 1)[20:], np.linalg.solve(A[20:], b[20:][..., None])[..., 0], rtol=1e-8, atol=1e-10)
    assert np.allclose(det[20:], np.linalg.det(A[20:]), rtol=1e-8)


def _similarity_pose(T: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``cam_from_world`` of the same camera once the world is mapped by ``x -> s R x + t`` (units scale too)."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3] @ R.T
    out[:3, 3] = s * T[:3, 3] - out[:3, :3] @ t
    return out


def test_keyframes_follow_a_change_of_frame_and_a_corrected_pose(flight):
    """An online solver re-expresses its model (new gauge after global BA) and corrects a bad early pose."""
    cfg, truth, fl = flight
    span = cfg.aircraft.span_m
    sparse, _ = sample_surface(truth, 2000, np.random.default_rng(0))
    bad = 3
    T_bad = fl[bad][0].cam_from_world.copy()
    T_bad[:3, 3] -= T_bad[:3, :3] @ np.array([0.02 * span, 0.0, 0.01 * span])  # centre 22 mm off
    rec = DenseReconstructor(DenseConfig(threads=2))
    for i, (f, cam, r) in enumerate(fl):
        rec.add_view(prepare_view(f.image_id, r.rgb, cam, T_bad if i == bad else f.cam_from_world, r.part))
    rec.set_points(sparse)
    rec.run()
    a = np.radians(30)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    s, t = 1.7, np.array([0.3, -0.2, 0.1])
    new = {i: _similarity_pose(f.cam_from_world, s, R, t) for i, (f, _, _) in enumerate(fl)}
    used_bad = sorted(i for i, dm in rec.depth_maps.items() if i == bad or bad in dm.sources)
    done = rec.update_poses(new, tol_m=0.001 * span * s, tol_deg=0.1)
    assert abs(done["scale"] - s) < 0.01 * s  # the bad view is left out of the similarity fit
    # the corrected view and every view whose depth was swept with it as a source
    assert bad in used_bad and len(used_bad) < len(fl) and done["recompute"] == used_bad
    assert bad not in rec.depth_maps and all(i not in rec.fused for i in done["refuse"])
    for i in range(len(rec.views)):
        if i not in rec.depth_maps:
            rec.compute_depth(i)
    rec.fuse(sorted(set(rec.depth_maps) - rec.fused))
    cloud = rec.finish(rec.fused_points(), s * 0.002)
    back = (cloud.points - t) @ R / s
    d = distance_to_mesh(back, truth)
    assert len(cloud) > 3000 and np.median(d) < 0.0025 * span and np.percentile(d, 90) < 0.008 * span
    # normals moved with the frame: up on the wings' upper skin stays up after the inverse rotation
    wings = np.isin(cloud.parts, (1, 2))
    assert wings.sum() > 300 and np.median((cloud.normals @ R)[wings, 2]) > 0.8
    # a pure change of frame recomputes nothing and moves the fused points exactly
    before = rec.fused_points().points
    s2, R2, t2 = 0.5, R.T, np.array([-1.0, 0.5, 2.0])
    done2 = rec.update_poses({i: _similarity_pose(v.cam_from_world, s2, R2, t2) for i, v in enumerate(rec.views)},
                             tol_m=0.001 * span * s * s2, tol_deg=0.1)
    assert done2["refuse"] == [] and done2["recompute"] == [] and abs(done2["scale"] - s2) < 1e-9
    assert np.allclose(rec.fused_points().points, s2 * before @ R2.T + t2, atol=1e-9)


def test_quadratic_fill_follows_a_curved_skin_and_refuses_to_extrapolate():
    h, w = 200, 240
    ys, xs = np.mgrid[0:h, 0:w].astype(float)
    f = 400.0
    Y = (ys - h / 2) / f
    depth = 0.6 - np.sqrt(0.08 ** 2 - (0.3 * Y) ** 2)       # a fuselage-like cylinder seen from the side
    label = np.ones((h, w), np.uint8)
    seams = (ys % 40 < 2) | (xs % 40 < 2)                  # measured only along panel seams
    holey = np.where(seams, depth, np.nan)
    inner = (np.abs(0.3 * Y) < 0.6 * 0.08) & ~seams
    err = {}
    for order in (1, 2):
        out = fill_depth_holes(holey, label, radius_px=32, order=order)
        ok = inner & np.isfinite(out)
        assert ok.sum() > 0.9 * inner.sum()
        err[order] = np.percentile(np.abs(out - depth)[ok], 90)
    # the plane bends away from the skin between seams; the quadric follows it to a fraction of a mm
    assert err[2] < 0.0005 and err[1] > 3 * err[2]
    # support on one side only: the far side is an extrapolation, left empty
    half = np.where(xs < 60, depth, np.nan)
    out = fill_depth_holes(half, label, radius_px=32, order=2)
    assert np.isfinite(out[:, 60:70]).mean() > 0.9 and np.isnan(out[:, 100:]).all()


def test_fills_rest_on_confirmed_depths_only(flight):
    """Wrong measured depths in a view (rows pushed 3 % off) must not bend its fills: only depths that another
    view confirms support them, so the fills still come and land on the surface; with every measured depth as
    support the fits fail their residual test and most holes stay empty."""
    cfg, truth, fl = flight
    views = [prepare_view(f.image_id, r.rgb, cam, f.cam_from_world, r.part) for f, cam, r in fl][:5]
    sparse, _ = sample_surface(truth, 2000, np.random.default_rng(0))
    span = cfg.aircraft.span_m
    fills = {}
    for support in (2, 0):
        rec = DenseReconstructor(DenseConfig(threads=2, fill_support_views=support,
                                             fill_support_ratio=DenseConfig().fill_support_ratio if support else 0.0))
        for v in views:
            rec.add_view(v)
        rec.set_points(sparse)
        for i in range(len(views)):
            rec.compute_depth(i)
        dm = rec.depth_maps[2]
        assert not dm.filled and np.isfinite(dm.depth).sum() == dm.measured.sum()  # filled before fusion
        ys, xs = np.nonzero(dm.measured)
        bad = ys % 10 < 3
        dm.depth[ys[bad], xs[bad]] *= 1.03
        rec.fuse()
        assert rec.depth_maps[2].filled
        v = views[2]
        fy, fx = np.nonzero(np.isfinite(dm.depth) & ~dm.measured)
        fills[support] = len(fy)
        if support == 2:
            rays = np.stack([fx, fy, np.ones_like(fx)], 1).astype(float) @ np.linalg.inv(v.K).T
            d = distance_to_mesh((rays * dm.depth[fy, fx, None] - v.t) @ v.R, truth)
            # 480 px views: one pixel is ~2.3 mm on the surface
            assert len(fy) > 2500 and np.median(d) < 0.0025 * span
            # the pushed depths (~15 mm off) do not survive the consistency check
            assert np.percentile(distance_to_mesh(rec.view_clouds[2].points, truth), 90) < 0.003 * span
    assert fills[0] < fills[2] / 3


def test_a_mirror_image_behind_the_skin_is_refused(flight):
    """A highlight on a shiny convex skin moves with the viewpoint, and the views that see it match its virtual
    image a few mm behind the skin, consistently among themselves. The views that see plain skin there hold a
    depth just in front of that image: with ``occlusion_gap_rel`` they count against it, without it they count
    as occluded and the image survives."""
    cfg, truth, fl = flight
    views = [prepare_view(f.image_id, r.rgb, cam, f.cam_from_world, r.part) for f, cam, r in fl]
    sparse, _ = sample_surface(truth, 2000, np.random.default_rng(0))
    base = DenseConfig(threads=2, fill_radius_px=0, min_consistent=2, occlusion_gap_rel=0.0)
    rec = DenseReconstructor(base)
    for v in views:
        rec.add_view(v)
    rec.set_points(sparse)
    for i in range(len(views)):
        rec.compute_depth(i)
    # a virtual layer 25 mm behind the right wing's skin, matched densely in views 0, 1 and 2; the other views
    # hold the skin itself there (as their fills of the plain paint would)
    v1 = views[1]
    ys, xs = np.nonzero(rec._roi(v1) & (v1.label == 2))
    rays = np.stack([xs, ys, np.ones_like(xs)], 1).astype(float) @ np.linalg.inv(v1.K).T
    centre = np.median((rays * fl[1][2].depth[ys, xs, None] - v1.t) @ v1.R, axis=0)
    gap, radius = 0.025, 0.06
    for j in range(len(views)):
        v, dm = views[j], rec.depth_maps[j]
        ys, xs = np.nonzero(rec._roi(v))
        rays = np.stack([xs, ys, np.ones_like(xs)], 1).astype(float) @ np.linalg.inv(v.K).T
        true_depth = fl[j][2].depth[ys, xs]
        X = (rays * true_depth[:, None] - v.t) @ v.R
        near = np.linalg.norm(X - centre, axis=1) < (radius if j < 3 else 2 * radius)
        if j >= 3:
            dm.depth[ys[near], xs[near]] = true_depth[near]
            dm.measured[ys[near], xs[near]] = True
            continue
        n = truth.face_normals()[closest_face(X[near], truth)] @ v.R.T      # camera frame
        r = rays[near] / np.linalg.norm(rays[near], axis=1, keepdims=True)
        t = gap / np.abs(np.sum(n * r, axis=1))                             # along the ray to the offset skin
        dm.depth[ys[near], xs[near]] = (true_depth[near] + t / np.linalg.norm(rays[near], axis=1)).astype(np.float32)
        dm.measured[ys[near], xs[near]] = True
    kept = {}
    for rule in (0.0, 0.05):
        other = DenseReconstructor(dataclasses.replace(base, occlusion_gap_rel=rule))
        for v in views:
            other.add_view(v)
        other.set_points(sparse)
        other.depth_maps = rec.depth_maps
        pts = other.fuse([1]).points
        behind = (np.linalg.norm(pts - centre, axis=1) < radius) & (distance_to_mesh(pts, truth) > gap / 2)
        kept[rule] = (int(behind.sum()), len(pts))
    print(kept)
    assert kept[0.0][0] > 60                       # without the rule the image is kept
    assert kept[0.05][0] < 0.1 * kept[0.0][0]      # with it, it is not
    # ... and the rule costs little of the rest of the view
    assert kept[0.05][1] - kept[0.05][0] > 0.8 * (kept[0.0][1] - kept[0.0][0])


@pytest.mark.parametrize("shape,k", [((5, 3, 38, 38), 7), ((1, 2, 9, 13), 5), ((2, 1, 3, 4), 7), ((1, 1, 40, 1), 3)])
def test_box_filter_is_the_mean_of_the_pixels_inside_each_window(shape, k):
    """The NCC's window mean (shifted adds) against a direct mean over the window's pixels inside the grid."""
    import torch

    from wing_inspection.core.dense.ncc import box as _box

    x = torch.rand(*shape, generator=torch.Generator().manual_seed(k))
    got = _box(x, k).numpy()
    a = x.numpy()
    H, W = shape[-2:]
    want = np.empty_like(a)
    for y in range(H):
        for xx in range(W):
            want[..., y, xx] = a[..., max(0, y - k // 2):y + k // 2 + 1, max(0, xx - k // 2):xx + k // 2 + 1].mean((-2, -1))
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)
    assert not np.allclose(got, a)


def test_valid_box_filter_is_the_interior_of_the_padded_one():
    """The tiles' window means (windows inside the tile) equal the full filter's away from the edges."""
    import torch

    from wing_inspection.core.dense.ncc import box as _box
    from wing_inspection.core.dense.ncc import box_valid as _box_valid

    x = torch.rand(4, 3, 38, 38, generator=torch.Generator().manual_seed(3))
    np.testing.assert_allclose(_box_valid(x, 7).numpy(), _box(x, 7)[..., 3:35, 3:35].numpy(), rtol=0, atol=2e-6)


@pytest.mark.parametrize("n_src,n_best", [(6, 3), (5, 3), (2, 1), (8, 4), (11, 6)])
def test_mean_of_the_best_sources_is_the_mean_of_the_largest_scores(n_src, n_best):
    import torch

    from wing_inspection.core.dense.ncc import mean_of_best as _mean_of_best

    g = torch.Generator().manual_seed(n_src)
    scores = [torch.rand(3, 7, 5, generator=g) * 2 - 1 for _ in range(n_src)]
    want = np.sort(np.stack([s.numpy() for s in scores]), axis=0)[-n_best:].mean(0)
    np.testing.assert_allclose(_mean_of_best(scores, n_best).numpy(), want, rtol=0, atol=1e-6)


@pytest.mark.parametrize("crop", [0, 3])
def test_masked_windows_match_the_aircraft_and_ignore_the_background(crop):
    """A source that repeats the reference's aircraft pixels exactly but shows another background (what a view
    from elsewhere sees behind a silhouette) scores NCC 1 with windows weighted by the mask, not without."""
    import torch

    from wing_inspection.core.dense.ncc import box as _box
    from wing_inspection.core.dense.ncc import box_valid as _box_valid
    from wing_inspection.core.dense.ncc import ncc_for_hypotheses as _ncc_for_hypotheses

    S, k = 38, 7
    g = torch.Generator().manual_seed(5)
    rg = torch.rand(1, 1, S, S, generator=g) * 100
    fg = torch.zeros(1, 1, S, S)
    fg[..., :, :20] = 1.0                                          # aircraft left of column 20
    sg = torch.where(fg > 0, rg, torch.rand(1, 1, S, S, generator=g) * 100)
    # identity warp: gx = Ax / (Cz d + tz) with Cz = 1, tz = 0 and d = 1 lands on the same pixel centre
    u = (2 * torch.arange(S, dtype=torch.float32) + 1) / S - 1
    coef = (u[None, None, :].expand(1, S, S), torch.tensor(0.0), u[None, :, None].expand(1, S, S),
            torch.tensor(0.0), torch.ones(1, S, S), torch.tensor(0.0))
    depth = torch.ones(1, 1, S, S)
    box = (lambda x: _box_valid(x, k)) if crop else (lambda x: _box(x, k))
    cut = (lambda x: x[..., crop:S - crop, crop:S - crop]) if crop else (lambda x: x)
    mr = box(rg)
    plain = _ncc_for_hypotheses(rg[0:1], mr, box(rg * rg) - mr * mr, sg, coef, depth, k, crop)[0, 0]
    wsum = box(fg)
    mw = box(rg * fg) / wsum
    masked = _ncc_for_hypotheses(rg[0:1], mw, box(rg * rg * fg) / wsum - mw * mw, sg, coef, depth, k, crop,
                                 fg[0:1], 1.0 / wsum)[0, 0]
    col = cut(torch.arange(S)[None, :].expand(S, S))               # full-grid column of each scored pixel
    row = cut(torch.arange(S)[:, None].expand(S, S))
    centres = (cut(fg)[0, 0] > 0) & (col >= k) & (row >= k) & (row < S - k)   # windows inside the source
    assert float(masked[centres].min()) > 0.999
    edge = centres & (col >= 18)                                   # 2-3 of the window's 7 columns background
    assert float(plain[edge].max()) < 0.9                          # the background pulls the plain NCC down
    # away from the silhouette the two agree
    far = centres & (col < 20 - k // 2 - 1)
    np.testing.assert_allclose(masked[far].numpy(), plain[far].numpy(), atol=1e-4)


def _two_skins(H=96, W=128, f=150.0, z_far=1.0, z_near=0.85, baseline=0.06):
    """Three views along the x axis of two textured fronto-parallel skins: part 1 at ``z_far`` and part 2, nearer,
    over world x >= 0 (a horizontal tail over the fuselage), with the depth of each view's pixels."""
    import cv2

    rng = np.random.default_rng(0)
    tex = [cv2.GaussianBlur(rng.uniform(0, 255, (400, 400)).astype(np.float32), (0, 0), 1.5) for _ in range(2)]
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    x, y = (u - K[0, 2]) / f, (v - K[1, 2]) / f
    views, depths = [], []
    for c in (-baseline, 0.0, baseline):
        near = c + x * z_near >= 0
        Z = np.where(near, z_near, z_far)
        mx, my = (200 + (c + x * Z) * 150).astype(np.float32), (200 + y * Z * 150).astype(np.float32)
        g = np.where(near, cv2.remap(tex[1], mx, my, cv2.INTER_LINEAR), cv2.remap(tex[0], mx, my, cv2.INTER_LINEAR))
        T = np.eye(4)
        T[0, 3] = -c
        views.append(DenseView(f"v{len(views)}", np.repeat(np.clip(g, 0, 255).astype(np.uint8)[..., None], 3, 2), K,
                               T, np.where(near, 2, 1).astype(np.uint8)))
        depths.append(Z)
    return views, depths


def test_part_windows_keep_a_skin_next_to_a_nearer_part_at_its_own_depth():
    """Where a nearer part borders a skin (the fuselage under a horizontal tail), a window that weighs both parts
    matches neither depth; windows of the pixel's own part hold the skin's depth."""
    import cv2

    from wing_inspection.core.dense.sweep import sweep_by_part as _sweep_by_part

    views, depths = _two_skins()
    ref = views[1]
    roi = np.zeros(ref.shape, bool)
    roi[8:-8, 8:-8] = True
    far_edge = (ref.label == 1) & cv2.dilate((ref.label == 2).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    interior = cv2.erode((ref.label == 1).astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool) | \
        cv2.erode((ref.label == 2).astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    ok = {}
    for part_windows in (False, True):
        cfg = DenseConfig(part_windows=part_windows, levels=1, min_detail_snr=0.0, depth_samples=64)
        d, _ = _sweep_by_part(ref, [views[0], views[2]], roi, (0.7, 1.2), cfg, "cpu")
        good = np.abs(d - depths[1]) < 0.005 * depths[1]
        ok[part_windows] = (good[far_edge & roi].mean(), good[interior & roi].mean())
    print(ok)
    assert ok[False][0] < 0.3 and ok[True][0] > 0.95            # the 4 px next to the nearer part
    assert ok[True][1] > 0.9 and abs(ok[True][1] - ok[False][1]) < 0.03   # away from the junction: the same


def _ring_views(shape_depth, n_az=24, elevations=(12.0, 28.0, 45.0), dist=1.2, f=600.0, W=640, H=480):
    """Views on rings around the origin looking at it, with the mask and depth of an analytic object:
    ``shape_depth(centre, rays [N x 3] unit, world)`` -> ray length to the surface (inf: miss)."""
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    cam_rays = np.stack([(u - W / 2) / f, (v - H / 2) / f, np.ones_like(u)], -1).reshape(-1, 3)
    views, depths = [], []
    for e in elevations:
        for k in range(n_az):
            a, el = np.radians(360.0 * k / n_az + e), np.radians(e)
            c = dist * np.array([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)])
            z = -c / np.linalg.norm(c)
            x = np.cross(z, [0.0, 0.0, 1.0])
            x /= np.linalg.norm(x)
            R = np.stack([x, np.cross(z, x), z])                                # rows: camera axes in the world
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, -R @ c
            world = cam_rays @ R
            t = shape_depth(c, world / np.linalg.norm(world, axis=1, keepdims=True))
            depth = (t / np.linalg.norm(cam_rays, axis=1)).reshape(H, W)      # along the optical axis
            hit = np.isfinite(depth)
            views.append(DenseView(f"e{e:g}a{k}", np.zeros((H, W, 3), np.uint8), K, T, hit.astype(np.uint8)))
            depths.append(np.where(hit, depth, np.nan))
    return views, depths


def _sphere(r):
    def depth(c, d):
        b = d @ c
        disc = b * b - (c @ c - r * r)
        return np.where(disc > 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
    return depth


def _plate(half, thick):
    def depth(c, d):
        lo, hi = np.array([-half, -half, -thick / 2]), np.array([half, half, thick / 2])
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (lo - c) / d, (hi - c) / d
        tn, tf = np.minimum(t0, t1).max(1), np.maximum(t0, t1).min(1)
        return np.where((tn <= tf) & (tf > 0), tn, np.inf)
    return depth


def test_visual_hull_depth_meets_a_convex_skin_and_tolerates_an_occluded_mask():
    import cv2

    from wing_inspection.core.dense.hull import hull_depth as _hull_depth
    from wing_inspection.core.dense.hull import silhouette_stack as _silhouette_stack

    r = 0.1
    views, depths = _ring_views(_sphere(r))
    i = 3                                                                      # low ring
    ref, truth = views[i], depths[i]
    ys, xs = np.nonzero(np.isfinite(truth))
    rays = np.stack([xs, ys, np.ones_like(xs)], 1) @ np.linalg.inv(ref.K).T
    X = rays * truth[ys, xs, None] @ ref.R - ref.R.T @ ref.t
    low = X[:, 2] < -0.5 * r                                                   # the underside, seen obliquely
    ys, xs, z = ys[low], xs[low], truth[ys[low], xs[low]]
    inner = []
    for k, v in enumerate(views):
        m = np.pad(v.label > 0, 1).astype(np.uint8)
        if k == 10:                                                            # a box in front of the sphere
            m[300:, :] = 0
        inner.append(cv2.distanceTransform(m, cv2.DIST_L2, 5)[1:-1, 1:-1])
    stack = _silhouette_stack(inner, "cpu")
    got = {mo: _hull_depth(ref, ys, xs, views, stack, 0.94 * z, 1.06 * z, mo, "cpu") for mo in (0, 2)}
    err = np.abs(got[2] - z) * 1000                                            # mm along the optical axis
    print(len(z), np.nanmedian(err), np.nanpercentile(err, 90), np.isfinite(got[2]).mean())
    assert np.isfinite(got[2]).mean() > 0.99
    assert np.nanmedian(err) < 1.5 and np.nanpercentile(err, 90) < 4.0         # 1 px is 2 mm here
    # the hull holds the skin, up to the masks' pixels (a contour point rounds to a pixel outside the mask)
    assert np.nanpercentile(got[2] - z, 98) < 0.004
    # without leave for one bad mask, the occluded view carves part of the sphere away
    assert np.nanpercentile(np.abs(got[0] - z) * 1000, 99) > 10 or np.isnan(got[0]).mean() > 0.01


def test_hull_fills_an_untextured_underside_but_not_a_flat_skin_it_cannot_bound():
    """The hole under a sphere (the belly) takes the hull's depths, which meet its measured rim; a hole in the top of
    a plate seen only from above does not: the masks bound it by a roof far above the skin, which its rim refutes."""
    from wing_inspection.core.dense import DepthMap
    from wing_inspection.core.dense.views import normals_from_depth as _normals_from_depth

    for shape, hole_of, want, i in ((_sphere(0.1), lambda X: X[:, 2] < -0.05, "filled", 5),        # 12 deg ring
                                    (_plate(0.15, 0.02), lambda X: (np.abs(X[:, :2]).max(1) < 0.06) &
                                     (X[:, 2] > 0.009), "empty", 24 + 5)):                       # 28 deg ring
        views, depths = _ring_views(shape)
        rec = DenseReconstructor(DenseConfig())
        for v in views:
            rec.add_view(v)
        v, truth = views[i], depths[i].astype(np.float32)
        ys, xs = np.nonzero(np.isfinite(truth))
        X = (np.stack([xs, ys, np.ones_like(xs)], 1) @ np.linalg.inv(v.K).T) * truth[ys, xs, None] @ v.R - v.R.T @ v.t
        hole = np.zeros(truth.shape, bool)
        hole[ys[hole_of(X)], xs[hole_of(X)]] = True
        measured = np.isfinite(truth) & ~hole
        depth = np.where(measured, truth, np.nan).astype(np.float32)
        rec.depth_maps[i] = DepthMap(depth, _normals_from_depth(depth, v), measured.astype(np.float32), [], 0.0,
                                     measured.copy())
        rec._hull_fill(i, depth.copy())
        inside = hole & rec._roi(v)
        got = rec.depth_maps[i].depth[inside]
        print(want, inside.sum(), np.isfinite(got).mean())
        if want == "filled":
            assert inside.sum() > 500 and np.isfinite(got).mean() > 0.9
            gy, gx = np.nonzero(inside)
            P = (np.stack([gx, gy, np.ones_like(gx)], 1) @ np.linalg.inv(v.K).T) * got[:, None] @ v.R - v.R.T @ v.t
            off = np.abs(np.linalg.norm(P, axis=1) - 0.1)                     # distance to the sphere's skin
            print(np.nanmedian(off), np.nanpercentile(off, 90))
            assert np.nanmedian(off) < 0.001 and np.nanpercentile(off, 90) < 0.002
            assert not rec.depth_maps[i].measured[inside].any()
        else:
            assert inside.sum() > 1000 and np.isfinite(got).mean() == 0


def test_each_part_is_swept_over_its_own_scene_points_depths():
    """The two skins (far part 1 at 1.0 m, near part 2 at 0.85 m): each part's sweep range holds its own scene
    points' depths (+ the margin) inside the view's range; a part with fewer than 10 points keeps the view's. Swept
    so, each skin still gets its depth."""
    import cv2

    from wing_inspection.core.dense.sweep import part_depth_range as _part_depth_range
    from wing_inspection.core.dense.sweep import sweep_by_part as _sweep_by_part

    views, depths = _two_skins()
    ref = views[1]
    rng = np.random.default_rng(0)
    ys, xs = rng.integers(8, ref.shape[0] - 8, 400), rng.integers(8, ref.shape[1] - 8, 400)
    z = depths[1][ys, xs]
    pts = np.stack([(xs - ref.K[0, 2]) / ref.K[0, 0] * z, (ys - ref.K[1, 2]) / ref.K[1, 1] * z, z], 1)
    far = _part_depth_range(ref, pts, ref.label == 1, (0.7, 1.2), 0.05)
    near = _part_depth_range(ref, pts, ref.label == 2, (0.7, 1.2), 0.05)
    assert far == pytest.approx((0.95, 1.05), abs=1e-6) and near == pytest.approx((0.8075, 0.8925), abs=1e-6)
    assert _part_depth_range(ref, pts[:9], ref.label == 1, (0.7, 1.2), 0.05) == (0.7, 1.2)
    assert _part_depth_range(ref, pts, ref.label == 1, (0.7, 0.99), 0.05) == pytest.approx((0.95, 0.99))
    roi = np.zeros(ref.shape, bool)
    roi[12:-12, 12:-12] = True
    near2 = (ref.label == 2).astype(np.uint8)
    band = cv2.dilate(near2, np.ones((9, 9), np.uint8)) > cv2.erode(near2, np.ones((9, 9), np.uint8))
    cfg = DenseConfig(levels=1, min_detail_snr=0.0, depth_samples=64, depth_margin=0.05)
    share = {}
    for p in (None, pts):    # the view's range for every part; each part's own
        d, _ = _sweep_by_part(ref, [views[0], views[2]], roi, (0.7, 1.2), cfg, "cpu", p)
        good = np.abs(d - depths[1]) < 0.005 * depths[1]
        share[p is None] = [good[roi & ~band & (ref.label == k)].mean() for k in (1, 2)]
    print(share)
    assert share[False][0] > 0.95 and share[False][1] > 0.8 and np.allclose(share[False], share[True], atol=0.02)


def test_quadratic_detail_removes_curved_shading_and_keeps_texture():
    """The detail left after the best quadratic is the least-squares residual's std; curved shading (a tail cone,
    a highlight's crest) keeps detail after a linear ramp but none after the quadratic, while texture keeps it."""
    import torch

    from wing_inspection.core.dense.ncc import box as _box
    from wing_inspection.core.dense.texture import window_detail as _window_detail

    S, k = 40, 7
    yy, xx = torch.meshgrid(torch.arange(S, dtype=torch.float64), torch.arange(S, dtype=torch.float64), indexing="ij")
    tex = torch.rand(S, S, generator=torch.Generator().manual_seed(5), dtype=torch.float64) * 40

    def detail(img, order):
        m = _box(img[None, None], k)[0, 0]
        return _window_detail(img, _box((img * img)[None, None], k)[0, 0] - m * m, k, order)

    shading = 150 + 0.8 * (xx - 20) ** 2 - 0.6 * (xx - 20) * (yy - 20) + 0.4 * (yy - 20) ** 2 + 1.5 * xx
    inner = (slice(k, S - k), slice(k, S - k))
    assert float(detail(shading, 1)[inner].min()) > 3            # a linear ramp leaves the curvature
    assert float(detail(shading, 2)[inner].max()) < 0.2            # float32 window sums: ~0.07 left
    # the residual of a least-squares quadratic over one window, by numpy
    r = np.arange(-3, 4, dtype=float)
    X, Y = np.meshgrid(r, r)
    B = np.stack([np.ones(49), X.ravel(), Y.ravel(), X.ravel() ** 2, (X * Y).ravel(), Y.ravel() ** 2], 1)
    w = (tex + shading)[17:24, 9:16].numpy().ravel()
    resid = w - B @ np.linalg.lstsq(B, w, rcond=None)[0]
    assert abs(float(detail(tex + shading, 2)[20, 12]) - resid.std()) < 0.05
    assert float(detail(tex + shading, 2)[inner].min()) > 5      # texture stays


def test_the_consistency_checks_depth_tolerance_follows_the_ground_sample_distance():
    """With geo_depth_gsd the check takes a depth within that many pixel footprints (depth / focal length) of the
    other views': at a 100 px and a 400 px focal length alike, 1.0 footprint off is confirmed and 1.6 is not; the
    relative tolerance of geo_rel_depth (0.003 at 0) does not follow the resolution."""
    from wing_inspection.core.dense import DepthMap

    H, W = 60, 80
    for f in (100.0, 400.0):
        K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
        views = []
        for c in (-0.02, 0.0, 0.02):                              # a plane at z = 1 seen by three views
            T = np.eye(4)
            T[0, 3] = -c
            views.append(DenseView(f"v{len(views)}", np.zeros((H, W, 3), np.uint8), K, T, np.ones((H, W), np.uint8)))
        for gsd in (1.25, 0.0):
            rec = DenseReconstructor(DenseConfig(check_views=2, geo_depth_gsd=gsd))
            for v in views:
                rec.add_view(v)
            for i in range(3):
                d = np.ones((H, W), np.float32)
                rec.depth_maps[i] = DepthMap(d, np.zeros((H, W, 3), np.float32), np.ones((H, W), np.float32),
                                             [j for j in range(3) if j != i], 0.0, np.ones((H, W), bool))
            assert rec.depth_tolerance(1) == pytest.approx(1.25 / f if gsd else 0.003)
            ys, xs = np.array([30, 30]), np.array([40, 40])
            count, _, _ = rec._confirm(1, ys, xs, np.array([1 + 1.0 / f, 1 + 1.6 / f]), True)
            want = [2, 0] if gsd or f == 400 else [0, 0]           # 0.003: 1.2 footprints at 400 px, 0.3 at 100
            assert count.tolist() == want, (f, gsd, count)


def test_a_measured_depth_is_averaged_with_measurements_only():
    """Fusion of a measured crest (a bump in a plain panel): of the three other views, two measured it and one
    filled its hole flat, 0.8 footprints behind. All three confirm it, but its point is the mean of the
    measurements; a filled depth still averages with every depth that confirms it. Off, the fill pulls it back."""
    from wing_inspection.core.dense import DepthMap

    H, W, f = 60, 80, 100.0
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    views = []
    for c in (-0.02, 0.0, 0.02, 0.04):                        # a plane at z = 1
        T = np.eye(4)
        T[0, 3] = -c
        views.append(DenseView(f"v{len(views)}", np.zeros((H, W, 3), np.uint8), K, T, np.ones((H, W), np.uint8)))
    for first in (True, False):
        rec = DenseReconstructor(DenseConfig(check_views=3, fuse_measured_first=first))
        for v in views:
            rec.add_view(v)
        for i in range(4):
            filled = i == 3
            d = np.full((H, W), 1 + 0.8 / f if filled else 1.0, np.float32)
            rec.depth_maps[i] = DepthMap(d, np.zeros((H, W, 3), np.float32), np.ones((H, W), np.float32),
                                         [j for j in range(4) if j != i], 0.0, np.full((H, W), not filled))
        ys, xs = np.array([30, 30]), np.array([40, 40])
        count, seen, mean = rec._confirm(1, ys, xs, np.ones(2), True, own_measured=np.array([True, False]))
        assert count.tolist() == [3, 3] and seen.tolist() == [3, 3]
        want = 1.0 if first else 1 + 0.2 / f                  # the fill is one of four points in the mean
        assert mean[0, 2] == pytest.approx(want, abs=1e-5), (first, mean[0])
        assert mean[1, 2] == pytest.approx(1 + 0.2 / f, abs=1e-5)


def test_views_worked_on_in_parallel_give_what_one_thread_gives_and_torch_threads_come_back(flight):
    import torch

    cfg, truth, fl = flight
    views = [prepare_view(f.image_id, r.rgb, cam, f.cam_from_world, r.part) for f, cam, r in fl[:5]]
    sparse, _ = sample_surface(truth, 2000, np.random.default_rng(0))
    one = dense_reconstruct(views, sparse, DenseConfig(threads=1))          # one view at a time, one thread
    assert torch.get_num_threads() == 1
    two = dense_reconstruct(views, sparse, DenseConfig(threads=2))          # two views at a time, one thread each
    assert torch.get_num_threads() == 2                                     # put back after each parallel section
    assert len(two.cloud) > 500 and len(two.cloud) == len(one.cloud)
    for name, dm in one.depth_maps.items():                                 # after fills, hull and all
        assert np.array_equal(dm.depth, two.depth_maps[name].depth, equal_nan=True)
        assert np.array_equal(dm.measured, two.depth_maps[name].measured)
    order = lambda c: np.lexsort(c.points.T)                                # noqa: E731
    assert np.array_equal(one.cloud.points[order(one.cloud)], two.cloud.points[order(two.cloud)])
