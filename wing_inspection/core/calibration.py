"""Module 1: chessboard camera calibration (Zhang's method) an inspector can trust.

``calibrate_from_chessboard`` detects corners (OpenCV's sector-based detector with its accuracy
flag; the classic detector plus sub-pixel refinement as fallback), calibrates the plumb_bob model
(rational polynomial and fisheye as options), rejects outlier views with the reason, gives the
standard deviation of every intrinsic, the board poses in metres and how well the corners cover the
image. :func:`check_quality` is the gate: RMS and coverage bounds, or a clear refusal.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wing_inspection.core.camera import CameraModel
from wing_inspection.errors import WingInspectionError

log = logging.getLogger(__name__)

MODELS = ("plumb_bob", "rational_polynomial", "equidistant")
DETECT_LONG_EDGE = 1600
REGION_NAMES = [["top-left corner", "top edge", "top-right corner"],
                ["left edge", "centre", "right edge"],
                ["bottom-left corner", "bottom edge", "bottom-right corner"]]


class CalibrationError(WingInspectionError):
    """Calibration is impossible with these images or settings."""


class CalibrationQualityError(CalibrationError):
    """Calibration ran but fails the quality gate; ``result`` holds it for inspection."""

    def __init__(self, message: str, result: CalibrationResult) -> None:
        super().__init__(message)
        self.result = result


@dataclass(frozen=True)
class CalibrationConfig:
    """Parameters of module 1 (``calibration_node`` and ``wing-inspect calibrate``)."""

    board_cols: int = field(default=9, metadata={"help": "inner corners across the board"})
    board_rows: int = field(default=6, metadata={"help": "inner corners down the board"})
    square_size_m: float = field(default=0.022, metadata={"help": "side of one square (paper: 22 mm)"})
    model: str = field(default="plumb_bob", metadata={
        "help": "plumb_bob (k1 k2 p1 p2 k3), rational_polynomial (k1..k6) or equidistant (fisheye k1..k4)"})
    detector: str = field(default="auto", metadata={
        "help": "auto (sector-based, classic as fallback), sb (sector-based only) or classic"})
    max_rms_px: float = field(default=0.5, metadata={"help": "quality gate: largest accepted RMS reprojection error"})
    min_coverage: float = field(default=0.5, metadata={
        "help": "quality gate: smallest share of the image (8x6 cells) holding corners"})
    min_views: int = field(default=3, metadata={"help": "fewest usable views to calibrate"})
    outlier_factor: float = field(default=2.5, metadata={
        "help": "reject a view whose RMS exceeds this multiple of the median view RMS (and 0.3 px)"})
    camera_name: str = field(default="camera", metadata={"help": "camera_name in the camera_info YAML"})
    workers: int = field(default=2, metadata={"help": "threads for corner detection"})

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise CalibrationError(f"unknown distortion model {self.model!r}; use one of {', '.join(MODELS)}")
        if self.board_cols < 2 or self.board_rows < 2:
            raise CalibrationError(f"board must have at least 2x2 inner corners, got {self.board_cols}x{self.board_rows}")
        if self.detector not in ("auto", "sb", "classic"):
            raise CalibrationError(f"unknown detector {self.detector!r}; use auto, sb or classic")

    def object_points(self) -> np.ndarray:
        """``[rows*cols x 3]`` corners in the board frame (m), OpenCV's order (x along a row first)."""
        j, i = np.mgrid[0:self.board_rows, 0:self.board_cols]
        return np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], 1).astype(np.float32) * self.square_size_m


@dataclass
class ViewResult:
    """One input image: whether it was used, why not, and its reprojection error."""

    name: str
    found: bool
    used: bool = False
    detector: str = ""
    rms_px: float | None = None
    reason: str = ""
    corners: np.ndarray | None = field(default=None, repr=False)   # [N x 2] px
    cam_from_board: np.ndarray | None = field(default=None, repr=False)

    def to_json(self) -> dict[str, Any]:
        d = {"name": self.name, "found": self.found, "used": self.used, "detector": self.detector,
             "rms_px": None if self.rms_px is None else round(self.rms_px, 5), "reason": self.reason}
        if self.cam_from_board is not None:
            d["cam_from_board"] = np.round(self.cam_from_board, 8).tolist()
        return d


