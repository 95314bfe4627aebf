"""Which views a reference view is matched against (its sources) and checked against (its check views), and its
depth range, from the scene points (the sparse cloud) it sees: a mixin of :class:`DenseReconstructor`."""

from __future__ import annotations

import math

import cv2
import numpy as np

from wing_inspection.core.dense.views import DenseView


class SourceSelection:
    """Source and check views of each view (needs ``views``, ``cfg``, ``points``, ``depth_maps``, ``_ranked``)."""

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
