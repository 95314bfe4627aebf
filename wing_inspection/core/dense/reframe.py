"""Following a pose solver that keeps refining (online bundle adjustment with a re-normalised gauge): a change
of frame moves what was computed, a moved view is fused again, a drifted one recomputed (a mixin of
:class:`DenseReconstructor`)."""

from __future__ import annotations

import numpy as np

from wing_inspection.core.cloud import LabelledCloud


class Reframing:
    """:meth:`update_poses` (needs ``views``, ``depth_maps``, ``view_clouds``, ``fused``, ``check_views``)."""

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
        from wing_inspection.core.geometry import camera_center, pose_in_frame, robust_similarity, rotation_angle_deg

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
        self._ranked.clear()
        if recompute:  # a view confirmed by a recomputed one is fused again once that one is back
            for i in list(self.fused):
                if any(j in recompute for j in self.check_views(i)):
                    self.fused.discard(i)
                    self.view_clouds.pop(i, None)
                    refuse.append(i)
        return {"scale": s, "refuse": sorted(set(refuse)), "recompute": recompute}
