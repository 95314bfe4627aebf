"""Diagnosis: how far would a bundle adjustment on dense tracks refine the poses of a finished demo run?

Usage: .venv/bin/python bench/diag_dense_track_ba.py RUN [--points 20000] [--no-sparse] [--dense]
  RUN         a folder of `bench_inspection.py --out RUN`, flight `damaged` or `undamaged` (RUN/sim: the simulated
              flight and its truth; RUN/report: the pipeline's calibration, poses, sparse model, masks, dense cloud)
  --no-sparse leave the model's own feature tracks out of the adjustment (dense tracks only)
  --dense     rerun modules 5-6 with the run's poses and with the refined ones (same calibration, masks, config) and
              print the dense accuracy, the deviation noise and the findings of both

Tracks: measured dense points (confidence >= 0.7, ``--points`` of them at random), each anchored in the view that
faces it most squarely. Its tangent-plane patch (11 x 11 samples at that view's ground sample distance) is aligned in
every other view that sees it (a z-buffer of the cloud, incidence under 72 deg) by Gauss-Newton on a 2-D shift under
zero-mean NCC; an alignment is kept at NCC >= 0.9, converged, within 3 px. The plane-induced warp replaces the local
affine of ``core/keypoint_refine.py``: the dense surface gives each patch its shape in every view. The model's feature
tracks are added (undistorted into the same pinhole views) so that views with few dense tracks, the low orbit's
views along the fuselage (~100 of them against a median of ~2,500), stay held. pycolmap's bundle adjustment
(intrinsics fixed at the calibration, Cauchy loss at 1 px), then twice more after dropping observations beyond 1.0
and 0.6 px.

Measured on the demo flights (session 31; `bench_inspection.py` runs of session 30; run poses -> refined):
  damaged:   camera centres 1.13 -> 0.59 mm median (max 2.79 -> 1.87), rotations 0.060 -> 0.031 deg (max 0.159 ->
             0.104); --dense: cloud 0.090 -> 0.068 % of span, deviation noise 0.515 -> 0.439 mm, findings the same
             count (both dents, 1 false, the bump missed), the dents -4.33 / -2.99 -> -3.81 / -2.57 mm
  undamaged: centres 1.25 -> 0.81 mm (max 3.92 -> 2.28), rotations 0.078 -> 0.057 deg; --dense: cloud 0.080 ->
             0.079 %, noise 0.487 -> 0.452 mm, false findings 0 -> 3
  Dense tracks alone (--no-sparse): damaged 0.89 mm, 0.043 deg, the low orbit's views worse than before.
The lower noise lowers the adaptive tolerance (undamaged 1.46 -> 1.36 mm) below errors the refinement leaves, so the
undamaged flight gains false findings: the pipeline does not refine its poses this way.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from wing_inspection.core.cloud import read_cloud_ply
from wing_inspection.core.dense import DenseConfig, DenseView, dense_reconstruct, prepare_view
from wing_inspection.core.evaluation import camera_center, distance_to_mesh, evaluate_findings, evaluate_poses, umeyama
from wing_inspection.core.keypoint_refine import _sample   # bilinear [N x P x 2] sampling (N < 32767 rows)
from wing_inspection.pipeline import load_flight
from wing_inspection.sim.flight import camera_from_json

HALF = 5            # patch half width (samples)
MIN_STD = 5.0       # grey-level std of an anchor patch
MIN_NCC = 0.9


def dense_tracks(views: list[DenseView], cloud, n_points: int, seed: int = 0) -> tuple[np.ndarray, dict]:
    """``(points [N x 3], {point index: [(view index, (u, v)), ...]})`` in the views' pinhole pixels."""
    grey = [cv2.GaussianBlur(cv2.cvtColor(v.image, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 0.8) for v in views]
    gx = [cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8 for g in grey]
    gy = [cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8 for g in grey]
    sel = cloud.confidence >= 0.7
    P, N = cloud.points[sel], cloud.normals[sel]
    N = N / np.linalg.norm(N, axis=1, keepdims=True)
    k = np.random.default_rng(seed).choice(len(P), min(n_points, len(P)), replace=False)
    P, N = P[k], N[k]
    vis = np.zeros((len(P), len(views)), bool)
    facing = np.zeros((len(P), len(views)))
    for j, v in enumerate(views):
        h, w = v.shape
        uv, z = v.project(cloud.points)                 # z-buffer of the whole cloud at 1/4 size
        q = (uv / 4).astype(int)
        ok = (z > 0) & (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < w // 4) & (q[:, 1] < h // 4)
        zb = np.full((h // 4, w // 4), np.inf)
        np.minimum.at(zb, (q[ok, 1], q[ok, 0]), z[ok])
        zb = cv2.erode(zb.astype(np.float32), np.ones((3, 3), np.uint8))
        uv, z = v.project(P)
        ray = v.center - P
        c = np.sum(ray * N, 1) / np.linalg.norm(ray, axis=1)
        m = 3 * HALF
        inb = (z > 0) & (uv[:, 0] > m) & (uv[:, 1] > m) & (uv[:, 0] < w - m) & (uv[:, 1] < h - m)
        q = (uv / 4).astype(int)
        zp = np.full(len(P), np.inf)
        zp[inb] = zb[q[inb, 1], q[inb, 0]]
        vis[:, j] = inb & (c > 0.3) & (z < zp * 1.01)
        facing[:, j] = c
    anchor = np.argmax(np.where(vis, facing, -1), axis=1)
    a = np.where(np.abs(N[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    T1 = np.cross(N, a)
    T1 /= np.linalg.norm(T1, axis=1, keepdims=True)
    T2 = np.cross(N, T1)
    gu, gv = (g.ravel().astype(float) for g in np.meshgrid(np.arange(-HALF, HALF + 1), np.arange(-HALF, HALF + 1)))
    tracks, patch, grid = {}, {}, {}
    for j, v in enumerate(views):
        pts = np.flatnonzero((vis.sum(1) >= 3) & (anchor == j))
        if not len(pts):
            continue
        uv0, z = v.project(P[pts])
        s = z / v.K[0, 0]
        g3 = P[pts, None] + (gu[None, :, None] * T1[pts, None] + gv[None, :, None] * T2[pts, None]) * s[:, None, None]
        I = _sample(grey[j], v.project(g3.reshape(-1, 3))[0].reshape(len(pts), -1, 2))
        Iz = I - I.mean(1, keepdims=True)
        sd = np.sqrt((Iz ** 2).mean(1))
        for p, row, g, u, good in zip(pts, Iz / np.maximum(sd[:, None], 1e-6), g3, uv0, sd > MIN_STD):
            if good:
                patch[p], grid[p], tracks[p] = row, g, [(j, u)]
    idx = np.array(sorted(patch))
    for j, v in enumerate(views):
        pts = idx[vis[idx, j] & (anchor[idx] != j)]
        if not len(pts):
            continue
        R = np.stack([patch[p] for p in pts])
        uvg = v.project(np.stack([grid[p] for p in pts]).reshape(-1, 3))[0].reshape(len(pts), -1, 2)
        c0 = v.project(P[pts])[0]
        d = np.zeros((len(pts), 2))
        for _ in range(10):
            q = uvg + d[:, None]
            I, Gx, Gy = _sample(grey[j], q), _sample(gx[j], q), _sample(gy[j], q)
            Iz = I - I.mean(1, keepdims=True)
            sd = np.sqrt((Iz ** 2).mean(1, keepdims=True)) + 1e-6
            r = Iz / sd - R
            Jx, Jy = (Gx - Gx.mean(1, keepdims=True)) / sd, (Gy - Gy.mean(1, keepdims=True)) / sd
            A11, A12, A22 = (Jx * Jx).sum(1), (Jx * Jy).sum(1), (Jy * Jy).sum(1)
            b1, b2 = -(Jx * r).sum(1), -(Jy * r).sum(1)
            det = A11 * A22 - A12 ** 2 + 1e-9
            step = np.clip(np.stack([(A22 * b1 - A12 * b2) / det, (A11 * b2 - A12 * b1) / det], 1), -1, 1)
            d += step
        Iz = _sample(grey[j], uvg + d[:, None])
        Iz = Iz - Iz.mean(1, keepdims=True)
        ncc = (Iz / (np.sqrt((Iz ** 2).mean(1, keepdims=True)) + 1e-6) * R).mean(1)
        ok = (ncc > MIN_NCC) & (np.linalg.norm(d, axis=1) < 3) & (np.abs(step).max(1) < 0.05)
        for p, c, dd in zip(pts[ok], c0[ok], d[ok]):
            tracks[p].append((j, c + dd))
    return P, {p: o for p, o in tracks.items() if len(o) >= 3}


def sparse_tracks(model_dir: Path, views: list[DenseView], cams: dict, start: int) -> tuple[np.ndarray, dict]:
    """The COLMAP model's own tracks, undistorted into the views' pinhole pixels."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    at = {v.name: j for j, v in enumerate(views)}
    pts, tracks = [], {}
    for pt in rec.points3D.values():
        obs = []
        for el in pt.track.elements:
            im = rec.image(el.image_id)
            cam = cams[im.name]
            xy = np.asarray(im.points2D[el.point2D_idx].xy, float) - 0.5      # COLMAP's pixel centres are at +0.5
            und = cv2.undistortPoints(xy.reshape(1, 1, 2), cam.K, cam.dist, P=views[at[im.name]].K).reshape(2)
            obs.append((at[im.name], und))
        if len(obs) >= 3:
            tracks[start + len(pts)] = obs
            pts.append(pt.xyz)
    return np.array(pts).reshape(-1, 3), tracks


def bundle_adjust(views: list[DenseView], P: np.ndarray, tracks: dict) -> tuple[dict, np.ndarray, dict]:
    """pycolmap BA of the views' poses and the tracks' points (intrinsics fixed): ``(cam_from_world per view name,
    points, {(point, view): reprojection error px})``."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    per = {j: [] for j in range(len(views))}
    for p, obs in tracks.items():
        for j, uv in obs:
            per[j].append((p, uv))
    at = {}
    for j, v in enumerate(views):
        h, w = v.shape
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=w, height=h, camera_id=j + 1, params=[
            v.K[0, 0], v.K[1, 1], v.K[0, 2] + 0.5, v.K[1, 2] + 0.5]))
        im = pycolmap.Image(name=v.name, camera_id=j + 1, image_id=j + 1)
        im.points2D = [pycolmap.Point2D(np.asarray(uv, float) + 0.5) for _, uv in per[j]]
        at.update({(p, j): k for k, (p, _) in enumerate(per[j])})
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(v.R), v.t))
    ids = {}
    for p, obs in tracks.items():
        tr = pycolmap.Track()
        for j, _ in obs:
            tr.add_element(j + 1, at[(p, j)])
        ids[p] = rec.add_point3D(P[p], tr)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = opts.refine_principal_point = opts.refine_extra_params = False
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    opts.ceres.solver_options.max_num_iterations = 300
    pycolmap.bundle_adjustment(rec, opts)
    err, Pn = {}, P.copy()
    for p, obs in tracks.items():
        Pn[p] = rec.point3D(ids[p]).xyz
        for j, uv in obs:
            q = rec.image(j + 1).project_point(Pn[p])
            err[(p, j)] = np.inf if q is None else float(np.linalg.norm(np.asarray(q) - 0.5 - uv))
    poses = {}
    for j, v in enumerate(views):
        T = np.eye(4)
        T[:3] = rec.image(j + 1).cam_from_world().matrix()
        poses[v.name] = T
    return poses, Pn, err


def modules_5_6(run: Path, views: list[DenseView], sparse_points: np.ndarray, truth_poses: dict, span: float) -> str:
    from wing_inspection.core.deviation import DeviationConfig, compare_to_reference
    from wing_inspection.core.mesh import read_ply
    from wing_inspection.core.surface import MeshConfig, poisson_mesh

    t0 = time.perf_counter()
    dense = dense_reconstruct(views, sparse_points, DenseConfig())
    names = [v.name for v in views]
    s, R, t = umeyama(np.array([v.center for v in views]), np.array([camera_center(truth_poses[n]) for n in names]))
    d = distance_to_mesh((s * (R @ dense.cloud.points.T)).T + t, read_ply(run / "sim/truth/aircraft_damaged.ply"))
    mesh, _ = poisson_mesh(dense.cloud, MeshConfig())
    dev = compare_to_reference(mesh, read_ply(run / "sim/truth/aircraft_reference.ply"), DeviationConfig(), dense.cloud)
    fm = evaluate_findings(dev.findings, json.loads((run / "sim/truth/damage.json").read_text())["damages"], 0.01)
    return (f"dense {time.perf_counter() - t0:.0f} s, median {100 * np.median(d) / span:.4f} p90 "
            f"{100 * np.percentile(d, 90) / span:.4f} % of span (cloud onto the truth by the camera centres); "
            f"deviation noise {dev.stats['noise_sigma_mm']:.3f} mm, "
            f"tolerance {dev.stats['effective_tolerance_mm']:.2f}; "
            f"{len(dev.findings)} findings, matched {fm.matched} missed {fm.missed} false {len(fm.false)}, depths "
            f"{[round(f['depth_mm'], 2) for f in dev.findings]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--no-sparse", action="store_true")
    ap.add_argument("--dense", action="store_true")
    args = ap.parse_args()
    run = args.run
    t0 = time.perf_counter()
    truth = json.loads((run / "sim/truth/poses.json").read_text())
    truth_poses = {i["image_id"]: np.array(i["cam_from_world"]) for i in truth["images"]}
    span = json.loads((run / "sim/truth/scene.json").read_text())["span_m"]
    est = json.loads((run / "report/sparse/poses.json").read_text())["cam_from_world"]
    est = {k: np.array(v) for k, v in est.items()}
    calib = {d: json.loads((run / f"report/calibration/{d}/calibration.json").read_text()) for d in truth["cameras"]}
    drones = {d: camera_from_json(c["camera"], d) for d, c in calib.items()}
    cams = {i: drones[i.split("/")[0]] for i in est}
    flight = load_flight(run / "sim/flight/flight.mcap")
    names = sorted(est)
    masks = {i: cv2.imread(str(run / "report/masks" / (i.replace("/", "_") + ".png")), cv2.IMREAD_UNCHANGED)
             for i in names}
    views = [prepare_view(i, flight["images"][i], cams[i], est[i], masks[i]) for i in names]
    print(f"run's poses: {evaluate_poses(est, truth_poses, span)}")
    P, tracks = dense_tracks(views, read_cloud_ply(run / "report/dense/dense_points.ply"), args.points)
    print(f"dense tracks: {len(tracks)}, {sum(len(o) for o in tracks.values())} observations "
          f"({time.perf_counter() - t0:.0f} s)")
    if not args.no_sparse:
        Ps, st = sparse_tracks(run / "report/sparse/sparse", views, cams, len(P))
        P = np.concatenate([P, Ps])
        tracks.update(st)
        print(f"feature tracks added: {len(st)}")
    for limit in (None, 1.0, 0.6):
        if limit is not None:
            tracks = {p: [(j, uv) for j, uv in obs if err[(p, j)] < limit] for p, obs in tracks.items()}
            tracks = {p: obs for p, obs in tracks.items() if len(obs) >= 3}
        poses, Pn, err = bundle_adjust(views, P, tracks)
        e = np.array(list(err.values()))
        print(f"BA{'' if limit is None else f' (observations within {limit} px)'}: {len(tracks)} tracks, residual "
              f"median {np.median(e):.3f} px; poses {evaluate_poses(poses, truth_poses, span)} "
              f"({time.perf_counter() - t0:.0f} s)")
    if args.dense:
        sparse = read_cloud_ply(run / "report/sparse/sparse_points.ply").points
        print("run's poses:    " + modules_5_6(run, views, sparse, truth_poses, span))
        refined = [prepare_view(i, flight["images"][i], cams[i], poses[i], masks[i]) for i in names]
        print("refined poses:  " + modules_5_6(run, refined, Pn[list(tracks)], truth_poses, span))


if __name__ == "__main__":
    main()
