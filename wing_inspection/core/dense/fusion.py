"""Fusion: each view's consistency-checked points, then one point per voxel (measured points before fills), and
the view-count and isolated-point filters (a mixin of :class:`DenseReconstructor`)."""

from __future__ import annotations

import numpy as np

from wing_inspection.core.cloud import LabelledCloud, voxel_fuse


class Fusion:
    """Points and voxel fusion (needs ``views``, ``cfg``, ``depth_maps``, ``view_clouds``, ``_confirm``)."""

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
        if self.photometric.photometric and len(cloud):
            from wing_inspection.core.dense.photometric import refine_with_lamp

            maps = {self.views[i].name: dm for i, dm in self.depth_maps.items()}
            cloud, self.photometric_stats = refine_with_lamp(cloud, self.views, maps, self.photometric, voxel,
                                                             self.cfg.min_ncc, self.log)
        return cloud

    def auto_voxel(self) -> float:
        """The median ground sample distance (depth / focal) over the depth maps."""
        gsd = [float(np.nanmedian(dm.depth)) / self.views[i].K[0, 0] for i, dm in self.depth_maps.items()
               if np.isfinite(dm.depth).any()]
        return float(np.median(gsd)) if gsd else 0.0

    def fused_points(self) -> LabelledCloud:
        """Every fused view's consistency-checked points (before voxel fusion)."""
        return LabelledCloud.concatenate([self.view_clouds[i] for i in sorted(self.view_clouds)])
