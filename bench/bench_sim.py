"""Time of ``wing-inspect simulate --preset demo`` on this machine (target: <= 120 s on 2 cores).

Prints the total, the time per rendered flight image, and the share of it spent in Open3D ray
casting alone (the peer: the renderer's floor cost), so shading/texture overhead is visible.
Usage: .venv/bin/python bench/bench_sim.py [--preset demo]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from wing_inspection.sim.aircraft import apply_geometric_damage, build_aircraft, fuselage_shape, place_damage
from wing_inspection.sim.flight import SimConfig, drone_camera, plan_flight, simulate_to_folder
from wing_inspection.sim.render import pixel_rays, render
from wing_inspection.sim.scene import build_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="demo")
    args = ap.parse_args()
    cfg = SimConfig.from_preset(args.preset)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        simulate_to_folder(cfg, Path(tmp) / "sim", progress=False)
        total = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in (Path(tmp) / "sim").rglob("*") if p.is_file()) / 1e6
    ref = build_aircraft(cfg.aircraft)
    dmg = place_damage(ref, cfg.damage_specs())
    scene = build_scene(apply_geometric_damage(ref, dmg), cfg.aircraft, dmg, np.random.default_rng(0))
    plan = plan_flight(cfg, scene)[:8]
    cam = drone_camera(cfg, 0)
    _, radius, _ = fuselage_shape(cfg.aircraft)
    render(scene, cam, plan[0].cam_from_world, np.random.default_rng(0), fuselage_radius_m=radius)  # warm caches
    t0 = time.perf_counter()
    for f in plan:
        render(scene, cam, f.cam_from_world, np.random.default_rng(0), fuselage_radius_m=radius)
    per_image = (time.perf_counter() - t0) / len(plan)
    dirs = pixel_rays(cam)
    t0 = time.perf_counter()
    for f in plan:
        R, t = f.cam_from_world[:3, :3], f.cam_from_world[:3, 3]
        rays = np.concatenate([np.broadcast_to(-R.T @ t, dirs.shape), dirs @ R], 1).astype(np.float32)
        scene.raycaster.cast_rays(o3d.core.Tensor(rays))
    cast = (time.perf_counter() - t0) / len(plan)
    n_img = cfg.drones * cfg.images_per_drone
    print(f"preset {cfg.preset}: {n_img} flight images {cfg.width}x{cfg.height}, "
          f"{cfg.drones * cfg.calib_views} chessboard views, {cfg.seg_images} segmentation images")
    print(f"simulate total     : {total:7.1f} s  (budget 120 s: {total / 120:4.2f}x of it), {size:.0f} MB written")
    print(f"render per image   : {per_image * 1e3:7.0f} ms   ray casting alone {cast * 1e3:5.0f} ms "
          f"(one primary ray per pixel; shading+shadows+texture+sensor = {per_image / cast:4.1f}x of it)")
    print(f"mesh               : {len(scene.mesh.faces)} triangles ({scene.n_aircraft_faces} aircraft)")


if __name__ == "__main__":
    main()
