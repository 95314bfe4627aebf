"""Keypoint refinement: detector-noisy matches on a faintly textured plane seen 25-50 degrees apart."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from wing_inspection.core.features import Features, Matches
from wing_inspection.core.keypoint_refine import (
    LazyRefineImages,
    RefineConfig,
    RefineImage,
    RefineRef,
    _lk,
    _local_affines,
    refine_keypoints,
    refine_stream,
)

W, H = 640, 480


def _skin(rng: np.random.Generator, size: int = 1200) -> np.ndarray:
    """Low-contrast grain like painted skin: blurred noise, ~6 grey levels of std around 150."""
    t = cv2.GaussianBlur(rng.normal(0, 1, (size, size)).astype(np.float32), (0, 0), 2.0)
    return 150 + 6 * t / t.std()


def _homography(yaw_deg: float, shift: float) -> np.ndarray:
    """Image of the texture plane (texture px -> image px) from a camera turned ``yaw_deg`` about its y axis."""
    f = 600.0
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    # plane z = 0 in world (texture px at 1 mm), camera 700 mm in front, looking at (shift, 0)
    c = np.array([shift + 700 * np.sin(a), 0, -700 * np.cos(a)])
    t = -R @ c
    S = np.array([[1, 0, -600], [0, 1, -600], [0, 0, 1]], float)   # texture centre at world origin
    return K @ np.column_stack([R[:, 0], R[:, 1], t]) @ S


def _view(tex: np.ndarray, Hm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    img = cv2.warpPerspective(tex, Hm, (W, H), flags=cv2.INTER_CUBIC, borderValue=0)
    return np.clip(img + rng.normal(0, 0.7, img.shape), 0, 255).astype(np.uint8)


def _map(Hm: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = np.column_stack([p, np.ones(len(p))]) @ Hm.T
    return q[:, :2] / q[:, 2:]


def _features(kp: np.ndarray) -> Features:
    return Features(kp.astype(np.float32), np.ones(len(kp), np.float32), np.zeros((len(kp), 8), np.float32), (W, H))


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(3)
    tex = _skin(rng)
    Hs = [_homography(a, s) for a, s in ((-25.0, -20.0), (0.0, 0.0), (25.0, 20.0))]
    imgs = [_view(tex, Hm, rng) for Hm in Hs]
    # points of the texture seen by all three views, well inside the images
    g = np.stack(np.meshgrid(np.arange(420, 780, 18.0), np.arange(430, 770, 18.0)), -1).reshape(-1, 2)
    truth = [_map(Hm, g) for Hm in Hs]
    inside = np.all([(t[:, 0] > 20) & (t[:, 0] < W - 20) & (t[:, 1] > 20) & (t[:, 1] < H - 20) for t in truth], 0)
    truth = [t[inside] for t in truth]
    # a detector's independent localisation error: ~1.2 px per axis, at most 2.5 px
    noisy = [t + np.clip(rng.normal(0, 1.2, t.shape), -2.5, 2.5) for t in truth]
    return imgs, truth, noisy


def test_refined_keypoints_land_on_the_true_correspondence(scene):
    imgs, truth, noisy = scene
    n = len(truth[0])
    assert n > 200
    ref_img, new_img = RefineImage.from_image(imgs[0]), RefineImage.from_image(imgs[1])
    idx = np.column_stack([np.arange(n), np.arange(n)])
    # the anchor (first view) is exact: the error left is the refinement's own
    out, st = refine_keypoints(_features(noisy[1]), new_img, [RefineRef(truth[0], noisy[0], ref_img, idx)])
    before = np.linalg.norm(noisy[1] - truth[1], axis=1)
    after = np.linalg.norm(out.keypoints - truth[1], axis=1)
    assert st["moved"] >= 0.9 * n
    assert np.median(before) > 1.2
    assert np.median(after) < 0.25, np.median(after)
    assert np.mean(after < 1.0) > 0.95
    # 50 degrees apart: translation-only Lucas-Kanade (no local affine) is biased by the perspective change
    far = RefineImage.from_image(imgs[2])
    out, _ = refine_keypoints(_features(noisy[2]), far, [RefineRef(truth[0], noisy[0], ref_img, idx)])
    affine = np.median(np.linalg.norm(out.keypoints - truth[2], axis=1))
    plain, _ = _lk(ref_img, far, truth[0], noisy[2], np.repeat(np.eye(2)[None], n, 0), RefineConfig())
    assert affine < 0.25
    assert np.median(np.linalg.norm(plain - truth[2], axis=1)) > 2 * affine


def test_a_chain_of_views_keeps_one_track_consistent(scene):
    """Three views in a stream: the third is refined against the second (nearest), whose keypoints were refined
    against the first, so the track stays on one surface point across all three."""
    imgs, truth, noisy = scene
    n = len(truth[0])
    ids = ["a", "b", "c"]
    feats = {i: _features(k) for i, k in zip(ids, [truth[0], noisy[1], noisy[2]])}
    ar = np.arange(n)
    matches = {("a", "b"): Matches(np.column_stack([ar, ar]), np.ones(n)),
               ("c", "b"): Matches(np.column_stack([ar, ar]), np.ones(n)),   # stored the other way round
               ("a", "c"): Matches(np.column_stack([ar, ar]), np.ones(n))}
    prepared = {i: RefineImage.from_image(im) for i, im in zip(ids, imgs)}
    out, st = refine_stream(feats, matches, prepared, ids)
    assert np.array_equal(out["a"].keypoints, feats["a"].keypoints)   # the first image anchors the chain
    for k, i in ((1, "b"), (2, "c")):
        err = np.linalg.norm(out[i].keypoints - truth[k], axis=1)
        assert np.median(err) < 0.3, (i, np.median(err))
    assert st["moved"] >= 1.8 * n
    # disabled: nothing moves
    same, _ = refine_stream(feats, matches, prepared, ids, RefineConfig(enabled=False))
    assert all(np.array_equal(same[i].keypoints, feats[i].keypoints) for i in ids)
    # prepared on demand with only one held at a time (what run_sparse does over a whole flight): the same
    # keypoints, each image rebuilt when a later one needs it again
    lazy = LazyRefineImages(dict(zip(ids, imgs)), keep=1)
    out_lazy, _ = refine_stream(feats, matches, lazy, ids)
    assert all(np.array_equal(out_lazy[i].keypoints, out[i].keypoints) for i in ids)
    assert lazy.held() == 1 and lazy.built > len(ids) and len(lazy) == 3 and sorted(lazy) == ids


def test_flat_images_and_few_matches_leave_keypoints_where_they_were(scene):
    imgs, truth, noisy = scene
    n = len(truth[0])
    idx = np.column_stack([np.arange(n), np.arange(n)])
    flat = RefineImage.from_image(np.full((H, W), 128, np.uint8))
    out, st = refine_keypoints(_features(noisy[1]), flat, [RefineRef(truth[0], noisy[0], flat, idx)])
    assert st["moved"] == 0 and np.array_equal(out.keypoints, _features(noisy[1]).keypoints)
    ref_img, new_img = RefineImage.from_image(imgs[0]), RefineImage.from_image(imgs[1])
    out, st = refine_keypoints(_features(noisy[1]), new_img, [RefineRef(truth[0], noisy[0], ref_img, idx[:5])])
    assert st["moved"] == 0
    empty, st = refine_keypoints(_features(np.zeros((0, 2))), new_img, [RefineRef(truth[0], noisy[0], ref_img,
                                                                                 np.zeros((0, 2), int))])
    assert len(empty) == 0 and st["moved"] == 0


def test_a_large_image_is_refined_at_the_working_size(scene):
    """Keypoints are in full-size pixels; the refinement runs at the network's size and maps back."""
    imgs, truth, noisy = scene
    n = len(truth[0])
    big = [cv2.resize(im, (2 * W, 2 * H), interpolation=cv2.INTER_CUBIC) for im in imgs[:2]]
    up = lambda p: (p + 0.5) * 2 - 0.5   # noqa: E731 - pixel centres at full size
    ref_img, new_img = RefineImage.from_image(big[0], W), RefineImage.from_image(big[1], W)
    assert ref_img.scale == pytest.approx(0.5) and ref_img.gray.shape == (H, W)
    idx = np.column_stack([np.arange(n), np.arange(n)])
    out, _ = refine_keypoints(_features(up(noisy[1])), new_img, [RefineRef(up(truth[0]), up(noisy[0]), ref_img, idx)])
    err = np.linalg.norm(out.keypoints - up(truth[1]), axis=1)
    assert np.median(err) < 0.6, np.median(err)   # 0.25 px at the working size, doubled


