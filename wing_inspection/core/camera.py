"""Pinhole camera with plumb_bob (Brown-Conrady) distortion, the model of sensor_msgs/CameraInfo."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of one camera.

    ``K`` is the 3x3 matrix in pixels; ``dist`` the distortion coefficients in the order of
    ``distortion_model`` (plumb_bob: k1 k2 p1 p2 k3; rational_polynomial: k1 k2 p1 p2 k3 k4 k5 k6;
    equidistant: k1 k2 k3 k4).
    """

    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    distortion_model: str = "plumb_bob"
    name: str = "camera"

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "dist", np.asarray(self.dist, dtype=np.float64).ravel())

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def projection_matrix(self) -> np.ndarray:
        """3x4 P of an unrectified monocular camera: ``[K | 0]``."""
        return np.hstack([self.K, np.zeros((3, 1))])

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project points in the camera optical frame [N x 3] (m) to distorted pixels [N x 2].

        Points behind the camera come back as NaN.
        """
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = p[:, 0] / z
            yn = p[:, 1] / z
        xd, yd = distort_normalized(xn, yn, self.dist, self.distortion_model)
        uv = np.stack([self.fx * xd + self.K[0, 1] * yd + self.cx, self.fy * yd + self.cy], axis=1)
        uv[z <= 0] = np.nan
        return uv

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels [N x 2] to the pixels an ideal pinhole camera with the same ``K`` would see (OpenCV's
        iterative inversion of :meth:`project`'s distortion): where epipolar geometry holds exactly."""
        import cv2

        p = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if len(p) == 0 or not np.any(self.dist):
            return p.reshape(-1, 2).copy()
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        if self.distortion_model == "equidistant":
            d = np.zeros(4)
            d[: min(4, len(self.dist))] = self.dist[:4]
            out = cv2.fisheye.undistortPoints(p, self.K, d, P=self.K, criteria=crit)
        else:
            out = cv2.undistortPoints(p, self.K, self.dist, R=None, P=self.K, criteria=crit)
        return out.reshape(-1, 2)


def intrinsics_problem(K, dist, width: int, height: int) -> str | None:
    """What makes these intrinsics unusable (a sentence), or None: K all zero (uncalibrated), NaN or infinite
    values, focal lengths not positive, no image size, the principal point outside the image."""
    K = np.asarray(K, np.float64).reshape(-1)
    dist = np.asarray(dist, np.float64).reshape(-1)
    if K.size != 9 or K[0] == 0:
        return "no intrinsic matrix K (all zero: uncalibrated)"
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist))):
        return "NaN or infinite values in K or D"
    fx, fy, cx, cy = K[0], K[4], K[2], K[5]
    if fx <= 0 or fy <= 0:
        return f"focal lengths must be positive, got fx={fx:g} fy={fy:g}"
    if width <= 0 or height <= 0:
        return f"image size must be positive, got {width}x{height}"
    if not (0 <= cx <= width and 0 <= cy <= height):
        return f"principal point ({cx:g}, {cy:g}) lies outside the {width}x{height} image"
    return None


def distort_normalized(
    x: np.ndarray, y: np.ndarray, dist: np.ndarray, model: str = "plumb_bob"
) -> tuple[np.ndarray, np.ndarray]:
    """Apply lens distortion to normalised image coordinates (x = X/Z, y = Y/Z), as OpenCV does."""
    d = np.zeros(8)
    d[: min(8, len(dist))] = np.asarray(dist, dtype=np.float64)[:8]
    if model == "equidistant":
        r = np.hypot(x, y)
        theta = np.arctan(r)
        k1, k2, k3, k4 = d[:4]
        theta_d = theta * (1 + k1 * theta**2 + k2 * theta**4 + k3 * theta**6 + k4 * theta**8)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(r > 1e-12, theta_d / r, 1.0)
        return x * scale, y * scale
    k1, k2, p1, p2, k3, k4, k5, k6 = d
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0]),
            roll_rad: float = 0.0) -> np.ndarray:
    """4x4 ``cam_from_world`` of a camera at ``eye`` looking at ``target`` (optical frame: x right, y down)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    if roll_rad:
        c, s = math.cos(roll_rad), math.sin(roll_rad)
        x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T
