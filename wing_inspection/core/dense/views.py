"""Posed pinhole views (:func:`prepare_view` undistorts and scales an image and its mask), their depth maps, and
normals from a depth map."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from wing_inspection.core.camera import CameraModel
from wing_inspection.core.cloud import LabelledCloud
from wing_inspection.core.dense.config import DenseError


@dataclass
class DenseView:
    """A posed pinhole view: undistorted ``image`` (RGB uint8), ``K``, ``cam_from_world`` 4x4, ``label`` mask."""

    name: str
    image: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    label: np.ndarray | None = None
    depth_range: tuple[float, float] | None = None

    @property
    def R(self) -> np.ndarray:
        return np.asarray(self.cam_from_world)[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return np.asarray(self.cam_from_world)[:3, 3]

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def shape(self) -> tuple[int, int]:
        return self.image.shape[:2]

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points -> (pixels [N x 2], depth [N])."""
        pc = pts @ self.R.T + self.t
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (pc @ self.K.T)[:, :2] / z[:, None]
        return uv, z


def scaled_K(K: np.ndarray, s: float) -> np.ndarray:
    """K of an image resized by ``s`` (pixel centres at integer coordinates)."""
    out = np.array(K, float)
    out[0, 0] *= s
    out[1, 1] *= s
    out[0, 1] *= s
    out[0, 2] = (K[0, 2] + 0.5) * s - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * s - 0.5
    return out


def prepare_view(name: str, image: np.ndarray, camera: CameraModel, cam_from_world: np.ndarray,
                 label: np.ndarray | None = None, max_image_size: int = 0) -> DenseView:
    """Undistort ``image`` (and nearest-neighbour ``label``) to a pinhole camera, resized to ``max_image_size``."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.size == 0 or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise DenseError(f"view {name}: expected an RGB uint8 image, got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    if (w, h) != (camera.width, camera.height):
        raise DenseError(f"view {name}: image is {w}x{h} but its camera is {camera.width}x{camera.height}")
    if label is not None and np.asarray(label).shape[:2] != (h, w):
        raise DenseError(f"view {name}: mask is {np.asarray(label).shape[:2]} but the image is {(h, w)}")
    s = min(1.0, max_image_size / max(w, h)) if max_image_size > 0 else 1.0
    nw, nh = int(round(w * s)), int(round(h * s))
    newK = scaled_K(camera.K, s) if s < 1 else camera.K.copy()
    newK[0, 1] = 0.0
    if camera.distortion_model == "equidistant":
        m1, m2 = cv2.fisheye.initUndistortRectifyMap(camera.K, camera.dist[:4], np.eye(3), newK, (nw, nh),
                                                     cv2.CV_32FC1)
    else:
        m1, m2 = cv2.initUndistortRectifyMap(camera.K, camera.dist, None, newK, (nw, nh), cv2.CV_32FC1)
    und = cv2.remap(img, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    lab = None
    if label is not None:
        lab = cv2.remap(np.asarray(label, np.uint8), m1, m2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
    T = np.eye(4)
    T[:3, :] = np.asarray(cam_from_world, float)[:3, :]
    return DenseView(name, und, newK, T, lab)


@dataclass
class DepthMap:
    """Depth (m, NaN where none), world normals, NCC confidence and the sources used, at the view's size."""

    depth: np.ndarray
    normal: np.ndarray
    confidence: np.ndarray
    sources: list[int]
    seconds: float
    measured: np.ndarray | None = None   # True where the depth came from matching, not from hole filling
    poses: dict[int, np.ndarray] | None = None  # cam_from_world of the view and its sources when computed
    filled: bool = False  # holes filled (at computation, or from confirmed depths before fusion)


@dataclass
class DenseResult:
    """The fused cloud and what happened per view."""

    cloud: LabelledCloud
    depth_maps: dict[str, DepthMap]
    skipped: dict[str, str]
    per_view: dict[str, dict]
    seconds: float
    voxel_m: float
    photometric: dict = field(default_factory=dict)   # the photometric step's figures (empty: it did not run)


def normals_from_depth(depth: np.ndarray, v: DenseView) -> np.ndarray:
    """World-frame unit normals from the depth map's neighbours, facing the camera (float32, computed over the
    box that holds depths; elsewhere the normal faces the camera)."""
    h, w = depth.shape
    rays, facing = pixel_rays(tuple(np.asarray(v.K, float).ravel()), h, w)
    n = facing.copy()
    rows, cols = np.nonzero(np.isfinite(depth).any(1))[0], np.nonzero(np.isfinite(depth).any(0))[0]
    if len(rows):
        y0, y1 = max(rows[0] - 1, 0), min(rows[-1] + 2, h)
        x0, x1 = max(cols[0] - 1, 0), min(cols[-1] + 2, w)
        dep = depth[y0:y1, x0:x1].astype(np.float32)
        P = [rays[y0:y1, x0:x1, a] * dep for a in range(3)]          # camera-frame points, one plane per axis
        dx = [np.zeros_like(dep) for _ in range(3)]
        dy = [np.zeros_like(dep) for _ in range(3)]
        for a in range(3):
            np.subtract(P[a][:, 2:], P[a][:, :-2], out=dx[a][:, 1:-1])
            np.subtract(P[a][2:], P[a][:-2], out=dy[a][1:-1])
        c = [dx[1] * dy[2] - dx[2] * dy[1], dx[2] * dy[0] - dx[0] * dy[2], dx[0] * dy[1] - dx[1] * dy[0]]
        norm = np.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
        good = np.isfinite(norm) & (norm >= 1e-12)
        inv = np.where(good, 1.0 / np.where(good, norm, 1.0), 0.0).astype(np.float32)
        sub = n[y0:y1, x0:x1]
        for k in range(3):
            sub[..., k] = np.where(good, c[k] * inv, sub[..., k])
        # no two measured neighbours (borders of holes) keep the camera-facing normal
        Pz = [np.nan_to_num(p) for p in P]
        flip = (sub[..., 0] * Pz[0] + sub[..., 1] * Pz[1] + sub[..., 2] * Pz[2]) > 0
        sub[flip] *= -1
    return (n.reshape(-1, 3) @ v.R.astype(np.float32)).reshape(h, w, 3).astype(np.float32)


@functools.lru_cache(maxsize=4)
def pixel_rays(K: tuple, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Rays ``K^-1 (u, v, 1)`` of every pixel [h x w x 3] and their unit opposites (camera-facing normals),
    float32, read-only: a view's depth map is turned into normals several times (after each fill and pass)."""
    Kinv = np.linalg.inv(np.asarray(K, float).reshape(3, 3)).astype(np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ Kinv.T
    facing = -rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    rays.flags.writeable = False
    facing.flags.writeable = False
    return rays, facing