def test_keypoints_on_panel_lines_are_fixed_along_the_line_by_their_neighbours():
    """A dark panel line on smooth sealant: the window's gradients all point across the line, so grey levels
    fix a keypoint on it across the line only. Matches that slipped along the line (what LightGlue's 3-10 px
    errors on the demo flight are) are put back by the prior at the local affine's prediction; without the
    prior they stay."""
    rng = np.random.default_rng(5)
    tex = _skin(rng)
    rows = np.arange(440, 780, 48)
    for y in rows:   # a smooth sealed seam: no grain within 20 px, a 3 px line 45 grey levels darker
        tex[y - 20:y + 21, :] = 150
        tex[y - 1:y + 2, :] -= 45
    tex = cv2.GaussianBlur(tex, (0, 0), 0.8)
    Hs = [_homography(a, s) for a, s in ((0.0, 0.0), (25.0, 20.0))]
    imgs = [_view(tex, Hm, rng) for Hm in Hs]
    on_line = np.stack(np.meshgrid(np.arange(420, 780, 15.0), rows.astype(float)), -1).reshape(-1, 2)
    between = np.stack(np.meshgrid(np.arange(427, 780, 15.0), rows[:-1] + 24.0), -1).reshape(-1, 2)
    g = np.concatenate([on_line, between])
    truth = [_map(Hm, g) for Hm in Hs]
    inside = np.all([(t[:, 0] > 20) & (t[:, 0] < W - 20) & (t[:, 1] > 20) & (t[:, 1] < H - 20) for t in truth], 0)
    g, truth = g[inside], [t[inside] for t in truth]
    line = np.isin(g[:, 1], rows)
    assert line.sum() > 80 and (~line).sum() > 80
    along = _map(Hs[1], g + [1.0, 0.0]) - truth[1]
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    noisy1 = truth[1] + np.clip(rng.normal(0, 1.2, truth[1].shape), -2.5, 2.5)
    # a matcher's along-the-line slips on the line keypoints: 2.5-4 px either way
    slip = rng.uniform(2.5, 4.0, n_all := len(g)) * rng.choice([-1.0, 1.0], n_all)
    noisy1[line] = truth[1][line] + slip[line, None] * along[line]
    n = len(g)
    idx = np.column_stack([np.arange(n), np.arange(n)])
    ref_img, new_img = RefineImage.from_image(imgs[0]), RefineImage.from_image(imgs[1])
    err = {}
    for name, cfg in (("prior", RefineConfig(prior_weight=0.003, max_prediction_gap_px=3.0)), ("none", RefineConfig())):
        out, _ = refine_keypoints(_features(noisy1), new_img, [RefineRef(truth[0], truth[0], ref_img, idx)], cfg)
        d = out.keypoints - truth[1]
        err[name] = (np.abs(np.sum(d * along, 1))[line], np.abs(np.sum(d * along[:, ::-1] * [1, -1], 1))[line],
                     np.linalg.norm(d, axis=1)[~line])
    before = np.abs(np.sum((noisy1 - truth[1]) * along, 1))[line]
    assert np.median(before) > 2.5
    # grey levels alone cannot see the slip (measured 3.4 px left of 3.3); the prior takes it to ~0.6 px, the
    # prediction's own error from 1.2 px-noisy neighbours
    assert np.median(err["none"][0]) > 0.8 * np.median(before), np.median(err["none"][0])
    assert np.median(err["prior"][0]) < 0.3 * np.median(before), (np.median(err["prior"][0]), np.median(before))
    # across the line and on the grain, the prior costs nothing
    assert np.median(err["prior"][1]) < 0.15
    assert np.median(err["prior"][2]) < 0.3


