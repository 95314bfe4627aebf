"""Keyframe selection for the live dense stage: which posed images add a viewpoint worth a depth map.

An image becomes a keyframe when its viewing direction differs from every keyframe's by ``angle_deg``, or its
centre lies ``distance`` (a share of the scene size) from every keyframe's. The scene size is the extent of the
sparse points (5th to 95th percentile diagonal).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from wing_inspection.core.geometry import camera_center


def scene_size(points: np.ndarray | None) -> float:
    """The diagonal of the 5th-95th percentile box of the scene points (1.0 with 10 points or fewer)."""
    if points is not None and len(points) > 10:
        lo, hi = np.percentile(points, [5, 95], axis=0)
        return float(np.linalg.norm(hi - lo))
    return 1.0


def is_new_viewpoint(T: np.ndarray, keyframes: Iterable[np.ndarray | None], angle_deg: float,
                     distance_m: float) -> bool:
    """Whether the camera ``T`` (``cam_from_world``) differs from every keyframe pose in ``keyframes`` (None:
    skipped) by at least ``angle_deg`` of viewing direction or ``distance_m`` of centre."""
    z, c = T[2, :3], camera_center(T)
    for E in keyframes:
        if E is None:
            continue
        ang = np.degrees(np.arccos(np.clip(float(z @ E[2, :3]), -1, 1)))
        if ang < angle_deg and np.linalg.norm(c - camera_center(E)) < distance_m:
            return False
    return True


def select_keyframes(candidates: Sequence[np.ndarray], keyframes: Sequence[np.ndarray | None], angle_deg: float,
                     distance_m: float) -> list[int]:
    """Indices of ``candidates`` (poses, in arrival order) that become keyframes, each judged against the
    existing ``keyframes`` and the candidates taken before it."""
    taken: list[int] = []
    for k, T in enumerate(candidates):
        if is_new_viewpoint(T, [*keyframes, *(candidates[j] for j in taken)], angle_deg, distance_m):
            taken.append(k)
    return taken
