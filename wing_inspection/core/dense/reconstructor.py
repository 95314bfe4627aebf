"""The dense reconstructor: holds the posed views and their depth maps, incrementally (add views, compute
depths, fuse what is ready), and :func:`dense_reconstruct` for a batch. Each concern is a mixin of its own module:
source selection, hole and hull fills, consistency, fusion, following refined poses."""

from __future__ import annotations

import threading
import time

import numpy as np

from wing_inspection.core.cloud import LabelledCloud
from wing_inspection.core.dense.config import DenseConfig, DenseError
from wing_inspection.core.dense.consistency import Consistency
from wing_inspection.core.dense.fusion import Fusion
from wing_inspection.core.dense.holes import HoleFilling, fill_depth_holes
from wing_inspection.core.dense.hull import HullFilling
from wing_inspection.core.dense.photometric import PhotometricConfig
from wing_inspection.core.dense.reframe import Reframing
from wing_inspection.core.dense.sources import SourceSelection
from wing_inspection.core.dense.sweep import sweep_by_part
from wing_inspection.core.dense.views import DenseResult, DenseView, DepthMap, normals_from_depth
from wing_inspection.core.device import resolve_device

_TORCH_THREADS = threading.Lock()   # one parallel section at a time sets torch's (process-wide) thread count


class DenseReconstructor(SourceSelection, HoleFilling, HullFilling, Consistency, Fusion, Reframing):
    """Holds views and their depth maps; incremental: add views, compute depths, fuse what is ready."""

    def __init__(self, cfg: DenseConfig = DenseConfig(), log=None, photometric: PhotometricConfig | None = None) -> None:
        import torch

        if cfg.window % 2 == 0 or cfg.window < 3:
            raise DenseError(f"window must be odd and >= 3, got {cfg.window}")
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self.cfg = cfg
        self.photometric = photometric if photometric is not None else PhotometricConfig()
        self.photometric_stats: dict = {}
        self.device = resolve_device(cfg.device, DenseError)
        self.views: list[DenseView] = []
        self.depth_maps: dict[int, DepthMap] = {}
        self.skipped: dict[str, str] = {}
        self.fused: set[int] = set()
        self.view_clouds: dict[int, LabelledCloud] = {}   # consistency-checked points of each fused view
        self._ranked: dict[int, list[int]] = {}
        self._inner_dist: dict[int, np.ndarray] = {}   # per view: its mask pixels' distance to the silhouette
        self._sil_stack = None   # (views, silhouette_stack of their _inner maps) for the hull fills
        self.points: np.ndarray | None = None
        self.log = log or (lambda msg: None)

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
        depth, score = sweep_by_part(v, [self.views[j] for j in sources], roi, rng, self.cfg, self.device,
                                     seen @ v.R.T + v.t if len(seen) >= 10 else None)
        dm = self._finish_depth(v, roi, depth, score, sources, time.perf_counter() - t0)
        dm.poses = {j: np.array(self.views[j].cam_from_world, float) for j in [i, *sources]}
        self.depth_maps[i] = dm
        self.skipped.pop(v.name, None)
        self.log(f"depth {v.name}: {int(np.isfinite(depth).sum())} px from {len(sources)} sources in "
                 f"{dm.seconds:.1f} s")
        return dm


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
        return DepthMap(depth, normals_from_depth(depth, v), conf, sources, seconds, measured, filled=fill_now)

    def fusable(self) -> list[int]:
        """Views with a depth map whose sources all have depth maps and that are not fused yet."""
        return [i for i, dm in sorted(self.depth_maps.items()) if i not in self.fused
                and all(j in self.depth_maps for j in dm.sources)]

    def fuse(self, indices: list[int] | None = None) -> LabelledCloud:
        """Consistency-checked points of the given views (default: every fusable one), not yet voxelised."""
        out = []
        todo = self.fusable() if indices is None else indices
        fill = (sorted({*todo, *(j for i in todo for j in self.check_views(i) if j in self.depth_maps)})
                if self.cfg.fill_from_confirmed else [])  # the views and every view that may confirm them
        # the supports of every view first, then each view's fills (its holes, then the hull), then each view's
        # consistent points: a view per thread (_each). A fill changes only the view's own holes, never a measured
        # depth another view's support reads, so the order the threads run in does not matter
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
                           per_view, time.perf_counter() - t0, voxel, dict(self.photometric_stats))


def dense_reconstruct(views: list[DenseView], points: np.ndarray | None, cfg: DenseConfig = DenseConfig(),
                      progress: bool = False, log=None, photometric: PhotometricConfig | None = None) -> DenseResult:
    """Depth maps for ``views`` (sources among them), consistency check, voxel fusion (see the package doc)."""
    if not views:
        raise DenseError("no views to reconstruct")
    rec = DenseReconstructor(cfg, log, photometric)
    for v in views:
        rec.add_view(v)
    if points is not None:
        rec.set_points(points)
    return rec.run(progress)