def test_neighbours_on_one_line_take_the_missing_direction_from_the_pair():
    """16 nearest matches all on one panel line fix the local affine along the line only; the weak prior at the
    pair's global affine supplies the other direction instead of a failed (or wild) fit."""
    rng = np.random.default_rng(2)
    A_true = np.array([[0.92, 0.18], [-0.07, 1.05]])
    line = np.column_stack([np.arange(100, 500, 8.0), np.full(50, 240.0)])
    spread = rng.uniform([50, 20], [590, 460], (200, 2))
    spread = spread[np.abs(spread[:, 1] - 240) > 100]   # the rest of the pair, away from the line
    q_ref = np.concatenate([line, spread])
    q_new = q_ref @ A_true.T + [12.0, -7.0] + rng.normal(0, 0.7, q_ref.shape)
    anchors = line[10:40]
    A0, t0, ok0 = _local_affines(anchors, q_ref, q_new, 16, 120.0, prior=0.0)
    A1, t1, ok1 = _local_affines(anchors, q_ref, q_new, 16, 120.0, prior=100.0)
    err0 = np.abs(A0 - A_true).max((1, 2))
    assert np.all(~ok0 | (err0 > 0.2))   # without the prior: refused or wrong across the line
    assert ok1.all()
    assert np.abs(A1 - A_true).max() < 0.05
    pred = anchors + t1   # the anchors' own positions in the new image
    assert np.median(np.linalg.norm(pred - (anchors @ A_true.T + [12.0, -7.0]), axis=1)) < 0.5


