"""Module 5: dense multi-view stereo inside the part masks, on CPU (torch; the same code runs on CUDA).

The paper runs CMVS/PMVS restricted to the Mask R-CNN regions. COLMAP's PatchMatch needs CUDA, so
this is our own MVS, written for a laptop CPU:

1. **Views**: images undistorted to a pinhole camera (:func:`prepare_view`), optionally scaled to a
   processing size, with the part label mask; depth range from the sparse points each view sees.
2. **Source views** per reference: the ``num_sources`` views with the best product of overlap (share of
   the reference's scene points they see) and a Gaussian preference for a ~10 degree triangulation
   angle (COLMAP/MVSNet style), within ``[min_angle_deg, max_angle_deg]``.
3. **Depth**: coarse-to-fine plane sweep over a 3-level image pyramid, cropped to the mask's bounding box.
   Level 0 sweeps ``depth_samples`` fronto-parallel planes uniform in inverse depth; finer levels test
   ``2 * refine_radius + 1`` per-pixel hypotheses around the upsampled estimate. The photometric
   cost is zero-mean NCC over a ``window`` (gain and offset invariant: shadows, exposure) that weighs the
   aircraft's pixels only (``masked_windows``: no background across a silhouette; ``part_windows``: only the
   pixel's own part, so no other skin across a junction), aggregated as
   the mean of the best half of the sources (occlusion robust); parabolic sub-sample refinement; pixels
   of too little texture or with low NCC get no depth; so do windows whose only structure is a linear
   ramp (smooth shading, the flanks of a highlight), which zero-mean NCC matches at any shift: their
   ramp-removed std must reach ``min_detail_snr`` times the image noise. The score is the per-pixel confidence.
4. **Holes** (textureless paint between seams, most of an airliner's skin): before fusion each view's
   holes are filled from a local quadratic fit of inverse depth (:func:`fill_depth_holes`, radii 16 then
   32 px, never across parts, no extrapolation) resting only on its measured depths that another view's
   measured depths confirm (``fill_from_confirmed``): a planar/quadric prior on reliable points, the
   idea of ACMP (Xu and Tao, AAAI 2020) without its PatchMatch. What stays empty (``hull_fill``): the
   depth where the ray enters the visual hull of every view's mask, for a hole whose rim of confirmed depths
   the hull meets (:meth:`DenseReconstructor._hull_fill`): the untextured belly that cameras above see only
   obliquely is bounded by the silhouettes to about a millimetre; a skin the masks do not bound is left empty.
5. **Geometric consistency** (:meth:`DenseReconstructor.fuse`): a depth survives if at least
   ``min_consistent`` of the ``check_views`` (any overlapping view up to ``check_max_angle_deg``) reproject
   onto it within ``geo_px`` (their depth sampled bilinearly) and ``geo_depth_gsd``, and those are at least
   ``min_consistent_ratio`` of the views that hold an unoccluded depth there; its point is the mean of the
   agreeing back-projections (of a measured depth: the agreeing measured ones, ``fuse_measured_first``).
6. **Fusion**: one point per ``voxel_m`` voxel (auto: the ground sample distance), with mean colour and
   normal, the majority part label of the masks and the number of views that saw it; where a voxel holds
   measured points, the fills in it are left out (``fuse_measured_first``).
"""

from __future__ import annotations

import functools
import math
import threading
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from wing_inspection.core.camera import CameraModel
from wing_inspection.core.cloud import LabelledCloud, voxel_fuse
from wing_inspection.core.device import resolve_device
from wing_inspection.errors import WingInspectionError


class DenseError(WingInspectionError):
    """Dense reconstruction cannot run on the given input."""


@dataclass(frozen=True)
class DenseConfig:
    """Options of the dense stage (ROS parameters of dense_node, CLI options)."""

    use_masks: bool = field(default=True, metadata={"help": "estimate depth inside the part masks only (paper Fig. 17b)"})
    max_image_size: int = field(default=1280, metadata={"help": "long edge the views are processed at (px)"})
    num_sources: int = field(default=6, metadata={"help": "source views per reference view"})
    min_sources: int = field(default=2, metadata={"help": "skip a reference view with fewer usable sources"})
    min_angle_deg: float = field(default=2.0, metadata={"help": "smallest triangulation angle of a source"})
    max_angle_deg: float = field(default=40.0, metadata={"help": "largest triangulation angle of a source"})
    best_angle_deg: float = field(default=10.0, metadata={"help": "preferred triangulation angle"})
    depth_samples: int = field(default=48, metadata={"help": "planes of the coarse sweep (inverse depth)"})
    levels: int = field(default=2, metadata={"help": "pyramid levels (coarse sweep on the smallest)"})
    refine_radius: int = field(default=3, metadata={"help": "per-pixel hypotheses either side on finer levels"})
    slanted_sweeps: bool = field(default=False, metadata={
        "help": "also sweep planes tilted about the camera axes on the coarse level (oblique skins)"})
    refine_iters: int = field(default=1, metadata={
        "help": "extra re-searches at full size around the median-smoothed surface"})
    propagation_iters: int = field(default=0, metadata={
        "help": "jump-flooding rounds at full size: pixels try their neighbours' depths (0: off)"})
    window: int = field(default=7, metadata={"help": "NCC window (odd, px)"})
    masked_windows: bool = field(default=True, metadata={
        "help": "with masks, the NCC window weighs the reference's aircraft pixels only: a window on a silhouette "
                "(a thin tail cone, a wing tip) otherwise matches the background edge, which other views see "
                "elsewhere on a curved skin (demo flight, truth poses: p90 0.209 against 0.219 % of span, false "
                "findings 9 against 12); the texture gates keep the plain window"})
    part_windows: bool = field(default=True, metadata={
        "help": "with masked windows, a pixel's window weighs the pixels of its own part only: at a junction (the "
                "fuselage under a horizontal tail, a fin or wing root) the window otherwise straddles two skins "
                "at different depths (demo flights, truth poses: 13 and 13 false findings against 11 and 17, "
                "p90 the same)"})
    contour_band_px: int = field(default=0, metadata={
        "help": "with masked windows, the windows also leave out the mask pixels this close to the background: the "
                "optics blur the silhouette's edge into them, and on a curved skin each view's silhouette lies "
                "elsewhere on the surface, so that edge matched gives depths behind the skin that neighbouring "
                "views confirm. Demo flights, truth poses (session 21): the false findings inside the wings (-4.1 "
                "and -3.6 mm, the views from behind read 7-30 mm behind the skin there) go, but the wing tips, "
                "then all hole and hull fills, turn into +3.4 to +3.8 mm bumps, and the 3 mm dent at y -0.37 "
                "reads 1.6 mm instead of 3.5: 12 false findings either way at a 1.6 mm tolerance, so 0 (off). A "
                "band at the junctions of two parts as well made bumps of 5-9 mm on the tail"})
    silhouette_confirm_px: int = field(default=0, metadata={
        "help": "a depth within this many px of its view's silhouette counts only the confirmations of views that "
                "see the point farther than this inside their own mask: on a curved skin the neighbours of a view "
                "match their own silhouettes' blurred edges the same wrong way (see contour_band_px) and confirm "
                "it. Demo flights, truth poses, 5 px (session 21): dense p90 0.167 / 0.166 % of span against 0.187 "
                "/ 0.185, the wings' interior false findings go, 11 false findings at 1.6 mm against 12 undamaged; "
                "but the 3 mm dent at y -0.37 reads 1.56 mm instead of 3.53 (that depth was partly the same "
                "artefact), so 0 (off)"})
    min_ncc: float = field(default=0.5, metadata={"help": "lowest aggregated NCC kept"})
    min_texture: float = field(default=1.0, metadata={"help": "lowest grey-level std in the window (0..255) kept"})
    min_detail_snr: float = field(default=2.5, metadata={
        "help": "lowest grey-level std of the window once its best linear ramp is removed, in units of the image "
                "noise (Immerkaer estimate inside the mask): zero-mean NCC cannot tell shifts of a ramp apart "
                "(smooth shading, highlights), so such windows match at any depth; 0: off"})
    detail_order: int = field(default=1, metadata={
        "help": "min_detail_snr's fit removed from each window: 1 its linear ramp, 2 its quadratic surface (the "
                "curved shading of a small-radius skin, a highlight's crest). Demo flight, undamaged, truth poses, "
                "2 (session 25): 16 false findings against 13, the tail cone's the same (-6.4 mm), so 1"})
    centre_window: int = field(default=0, metadata={
        "help": "a pixel keeps its depth only if the window this size around it (odd, px) passes min_detail_snr "
                "as well: a window matches on its strongest feature, so the plain pixels a few px from a seam or a "
                "silhouette take the feature's depth, wrong by their distance to it times the skin's slope (at "
                "grazing incidence several mm a pixel: their error maps show red and blue bands either side of "
                "every seam). Demo flight, undamaged, truth poses, 3 (session 25): dense 0.044 / 0.163 % of span "
                "against 0.056 / 0.186, the strongest accuracy lever measured, but the hull fills that take over "
                "read +2.3 to +3.3 mm out (the hull over a wing's upper skin is bounded only by its edges' "
                "silhouettes), so 19 false findings at a fixed 1.6 mm against 13 (25 at the adaptive 1.20 mm; "
                "without hull fills 23, the dense cloud 0.055 / 0.181): 0 (off) until the hull fills are tighter"})
    epipolar_snr: float = field(default=0.0, metadata={
        "help": "a source scores a pixel only where the reference window varies along that source's epipolar line: "
                "the window's std of the grey-level derivative along the line (its mean, a ramp, taken out) must "
                "reach this many times the image noise. A seam or a silhouette parallel to the line matches at "
                "any shift along it (the aperture problem). Demo flight, undamaged, truth poses, 1.5 (session 25): "
                "17 false findings against 13, the tail cone's the same, its views still 7-9 mm behind at 3: that "
                "bias is not the aperture problem, so 0 (off)"})
    fill_radius_px: int = field(default=32, metadata={
        "help": "fill depth holes of low texture up to this far from measured pixels, inside one part (0: off); "
                "filled depths must pass the same multi-view consistency check"})
    fill_order: int = field(default=2, metadata={
        "help": "hole fill model of inverse depth: 1 plane, 2 quadratic (follows curved skins across a panel)"})
    fill_max_residual: float = field(default=0.008, metadata={
        "help": "refuse a fill whose fit residual exceeds this share of the depth"})
    fill_max_offcentre: float = field(default=0.5, metadata={
        "help": "refuse a fill whose supporting pixels' centroid lies farther than this share of the radius from "
                "it (one-sided support: an extrapolation, e.g. up to a cylinder's silhouette)"})
    fill_from_confirmed: bool = field(default=True, metadata={
        "help": "fill holes before fusion, from the measured depths another view confirms (else at depth "
                "computation from every measured depth)"})
    fill_support_views: int = field(default=2, metadata={
        "help": "with fill_from_confirmed: other views' measured depths that must confirm a supporting depth"})
    fill_support_ratio: float = field(default=0.4, metadata={
        "help": "... and that share of the check views holding an unoccluded measured depth there (a highlight's "
                "virtual image, confirmed by the few views that see the highlight, must not carry fills)"})
    fill_support_edge_px: float = field(default=0.0, metadata={
        "help": "with fill_from_confirmed: a measured depth this close (px) to its view's silhouette (or the image "
                "border) supports no fill: the optics blur the background into the edge, and views around a curved "
                "skin match their blurred edges the same wrong way and confirm each other (the wing tips' supports "
                "read 3-15 mm behind the skin, the interior ones within 1-3 mm). Demo flights, truth poses, 6 px "
                "(session 25): dense 0.053 / 0.175 % of span against 0.056 / 0.186, but the tips' fills turn from "
                "-3.5 mm dents into +2.8 to +3.4 mm bumps, 18 false findings undamaged at the adaptive 1.40 mm (13 "
                "at a fixed 1.6 mm, as without) and the 3 mm dent at y -0.37 is missed (its depth was partly the "
                "same artefact), so 0 (off)"})
    fill_confirm_fills: bool = field(default=True, metadata={
        "help": "let other views' filled depths confirm a filled depth (else only measured depths do)"})
    hull_fill: bool = field(default=True, metadata={
        "help": "fill what holes remain from the visual hull of every view's mask, where the hull meets the "
                "hole's measured rim (the belly: untextured skin that cameras above see only obliquely)"})
    hull_max_outside: int = field(default=2, metadata={
        "help": "views whose mask may miss a point still inside the hull (clutter in front, mask errors)"})
    hull_search_rel: float = field(default=0.06, metadata={
        "help": "the hull is searched within this share of the depth around the nearest confirmed depth"})
    hull_rim_rel: float = field(default=0.003, metadata={
        "help": "largest median gap between the hull and a hole's confirmed rim depths (share of the depth)"})
    hull_min_tangent: int = field(default=0, metadata={
        "help": "a hull fill keeps a pixel only where at least this many views have its point within "
                "hull_tangent_px of their silhouette: the hull lies on a convex skin where many views' contours "
                "cross it, and stands off it (a roof over a wing's upper skin, cut by a few views' cones) where "
                "few do (ring views round a sphere: 20-26 of 72 within 2.5 px; over a plate: 3-10). Demo flight, "
                "undamaged, truth poses, 10 (session 26): with centre_window 3 the hull fills' bumps shrink, 22 "
                "false findings against 25 (16 against 19 at a fixed 1.6 mm); at the defaults 13 against 13 and "
                "dense p90 0.191 against 0.186 % of span, so 0 (off)"})
    hull_tangent_px: float = field(default=2.5, metadata={
        "help": "hull_min_tangent: how close to a view's silhouette (inside its mask, px) counts as tangent"})
    min_consistent: int = field(default=3, metadata={"help": "other views' depth maps that must agree with a depth"})
    min_consistent_ratio: float = field(default=0.6, metadata={
        "help": "share of the check views that hold an unoccluded depth there which must agree with a depth"})
    cross_view: bool = field(default=False, metadata={
        "help": "before fusing a view, re-score its depths against its neighbours' depth maps warped into it"})
    check_views: int = field(default=12, metadata={
        "help": "views whose depth maps are asked to confirm a depth: the sources, then the next best overlapping"})
    check_max_angle_deg: float = field(default=70.0, metadata={
        "help": "largest angle between a view and the views that may confirm its depths"})
    geo_px: float = field(default=2.0, metadata={
        "help": "reprojection tolerance of the consistency check (px). 1 px with geo_rel_depth 0.0015 (demo "
                "flight, truth poses, session 24): dense median / p90 0.034 / 0.121 % of span against 0.056 / "
                "0.186, completeness 88.8 against 91.1 %, but the 20-view ~1 MP set keeps 122,351 points of 355,278"})
    geo_rel_depth: float = field(default=0.003, metadata={
        "help": "relative depth tolerance of the check (0.003: 4 mm at 1.3 m) where geo_depth_gsd is 0"})
    geo_depth_gsd: float = field(default=1.25, metadata={
        "help": "depth tolerance of the check in the view's ground sample distances (depth / focal length in px), "
                "so that it follows the depth resolution: 1.25 is 0.0015 of the depth at the demo's 826 px focal "
                "length and 0.003 at 480 px wide views (0: geo_rel_depth). Demo flight, truth poses (session 26), "
                "against geo_rel_depth 0.003: dense median / p90 0.036 / 0.126 % of span against 0.056 / 0.186, "
                "447,296 points against 645,266; with DeviationConfig's measured_only 11 and 7 false findings on "
                "two undamaged flights against 13 and 12, 9 damaged against 12, the dents sized 0.37 / 0.74 mm "
                "off against 0.81 / 0.73"})
    occlusion_gap_rel: float = field(default=0.05, metadata={
        "help": "a check view whose surface lies in front of a depth by less than this share of the depth, and "
                "faces it, disagrees (a highlight's virtual image lies a few mm behind a shiny convex skin); 0: off"})
    voxel_m: float = field(default=0.0, metadata={"help": "fusion voxel (m); 0: the median ground sample distance"})
    fuse_measured_first: bool = field(default=True, metadata={
        "help": "measurements before guesses: a measured depth's point is the mean of the agreeing views' measured "
                "depths (their fills may confirm it but are not averaged in), and a fusion voxel that holds measured "
                "points is their mean alone; hole fills make a voxel only where none was measured (false: the mean "
                "of all, so the fills pull measurements flat and, by the mean confidence, make measured voxels "
                "interpolated ones: the demo's 2.5 mm fuselage bump, truth poses, had 38 measured points within "
                "half its radius and was missed)"})
    mask_erode_px: int = field(default=2, metadata={
        "help": "shrink the masks by this much: windows on the silhouette straddle a depth edge"})
    min_views: int = field(default=3, metadata={"help": "drop fused points seen by fewer views"})
    outlier_neighbors: int = field(default=6, metadata={
        "help": "drop fused points with fewer neighbours within 3 voxels (isolated outliers; 0: off)"})
    min_mask_pixels: int = field(default=400, metadata={"help": "skip a view whose mask has fewer pixels"})
    depth_margin: float = field(default=0.15, metadata={"help": "widen the sparse points' depth range by this share"})
    device: str = field(default="auto", metadata={"help": "cpu, cuda or auto"})
    threads: int = field(default=0, metadata={
        "help": "torch CPU threads (0: torch's default). On CPU the views are worked on that many at a time, "
                "each on one torch thread (depth maps, fills, consistency), the same results as one at a time: "
                "20-view ~1 MP set on 2 cores 53.9 against 59.0 s alternating while the machine was slow, 34.1 "
                "against 34.5 s while it was fast (session 22)"})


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