@dataclass
class Coverage:
    """How much of the image the used corners cover."""

    fraction: float
    grid: np.ndarray              # [gy x gx] bool: cell holds a corner
    missing_regions: list[str]    # named thirds of the image with little coverage

    def to_json(self) -> dict[str, Any]:
        return {"fraction": round(self.fraction, 4), "grid": self.grid.astype(int).tolist(),
                "missing_regions": self.missing_regions}


@dataclass
class CalibrationResult:
    """Everything the calibration found; ``camera`` is the estimate."""

    camera: CameraModel
    rms_px: float
    views: list[ViewResult]
    std: dict[str, float]
    coverage: Coverage
    config: CalibrationConfig
    seconds: float = 0.0

    @property
    def used_views(self) -> list[ViewResult]:
        return [v for v in self.views if v.used]

    @property
    def rejected_views(self) -> list[ViewResult]:
        return [v for v in self.views if not v.used]

    def to_json(self) -> dict[str, Any]:
        cam = self.camera
        return {
            "rms_px": round(self.rms_px, 5),
            "camera": {"name": cam.name, "width": cam.width, "height": cam.height, "K": np.round(cam.K, 6).tolist(),
                       "distortion_model": cam.distortion_model, "dist": np.round(cam.dist, 8).tolist()},
            "intrinsics": {k: round(float(v), 6) for k, v in _intrinsic_values(cam).items()},
            "std": {k: round(float(v), 8) for k, v in self.std.items()},
            "views_used": len(self.used_views), "views_total": len(self.views),
            "views": [v.to_json() for v in self.views],
            "coverage": self.coverage.to_json(),
            "board": {"cols": self.config.board_cols, "rows": self.config.board_rows,
                      "square_size_m": self.config.square_size_m},
            "seconds": round(self.seconds, 3), "opencv": cv2.__version__,
        }


def _intrinsic_values(cam: CameraModel) -> dict[str, float]:
    names = _dist_names(cam.distortion_model)
    out = {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}
    out.update({n: float(v) for n, v in zip(names, cam.dist)})
    return out


def _dist_names(model: str) -> list[str]:
    if model == "equidistant":
        return ["k1", "k2", "k3", "k4"]
    if model == "rational_polynomial":
        return ["k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"]
    return ["k1", "k2", "p1", "p2", "k3"]


# ------------------------------------------------------------------------------------ detection


def load_gray(path: str | Path) -> np.ndarray:
    """Grey image of a file; CalibrationError when empty or not an image."""
    path = Path(path)
    if not path.is_file() or path.stat().st_size == 0:
        raise CalibrationError(f"{path} is missing or empty")
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None or img.size == 0:
        raise CalibrationError(f"{path} is not a readable image (corrupt or unknown format)")
    return img


def detect_corners(gray: np.ndarray, cols: int, rows: int, detector: str = "auto") -> tuple[np.ndarray | None, str]:
    """Inner corners ``[rows*cols x 2]`` (px) and the detector that found them, or (None, "")."""
    if gray.ndim == 3:
        gray = cv2.cvtColor(gray, cv2.COLOR_RGB2GRAY)
    corners, used = None, ""
    # Large images: find the board on a copy of at most DETECT_LONG_EDGE px (the sector-based
    # detector costs ~2 s on 10 MP), then refine at full resolution below.
    scale = min(1.0, DETECT_LONG_EDGE / max(gray.shape))
    small = gray if scale == 1.0 else cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    if detector in ("auto", "sb"):
        flags = cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, found = cv2.findChessboardCornersSB(small, (cols, rows), flags=flags)
        if ok:
            corners, used = found, "sb"
    if corners is None and detector in ("auto", "classic"):
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, found = cv2.findChessboardCorners(small, (cols, rows), flags=flags)
        if ok:
            corners, used = found, "classic"
    if corners is None:
        return None, ""
    if scale != 1.0:  # pixel centres: x_full = (x_small + 0.5) / scale - 0.5
        corners = (corners + 0.5) / scale - 0.5
    # Sub-pixel refinement on the saddle: the sector-based detector's estimate is biased by up to
    # ~0.15 px on small, tilted, distorted squares (measured on rendered boards with known corners);
    # the gradient-orthogonality refinement removes most of it. Window: ~0.3 of the corner spacing.
    c = corners.reshape(-1, 2)
    grid = c.reshape(rows, cols, 2)
    spacing = min(np.linalg.norm(np.diff(grid, axis=0), axis=2).min(), np.linalg.norm(np.diff(grid, axis=1), axis=2).min())
    win = int(np.clip(0.3 * spacing, 2, 15))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-5)
    refined = cv2.cornerSubPix(gray, c.reshape(-1, 1, 2).astype(np.float32), (win, win), (-1, -1), crit)
    return refined.reshape(-1, 2).astype(np.float64), used