def test_matches_their_neighbours_put_elsewhere_are_dropped(scene):
    """Local affine consistency: on a plane seen 25 degrees apart, matches with one side detector-noisy (1.2 px per
    axis, what the refinement leaves to the other side) stay, and near misses of 5-9 px (LightGlue's wrong matches
    between adjacent views) go, whatever their direction, along the epipolar line too; at 0 px every match is
    kept; the tolerance is in the network's pixels."""
    from wing_inspection.core.features import FeatureConfig
    from wing_inspection.core.keypoint_refine import consistent, locally_consistent

    _, truth, noisy = scene
    rng = np.random.default_rng(7)
    n = len(truth[0])
    wrong = rng.random(n) < 0.15
    ang = rng.uniform(0, 2 * np.pi, n)
    kp1 = noisy[2].copy()
    kp1[wrong] = truth[2][wrong] + rng.uniform(5.0, 9.0, (wrong.sum(), 1)) * np.column_stack([np.cos(ang), np.sin(ang)])[wrong]
    idx = np.column_stack([np.arange(n), np.arange(n)])
    keep = locally_consistent(truth[1], kp1, idx, 4.0)
    assert wrong.sum() > 40 and (~wrong).sum() > 250
    assert np.mean(keep[~wrong]) > 0.97, np.mean(keep[~wrong])   # 0.981 measured
    assert np.mean(~keep[wrong]) > 0.9, np.mean(~keep[wrong])
    f0, f1 = _features(truth[1]), _features(kp1)
    m = Matches(idx, np.ones(n, np.float32))
    assert len(consistent(f0, f1, m, FeatureConfig(consistency_px=0.0))) == n
    kept = consistent(f0, f1, m, FeatureConfig(consistency_px=4.0)).indices[:, 0]
    assert np.array_equal(kept, np.flatnonzero(keep))
    # the same pixels in images of twice the network's size (1280 px, network 640): 4 px there is 8 px here
    big = [dataclasses.replace(f, image_size=(2 * W, 2 * H)) for f in (f0, f1)]
    loose = consistent(*big, m, FeatureConfig(consistency_px=4.0, resize_long_edge=W)).indices[:, 0]
    assert len(loose) > len(kept) and np.mean(np.isin(np.flatnonzero(wrong), loose)) > 0.5
