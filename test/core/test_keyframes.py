"""The live stages' core rules: keyframe selection (dense node) and keeping a re-adjusted model in the frame
already published (pose node)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wing_inspection.core.geometry import camera_center
from wing_inspection.core.keyframes import is_new_viewpoint, scene_size, select_keyframes
from wing_inspection.core.poses import SparseModel, in_frame_of
from wing_inspection.sim.render import look_at


def _ring(n: int, radius: float = 2.0) -> list[np.ndarray]:
    return [look_at(np.array([np.cos(a), np.sin(a), 0.4]) * radius, np.zeros(3))
            for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]


def test_scene_size_is_the_robust_diagonal_of_the_points():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (5000, 3)) * [2.0, 1.0, 0.5]
    assert scene_size(pts) == pytest.approx(0.9 * np.linalg.norm([4.0, 2.0, 1.0]), rel=0.03)
    assert scene_size(None) == 1.0 and scene_size(pts[:10]) == 1.0


def test_keyframes_are_the_poses_a_new_direction_or_place_away():
    """A ring of 72 cameras 5 deg apart: with 9 deg and a distance larger than the ring, every other one is
    taken; a camera at a keyframe's place looking the same way is not, one 20 deg turned is."""
    ring = _ring(72)
    taken = select_keyframes(ring, [], angle_deg=9.0, distance_m=10.0)
    assert taken == list(range(0, 72, 2))
    assert select_keyframes(ring, [], angle_deg=9.0, distance_m=0.0) == list(range(72))   # every place is new
    T = ring[0]
    turned = T.copy()
    turned[:3, :3] = Rotation.from_euler("y", 20, degrees=True).as_matrix() @ T[:3, :3]
    turned[:3, 3] = -turned[:3, :3] @ camera_center(T)
    assert not is_new_viewpoint(T.copy(), [T], 9.0, 1.0)
    assert is_new_viewpoint(turned, [T, None], 9.0, 1.0)


def _model(poses: dict[str, np.ndarray], points: np.ndarray) -> SparseModel:
    n = len(points)
    return SparseModel(poses, points, np.zeros((n, 3), np.uint8), np.full(n, 3), np.zeros(n), {}, Path("."))


def test_a_re_adjusted_model_is_mapped_back_onto_the_published_frame():
    ring = {f"d1/{k}": T for k, T in enumerate(_ring(12))}
    pts = np.random.default_rng(1).normal(size=(200, 3))
    published = _model(ring, pts)
    # the same model as a new adjustment returns it: scaled 3x, rotated and moved (another gauge)
    s, R, t = 3.0, Rotation.from_rotvec([0.2, -0.5, 0.9]).as_matrix(), np.array([1.0, -2.0, 0.5])
    moved = published.transformed(s, R, t)
    back, sim = in_frame_of(moved, published)
    assert sim is not None and sim[0] == pytest.approx(1 / 3, rel=1e-6)
    for i, T in ring.items():
        np.testing.assert_allclose(back.cam_from_world[i], T, atol=1e-6)
    np.testing.assert_allclose(back.points, pts, atol=1e-6)
    # nothing to map onto: the model as it is
    assert in_frame_of(moved, None) == (moved, None)