def _suggest_board(gray: np.ndarray, cols: int, rows: int) -> str:
    """A hint when the expected board is never found: the largest nearby size the image holds
    (the classic detector also finds sub-boards, so the largest one is the board)."""
    found = [(c * r, c, r) for c in range(max(2, cols - 3), cols + 4) for r in range(max(2, rows - 3), rows + 4)
             if (c, r) != (cols, rows) and cv2.findChessboardCorners(gray, (c, r), flags=cv2.CALIB_CB_FAST_CHECK)[0]]
    if not found:
        return ""
    _, c, r = max(found)
    return f"; the images seem to hold a {c}x{r} board: pass --board {c}x{r}"


# ---------------------------------------------------------------------------------- calibration


def _calibrate(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int], model: str):
    """-> rms, K, dist, rvecs, tvecs, std (array or None), per-view rms."""
    if model == "equidistant":
        o = [p.reshape(-1, 1, 3).astype(np.float64) for p in obj]
        i = [p.reshape(-1, 1, 2).astype(np.float64) for p in img]
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
        rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(o, i, size, np.eye(3), np.zeros(4), flags=flags, criteria=crit)
        per_view = []
        for p3, p2, rv, tv in zip(o, i, rvecs, tvecs):
            proj, _ = cv2.fisheye.projectPoints(p3, rv, tv, K, D)
            per_view.append(float(np.sqrt(np.mean(np.sum((proj - p2) ** 2, axis=-1)))))
        return rms, K, D.ravel(), rvecs, tvecs, None, np.array(per_view)
    flags = cv2.CALIB_RATIONAL_MODEL if model == "rational_polynomial" else 0
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    o = [p.astype(np.float32) for p in obj]
    i = [p.reshape(-1, 1, 2).astype(np.float32) for p in img]
    rms, K, D, rvecs, tvecs, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
        o, i, size, None, None, flags=flags, criteria=crit)
    n = 8 if model == "rational_polynomial" else 5
    return rms, K, D.ravel()[:n], rvecs, tvecs, std_in.ravel(), per_view.ravel()


def image_coverage(corners: Iterable[np.ndarray], width: int, height: int, grid: tuple[int, int] = (8, 6)) -> Coverage:
    """Share of an ``8 x 6`` grid of cells holding at least one corner, and the named thirds lacking them."""
    gx, gy = grid
    cells = np.zeros((gy, gx), bool)
    fine = np.zeros((9, 9), bool)
    for c in corners:
        c = np.asarray(c).reshape(-1, 2)
        ix = np.clip((c[:, 0] / width * gx).astype(int), 0, gx - 1)
        iy = np.clip((c[:, 1] / height * gy).astype(int), 0, gy - 1)
        cells[iy, ix] = True
        fx = np.clip((c[:, 0] / width * 9).astype(int), 0, 8)
        fy = np.clip((c[:, 1] / height * 9).astype(int), 0, 8)
        fine[fy, fx] = True
    missing = []
    for r in range(3):
        for q in range(3):
            if fine[3 * r:3 * r + 3, 3 * q:3 * q + 3].mean() < 0.5:
                missing.append(REGION_NAMES[r][q])
    return Coverage(float(cells.mean()), cells, missing)


def _pose(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, float).reshape(3)
    return T


