"""Calibration set: a printed chessboard seen by a drone's camera from varied poses.

The board is rendered analytically (ray-plane intersection, area-sampled with supersampling) through
the same distorted camera model as the flight, so the truth corners reproject onto the rendered
corners to a few hundredths of a pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from wing_inspection.core.camera import CameraModel
from wing_inspection.sim.render import pixel_rays


@dataclass(frozen=True)
class Board:
    """``cols x rows`` inner corners, ``square_m`` squares, a one-square white margin."""

    cols: int = 9
    rows: int = 6
    square_m: float = 0.022

    def corners(self) -> np.ndarray:
        """``[rows*cols x 3]`` inner corners in the board frame (m, z = 0), OpenCV's row-major order."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.stack([i.ravel() * self.square_m, j.ravel() * self.square_m, np.zeros(i.size)], 1)


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([rx, ry, rz], float))[0]


def board_poses(cam: CameraModel, board: Board, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """``n`` 4x4 ``cam_from_board`` poses of a careful capture: the board pushed into every corner and
    against every edge of the image (where distortion is strongest), tilted up to ~35 degrees."""
    sq = board.square_m
    outline = np.array([[-1.5 * sq, -1.5 * sq, 0], [(board.cols + 0.5) * sq, -1.5 * sq, 0],
                        [(board.cols + 0.5) * sq, (board.rows + 0.5) * sq, 0], [-1.5 * sq, (board.rows + 0.5) * sq, 0]])
    centre_board = np.array([(board.cols - 1) * sq / 2, (board.rows - 1) * sq / 2, 0])
    w_m = (board.cols + 2) * sq
    corners = [(-1, -1), (1, -1), (-1, 1), (1, 1)]
    places = corners + [(0, -1), (0, 1), (-1, 0), (1, 0)] + corners + [(0, 0)]
    margin = 0.006 * cam.width
    poses = []
    for k in range(n):
        sx, sy = places[k % len(places)]
        for attempt in range(200):
            big = sx == 0 or sy == 0
            fill = (rng.uniform(0.45, 0.6) if big else rng.uniform(0.3, 0.42)) * 0.99**attempt
            z = cam.fx * w_m / (fill * cam.width)
            tilt = 0.6 * 0.99**attempt
            R = _rotation(rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.uniform(-0.3, 0.3))
            t = np.array([0.0, 0.0, z]) - R @ centre_board
            # slide the board in its depth plane until its sheet touches the chosen corner/edge
            for _ in range(3):
                uv = cam.project(outline @ R.T + t)
                if not np.all(np.isfinite(uv)):
                    break
                shift = np.zeros(2)
                for axis, side, size in ((0, sx, cam.width), (1, sy, cam.height)):
                    if side < 0:
                        shift[axis] = margin + 1 - uv[:, axis].min()
                    elif side > 0:
                        shift[axis] = size - margin - 1 - uv[:, axis].max()
                    else:
                        shift[axis] = size / 2 - uv[:, axis].mean() + rng.normal(0, 0.03) * size
                t[:2] += shift / np.array([cam.fx, cam.fy]) * t[2]
            uv = cam.project(outline @ R.T + t)
            if np.all(np.isfinite(uv)) and uv[:, 0].min() > margin and uv[:, 1].min() > margin \
                    and uv[:, 0].max() < cam.width - margin and uv[:, 1].max() < cam.height - margin:
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, t
                poses.append(T)
                break
        else:
            raise ValueError(f"cannot fit a {board.cols}x{board.rows} board into a {cam.width}x{cam.height} view")
    return poses


def _tri(f: np.ndarray) -> np.ndarray:
    """Integral of the +-1 square wave of period 2 (+1 on [0, 1)): a triangle wave."""
    return 1 - np.abs(1 - np.mod(f, 2))


def _filtered_square(f: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The square wave box-filtered over a footprint ``w`` (in squares): exact area anti-aliasing."""
    w = np.maximum(w, 1e-6)
    return (_tri(f + w / 2) - _tri(f - w / 2)) / w


def _filtered_step(d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Fraction of a footprint of width ``w`` lying at positive signed distance ``d``."""
    return np.clip(d / np.maximum(w, 1e-9) + 0.5, 0, 1)


def render_board(cam: CameraModel, board: Board, cam_from_board: np.ndarray, rng: np.random.Generator, *,
                 noise: bool = True, blur_sigma_px: float = 0.5) -> np.ndarray:
    """``[H x W]`` uint8 grey image of the board in front of a textured wall.

    Each pixel is the board's reflectance box-filtered over the pixel's footprint on the board
    (analytic anti-aliasing), so edges and corners are where the geometry puts them.
    """
    H, W = cam.height, cam.width
    dirs = pixel_rays(cam)
    R, t = cam_from_board[:3, :3], cam_from_board[:3, 3]
    n = R[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (n @ t) / (dirs @ n)
        p = (dirs * s[:, None] - t) @ R  # board frame
    sq = board.square_m
    fx = (p[:, 0] / sq).reshape(H, W)
    fy = (p[:, 1] / sq).reshape(H, W)
    # footprint of one pixel on the board, in squares
    wx = np.abs(np.gradient(fx, axis=1)) + np.abs(np.gradient(fx, axis=0))
    wy = np.abs(np.gradient(fy, axis=1)) + np.abs(np.gradient(fy, axis=0))
    sx, sy = _filtered_square(fx, wx), _filtered_square(fy, wy)
    dark = 0.5 * (1 + sx * sy)
    in_sq = (_filtered_step(fx + 1, wx) * _filtered_step(board.cols - fx, wx)
             * _filtered_step(fy + 1, wy) * _filtered_step(board.rows - fy, wy))
    on_paper = (_filtered_step(fx + 1.5, wx) * _filtered_step(board.cols + 0.5 - fx, wx)
                * _filtered_step(fy + 1.5, wy) * _filtered_step(board.rows + 0.5 - fy, wy))
    on_paper = np.where(s.reshape(H, W) > 0, np.nan_to_num(on_paper), 0.0)
    d3 = dirs.reshape(H, W, 3)
    wall = 0.35 + 0.05 * np.sin(d3[..., 0] * 40) * np.cos(d3[..., 1] * 33)
    white, black = 0.88, 0.07
    board_val = white - (white - black) * np.nan_to_num(dark * in_sq)
    img = on_paper * board_val + (1 - on_paper) * wall
    img *= 0.9 + 0.15 * (1 - np.abs(d3[..., 0]))  # a gentle illumination gradient
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    dn = img * 255
    if noise:
        dn = dn + rng.normal(0, 1, dn.shape) * np.sqrt(0.3 + 0.006 * dn)  # calibration: good light, low ISO
    return np.clip(np.round(dn), 0, 255).astype(np.uint8)


def project_corners(cam: CameraModel, board: Board, cam_from_board: np.ndarray) -> np.ndarray:
    """Truth corners ``[rows*cols x 2]`` in distorted pixels (OpenCV projectPoints with the truth model)."""
    rvec = cv2.Rodrigues(cam_from_board[:3, :3])[0]
    uv, _ = cv2.projectPoints(board.corners(), rvec, cam_from_board[:3, 3], cam.K, cam.dist)
    return uv.reshape(-1, 2)


def angle_deg(T: np.ndarray) -> float:
    """Tilt of the board plane against the image plane (degrees)."""
    return math.degrees(math.acos(abs(T[2, 2])))