def _scaled_K(K: np.ndarray, s: float) -> np.ndarray:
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
    newK = _scaled_K(camera.K, s) if s < 1 else camera.K.copy()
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


class DenseReconstructor:
    """Holds views and their depth maps; incremental: add views, compute depths, fuse what is ready."""

    def __init__(self, cfg: DenseConfig = DenseConfig(), log=None) -> None:
        import torch

        if cfg.window % 2 == 0 or cfg.window < 3:
            raise DenseError(f"window must be odd and >= 3, got {cfg.window}")
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self.cfg = cfg
        self.device = resolve_device(cfg.device, DenseError)
        self.views: list[DenseView] = []
        self.depth_maps: dict[int, DepthMap] = {}
        self.skipped: dict[str, str] = {}
        self.fused: set[int] = set()
        self.view_clouds: dict[int, LabelledCloud] = {}   # consistency-checked points of each fused view
        self._ranked: dict[int, list[int]] = {}
        self._inner_dist: dict[int, np.ndarray] = {}   # per view: its mask pixels' distance to the silhouette
        self._sil_stack = None   # (views, _silhouette_stack of their _inner maps) for the hull fills
        self.refined: set[int] = set()
        self.points: np.ndarray | None = None
        self.log = log or (lambda msg: None)

    # ------------------------------------------------------------------ views and sources

    def add_view(self, view: DenseView) -> int:
        if self.cfg.use_masks and view.label is None:
            raise DenseError(f"view {view.name}: use_masks is on but the view has no mask")
        self.views.append(view)
        self._ranked.clear()
        return len(self.views) - 1

    def set_points(self, points: np.ndarray) -> None:
        """Scene points (the sparse cloud) for depth ranges and source selection."""
        self.points = np.asarray(points, float).reshape(-1, 3)
        self._ranked.clear()

    def _roi(self, view: DenseView) -> np.ndarray:
        if self.cfg.use_masks and view.label is not None:
            roi = view.label > 0
            e = self.cfg.mask_erode_px
            if e > 0:
                roi = cv2.erode(roi.astype(np.uint8), np.ones((2 * e + 1, 2 * e + 1), np.uint8)) > 0
            return roi
        return np.ones(view.shape, bool)

    def _seen_points(self, i: int) -> np.ndarray:
        """Scene points inside view ``i``'s ROI (the sparse points, or the ROI at mid range)."""
        v = self.views[i]
        roi = self._roi(v)
        h, w = v.shape
        if self.points is not None and len(self.points):
            uv, z = v.project(self.points)
            ok = (z > 0) & np.all(np.isfinite(uv), 1)
            ui, vi = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
            ok &= (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
            ok[ok] &= roi[vi[ok], ui[ok]]
            if ok.sum() >= 10:
                return self.points[ok]
        return np.zeros((0, 3))

    def depth_range(self, i: int) -> tuple[float, float] | None:
        v = self.views[i]
        if v.depth_range is not None:
            return v.depth_range
        pts = self._seen_points(i)
        if len(pts) < 10:
            return None
        z = v.project(pts)[1]
        lo, hi = np.percentile(z, [1, 99])
        m = self.cfg.depth_margin
        return float(lo * (1 - m)), float(hi * (1 + m))

    def select_sources(self, i: int) -> list[int]:
        """Best ``num_sources`` views for reference ``i`` (overlap x angle preference)."""
        return [j for s, j in self._ranked_views(i)[: self.cfg.num_sources] if s > 0.02]

    def check_views(self, i: int) -> list[int]:
        """Views whose depth maps may confirm view ``i``'s depths: its sources, then the next best ranked."""
        dm = self.depth_maps.get(i)
        out = list(dm.sources) if dm is not None else []
        if self.cfg.check_views > len(out):
            if i not in self._ranked:
                # confirming a depth needs overlap, not a good matching angle: a wide angle checks it best
                self._ranked[i] = [j for s, j in self._ranked_views(i, (0.0, self.cfg.check_max_angle_deg))
                                   if s > 0.02]
            out += [j for j in self._ranked[i] if j not in out][: self.cfg.check_views - len(out)]
        return out

    def _ranked_views(self, i: int, angles: tuple[float, float] | None = None) -> list[tuple[float, int]]:
        """(score, j) of every view overlapping ``i`` within the angle limits (default: the matching ones, with
        the preferred angle favoured; given ``angles``: overlap alone), best first."""
        ref = self.views[i]
        pts = self._seen_points(i)
        if len(pts) < 10:
            rng = self.depth_range(i)
            if rng is None:
                return []
            ys, xs = np.nonzero(self._roi(ref)[::8, ::8])
            d = math.sqrt(rng[0] * rng[1])
            rays = np.stack([xs * 8.0, ys * 8.0, np.ones_like(xs, float)], 1) @ np.linalg.inv(ref.K).T
            pts = (rays * d - ref.t) @ ref.R
        if len(pts) > 2000:
            pts = pts[np.random.default_rng(0).choice(len(pts), 2000, replace=False)]
        c0 = ref.center
        scores = []
        for j, src in enumerate(self.views):
            if j == i:
                continue
            uv, z = src.project(pts)
            h, w = src.shape
            inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            if inside.sum() < 0.1 * len(pts):
                continue
            a = pts[inside] - c0
            b = pts[inside] - src.center
            cos = np.sum(a * b, 1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
            ang = float(np.degrees(np.median(np.arccos(np.clip(cos, -1, 1)))))
            if angles is not None:
                if angles[0] <= ang <= angles[1]:  # a narrow angle confirms a depth weakly: rank it lower
                    scores.append((float(inside.mean()) * min(1.0, ang / self.cfg.best_angle_deg), j))
                continue
            if not (self.cfg.min_angle_deg <= ang <= self.cfg.max_angle_deg):
                continue
            pref = math.exp(-((ang - self.cfg.best_angle_deg) ** 2) / (2 * 6.0 ** 2)) if ang < self.cfg.best_angle_deg \
                else math.exp(-((ang - self.cfg.best_angle_deg) ** 2) / (2 * 15.0 ** 2))
            scores.append((float(inside.mean()) * pref, j))
        scores.sort(reverse=True)
        return scores

    # ------------------------------------------------------------------ depth estimation

    def compute_depth(self, i: int) -> DepthMap | None:
        """Depth map of view ``i`` (None, with the reason in ``skipped``, when it cannot be made)."""
        v = self.views[i]
        roi = self._roi(v)
        if roi.sum() < self.cfg.min_mask_pixels:
            self.skipped[v.name] = f"only {int(roi.sum())} mask pixels (min_mask_pixels {self.cfg.min_mask_pixels})"
            return None
        rng = self.depth_range(i)
        if rng is None:
            self.skipped[v.name] = "no depth range: fewer than 10 sparse points inside its mask"
            return None
        sources = self.select_sources(i)
        if len(sources) < self.cfg.min_sources:
            self.skipped[v.name] = (f"{len(sources)} source view(s) with overlap and a {self.cfg.min_angle_deg:g}-"
                                    f"{self.cfg.max_angle_deg:g} deg triangulation angle (min_sources "
                                    f"{self.cfg.min_sources})")
            return None
        t0 = time.perf_counter()
        seen = self._seen_points(i)
        depth, score = _sweep_by_part(v, [self.views[j] for j in sources], roi, rng, self.cfg, self.device,
                                      seen @ v.R.T + v.t if len(seen) >= 10 else None)
        dm = self._finish_depth(v, roi, depth, score, sources, time.perf_counter() - t0)
        dm.poses = {j: np.array(self.views[j].cam_from_world, float) for j in [i, *sources]}
        self.depth_maps[i] = dm
        self.skipped.pop(v.name, None)
        self.log(f"depth {v.name}: {int(np.isfinite(depth).sum())} px from {len(sources)} sources in "
                 f"{dm.seconds:.1f} s")
        return dm

    def _warp_depth(self, j: int, i: int, roi: np.ndarray) -> np.ndarray:
        """View ``j``'s measured depths seen from view ``i`` (forward splat, nearest surface wins; NaN: none)."""
        v, s, dmj = self.views[i], self.views[j], self.depth_maps[j]
        sel = dmj.measured if dmj.measured is not None else np.isfinite(dmj.depth)
        ys, xs = np.nonzero(sel)
        out = np.full(v.shape, np.nan, np.float32)
        if not len(ys):
            return out
        d = dmj.depth[ys, xs].astype(float)
        rays = np.stack([xs, ys, np.ones_like(xs)], 1).astype(float) @ np.linalg.inv(s.K).T
        uv, z = v.project((rays * d[:, None] - s.t) @ s.R)
        ui, vi = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
        h, w = v.shape
        ok = (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        ok[ok] &= roi[vi[ok], ui[ok]]
        order = np.argsort(-z[ok])                       # far first: the nearest is written last
        out[vi[ok][order], ui[ok][order]] = z[ok][order]
        return out

    def refine_depth(self, i: int) -> DepthMap | None:
        """Cross-view pass: every pixel of view ``i`` re-scores its own depth against the depths its neighbours
        measured there (their depth maps warped into it), keeps the photometrically best and refines it.

        Where the coarse sweep fell into a wrong basin (a low-texture or grazing patch) a neighbour that saw the
        patch better hands over the right depth, so more depths agree across views and survive the fusion check.
        """
        dm = self.depth_maps.get(i)
        if dm is None:
            return None
        v = self.views[i]
        roi = self._roi(v)
        rng = self.depth_range(i)
        others = [j for j in self.check_views(i) if j in self.depth_maps]
        if rng is None or not others:
            return dm
        t0 = time.perf_counter()
        own = np.where(dm.measured, dm.depth, np.nan) if dm.measured is not None else dm.depth
        cands = [own] + [self._warp_depth(j, i, roi) for j in others]
        depth, score = _sweep_by_part(v, [self.views[j] for j in dm.sources], roi, rng, self.cfg, self.device,
                                      candidates=cands)
        new = self._finish_depth(v, roi, depth, score, dm.sources, dm.seconds + time.perf_counter() - t0)
        new.poses = dm.poses
        self.depth_maps[i] = new
        self.refined.add(i)
        self.log(f"cross-view {v.name}: {int(new.measured.sum())} measured px (was {int(dm.measured.sum())}) in "
                 f"{time.perf_counter() - t0:.1f} s")
        return new

    def _finish_depth(self, v: DenseView, roi: np.ndarray, depth: np.ndarray, score: np.ndarray,
                      sources: list[int], seconds: float) -> DepthMap:
        depth[~roi] = np.nan
        measured = np.isfinite(depth)
        conf = np.where(measured, score, 0).astype(np.float32)
        fill_now = self.cfg.fill_radius_px > 0 and not self.cfg.fill_from_confirmed
        if fill_now:
            depth = fill_depth_holes(depth, v.label if (self.cfg.use_masks and v.label is not None) else
                                     roi.astype(np.uint8), self.cfg.fill_radius_px, self.cfg.fill_max_residual,
                                     self.cfg.fill_order, self.cfg.fill_max_offcentre)
            conf = np.where(measured, conf, np.where(np.isfinite(depth), 0.25 * self.cfg.min_ncc, 0)).astype(np.float32)
        return DepthMap(depth, _normals_from_depth(depth, v), conf, sources, seconds, measured, filled=fill_now)

    # ------------------------------------------------------------------ fusion

    def fusable(self) -> list[int]:
        """Views with a depth map whose sources all have depth maps and that are not fused yet."""
        return [i for i, dm in sorted(self.depth_maps.items()) if i not in self.fused
                and all(j in self.depth_maps for j in dm.sources)]

    def fuse(self, indices: list[int] | None = None) -> LabelledCloud:
        """Consistency-checked points of the given views (default: every fusable one), not yet voxelised."""
        out = []
        todo = self.fusable() if indices is None else indices
        if self.cfg.cross_view:
            for i in todo:
                if i not in self.refined:
                    self.refine_depth(i)
        fill = (sorted({*todo, *(j for i in todo for j in self.check_views(i) if j in self.depth_maps)})
                if self.cfg.fill_from_confirmed else [])  # the views and every view that may confirm them
        # the supports of every view first, then each view's fills (its holes, then the hull), then each view's
        # consistent points: a view per thread (_each). A fill changes only the view's own holes, never a measured
        # depth another view's support reads, so the order the threads run in does not matter
        if self.cfg.silhouette_confirm_px > 0:
            for j, w in enumerate(self.views):      # the cache the threads read, made before them
                if w.label is not None:
                    self._inner(j)
        supports = dict(zip(fill, self._each(self._fill_support, fill, torch_work=True)))
        hull = self.cfg.hull_fill and self.cfg.use_masks
        if hull and any(supports[i] is not None for i in fill):
            self._silhouettes()                     # the same: the hull fills' masks

        def fill_view(i: int) -> None:
            self._fill_holes(i, supports[i])
            if hull:
                self._hull_fill(i, supports[i])

        self._each(fill_view, [i for i in fill if supports[i] is not None], torch_work=True)
        clouds = self._each(self._consistent_points, list(todo), torch_work=True)
        for i, pts in zip(todo, clouds):
            self.view_clouds[i] = pts
            out.append(pts)
            self.fused.add(i)
        return LabelledCloud.concatenate(out)

    def _each(self, fn, items: list, torch_work: bool = False) -> list:
        """``[fn(i) for i in items]`` on one thread per torch CPU thread (``threads``).

        For numpy and OpenCV work (which releases the GIL and runs on one core per call) as it is; with
        ``torch_work`` (torch on CPU) each call runs on one torch thread, set for the time of the calls and put
        back after (torch's thread count is the process's: other torch work running meanwhile gets one thread
        too). On a GPU the calls run one after the other. ``fn`` must change only what belongs to its item."""
        import torch

        n0 = torch.get_num_threads()
        n = min(self.views_at_a_time() if torch_work else n0, len(items))
        if n <= 1:
            return [fn(i) for i in items]
        from concurrent.futures import ThreadPoolExecutor

        if not torch_work:
            with ThreadPoolExecutor(max_workers=n) as pool:
                return list(pool.map(fn, items))
        with _TORCH_THREADS:
            torch.set_num_threads(1)
            try:
                with ThreadPoolExecutor(max_workers=n) as pool:
                    return list(pool.map(fn, items))
            finally:
                torch.set_num_threads(n0)

    def views_at_a_time(self) -> int:
        """How many views :meth:`compute_depths` works on at once (torch's CPU threads; 1 on a GPU)."""
        import torch

        return max(1, torch.get_num_threads()) if self.device == "cpu" else 1

    def compute_depths(self, indices: list[int], done=None) -> list[DepthMap | None]:
        """:meth:`compute_depth` of each view in ``indices``, on CPU as many at a time as torch has threads
        (each view's map depends only on the images, poses and scene points, so the order does not matter);
        ``done(i)`` is called as each finishes."""
        def one(i: int):
            dm = self.compute_depth(i)
            if done is not None:
                done(i)
            return dm

        return self._each(one, list(indices), torch_work=True)

    def fused_points(self) -> LabelledCloud:
        """Every fused view's consistency-checked points (before voxel fusion)."""
        return LabelledCloud.concatenate([self.view_clouds[i] for i in sorted(self.view_clouds)])

    def update_poses(self, poses: dict[int, np.ndarray], tol_m: float, tol_deg: float,
                     recompute_factor: float = 5.0) -> dict:
        """Follow a pose solver that keeps refining (online bundle adjustment, re-normalised gauge).

        ``poses`` maps view index -> new ``cam_from_world``. The similarity from the old to the new camera
        centres (robust Umeyama) moves everything already computed: depths scale with it, normals and the
        fused points are transformed, so nothing is recomputed for a change of frame. A view whose new pose
        still differs from its moved old pose by more than ``tol_m`` / ``tol_deg`` is fused again. A depth map
        is recomputed once the view or one of its sources has drifted by more than ``recompute_factor`` times
        that since the map was computed (the drift is summed over updates, so small steps add up). Returns what
        was done.
        """
        from wing_inspection.core.evaluation import camera_center, pose_in_frame, robust_similarity, rotation_angle_deg

        idx = [i for i in sorted(poses) if i < len(self.views)]
        if not idx:
            return {"scale": 1.0, "refuse": [], "recompute": []}
        old_c = np.array([self.views[i].center for i in idx])
        new_T = {i: np.asarray(poses[i], float) for i in idx}
        new_c = np.array([-new_T[i][:3, :3].T @ new_T[i][:3, 3] for i in idx])
        s, Rs, ts = 1.0, np.eye(3), np.zeros(3)
        if len(idx) >= 3 and np.linalg.matrix_rank(old_c - old_c.mean(0), tol=1e-9) >= 2:
            s, Rs, ts = robust_similarity(old_c, new_c, min_inlier=tol_m)  # without the views that really moved

        def moved(T: np.ndarray) -> np.ndarray:  # a pose of the old frame, expressed in the new one
            return pose_in_frame(T, s, Rs, ts)

        def drift(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:  # centre (m) and angle (deg) apart
            return (float(np.linalg.norm(camera_center(A) - camera_center(B))),
                    rotation_angle_deg(A[:3, :3] @ B[:3, :3].T))

        refuse = []
        for i in idx:
            dc, da = drift(new_T[i], moved(self.views[i].cam_from_world))
            if dc > tol_m or da > tol_deg:
                refuse.append(i)
        for i in range(len(self.views)):  # the change of frame, for every view (posed anew or not)
            v = self.views[i]
            v.cam_from_world = new_T[i].copy() if i in new_T else moved(v.cam_from_world)
        recompute = []
        for i, dm in sorted(self.depth_maps.items()):  # filled by parallel workers: in no set order
            if dm.poses is None:
                continue
            dm.poses = {j: moved(T) for j, T in dm.poses.items()}
            worst = [drift(self.views[j].cam_from_world, T) for j, T in dm.poses.items() if j < len(self.views)]
            if any(dc > recompute_factor * tol_m or da > recompute_factor * tol_deg for dc, da in worst):
                recompute.append(i)
        refuse = [i for i in refuse if i not in recompute]
        for i, v in enumerate(self.views):  # depths scale with the frame, normals and points move with it
            if v.depth_range is not None:
                v.depth_range = (v.depth_range[0] * s, v.depth_range[1] * s)
            dm = self.depth_maps.get(i)
            if dm is not None:
                dm.depth = dm.depth * s
                dm.normal = dm.normal @ Rs.T
            c = self.view_clouds.get(i)
            if c is not None:
                self.view_clouds[i] = LabelledCloud(s * c.points @ Rs.T + ts, c.colors,
                                                    None if c.normals is None else c.normals @ Rs.T, c.parts,
                                                    c.views, c.confidence)
        for i in refuse + recompute:
            self.fused.discard(i)
            self.view_clouds.pop(i, None)
        for i in recompute:
            self.depth_maps.pop(i, None)
            self.refined.discard(i)
        self._ranked.clear()
        if recompute:  # a view confirmed by a recomputed one is fused again once that one is back
            for i in list(self.fused):
                if any(j in recompute for j in self.check_views(i)):
                    self.fused.discard(i)
                    self.view_clouds.pop(i, None)
                    refuse.append(i)
        return {"scale": s, "refuse": sorted(set(refuse)), "recompute": recompute}

    def depth_tolerance(self, i: int) -> float:
        """The consistency check's relative depth tolerance for view ``i``'s depths (``geo_depth_gsd``)."""
        if self.cfg.geo_depth_gsd > 0:
            return self.cfg.geo_depth_gsd / float(self.views[i].K[0, 0])
        return self.cfg.geo_rel_depth

    def _measured_depth(self, j: int) -> np.ndarray:
        dm = self.depth_maps[j]
        return dm.depth if dm.measured is None else np.where(dm.measured, dm.depth, np.nan)

    def _confirm(self, i: int, ys: np.ndarray, xs: np.ndarray, d: np.ndarray, filled_ok,
                 measured_only: bool = False, normals: np.ndarray | None = None,
                 own_measured: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """How many check views' depth maps agree with view ``i``'s depths ``d`` at pixels (``ys``, ``xs``), how
        many hold an unoccluded depth there at all, and the mean of the agreeing 3-D points (the view's own
        included). ``filled_ok``: per pixel, may a filled depth of another view confirm it; ``measured_only``: use
        the other views' measured depths alone; ``normals`` (world, per pixel): with ``occlusion_gap_rel``, a view
        whose surface lies just in front of the point and faces it counts as holding a depth there;
        ``own_measured`` (per pixel, with ``fuse_measured_first``): a measured depth's mean takes the agreeing
        views' measured depths only (another view's fill may confirm it, but is a guess: averaged in, the fills
        of the views that saw a plain panel's bump unmeasured pulled its measured crest ~1 mm flat).

        In torch float32 (every core; 0.3 um at 3 m, far below the check's tolerances): the same test in numpy
        float64 took twice as long, and its BLAS threads spinning on the small matrix products slowed any other thread
        down (20-view set: 6.8 against 3.7 s for the views' consistent points)."""
        import torch

        def t32(a):
            return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))

        v, cfg = self.views[i], self.cfg
        rel = self.depth_tolerance(i)
        x, y, d_t = t32(xs), t32(ys), t32(d)
        rays = torch.stack([x, y, torch.ones_like(x)], 1) @ t32(np.linalg.inv(v.K).T)
        Xw = (rays * d_t[:, None] - t32(v.t)) @ t32(v.R)
        acc = Xw.clone()
        n_acc = torch.ones(len(d), dtype=torch.float32)
        pure = (torch.from_numpy(np.asarray(own_measured, bool)) if own_measured is not None and cfg.fuse_measured_first
                else None)
        count = torch.zeros(len(d), dtype=torch.int32)
        seen = torch.zeros(len(d), dtype=torch.int32)
        filled_ok = torch.from_numpy(np.broadcast_to(np.asarray(filled_ok, bool), (len(d),)).copy())
        M_i, b_i = t32(v.K @ v.R), t32(v.K @ v.t)
        facing_test = cfg.occlusion_gap_rel > 0 and normals is not None
        sil_i = None
        if cfg.silhouette_confirm_px > 0 and v.label is not None:
            sil_i = torch.from_numpy(self._inner(i)[ys, xs] <= cfg.silhouette_confirm_px)
        if facing_test:
            nrm = t32(normals)
            nX, X2 = (nrm * Xw).sum(1), (Xw * Xw).sum(1)
        for j in self.check_views(i):
            if j not in self.depth_maps:
                continue
            s, dmj = self.views[j], self.depth_maps[j]
            h, w = s.shape
            ds = torch.from_numpy(self._measured_depth(j) if measured_only else dmj.depth).float().reshape(-1)
            uvw = Xw @ t32(s.K @ s.R).T + t32(s.K @ s.t)      # K (R X + t): a pinhole K's last row is (0, 0, 1)
            z = uvw[:, 2]
            uv = uvw[:, :2] / z[:, None]
            ok = (z > 0) & torch.isfinite(uv).all(1)
            uv = torch.where(ok[:, None], uv, -10.0)
            ok &= (uv[:, 0] > -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < h - 0.5)
            ui = torch.round(uv[:, 0]).long().clamp_(0, w - 1)
            vi = torch.round(uv[:, 1]).long().clamp_(0, h - 1)
            # the depth of view j where view i's point lands, bilinear where the four neighbours hold depths within
            # 2 % of each other, else the nearest pixel's: rounding alone moves a correct match ~0.5 px
            x0f, y0f = torch.floor(uv[:, 0]), torch.floor(uv[:, 1])
            fx, fy = uv[:, 0] - x0f, uv[:, 1] - y0f
            x0, y0 = x0f.long(), y0f.long()
            xa, xb = x0.clamp(0, w - 1), (x0 + 1).clamp_(0, w - 1)
            ya, yb = y0.clamp(0, h - 1) * w, (y0 + 1).clamp_(0, h - 1) * w
            d00, d01, d10, d11 = ds[ya + xa], ds[ya + xb], ds[yb + xa], ds[yb + xb]
            lo = torch.minimum(torch.minimum(d00, d01), torch.minimum(d10, d11))   # NaN propagates
            hi = torch.maximum(torch.maximum(d00, d01), torch.maximum(d10, d11))
            bil = torch.isfinite(lo) & (hi <= 1.02 * lo)
            pix = vi * w + ui
            dsrc = torch.where(bil, (d00 * (1 - fx) + d01 * fx) * (1 - fy) + (d10 * (1 - fx) + d11 * fx) * fy, ds[pix])
            ok &= torch.isfinite(dsrc)
            pj = torch.where(bil[:, None], uv, torch.stack([ui, vi], 1).float())
            raysj = torch.cat([pj, torch.ones(len(pj), 1)], 1) @ t32(np.linalg.inv(s.K).T)
            Xj = (raysj * torch.where(ok, dsrc, 1.0)[:, None] - t32(s.t)) @ t32(s.R)
            uvr = Xj @ M_i.T + b_i
            zr = uvr[:, 2]
            err = torch.hypot(uvr[:, 0] / zr - x, uvr[:, 1] / zr - y)
            good = ok & (err < cfg.geo_px) & ((zr - d_t).abs() < rel * d_t)
            if dmj.measured is not None and not measured_only:
                good &= filled_ok | torch.from_numpy(dmj.measured).reshape(-1)[pix]
            if sil_i is not None and s.label is not None:
                good &= ~sil_i | (torch.from_numpy(self._inner(j)).reshape(-1)[pix] > cfg.silhouette_confirm_px)
            count += good
            # views that have a depth there and are not occluded in front of the point (a depth beyond it is
            # a disagreement: view j sees through where the point would be)
            near = dsrc > z * (1 - 3 * rel)
            if facing_test:
                # ... and a surface just in front of the point, facing view j as the point does, is the same skin
                # seen where the point is not: the point lies behind the skin (a mirror image), not behind a wing.
                # n . (c - X) > 0.2 |c - X|, expanded so the per-view part is two matrix-vector products
                c = t32(s.center)
                dot = nrm @ c - nX
                dist2 = (c @ c) - 2 * (Xw @ c) + X2
                near |= (dot > 0) & (dot * dot > 0.04 * dist2) & (dsrc > z * (1 - cfg.occlusion_gap_rel))
            seen += ok & near
            use = good
            if pure is not None and dmj.measured is not None:
                use = good & (~pure | torch.from_numpy(dmj.measured).reshape(-1)[pix])
            acc += torch.where(use[:, None], Xj, 0.0)
            n_acc += use
        return count.numpy(), seen.numpy(), (acc / n_acc[:, None]).double().numpy()

    def _fill_support(self, i: int) -> np.ndarray | None:
        """View ``i``'s measured depths that enough other views' measured depths confirm (NaN elsewhere): what its
        holes are filled from (:meth:`_fill_holes`); None when the view needs no fill.

        Wrong matches (repeated seams, grazing skin) would bend the local fits; confirmed ones are what a planar
        prior should rest on (ACMP, Xu and Tao 2020, triangulates only reliable points for its priors)."""
        dm = self.depth_maps[i]
        if dm.filled or self.cfg.fill_radius_px <= 0:
            return None
        own = self._measured_depth(i)
        ys, xs = np.nonzero(np.isfinite(own))
        support = np.full(own.shape, np.nan, np.float32)
        if len(ys):
            count, seen, _ = self._confirm(i, ys, xs, own[ys, xs], True, measured_only=True,
                                           normals=dm.normal[ys, xs])
            k = (count >= self.cfg.fill_support_views) & (count >= self.cfg.fill_support_ratio * seen)
            if self.cfg.fill_support_edge_px > 0 and self.cfg.use_masks and self.views[i].label is not None:
                k &= self._inner(i)[ys, xs] >= self.cfg.fill_support_edge_px
            support[ys[k], xs[k]] = own[ys[k], xs[k]]
        return support

    def _fill_holes(self, i: int, support: np.ndarray) -> None:
        """Fill view ``i``'s holes from the local fits through ``support`` (numpy and OpenCV only)."""
        dm, v = self.depth_maps[i], self.views[i]
        own = self._measured_depth(i)
        roi = self._roi(v)
        label = v.label if (self.cfg.use_masks and v.label is not None) else roi.astype(np.uint8)
        filled = fill_depth_holes(support, label, self.cfg.fill_radius_px, self.cfg.fill_max_residual,
                                  self.cfg.fill_order, self.cfg.fill_max_offcentre)
        new = np.where(np.isfinite(own), own, np.where(roi, filled, np.nan)).astype(np.float32)
        dm.depth = new
        dm.normal = _normals_from_depth(new, v)
        dm.confidence = np.where(dm.measured, dm.confidence,
                                 np.where(np.isfinite(new), 0.25 * self.cfg.min_ncc, 0)).astype(np.float32)
        dm.filled = True

    def _inner(self, j: int) -> np.ndarray:
        """View ``j``'s mask pixels' distance (px) to the nearest pixel outside the mask (0 outside), cached."""
        if j not in self._inner_dist:
            m = np.pad(self.views[j].label > 0, 1).astype(np.uint8)             # the image border bounds it
            self._inner_dist[j] = cv2.distanceTransform(m, cv2.DIST_L2, 5)[1:-1, 1:-1]
        return self._inner_dist[j]

    def _silhouettes(self) -> tuple:
        """The views with masks and :func:`_silhouette_stack` of their :meth:`_inner` maps, cached until a view
        with a mask is added."""
        sil = tuple(j for j, w in enumerate(self.views) if w.label is not None)
        if self._sil_stack is None or self._sil_stack[0] != sil:
            self._sil_stack = (sil, _silhouette_stack([self._inner(j) for j in sil], self.device))
        return self._sil_stack

    def _hull_fill(self, i: int, support: np.ndarray) -> None:
        """Fill view ``i``'s remaining holes (after :meth:`_fill_holes`) from the visual hull of the masks.

        A skin with no texture and no measured depth nearby (the grey belly under the cheat line, which the
        orbits see only from above and at 50-80 deg) still has a silhouette in every view: the hull of the masks
        (Laurentini 1994) touches a convex skin along each view's contour, so with views all around it lies within
        about a millimetre of it. Over a concavity or a flat skin seen from one side it does not (a roof over the
        wing), so a hole takes the hull's depths only where they meet the hole's rim of confirmed measured depths
        (``support``) within ``hull_rim_rel`` (silhouette and stereo together: Esteban and Schmitt 2004)."""
        dm, v, cfg = self.depth_maps[i], self.views[i], self.cfg
        roi = self._roi(v)
        if not roi.any():
            return
        # everything on the ROI's bounding box (+ the rims' reach)
        rows, cols = np.nonzero(roi.any(1))[0], np.nonzero(roi.any(0))[0]
        y0, y1 = max(rows[0] - 4, 0), min(rows[-1] + 5, v.shape[0])
        x0, x1 = max(cols[0] - 4, 0), min(cols[-1] + 5, v.shape[1])
        crop = np.s_[y0:y1, x0:x1]
        roi, sup = roi[crop], support[crop]
        label = v.label[crop] if v.label is not None else roi.astype(np.uint8)
        # every pixel without a confirmed depth or a fill from one: a measured depth that no other view confirms is
        # most likely a wrong match (on the belly nine in ten are), and the final check would drop it
        known = np.isfinite(sup)
        filled = (np.isfinite(dm.depth[crop]) & ~dm.measured[crop] if dm.measured is not None
                  else np.zeros_like(known))
        holes = roi & ~known & ~filled
        if holes.sum() < 10 or not known.any():
            return
        # the nearest confirmed depth (OpenCV labels each zero pixel in raster order: 5x faster than scipy's)
        _, nearest = cv2.distanceTransformWithLabels((~known).astype(np.uint8), cv2.DIST_L2, 5,
                                                     labelType=cv2.DIST_LABEL_PIXEL)
        prior = sup[known][np.maximum(nearest, 1) - 1]
        # connected holes of one part each, and their rims: confirmed depths of the part within 3 px
        comp = np.zeros(roi.shape, np.int32)
        rim = np.zeros(roi.shape, np.int32)
        n_comp = 0
        for k in np.unique(label[holes]):
            n, cc, stats, _ = cv2.connectedComponentsWithStats((holes & (label == k)).astype(np.uint8),
                                                               connectivity=8)
            big = stats[:, cv2.CC_STAT_AREA] >= 30                                 # not the scattered pixels
            big[0] = False
            cc = np.where(big[cc], cc + n_comp, 0).astype(np.int32)
            grown = cv2.dilate(cc.astype(np.float32), np.ones((7, 7), np.uint8)).astype(np.int32)
            comp += cc
            rim += np.where(known & (label == k), grown, 0)
            n_comp += n - 1
        sil, stack = self._silhouettes()

        def hull_at(ys, xs, p):
            return _hull_depth(v, ys + y0, xs + x0, [self.views[j] for j in sil], stack,
                               (1 - cfg.hull_search_rel) * p, (1 + cfg.hull_search_rel) * p, cfg.hull_max_outside,
                               self.device)

        # a hole takes the hull where at least half of its rim agrees with it (every sixth rim pixel is asked)
        yy, xx = np.ogrid[:roi.shape[0], :roi.shape[1]]
        ry, rx = np.nonzero((rim > 0) & ((yy + xx) % 3 == 0) & (yy % 2 == 0))
        ids = rim[ry, rx]
        gap = np.abs(hull_at(ry, rx, sup[ry, rx]) - sup[ry, rx])
        n_rim = np.bincount(ids, minlength=n_comp + 1)
        good = (n_rim >= 4) & (np.bincount(ids, gap <= cfg.hull_rim_rel * sup[ry, rx], minlength=n_comp + 1)
                               >= 0.5 * n_rim)                                   # NaN: no agreement
        good[0] = False
        # then the hull on every third pixel of those holes (it is smooth), bilinear between
        grid = good[comp] & (yy % 3 == 0) & (xx % 3 == 0)
        ys, xs = np.nonzero(grid)
        if not len(ys):
            return
        g = np.full(roi.shape, np.nan, np.float32)
        g[ys, xs] = hull_at(ys, xs, prior[ys, xs])
        have = np.isfinite(g)
        tent = np.array([1 / 3, 2 / 3, 1.0, 2 / 3, 1 / 3], np.float32)
        w = cv2.sepFilter2D(have.astype(np.float32), -1, tent, tent, borderType=cv2.BORDER_CONSTANT)
        num = cv2.sepFilter2D(np.where(have, g, 0), -1, tent, tent, borderType=cv2.BORDER_CONSTANT)
        add = good[comp] & (w > 0)
        if not add.any():
            return
        hull = np.where(add, num / np.maximum(w, 1e-6), np.nan).astype(np.float32)
        # bilinear interpolation between samples 3 px apart errs by about an eighth of their second difference:
        # where that may pass a tenth of the rim tolerance (a skin seen edge-on, the end of a hole at a contour)
        # the pixel gets its own hull depth
        G = g[::3, ::3]
        curv = np.full(G.shape, np.nan, np.float32)
        curv[:, 1:-1] = np.abs(G[:, 2:] - 2 * G[:, 1:-1] + G[:, :-2])
        curv[1:-1] = np.fmax(curv[1:-1], np.abs(G[2:] - 2 * G[1:-1] + G[:-2]))
        sharp = ~(curv / 8 <= cfg.hull_rim_rel / 10 * G)                           # NaN (no neighbours): sharp
        ny = np.minimum((np.arange(roi.shape[0]) + 1) // 3, G.shape[0] - 1)
        nx = np.minimum((np.arange(roi.shape[1]) + 1) // 3, G.shape[1] - 1)
        ys, xs = np.nonzero(add & ~grid & sharp[ny[:, None], nx[None, :]])
        if len(ys):
            hull[ys, xs] = hull_at(ys, xs, hull[ys, xs])
            add &= np.isfinite(hull)
        if cfg.hull_min_tangent > 0:
            ys, xs = np.nonzero(add)
            tan = _tangent_views(v, ys + y0, xs + x0, hull[ys, xs], [self.views[j] for j in sil], stack,
                                 cfg.hull_tangent_px, self.device)
            add[ys[tan < cfg.hull_min_tangent], xs[tan < cfg.hull_min_tangent]] = False
            if not add.any():
                return
        full = np.zeros(v.shape, bool)
        full[crop] = add
        dm.depth = dm.depth.copy()
        dm.depth[full] = hull[add]
        if dm.measured is not None:
            dm.measured = dm.measured & ~full
        # normals where the depths changed (and their neighbours), from the box around them
        ay, ax = np.nonzero(full)
        by0, by1, bx0, bx1 = max(ay.min() - 2, 0), ay.max() + 3, max(ax.min() - 2, 0), ax.max() + 3
        part = np.full(v.shape, np.nan, np.float32)
        part[by0:by1, bx0:bx1] = dm.depth[by0:by1, bx0:bx1]
        near = cv2.dilate(full.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        dm.normal = dm.normal.copy()
        dm.normal[near] = _normals_from_depth(part, v)[near]
        dm.confidence = np.where(full, 0.1 * cfg.min_ncc, dm.confidence).astype(np.float32)
        self.log(f"hull {v.name}: {int(full.sum())} of {int(holes.sum())} px without a confirmed depth")

    def _consistent_points(self, i: int) -> LabelledCloud:
        v, dm = self.views[i], self.depth_maps[i]
        ys, xs = np.nonzero(np.isfinite(dm.depth))
        # a filled depth must be confirmed by measured depths, not by other views' fills (unless told otherwise)
        filled_ok = (np.ones(len(ys), bool) if (self.cfg.fill_confirm_fills or dm.measured is None)
                     else dm.measured[ys, xs])
        count, seen, mean = self._confirm(i, ys, xs, dm.depth[ys, xs], filled_ok, normals=dm.normal[ys, xs],
                                          own_measured=dm.measured[ys, xs] if dm.measured is not None else None)
        # with many views around, a few agreeing ones are not enough: a wrong depth finds some by chance
        keep = (count >= self.cfg.min_consistent) & (count >= self.cfg.min_consistent_ratio * seen)
        pts = mean[keep]
        yk, xk = ys[keep], xs[keep]
        parts = v.label[yk, xk] if v.label is not None else np.zeros(len(yk), np.uint8)
        return LabelledCloud(pts, v.image[yk, xk], dm.normal[yk, xk], parts, count[keep] + 1, dm.confidence[yk, xk])

    def finish(self, raw: LabelledCloud, voxel: float) -> LabelledCloud:
        """Voxel fusion, then the view-count and isolated-point filters."""
        cloud = voxel_fuse(raw, voxel, 0.5 * self.cfg.min_ncc if self.cfg.fuse_measured_first else None)
        if len(cloud) and cloud.views is not None and self.cfg.min_views > 1:
            cloud = cloud.select(cloud.views >= self.cfg.min_views)
        if len(cloud) and self.cfg.outlier_neighbors > 0 and voxel > 0:
            from scipy.spatial import cKDTree

            tree = cKDTree(cloud.points)
            counts = tree.query_ball_point(cloud.points, 3 * voxel, return_length=True, workers=-1)
            cloud = cloud.select(counts > self.cfg.outlier_neighbors)
        return cloud

    def auto_voxel(self) -> float:
        """The median ground sample distance (depth / focal) over the depth maps."""
        gsd = [float(np.nanmedian(dm.depth)) / self.views[i].K[0, 0] for i, dm in self.depth_maps.items()
               if np.isfinite(dm.depth).any()]
        return float(np.median(gsd)) if gsd else 0.0

    def run(self, progress: bool = False) -> DenseResult:
        """Depth for every view, then consistency and fusion of all of them."""
        t0 = time.perf_counter()
        bar = None
        todo = [i for i in range(len(self.views)) if i not in self.depth_maps]
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(todo), desc="dense", unit="view")
        self.compute_depths(todo, (lambda i: bar.update(1)) if bar else None)
        if bar:
            bar.close()
        for name, why in self.skipped.items():
            self.log(f"skipped view {name}: {why}")
        raw = self.fuse(sorted(self.depth_maps))
        voxel = self.cfg.voxel_m or self.auto_voxel()
        cloud = self.finish(raw, voxel)
        per_view = {self.views[i].name: {"depth_px": int(np.isfinite(dm.depth).sum()), "sources":
                                         [self.views[j].name for j in dm.sources], "seconds": round(dm.seconds, 2)}
                    for i, dm in sorted(self.depth_maps.items())}
        return DenseResult(cloud, {self.views[i].name: dm for i, dm in sorted(self.depth_maps.items())}, dict(self.skipped),
                           per_view, time.perf_counter() - t0, voxel)


def dense_reconstruct(views: list[DenseView], points: np.ndarray | None, cfg: DenseConfig = DenseConfig(),
                      progress: bool = False, log=None) -> DenseResult:
    """Depth maps for ``views`` (sources among them), consistency check, voxel fusion (see the module doc)."""
    if not views:
        raise DenseError("no views to reconstruct")
    rec = DenseReconstructor(cfg, log)
    for v in views:
        rec.add_view(v)
    if points is not None:
        rec.set_points(points)
    return rec.run(progress)


# --------------------------------------------------------------------------------- the torch kernels

_TORCH_THREADS = threading.Lock()   # one parallel section at a time sets torch's (process-wide) thread count


def fill_depth_holes(depth: np.ndarray, label: np.ndarray, radius_px: int, max_residual: float = 0.008,
                     order: int = 1, max_offcentre: float = 1.0) -> np.ndarray:
    """Fill NaN holes of ``depth`` inside each part of ``label`` from a local fit of inverse depth.

    Inverse depth is linear in the pixel coordinates on a plane, so a (box-)weighted least-squares
    plane (``order`` 1) through the measured pixels around a hole (radius ``radius_px``) interpolates wing
    skins exactly; ``order`` 2 adds the quadratic terms, which follow a curved skin (the fuselage) over a
    whole panel between its seams. A fill is refused where the fit's weighted residual exceeds
    ``max_residual`` (relative), where too few pixels support it, where the supporting pixels lie to one side
    of the hole (their centroid more than ``max_offcentre`` x the radius from it: an extrapolation), and never
    across parts (the wing root is a depth edge). The multi-view consistency check decides what is kept.
    """
    out = depth.copy()
    r = int(radius_px)
    radii = [r]
    while radii[0] > 16:  # small windows first (they follow the surface closest), larger ones for what is left
        radii.insert(0, radii[0] // 2)
    for rad in radii:
        _fill_pass(depth, out, label, rad, max_residual, order, max_offcentre)
    return out


def _fill_pass(depth, out, label, radius_px, max_residual, order, max_offcentre) -> None:
    """One radius of :func:`fill_depth_holes`: fits on ``depth``'s measured pixels, fills ``out``'s holes."""
    from math import comb

    h, w = depth.shape
    r100 = radius_px / 100.0
    ksize = 2 * int(radius_px) + 1
    basis = [(a, b) for a in range(order + 1) for b in range(order + 1 - a)]
    n = len(basis)
    scale = np.array([r100 ** (a + b) for a, b in basis])      # condition the system on the window's size
    finite = np.isfinite(depth)
    for part in np.unique(label):
        if part == 0:
            continue
        ys_, xs_ = np.nonzero(label == part)
        # the part's bounding box and a radius around it: the box filters see everything a window can reach
        y0, y1 = max(0, ys_.min() - radius_px - 1), min(h, ys_.max() + radius_px + 2)
        x0, x1 = max(0, xs_.min() - radius_px - 1), min(w, xs_.max() + radius_px + 2)
        m = label[y0:y1, x0:x1] == part
        dep = depth[y0:y1, x0:x1]
        valid = m & finite[y0:y1, x0:x1]
        if valid.sum() < 20:
            continue
        holes = m & ~valid & ~np.isfinite(out[y0:y1, x0:x1])
        if not holes.any():
            continue
        dist = cv2.distanceTransform((~valid).astype(np.uint8), cv2.DIST_L2, 5)
        todo = holes & (dist <= radius_px)
        if not todo.any():
            continue
        hh, ww = m.shape
        x1d = (np.arange(ww) - ww / 2) / 100.0                     # centred on the crop, in 100 px: well scaled
        y1d = (np.arange(hh) - hh / 2) / 100.0
        xp = [np.ones(ww)]
        yp = [np.ones(hh)]
        for _ in range(2 * order):
            xp.append(xp[-1] * x1d)
            yp.append(yp[-1] * y1d)
        wgt = valid.astype(np.float64)
        z = np.where(valid, 1.0 / np.where(valid, dep, 1.0), 0.0)
        # centred on each hole pixel, the basis is (1, dx, dy[, dx^2, dx dy, dy^2]) with dx = x' - x: the
        # window sums of x'^a y'^b give those moments by the binomial expansion, so one box filter per monomial
        G = (lambda a: cv2.boxFilter(a, -1, (ksize, ksize), normalize=True, borderType=cv2.BORDER_CONSTANT)[todo])
        wx = [wgt * xp[a][None, :] for a in range(2 * order + 1)]
        Sw = {(a, b): G(wx[a] * yp[b][:, None]) for a in range(2 * order + 1) for b in range(2 * order + 1 - a)}
        wz = wgt * z
        Sz = {(a, b): G(wz * yp[b][:, None] * xp[a][None, :]) for a, b in basis}
        zz = G(wz * z)
        ty, tx = np.nonzero(todo)
        npx, npy = [np.ones(len(tx)), -x1d[tx]], [np.ones(len(ty)), -y1d[ty]]
        for _ in range(2, 2 * order + 1):
            npx.append(npx[-1] * npx[1])
            npy.append(npy[-1] * npy[1])

        def centred(S: dict, top: int) -> dict:
            """Window means of wgt * (x'-x)^a (y'-y)^b [* z] for a + b <= top from the raw moments ``S``: the
            binomial expansion in x, then in y (separable, so each term is summed once)."""
            T = {(a, j): sum(comb(a, i) * npx[a - i] * S[(i, j)] for i in range(a + 1))
                 for a in range(top + 1) for j in range(top + 1 - a)}
            return {(a, b): sum(comb(b, j) * npy[b - j] * T[(a, j)] for j in range(b + 1))
                    for a in range(top + 1) for b in range(top + 1 - a)}
        Cw, Cz = centred(Sw, 2 * order), centred(Sz, order)
        A = {(i, j): Cw[(a1 + a2, b1 + b2)] / (scale[i] * scale[j])
             for i, (a1, b1) in enumerate(basis) for j, (a2, b2) in enumerate(basis) if j <= i}
        bvec = [Cz[ab] / scale[i] for i, ab in enumerate(basis)]
        support = A[(0, 0)]
        # a well-spread support: the scaled normal matrix far from singular (det against its diagonal). The
        # systems are small and symmetric positive (semi-)definite: a Cholesky factorisation written out over the
        # batch gives the det and the solve (0.5 s against torch's batched LAPACK calls' 1.6 s, 8 views at 1 MP)
        beta, det, pd = _batched_cholesky_solve(A, bvec, n)
        ok = (support > 0.02) & pd & (det > 1e-6 * np.prod([A[(i, i)].clip(1e-12) for i in range(n)], axis=0))
        beta = [np.where(ok, bt, 0.0) for bt in beta]
        val = beta[0]                                                 # the fit at the hole pixel itself
        resid = np.sqrt(np.maximum(zz - sum(bt * bv for bt, bv in zip(beta, bvec)), 0) / np.maximum(support, 1e-12))
        cx = A[(basis.index((1, 0)), 0)] * r100 / np.maximum(support, 1e-12)
        cy = A[(basis.index((0, 1)), 0)] * r100 / np.maximum(support, 1e-12)
        ok &= np.hypot(cx, cy) <= max_offcentre * r100
        ok &= (val > 0) & (resid < max_residual * np.maximum(val, 1e-12))
        out[ty[ok] + y0, tx[ok] + x0] = 1.0 / val[ok]


def _batched_cholesky_solve(A: dict, b: list, n: int) -> tuple[list, np.ndarray, np.ndarray]:
    """Solve ``A x = b`` for a batch of symmetric n x n systems given as their lower entries ``A[(i, j)]``, j <= i
    (arrays [N]), by Cholesky. Returns (x as n arrays, det A, positive definite); where a system is not positive
    definite its x and det are meaningless (finite)."""
    L: dict = {}
    pd = np.ones(len(A[(0, 0)]), bool)
    for j in range(n):
        s = A[(j, j)] - sum(L[(j, k)] ** 2 for k in range(j))
        pd &= s > 0
        L[(j, j)] = np.sqrt(np.where(s > 0, s, 1.0))
        for i in range(j + 1, n):
            L[(i, j)] = (A[(i, j)] - sum(L[(i, k)] * L[(j, k)] for k in range(j))) / L[(j, j)]
    y: list = []
    for i in range(n):
        y.append((b[i] - sum(L[(i, k)] * y[k] for k in range(i))) / L[(i, i)])
    x: list = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[(k, i)] * x[k] for k in range(i + 1, n))) / L[(i, i)]
    det = np.prod([L[(i, i)] for i in range(n)], axis=0) ** 2
    return x, det, pd


def _silhouette_stack(inner: list[np.ndarray], device: str):
    """The views' ``inner`` distance maps stacked into one flat int16 tensor (padded to the largest view), its
    (height, width), and each view's (width, height): what :func:`_hull_depth` reads."""
    import torch

    H = max(d.shape[0] for d in inner)
    W = max(d.shape[1] for d in inner)
    dist = torch.zeros(len(inner), H, W, dtype=torch.int16, device=device)
    for m, d in enumerate(inner):
        dist[m, :d.shape[0], :d.shape[1]] = torch.from_numpy(np.minimum(d, 32767).astype(np.int16)).to(device)
    size = torch.tensor([[d.shape[1], d.shape[0]] for d in inner], dtype=torch.float32, device=device)
    return dist.reshape(-1), (H, W), size


def _hull_depth(v: DenseView, ys: np.ndarray, xs: np.ndarray, views: list[DenseView], stack, lo: np.ndarray,
                hi: np.ndarray, max_outside: int, device: str, samples: int = 8, bisections: int = 6) -> np.ndarray:
    """Depth (m, NaN: none) where the rays of view ``v``'s pixels (``ys``, ``xs``) enter the visual hull of the
    ``views``' masks between the depths ``lo`` and ``hi`` (per pixel): the first depth whose point projects outside
    the mask of at most ``max_outside`` of the views whose image it falls in (and into at least ``max_outside + 3``
    images), searched at ``samples`` depths, then bisected (a 1.7 cm step becomes 0.27 mm).

    ``stack``: :func:`_silhouette_stack` of the views' masks, each mask pixel's distance to the nearest pixel
    outside the mask (0 outside). A view whose mask holds the ray's whole segment [lo, hi] with room to spare cannot
    carve it and is not tested (about a tenth of the pairs on the demo flight: a 12 cm segment projects long)."""
    import torch

    out = np.full(len(ys), np.nan, np.float32)
    M = len(views)
    if not len(ys) or M < max_outside + 3:
        return out
    dist, (H, W), size = stack
    base = torch.arange(M, device=device) * (H * W)
    # each view's projection of the ray's point at depth z is A + z B (homogeneous), A the reference's centre
    P = np.stack([w.K @ np.asarray(w.cam_from_world, float)[:3, :] for w in views])     # M x 3 x 4
    A = torch.tensor(P[:, :, :3] @ v.center + P[:, :, 3], dtype=torch.float32, device=device)   # M x 3
    P3 = torch.tensor(P[:, :, :3], dtype=torch.float32, device=device)
    rays = np.stack([xs, ys, np.ones_like(xs)], 1).astype(float) @ np.linalg.inv(v.K).T @ v.R   # z = 1 in v

    def project(h, wh):
        """Pixels of homogeneous points ``h`` [... x 3] and whether they fall inside images of size ``wh``."""
        uv = h[..., :2] / h[..., 2:].clamp_min(1e-9)
        return uv, (h[..., 2] > 0) & (uv >= -0.5).all(-1) & (uv < wh - 0.5).all(-1)

    def inner_at(uv, offset):
        """The masks' inner distance at pixels ``uv`` of the views starting at ``offset`` in the stack."""
        px = uv.round().long()
        return dist[offset + px[..., 1].clamp(0, H - 1) * W + px[..., 0].clamp(0, W - 1)]

    chunk = 4096
    steps = torch.linspace(0, 1, samples, device=device)
    for c0 in range(0, len(ys), chunk):
        sl = slice(c0, c0 + chunk)
        B = torch.einsum("mij,nj->nmi", P3, torch.tensor(rays[sl], dtype=torch.float32, device=device))  # n x M x 3
        n = len(B)
        z0 = torch.tensor(lo[sl], dtype=torch.float32, device=device)
        z1 = torch.tensor(hi[sl], dtype=torch.float32, device=device)
        mids = 0.5 * (z0 + z1)
        uv0, in0 = project(A + z0[:, None, None] * B, size)
        uv1, in1 = project(A + z1[:, None, None] * B, size)
        uvm, inm = project(A + mids[:, None, None] * B, size)
        seen = inm.sum(1)                                                        # views whose image holds it
        half = 0.5 * (uv1 - uv0).norm(dim=-1)
        deep = inner_at(uvm, base) > half + 1.5
        # a pair matters where the segment may leave the mask or the image
        r_idx, m_idx = torch.nonzero((in0 | in1 | inm) & ~(deep & in0 & in1 & inm), as_tuple=True)
        Ap, Bp = A[m_idx][:, None], B[r_idx, m_idx][:, None]                    # p x 1 x 3
        sz, off = size[m_idx][:, None], base[m_idx][:, None]

        def inside(z):
            """[n x k] whether the rays' points at depths ``z`` [n x k] lie inside the hull."""
            uv, inimg = project(Ap + z[r_idx][..., None] * Bp, sz)               # p x k
            miss = (inimg & (inner_at(uv, off) <= 0)).float()
            count = torch.zeros(n, z.shape[1], device=device).index_add_(0, r_idx, miss)
            return (count <= max_outside) & (seen >= max_outside + 3)[:, None]

        zs = z0[:, None] + (z1 - z0)[:, None] * steps                            # n x samples
        ins = inside(zs)
        first = ins.float().argmax(1)
        ok = ins.any(1) & (first > 0)                                            # outside at the near end
        a = zs.gather(1, (first - 1).clamp_min(0)[:, None])[:, 0]
        b = zs.gather(1, first[:, None])[:, 0]
        for _ in range(bisections):
            mid = 0.5 * (a + b)
            m = inside(mid[:, None])[:, 0]
            b, a = torch.where(m, mid, b), torch.where(m, a, mid)
        out[sl] = torch.where(ok, b, torch.full_like(b, float("nan"))).cpu().numpy()
    return out


def _tangent_views(v: DenseView, ys: np.ndarray, xs: np.ndarray, depth: np.ndarray, views: list[DenseView], stack,
                   px: float, device: str) -> np.ndarray:
    """How many of the ``views`` (their masks in ``stack``, :func:`_silhouette_stack`) hold the point at ``depth``
    on view ``v``'s ray through pixel (``ys``, ``xs``) inside their mask within ``px`` of its edge."""
    import torch

    out = np.zeros(len(ys), np.int32)
    if not len(ys) or not views:
        return out
    dist, (H, W), size = stack
    base = torch.arange(len(views), device=device) * (H * W)
    P = torch.tensor(np.stack([w.K @ np.asarray(w.cam_from_world, float)[:3, :] for w in views]),
                     dtype=torch.float32, device=device)                                        # M x 3 x 4
    rays = np.stack([xs, ys, np.ones_like(xs)], 1).astype(float) @ np.linalg.inv(v.K).T @ v.R   # z = 1 in v
    X = v.center + rays * np.asarray(depth, float)[:, None]
    chunk = 8192
    for c0 in range(0, len(ys), chunk):
        Xc = torch.tensor(X[c0:c0 + chunk], dtype=torch.float32, device=device)
        h = torch.einsum("mij,nj->nmi", P[:, :, :3], Xc) + P[:, :, 3]                           # n x M x 3
        uv = h[..., :2] / h[..., 2:].clamp_min(1e-9)
        inimg = (h[..., 2] > 0) & (uv >= -0.5).all(-1) & (uv < size - 0.5).all(-1)
        q = uv.round().long()
        d = dist[base + q[..., 1].clamp(0, H - 1) * W + q[..., 0].clamp(0, W - 1)].float()
        out[c0:c0 + chunk] = (inimg & (d > 0) & (d <= px)).sum(1).cpu().numpy()
    return out


def _normals_from_depth(depth: np.ndarray, v: DenseView) -> np.ndarray:
    """World-frame unit normals from the depth map's neighbours, facing the camera (float32, computed over the
    box that holds depths; elsewhere the normal faces the camera)."""
    h, w = depth.shape
    rays, facing = _pixel_rays(tuple(np.asarray(v.K, float).ravel()), h, w)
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
def _pixel_rays(K: tuple, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Rays ``K^-1 (u, v, 1)`` of every pixel [h x w x 3] and their unit opposites (camera-facing normals),
    float32, read-only: a view's depth map is turned into normals several times (after each fill and pass)."""
    Kinv = np.linalg.inv(np.asarray(K, float).reshape(3, 3)).astype(np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ Kinv.T
    facing = -rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    rays.flags.writeable = False
    facing.flags.writeable = False
    return rays, facing


def _box(x, k: int):
    """k x k mean of [N x C x h x w] (edges: mean of the pixels inside), as two 1-D passes of shifted adds.

    The same values as two ``avg_pool2d(..., count_include_pad=False)`` passes, 4-5x faster on CPU for the
    MVS tiles (38 x 38 planes by the thousand, where avg_pool2d's per-plane overhead dominates): 11 ms
    against 56 ms for 900 x 3 x 38 x 38 (session 11, 2-core AMD EPYC).
    """
    h = k // 2
    H, W = x.shape[-2:]
    s = x.clone()
    for i in range(1, min(h, W - 1) + 1):
        s[..., :-i] += x[..., i:]
        s[..., i:] += x[..., :-i]
    out = s.clone()
    for i in range(1, min(h, H - 1) + 1):
        out[..., :-i, :] += s[..., i:, :]
        out[..., i:, :] += s[..., :-i, :]
    return out.mul_(_box_norm(H, W, k, str(x.device)))


def _box_valid(x, k: int):
    """k x k mean of [N x C x h x w] where the window lies inside: [N x C x (h - k + 1) x (w - k + 1)]."""
    H, W = x.shape[-2:]
    s = x[..., :, 0:W - k + 1] + x[..., :, 1:W - k + 2]
    for i in range(2, k):
        s += x[..., :, i:i + W - k + 1]
    out = s[..., 0:H - k + 1, :] + s[..., 1:H - k + 2, :]
    for i in range(2, k):
        out += s[..., i:i + H - k + 1, :]
    return out.mul_(1.0 / (k * k))


def _mean_of_best(scores: list, n_best: int):
    """Per element, the mean of the ``n_best`` largest of ``scores`` (equal-shape tensors).

    Up to 8 sources: an odd-even transposition sort of elementwise min/max (3.5x faster than ``topk`` over
    the stacked sources' leading dimension on CPU: 75 against 261 ms for 6 x 2.8 M); beyond that, topk."""
    import torch

    if len(scores) > 8:
        return torch.topk(torch.stack(scores, 0), n_best, dim=0).values.mean(0)
    r = list(scores)
    for p in range(len(r)):
        for i in range(p % 2, len(r) - 1, 2):
            r[i], r[i + 1] = torch.minimum(r[i], r[i + 1]), torch.maximum(r[i], r[i + 1])
    return sum(r[len(r) - n_best:]) / n_best


@functools.lru_cache(maxsize=64)
def _box_norm(H: int, W: int, k: int, device: str):
    """1 / (pixels inside each k x k window) of an H x W grid."""
    import torch

    def inside(n: int):
        i = torch.arange(n)
        return ((i + k // 2).clamp(max=n - 1) - (i - k // 2).clamp(min=0) + 1).float()

    return (1.0 / (inside(H)[:, None] * inside(W)[None, :])).to(device)


SLANT_NORMALS = [(0.0, 0.0, 1.0)] + [(0.0, float(np.sin(np.radians(a))), float(np.cos(np.radians(a))))
                                     for a in (35.0, 60.0, 78.0)] + \
    [(float(np.sin(np.radians(a))), 0.0, float(np.cos(np.radians(a)))) for a in (-45.0, 45.0)]


def _sweep_by_part(ref: DenseView, sources: list[DenseView], roi: np.ndarray, depth_range: tuple[float, float],
                   cfg: DenseConfig, device: str, points_cam: np.ndarray | None = None,
                   candidates: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_plane_sweep` of the whole ROI, or with ``part_windows`` one sweep per part of the mask whose
    windows weigh that part's pixels only (the noise level, an image property, is measured once over the ROI)."""
    if not (cfg.part_windows and cfg.masked_windows and cfg.use_masks and ref.label is not None):
        return _plane_sweep(ref, sources, roi, depth_range, cfg, device, points_cam, candidates)
    parts = [int(k) for k in np.unique(ref.label[roi]) if k > 0]
    if len(parts) <= 1:
        return _plane_sweep(ref, sources, roi, depth_range, cfg, device, points_cam, candidates)
    import torch

    g = torch.from_numpy(cv2.cvtColor(ref.image, cv2.COLOR_RGB2GRAY).astype(np.float32)).to(device)
    sigma = _noise_sigma(g, torch.from_numpy(roi).to(device))
    depth = np.full(ref.shape, np.nan, np.float32)
    score = np.zeros(ref.shape, np.float32)
    step = (1.0 / depth_range[0] - 1.0 / depth_range[1]) / max(cfg.depth_samples - 1, 1)
    for k in parts:
        part = ref.label == k
        rk = roi & part
        rng = depth_range if candidates is not None else _part_depth_range(ref, points_cam, part, depth_range,
                                                                           cfg.depth_margin)
        d, s = _plane_sweep(ref, sources, rk, rng, cfg, device, points_cam, candidates, window_mask=part,
                            noise_sigma=sigma, step=step)
        depth[rk], score[rk] = d[rk], s[rk]
    return depth, score


def _part_depth_range(ref: DenseView, points_cam: np.ndarray | None, part: np.ndarray,
                      depth_range: tuple[float, float], margin: float) -> tuple[float, float]:
    """The depths of the scene points (camera frame) that land in ``part``, widened by ``margin`` and kept inside
    ``depth_range``; ``depth_range`` itself with fewer than 10 such points. A wing spans a fraction of the
    aircraft's depths: swept at the view's step, its planes are 62 % of the view's on the 20-view set."""
    if points_cam is None or not len(points_cam):
        return depth_range
    z = points_cam[:, 2]
    front = z > 0
    uvw = points_cam[front] @ ref.K.T
    u = np.round(uvw[:, 0] / uvw[:, 2]).astype(np.int64)
    v = np.round(uvw[:, 1] / uvw[:, 2]).astype(np.int64)
    h, w = part.shape
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ok[ok] = part[v[ok], u[ok]]
    if ok.sum() < 10:
        return depth_range
    lo, hi = np.percentile(z[front][ok], [1, 99])
    lo, hi = max(depth_range[0], lo * (1 - margin)), min(depth_range[1], hi * (1 + margin))
    return (float(lo), float(hi)) if hi > lo else depth_range


def _plane_sweep(ref: DenseView, sources: list[DenseView], roi: np.ndarray, depth_range: tuple[float, float],
                 cfg: DenseConfig, device: str, points_cam: np.ndarray | None = None,
                 candidates: list[np.ndarray] | None = None, window_mask: np.ndarray | None = None,
                 noise_sigma: float | None = None, step: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Coarse-to-fine NCC sweep; returns (depth, score) at the reference's size.

    ``candidates`` (full-size depth maps, NaN where none; the first is the view's current depth): skip the
    sweep, score each candidate per pixel at full size, keep the best, refine it locally. ``window_mask``
    (full size): the pixels the NCC windows weigh (default, with ``masked_windows``: the aircraft's);
    ``noise_sigma``: the image noise for the detail gate (default: measured inside ``roi``); ``step``: the
    largest inverse-depth step of the coarse sweep (default: ``depth_samples`` planes over ``depth_range``).
    """
    import torch
    import torch.nn.functional as F

    h, w = ref.shape
    L = max(1, cfg.levels)
    ys, xs = np.nonzero(roi)
    pad = cfg.window * 2 ** (L - 1)
    x0, x1 = max(0, xs.min() - pad), min(w, xs.max() + 1 + pad)
    y0, y1 = max(0, ys.min() - pad), min(h, ys.max() + 1 + pad)

    def gray(v: DenseView):
        g = cv2.cvtColor(v.image, cv2.COLOR_RGB2GRAY).astype(np.float32)
        return torch.from_numpy(g).to(device)[None, None]

    ref_full = gray(ref)[..., y0:y1, x0:x1]
    if window_mask is None and cfg.masked_windows and cfg.use_masks and ref.label is not None:
        window_mask = ref.label > 0
    mask_full = None
    if window_mask is not None and cfg.contour_band_px > 0 and ref.label is not None:
        b = cfg.contour_band_px
        near_bg = cv2.dilate((ref.label == 0).astype(np.uint8), np.ones((2 * b + 1, 2 * b + 1), np.uint8)) > 0
        window_mask = window_mask & ~near_bg
    if window_mask is not None:
        mask_full = torch.from_numpy(window_mask[y0:y1, x0:x1].astype(np.float32)).to(device)[None, None]
    src_full = [gray(s) for s in sources]
    rel = []
    for s in sources:
        R = s.R @ ref.R.T
        t = s.t - R @ ref.t
        rel.append((torch.tensor(R, dtype=torch.float32, device=device), torch.tensor(t, dtype=torch.float32,
                                                                                        device=device)))
    epi = []   # per source: the epipole in the reference image (homogeneous, full size), for epipolar_snr
    sig_full = None
    if cfg.epipolar_snr > 0:
        for s in sources:
            epi.append(ref.K @ (ref.R @ s.center + ref.t))
        sig_full = noise_sigma if noise_sigma is not None else _noise_sigma(
            ref_full[0, 0], torch.from_numpy(roi[y0:y1, x0:x1]).to(device))
    near, far = depth_range
    inv_hi, inv_lo = 1.0 / near, 1.0 / far
    n_planes = cfg.depth_samples if step is None else max(2, math.ceil((inv_hi - inv_lo) / step - 1e-9) + 1)
    step0 = (inv_hi - inv_lo) / max(n_planes - 1, 1)
    k = cfg.window
    n_best = max(1, math.ceil(len(sources) / 2))

    inv = None
    score = None
    spread = None  # per level: flat index of each crop pixel's nearest window-mask pixel (None: no mask)

    def smooth(x, near):
        """5 x 5 median of an inverse-depth map over the window mask's pixels: the others first take the depth
        of their nearest mask pixel, so a skin's depths are not pulled towards a neighbouring part's."""
        if near is not None:
            x = x.reshape(-1)[near].reshape(x.shape)
        return _median(x, 5)

    for level in range(L):
        if candidates is not None and level < L - 1:
            continue
        f = 0.5 ** (L - 1 - level)
        if f < 1:
            rg = F.interpolate(ref_full, scale_factor=f, mode="area", recompute_scale_factor=False)
            srcs = [F.interpolate(sg, scale_factor=f, mode="area", recompute_scale_factor=False) for sg in src_full]
        else:
            rg, srcs = ref_full, src_full
        hh, ww = rg.shape[-2:]
        Kr = _scaled_K(ref.K, f)
        # pixel (u, v) of the crop at this level is ((u + 0.5) / f - 0.5 + x0) at full size
        us = (torch.arange(ww, device=device, dtype=torch.float32) + 0.5) / f - 0.5 + x0
        vs = (torch.arange(hh, device=device, dtype=torch.float32) + 0.5) / f - 0.5 + y0
        Kf_inv = torch.tensor(np.linalg.inv(ref.K), dtype=torch.float32, device=device)
        grid_v, grid_u = torch.meshgrid(vs, us, indexing="ij")
        pix = torch.stack([grid_u, grid_v, torch.ones_like(grid_u)], 0).reshape(3, -1)
        rays = (Kf_inv @ pix).reshape(3, hh, ww)
        del Kr
        mr = _box(rg, k)
        vr = (_box(rg * rg, k) - mr * mr).clamp_min(0)
        rot_rays = [torch.einsum("ij,jhw->ihw", R, rays) for R, _ in rel]
        tiles = _RoiTiles(roi[y0:y1, x0:x1], hh, ww, k // 2, device)
        rg_t = tiles.maps(rg[0])                                                     # n x 1 x S x S
        wt_t = winv_t = None
        if mask_full is None:
            mr_t, vr_t = tiles.interior(tiles.maps(mr[0])), tiles.interior(tiles.maps(vr[0]))  # n x 1 x T x T
        else:
            # weighted window moments (weights: the aircraft's share of each pixel at this level); the texture
            # gates below keep the plain ones
            mk = F.interpolate(mask_full, scale_factor=f, mode="area", recompute_scale_factor=False) if f < 1 \
                else mask_full
            wsum = _box(mk, k).clamp_min(1e-3)
            mrw = _box(rg * mk, k) / wsum
            vrw = (_box(rg * rg * mk, k) / wsum - mrw * mrw).clamp_min(0)
            mr_t, vr_t = tiles.interior(tiles.maps(mrw[0])), tiles.interior(tiles.maps(vrw[0]))
            wt_t, winv_t = tiles.maps(mk[0]), tiles.interior(tiles.maps(1.0 / wsum[0]))
        prev_spread, spread = spread, None
        if mask_full is not None:
            inside = (mk[0, 0] >= 0.5).cpu().numpy()
            if inside.any() and not inside.all():
                from scipy.ndimage import distance_transform_edt

                _, (iy, ix) = distance_transform_edt(~inside, return_indices=True)
                spread = torch.from_numpy((iy * ww + ix).ravel()).to(device)
        coefs = [_warp_coefficients(tiles.maps(rr), t.cpu().numpy(), s.K, f, *sg.shape[-2:])
                 for rr, (_, t), s, sg in zip(rot_rays, rel, sources, srcs, strict=True)]
        gates = [None] * len(sources)
        if epi:
            gates = [tiles.interior(tiles.maps(g[None])) for g in
                     _epipolar_texture(rg[0, 0], grid_u, grid_v, epi, k, cfg.epipolar_snr * sig_full * f)]
        if candidates is not None:
            pass  # hypotheses are the candidates (below)
        elif level == 0:
            hyps = torch.linspace(inv_lo, inv_hi, n_planes, device=device)[:, None, None].expand(
                -1, hh, ww)
            step = step0
            if cfg.slanted_sweeps and points_cam is not None:
                # multi-direction sweep (Gallup et al. 2007): planes tilted about the camera axes as well, so
                # skins seen at a grazing angle (wings from an oblique orbit) are matched with warped windows
                extra = []
                for n in SLANT_NORMALS[1:]:
                    nv = torch.tensor(n, dtype=torch.float32, device=device)
                    rho = points_cam @ np.asarray(n)
                    lo, hi = np.percentile(rho, [1, 99])
                    m = cfg.depth_margin * (hi - lo) + 1e-6
                    ndr = torch.einsum("c,chw->hw", nv, rays)
                    for r_ in torch.linspace(float(lo - m), float(hi + m), max(cfg.depth_samples // 2, 8),
                                             device=device):
                        d = torch.where(ndr > 0.05, r_ / ndr.clamp_min(0.05), torch.full_like(ndr, far * 10))
                        extra.append((1.0 / d.clamp(near * 0.5, far * 10)))
                hyps = torch.cat([hyps, torch.stack(extra)], 0)
        else:
            inv = F.interpolate(smooth(inv, prev_spread)[None, None], size=(hh, ww), mode="bilinear",
                                align_corners=False)[0, 0]
            step = step0 * 0.5 ** level * 2 / max(cfg.refine_radius, 1)
            offs = torch.arange(-cfg.refine_radius, cfg.refine_radius + 1, device=device, dtype=torch.float32)
            hyps = (inv[None] + offs[:, None, None] * step).clamp(inv_lo * 0.9, inv_hi * 1.1)
        def cost(hyps_inv):
            """Aggregated NCC [D x h x w] of inverse-depth hypotheses: mean of the best half of the sources.

            Only the tiles that hold mask pixels are evaluated (the rest stay -1): a wing-and-fuselage cross
            fills a quarter to a third of its bounding box.
            """
            D = len(hyps_inv)
            out = torch.full((D, hh, ww), -1.0, device=device)
            chunk = max(1, int(4e6 // max(tiles.pixels, 1)))
            for c0 in range(0, D, chunk):
                dep = 1.0 / tiles.hyps(hyps_inv[c0:c0 + chunk])                    # d x n x S x S
                per_src = [_ncc_for_hypotheses(rg_t, mr_t, vr_t, sg, cf, dep, k, tiles.crop, wt_t, winv_t, gt)
                           for sg, cf, gt in zip(srcs, coefs, gates, strict=True)]
                # S sources x d x n x S' x S'
                agg = _mean_of_best(per_src, n_best) if len(per_src) > n_best else torch.stack(per_src, 0).mean(0)
                tiles.scatter(out[c0:c0 + chunk], agg)
            return out

        if candidates is not None:
            # re-scoring: each pixel keeps the best of its own depth and the neighbours' (warped) depths,
            # then a local sub-step search around it
            cand = np.stack([c[y0:y1, x0:x1] for c in candidates]).astype(np.float32)
            ok = np.isfinite(cand) & (cand > 0)
            # a window sees its neighbours at their depths: fill each field's holes from the nearest depth of
            # the view's own map, so a candidate is judged with a coherent window
            base = cand[0]
            if ok[0].any() and not ok[0].all():
                from scipy.ndimage import distance_transform_edt

                _, (iy, ix) = distance_transform_edt(~ok[0], return_indices=True)
                base = base[iy, ix]
            elif not ok[0].any():
                base = np.full_like(base, math.sqrt(near * far))
            cand = np.where(ok, cand, base[None])
            have = torch.from_numpy(ok).to(device)
            hyps = torch.from_numpy(1.0 / cand).to(device).clamp(inv_lo * 0.9, inv_hi * 1.1)
            c = torch.where(have, cost(hyps), torch.full_like(hyps, -2.0))
            score, idx = c.max(0)
            inv = hyps.gather(0, idx[None])[0]
            fine = step0 * 0.5 ** (L - 1) / max(cfg.refine_radius, 1)
            offs = torch.arange(-cfg.refine_radius, cfg.refine_radius + 1, device=device, dtype=torch.float32)
            hyps = (inv[None] + offs[:, None, None] * fine).clamp(inv_lo * 0.9, inv_hi * 1.1)
            inv2, score2 = _best_with_parabola(hyps, cost(hyps), fine)
            better = score2 > score
            inv, score = torch.where(better, inv2, inv), torch.where(better, score2, score)
            score = torch.where(have.any(0), score, torch.full_like(score, -1.0))
        elif level == 0 and len(hyps) > n_planes:
            c = cost(hyps)
            score, idx = c.max(0)
            inv = hyps.gather(0, idx[None])[0]
        else:
            inv, score = _best_with_parabola(hyps, cost(hyps), step)
        if level == L - 1 and candidates is None:
            # the window follows the current surface (each neighbour at its own depth + a common offset), so a
            # few smoothed re-searches settle slanted skins that fronto-parallel planes only approximate
            fine = step
            for _ in range(cfg.refine_iters):
                fine = fine / 2
                offs = torch.arange(-cfg.refine_radius, cfg.refine_radius + 1, device=device, dtype=torch.float32)
                hyps = (smooth(inv, spread)[None] + offs[:, None, None] * fine * 2).clamp(inv_lo * 0.9, inv_hi * 1.1)
                inv, score = _best_with_parabola(hyps, cost(hyps), fine * 2)
        if level == L - 1 and cfg.propagation_iters > 0 and candidates is None:
            # jump-flooding propagation: every pixel tries its neighbours' depths at 16, 4 and 1 px, so good
            # depths from textured areas flow into regions where the coarse levels picked a wrong basin
            # (thin wings against the floor); then a sub-sample refinement around the winner
            for _ in range(cfg.propagation_iters):
                for jump in (16, 4, 1):
                    cands = torch.stack([torch.roll(inv, shifts=sh, dims=(0, 1)) for sh in
                                         ((0, jump), (0, -jump), (jump, 0), (-jump, 0))])
                    sc = cost(cands)
                    best_sc, best_i = sc.max(0)
                    better = best_sc > score
                    inv = torch.where(better, cands.gather(0, best_i[None])[0], inv)
                    score = torch.where(better, best_sc, score)
            fine = step / 2
            offs = torch.arange(-2, 3, device=device, dtype=torch.float32)
            hyps = (inv[None] + offs[:, None, None] * fine).clamp(inv_lo * 0.9, inv_hi * 1.1)
            inv, score = _best_with_parabola(hyps, cost(hyps), fine)
        tex = vr[0, 0].sqrt()
        keep = tex >= cfg.min_texture
        if cfg.min_detail_snr > 0 and level == L - 1:
            sigma = noise_sigma if noise_sigma is not None else _noise_sigma(
                rg[0, 0], torch.from_numpy(roi[y0:y1, x0:x1]).to(device))
            keep &= _window_detail(rg[0, 0], vr[0, 0], k, cfg.detail_order) >= cfg.min_detail_snr * sigma
            if cfg.centre_window > 0:
                kc = cfg.centre_window
                mc = _box(rg, kc)
                vc = (_box(rg * rg, kc) - mc * mc).clamp_min(0)
                keep &= _window_detail(rg[0, 0], vc[0, 0], kc) >= cfg.min_detail_snr * sigma
            if mask_full is not None and cfg.contour_band_px > 0:
                # the windows weigh fewer pixels than the plain window: their own texture must pass too
                keep &= _weighted_detail(rg[0, 0], mk[0, 0], k) >= cfg.min_detail_snr * sigma
        score = torch.where(keep, score, torch.full_like(score, -1.0))
    depth = torch.where(score >= cfg.min_ncc, 1.0 / inv, torch.full_like(inv, float("nan")))
    out_d = np.full((h, w), np.nan, np.float32)
    out_s = np.zeros((h, w), np.float32)
    out_d[y0:y1, x0:x1] = depth.cpu().numpy()
    out_s[y0:y1, x0:x1] = score.clamp_min(0).cpu().numpy()
    return out_d, out_s


def _window_detail(g, var, k: int, order: int = 1):
    """Grey-level std of each k x k window after removing the window's least-squares linear ramp (``order`` 2:
    its best quadratic surface).

    A shifted linear ramp is the same ramp plus a constant, which zero-mean NCC ignores: windows whose
    only structure is a gradient (shading across a curved skin, a specular highlight's flank) score high
    at every depth. What is left after the ramp is the texture that pins the match down. Shading across a
    small-radius skin (a tail cone) or a highlight's crest is curved as well: the quadratic takes that out too.
    """
    import torch
    import torch.nn.functional as F

    r = k // 2
    x = np.arange(-r, r + 1, dtype=np.float64)
    X, Y = np.meshgrid(x, x)
    terms = [X, Y] if order < 2 else [X, Y, X * X, X * Y, Y * Y]
    # an orthonormal basis (mean inner product over the window) of the terms, orthogonal to the constant: the
    # energy of a window's projection on it is what the fit removes from its variance
    basis = []
    for t in terms:
        b = t - t.mean()
        for q in basis:
            b = b - (b * q).mean() * q
        basis.append(b / np.sqrt((b * b).mean()))
    ker = torch.tensor(np.stack(basis) / (k * k), dtype=g.dtype, device=g.device)[:, None]   # T x 1 x k x k
    gp = F.pad(g[None, None], (r, r, r, r), mode="replicate")
    m = F.conv2d(gp, ker)[0]                                             # window means of g * each basis term
    return (var - (m * m).sum(0)).clamp_min(0).sqrt()


def _weighted_detail(g, wt, k: int):
    """:func:`_window_detail` of the weighted windows (weights ``wt``, [h x w]): the weighted grey-level std
    after the weighted least-squares ramp; 0 where the window weighs under a third of its pixels."""
    import torch

    g64, w64 = g.double(), wt.double()
    H, W = g.shape
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64, device=g.device) - H / 2,
                            torch.arange(W, dtype=torch.float64, device=g.device) - W / 2, indexing="ij")
    terms = torch.stack([w64, w64 * xx, w64 * yy, w64 * g64, w64 * xx * xx, w64 * xx * yy, w64 * yy * yy,
                         w64 * g64 * xx, w64 * g64 * yy, w64 * g64 * g64])[None]
    m = _box(terms, k)[0]
    sw = m[0].clamp_min(1e-9)
    ex, ey, eg = m[1] / sw, m[2] / sw, m[3] / sw
    cxx, cxy, cyy = m[4] / sw - ex * ex, m[5] / sw - ex * ey, m[6] / sw - ey * ey
    cgx, cgy, vg = m[7] / sw - eg * ex, m[8] / sw - eg * ey, m[9] / sw - eg * eg
    det = (cxx * cyy - cxy * cxy).clamp_min(1e-9)
    ramp = (cgx * (cyy * cgx - cxy * cgy) + cgy * (cxx * cgy - cxy * cgx)) / det
    out = (vg - ramp).clamp_min(0).sqrt()
    return torch.where(m[0] >= 1.0 / 3.0, out, torch.zeros_like(out)).to(g.dtype)


def _noise_sigma(g, roi) -> float:
    """Image noise std (grey levels) inside ``roi`` by Immerkaer's Laplacian-difference estimate (1996)."""
    import torch
    import torch.nn.functional as F

    ker = torch.tensor([[1.0, -2, 1], [-2, 4, -2], [1, -2, 1]], dtype=g.dtype, device=g.device)[None, None]
    lap = F.conv2d(g[None, None], ker, padding=1)[0, 0].abs()
    sel = lap[roi] if bool(roi.any()) else lap.flatten()
    return float(math.sqrt(math.pi / 2) / 6 * sel.mean())


def _median(x, k: int):
    """k x k median filter of a 2-D tensor (edges replicated).

    On CPU for k = 3 or 5, OpenCV's float median (the same values, ~20x faster than unfold + median: 2.5 s of a
    20-view run); elsewhere unfold + median (any k, CUDA)."""
    import torch
    import torch.nn.functional as F

    if x.device.type == "cpu" and k in (3, 5) and x.dtype == torch.float32 and bool(torch.isfinite(x).all()):
        return torch.from_numpy(cv2.medianBlur(np.ascontiguousarray(x.numpy()), k))
    pad = k // 2
    xp = F.pad(x[None, None], (pad, pad, pad, pad), mode="replicate")
    return F.unfold(xp, k).median(dim=1).values.reshape(x.shape)


def _best_with_parabola(hyps, costs, step: float):
    """Per-pixel best hypothesis of ``costs`` [D x h x w], refined by a parabola through its neighbours."""
    import torch

    sc, idx = costs.max(0)
    D = len(hyps)
    im = (idx - 1).clamp(0, D - 1)
    ip = (idx + 1).clamp(0, D - 1)
    s_m = costs.gather(0, im[None])[0]
    s_p = costs.gather(0, ip[None])[0]
    denom = s_m - 2 * sc + s_p
    off = torch.where((denom < -1e-6) & (idx > 0) & (idx < D - 1), 0.5 * (s_m - s_p) / denom,
                      torch.zeros_like(sc)).clamp(-0.5, 0.5)
    return hyps.gather(0, idx[None])[0] + off * step, sc


class _RoiTiles:
    """The square tiles (with a halo of ``halo`` px) of an h x w grid that hold ROI pixels.

    ``maps`` and ``hyps`` cut [C x h x w] / [d x h x w] tensors into tiles (S = tile + 2 halo, grid edges
    replicated); ``scatter`` writes tile interiors back. When the tiles would cover most of the grid, one tile
    is the whole grid (no halo, no copy overhead).
    """

    TILE = 32

    def __init__(self, roi: np.ndarray, hh: int, ww: int, halo: int, device: str) -> None:
        import torch

        T = self.TILE
        small = cv2.resize(roi.astype(np.uint8), (ww, hh), interpolation=cv2.INTER_AREA) > 0 \
            if roi.shape != (hh, ww) else roi
        small = cv2.dilate(small.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        nty, ntx = -(-hh // T), -(-ww // T)
        padded = np.zeros((nty * T, ntx * T), bool)
        padded[:hh, :ww] = small
        active = np.argwhere(padded.reshape(nty, T, ntx, T).any(axis=(1, 3)))
        S = T + 2 * halo
        self.full = len(active) * S * S > 0.8 * hh * ww
        self.hh, self.ww = hh, ww
        if self.full:
            self.n, self.pixels = 1, hh * ww
            return
        self.n, self.S, self.T, self.halo = len(active), S, T, halo
        self.pixels = self.n * S * S
        ty = torch.as_tensor(active[:, 0], device=device)[:, None] * T
        tx = torch.as_tensor(active[:, 1], device=device)[:, None] * T
        ar = torch.arange(S, device=device)[None] - halo
        self.iy = (ty + ar).clamp(0, hh - 1)[:, :, None]           # n x S x 1
        self.ix = (tx + ar).clamp(0, ww - 1)[:, None, :]           # n x 1 x S
        ai = torch.arange(T, device=device)[None]
        oy, ox = ty + ai, tx + ai                                   # interiors, n x T (may pass the grid edge)
        keep = (oy[:, :, None] < hh) & (ox[:, None, :] < ww)       # n x T x T
        self.oy = oy[:, :, None].expand(-1, -1, T)[keep]
        self.ox = ox[:, None, :].expand(-1, T, -1)[keep]
        self.keep = keep

    def maps(self, x):
        """[C x h x w] -> [n x C x S x S]."""
        return x[None] if self.full else x[:, self.iy, self.ix].transpose(0, 1)

    def hyps(self, x):
        """[d x h x w] -> [d x n x S x S]."""
        return x[:, None] if self.full else x[:, self.iy, self.ix]

    @property
    def crop(self) -> int:
        """Halo to cut from a tile to get its interior (0 for the whole grid)."""
        return 0 if self.full else self.halo

    def interior(self, x):
        """[... x S x S] tiles -> their [... x T x T] interiors (the whole grid as it is)."""
        h0 = self.crop
        return x if not h0 else x[..., h0:h0 + self.T, h0:h0 + self.T]

    def scatter(self, out, tiles) -> None:
        """Write ``tiles`` (their [d x n x T x T] interiors; the [d x 1 x h x w] grid) into ``out`` [d x h x w]."""
        if self.full:
            out.copy_(tiles.reshape(out.shape))
            return
        out[:, self.oy, self.ox] = tiles[:, self.keep]


def _warp_coefficients(Rrays, t, Ks: np.ndarray, f: float, Hs: int, Ws: int):
    """Per-pixel coefficients of the source sampling position as a function of the reference depth ``d``.

    With ``X = d * Rrays + t`` in the source frame, grid_sample's normalised coordinates are
    ``gx = (Ax d + Bx) / (Cz d + t_z)`` and ``gy = (Ay d + By) / (Cz d + t_z)``: the intrinsics and the
    normalisation folded in once per source, so a hypothesis costs a handful of multiply-adds.
    Returns ``Ax, Bx, Ay, By, Cz, tz`` (tensors broadcastable against [d x n x S x S]).
    """
    Ksl = _scaled_K(Ks, f)
    fx, cx, fy, cy = float(Ksl[0, 0]), float(Ksl[0, 2]), float(Ksl[1, 1]), float(Ksl[1, 2])
    r0, r1, r2 = Rrays[:, 0], Rrays[:, 1], Rrays[:, 2]                 # n x S x S
    t0, t1, t2 = float(t[0]), float(t[1]), float(t[2])
    # u = (fx x + cx z) / z; gx = (2 u + 1) / W - 1 = (2/W) u + (1/W - 1)
    ax, bx = 2.0 / Ws, 1.0 / Ws - 1.0
    ay, by = 2.0 / Hs, 1.0 / Hs - 1.0
    Ax = ax * (fx * r0 + cx * r2) + bx * r2
    Bx = ax * (fx * t0 + cx * t2) + bx * t2
    Ay = ay * (fy * r1 + cy * r2) + by * r2
    By = ay * (fy * t1 + cy * t2) + by * t2
    return Ax, Bx, Ay, By, r2, t2


def _epipolar_texture(g, gu, gv, epipoles: list[np.ndarray], k: int, threshold: float) -> list:
    """Per source, where the k x k window of ``g`` [h x w] varies along the source's epipolar line: the window's
    std of the derivative along the line (the window's mean derivative, a linear ramp, taken out) reaches
    ``threshold`` (grey levels per pixel of ``g``). ``gu``, ``gv`` [h x w]: each pixel's full-size coordinates;
    ``epipoles``: the source centres projected into the reference (homogeneous, full size; the lines through a
    pixel and its epipole are the epipolar lines, also for an epipole at infinity)."""
    import torch
    import torch.nn.functional as F

    gp = F.pad(g[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    dx = 0.5 * (gp[1:-1, 2:] - gp[1:-1, :-2])
    dy = 0.5 * (gp[2:, 1:-1] - gp[:-2, 1:-1])
    m = _box(torch.stack([dx, dy, dx * dx, dx * dy, dy * dy])[None], k)[0]
    cxx, cxy, cyy = m[2] - m[0] * m[0], m[3] - m[0] * m[1], m[4] - m[1] * m[1]
    out = []
    for e in epipoles:
        ex, ey = float(e[0]) - gu * float(e[2]), float(e[1]) - gv * float(e[2])
        n2 = (ex * ex + ey * ey).clamp_min(1e-12)
        var = (ex * ex * cxx + 2 * ex * ey * cxy + ey * ey * cyy) / n2
        out.append(var.clamp_min(0) >= threshold * threshold)
    return out


def _ncc_for_hypotheses(rg, mr, vr, sg, coef, depths, k: int, crop: int = 0, wt=None, winv=None, gate=None):
    """NCC between reference windows and the source warped by per-pixel depth hypotheses.

    ``depths`` [d x n x S x S] (d hypotheses on n tiles); ``rg`` [n x 1 x S x S] the reference grey level,
    ``mr``, ``vr`` its window mean and variance on the tiles' interiors; ``coef`` from :func:`_warp_coefficients`.
    With ``crop`` (a tile's halo, k // 2) only the interiors [S - 2 crop] are scored: their windows lie inside
    the tile, so the window sums need no edge handling. A window counts only when it lies inside the source
    image (its centre half a window in); else -1. Returns [d x n x S' x S'], S' = S - 2 crop.
    With ``wt`` [n x 1 x S x S] (pixel weights) and ``winv`` (1 / their window mean, on the interiors) the window
    moments are weighted means; ``mr``, ``vr`` must then be weighted the same way. ``gate`` [n x 1 x S' x S']
    (bool): the pixels this source may score (else -1 at every hypothesis).

    In place where it can (buffers written once, no concatenation): 8.6 % faster over a 20-view run than the
    plain expressions (63.4 against 69.4 s, alternating, session 21), the same cloud within float rounding.
    """
    import torch
    import torch.nn.functional as F

    d, n, hh, ww = depths.shape
    Ax, Bx, Ay, By, Cz, tz = coef
    Hs, Ws = sg.shape[-2:]
    z = depths * Cz
    z += tz
    zi = z.clamp_min(1e-6).reciprocal_()
    grid = torch.empty(d, n, hh, ww, 2, dtype=depths.dtype, device=depths.device)
    gx, gy = grid[..., 0], grid[..., 1]
    torch.mul(depths, Ax, out=gx)
    gx += Bx
    gx *= zi
    torch.mul(depths, Ay, out=gy)
    gy += By
    gy *= zi
    mx, my = 1.0 - (2 * (k // 2) + 1) / Ws, 1.0 - (2 * (k // 2) + 1) / Hs
    if crop:
        c = (Ellipsis, slice(crop, hh - crop), slice(crop, ww - crop))
        inside = (z[c] > 0) & (gx[c].abs() <= mx) & (gy[c].abs() <= my)
    else:
        inside = (z > 0) & (gx.abs() <= mx) & (gy.abs() <= my)
    if gate is not None:
        inside &= gate[:, 0][None]
    warped = F.grid_sample(sg.expand(d * n, -1, -1, -1), grid.reshape(d * n, hh, ww, 2), mode="bilinear",
                           padding_mode="zeros", align_corners=False).reshape(d, n, 1, hh, ww)
    stacked = torch.empty(d, n, 3, hh, ww, dtype=warped.dtype, device=warped.device)
    first = stacked[:, :, 0:1]
    if wt is not None:
        torch.mul(warped, wt[None], out=first)
    else:
        first.copy_(warped)
    torch.mul(first, warped, out=stacked[:, :, 1:2])
    torch.mul(first, rg[None], out=stacked[:, :, 2:3])
    stacked = stacked.reshape(d * n, 3, hh, ww)
    if crop:
        moments = _box_valid(stacked, k).reshape(d, n, 3, hh - 2 * crop, ww - 2 * crop)
    else:
        moments = _box(stacked, k).reshape(d, n, 3, hh, ww)
    if winv is not None:
        moments *= winv[None]
    ms = moments[:, :, 0]
    vs = torch.addcmul(moments[:, :, 1], ms, ms, value=-1.0).clamp_min_(0)
    cov = torch.addcmul(moments[:, :, 2], ms, mr[None, :, 0], value=-1.0)
    vs *= vr[None, :, 0]
    vs += 1e-3
    cov /= vs.sqrt_()
    return cov.masked_fill_(~inside, -1.0)