def calibrate_from_chessboard(images: Sequence[tuple[str, np.ndarray | str | Path]],
                              config: CalibrationConfig = CalibrationConfig()) -> CalibrationResult:
    """Calibrate one camera from chessboard views.

    ``images``: ``(name, grey/RGB array or file path)`` pairs, all of one size. Raises
    :class:`CalibrationError` (naming the files and what was expected) when fewer than
    ``min_views`` views hold the board. The quality gate is separate: :func:`check_quality`.
    """
    t0 = time.perf_counter()
    if not images:
        raise CalibrationError("no images given; expected chessboard photos of the camera to calibrate")
    cols, rows = config.board_cols, config.board_rows
    grays, bad_files, (width, height) = _load_grays(images)

    def detect(g):
        return (None, "") if g is None else detect_corners(g, cols, rows, config.detector)

    with ThreadPoolExecutor(max_workers=max(1, config.workers)) as pool:  # OpenCV releases the GIL
        found = list(pool.map(detect, grays))
    views: list[ViewResult] = []
    for (name, _), g, (corners, det) in zip(images, grays, found):
        if g is None:
            views.append(ViewResult(name, False, reason="unreadable or empty file"))
        elif corners is None:
            views.append(ViewResult(name, False, reason=f"no {cols}x{rows} chessboard found"))
        else:
            views.append(ViewResult(name, True, used=True, detector=det, corners=corners))
    usable = [v for v in views if v.found]
    if len(usable) < config.min_views:
        hint = ""
        first = next((g for g in grays if g is not None), None)
        if not usable and first is not None:
            hint = _suggest_board(first, cols, rows)
        missing = [v.name for v in views if not v.found]
        raise CalibrationError(
            f"only {len(usable)} of {len(views)} images show a {cols}x{rows} inner-corner chessboard "
            f"(at least {config.min_views} needed); no board in: {', '.join(missing)}{hint}"
            + (f"; unreadable: {'; '.join(bad_files)}" if bad_files else ""))
    rms, K, D, std = _calibrate_rejecting_outliers(views, (width, height), config)
    names = _dist_names(config.model)
    std_map: dict[str, float] = {}
    if std is not None:
        for key, val in zip(["fx", "fy", "cx", "cy"] + names, std):
            std_map[key] = float(val)
    cam = CameraModel(width, height, K, D, config.model, name=config.camera_name)
    coverage = image_coverage([v.corners for v in views if v.used], width, height)
    result = CalibrationResult(cam, float(rms), views, std_map, coverage, config, time.perf_counter() - t0)
    log.info("calibrated %s from %d/%d views: RMS %.3f px, coverage %.0f %%", config.camera_name,
             len(result.used_views), len(views), rms, 100 * coverage.fraction)
    return result


def _load_grays(images: Sequence[tuple[str, np.ndarray | str | Path]]
                ) -> tuple[list[np.ndarray | None], list[str], tuple[int, int]]:
    """Each view as grey (None where unreadable), the reasons of the unreadable ones, and the one size (w, h)."""
    def load(item):
        name, src = item
        if isinstance(src, np.ndarray):
            if src.size == 0:
                raise CalibrationError(f"{name}: empty image")
            return src if src.ndim == 2 else cv2.cvtColor(src, cv2.COLOR_RGB2GRAY)
        return load_gray(src)

    grays: list[np.ndarray | None] = []
    bad_files: list[str] = []
    for item in images:
        try:
            grays.append(load(item))
        except CalibrationError as err:
            bad_files.append(str(err))
            grays.append(None)
    sizes = {g.shape for g in grays if g is not None}
    if not sizes:
        raise CalibrationError("no readable image: " + "; ".join(bad_files))
    if len(sizes) > 1:
        raise CalibrationError(f"images differ in size ({', '.join(f'{w}x{h}' for h, w in sorted(sizes))}): "
                               "one calibration is for one camera at one resolution")
    height, width = next(iter(sizes))
    return grays, bad_files, (width, height)


def _calibrate_rejecting_outliers(views: list[ViewResult], size: tuple[int, int], config: CalibrationConfig):
    """Calibrate on the used views, dropping the worst view while its RMS exceeds ``outlier_factor`` x the median
    (and more than ``min_views`` remain); sets each used view's RMS and board pose. ``(rms, K, D, std)``."""
    obj = config.object_points()
    while True:
        used = [v for v in views if v.used]
        rms, K, D, rvecs, tvecs, std, per_view = _calibrate([obj] * len(used), [v.corners for v in used],
                                                            size, config.model)
        for v, e, rv, tv in zip(used, per_view, rvecs, tvecs):
            v.rms_px = float(e)
            v.cam_from_board = _pose(rv, tv)
        median = float(np.median(per_view))
        worst = int(np.argmax(per_view))
        limit = max(config.outlier_factor * median, 0.3)
        if per_view[worst] > limit and len(used) > config.min_views:
            v = used[worst]
            v.used = False
            v.reason = (f"outlier: reprojection RMS {per_view[worst]:.3f} px is {per_view[worst] / median:.1f}x "
                        f"the median {median:.3f} px (blurred, moving, or a misdetected corner)")
            log.info("rejected view %s: %s", v.name, v.reason)
            continue
        return rms, K, D, std


def check_quality(result: CalibrationResult, force: bool = False) -> list[str]:
    """The quality gate. Returns the problems; raises :class:`CalibrationQualityError` unless ``force``."""
    cfg = result.config
    problems = []
    if result.rms_px > cfg.max_rms_px:
        problems.append(f"RMS reprojection error {result.rms_px:.3f} px exceeds {cfg.max_rms_px} px "
                        "(blurred or moving views, a bent board, or the wrong distortion model)")
    if result.coverage.fraction < cfg.min_coverage:
        where = ", ".join(result.coverage.missing_regions) or "the image borders"
        problems.append(f"corners cover {100 * result.coverage.fraction:.0f} % of the image (needs "
                        f"{100 * cfg.min_coverage:.0f} %); add views with the board in the {where}")
    if problems and not force:
        raise CalibrationQualityError("calibration refused: " + "; ".join(problems)
                                      + " (force to accept)", result)
    return problems


def distortion_displacement(cam: CameraModel, step_px: int = 16) -> np.ndarray:
    """``[N x 2]`` pixel displacement distorted -> ideal (``K`` applied, no distortion) over a grid of the image.

    Two models agree on the lens when these fields agree; comparing them with the same ``K``
    separates distortion from focal length.
    """
    u, v = np.meshgrid(np.arange(0, cam.width, step_px, dtype=float), np.arange(0, cam.height, step_px, dtype=float))
    pts = np.stack([u.ravel(), v.ravel()], 1)
    return cam.undistort_pixels(pts) - pts


def max_distortion_difference_px(est: CameraModel, truth: CameraModel, step_px: int = 16,
                                 within: np.ndarray | None = None) -> float:
    """Largest difference (px) between the distortion fields of two models over the image.

    ``within``: points ``[N x 2]`` (e.g. every corner used) whose convex hull limits the comparison to
    where the calibration saw the board; outside it the model is extrapolated.
    """
    d = distortion_displacement(est, step_px) - distortion_displacement(truth, step_px)
    u, v = np.meshgrid(np.arange(0, est.width, step_px, dtype=float), np.arange(0, est.height, step_px, dtype=float))
    keep = np.ones(u.size, bool)
    if within is not None:
        hull = cv2.convexHull(np.asarray(within, np.float32).reshape(-1, 1, 2))
        keep = np.array([cv2.pointPolygonTest(hull, (float(a), float(b)), False) >= 0
                         for a, b in zip(u.ravel(), v.ravel())])
    return float(np.linalg.norm(d[keep], axis=1).max())


# ------------------------------------------------------------------------------- camera_info YAML


def view_diversity(corners: np.ndarray, width: int, height: int) -> np.ndarray:
    """camera_calibration's view descriptor: board centre x, y, size and skew, each in [0, 1]."""
    c = np.asarray(corners).reshape(-1, 2)
    hull = cv2.convexHull(c.astype(np.float32)).reshape(-1, 2)
    area = cv2.contourArea(hull)
    x = (c[:, 0].mean() - 0.25 * width) / (0.5 * width)
    y = (c[:, 1].mean() - 0.25 * height) / (0.5 * height)
    size = math.sqrt(area / (width * height))
    rect = cv2.minAreaRect(c.astype(np.float32))
    w, h = rect[1]
    skew = 1 - min(w, h) / max(w, h, 1e-9)
    return np.clip(np.array([x, y, size, skew]), 0, 1)


def select_views(frames: Iterable[tuple[str, np.ndarray]], config: CalibrationConfig, *, min_distance: float = 0.12,
                 max_views: int = 40) -> list[tuple[str, np.ndarray]]:
    """Keep the frames of a video/bag whose board adds diversity (see :func:`view_diversity`)."""
    kept: list[tuple[str, np.ndarray, np.ndarray]] = []
    for name, img in frames:
        gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        corners, _ = detect_corners(gray, config.board_cols, config.board_rows, config.detector)
        if corners is None:
            continue
        desc = view_diversity(corners, gray.shape[1], gray.shape[0])
        if kept and min(np.linalg.norm(desc - d) for _, _, d in kept) < min_distance:
            continue
        kept.append((name, gray, desc))
        if len(kept) >= max_views:
            break
    return [(n, g) for n, g, _ in kept]


__all__ = ["select_views", "CalibrationConfig", "CalibrationError", "CalibrationQualityError", "CalibrationResult",
           "calibrate_from_chessboard", "check_quality",
           "detect_corners", "image_coverage", "max_distortion_difference_px", "view_diversity", "asdict"]
