"""The simulator against its own geometry: depth, masks, chessboard corners, determinism, bag content."""

from __future__ import annotations

import hashlib
import json
import math

import cv2
import numpy as np
import pytest

from wing_inspection.cli import main as cli_main
from wing_inspection.core.calibration import detect_corners
from wing_inspection.core.camera import CameraModel
from wing_inspection.core.evaluation import distance_to_mesh
from wing_inspection.core.mesh import read_ply, write_ply
from wing_inspection.core.parts import AIRCRAFT_PARTS, Part
from wing_inspection.io.bag import BagReader
from wing_inspection.io.convert import camera_info_to_model, image_msg_to_rgb8
from wing_inspection.sim.aircraft import (
    AircraftParams,
    apply_geometric_damage,
    build_aircraft,
    default_damage,
    fuselage_shape,
    place_damage,
)
from wing_inspection.sim.chessboard import Board, angle_deg, board_poses, project_corners, render_board
from wing_inspection.sim.flight import SimConfig, camera_from_json, drone_camera, load_truth, simulate_to_folder
from wing_inspection.sim.render import look_at, pixel_rays, render
from wing_inspection.sim.scene import build_scene

PARAMS = AircraftParams(edge_length=1 / 150)


@pytest.fixture(scope="module")
def aircraft():
    ref = build_aircraft(PARAMS)
    damages = place_damage(ref, default_damage(PARAMS))
    return ref, damages, apply_geometric_damage(ref, damages)


@pytest.fixture(scope="module")
def scene(aircraft):
    ref, damages, damaged = aircraft
    return build_scene(damaged, PARAMS, damages, np.random.default_rng(5))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "tiny"
    simulate_to_folder(SimConfig.from_preset("tiny", seed=3), out, progress=False)
    return out


def test_aircraft_shape_and_labels(aircraft):
    ref, _, _ = aircraft
    counts = np.bincount(ref.face_part, minlength=5)
    assert counts[0] == 0 and all(counts[int(p)] > 500 for p in AIRCRAFT_PARTS)
    v, vp = ref.vertices, ref.vertex_part
    left, right = v[vp == Part.LEFT_WING], v[vp == Part.RIGHT_WING]
    # REP-103: left wing on +y (the root lies inside the fuselage, a hair across the plane y = 0)
    assert left[:, 1].min() > -0.005 and right[:, 1].max() < 0.005 and np.mean(left[:, 1] > 0.06) > 0.8
    assert left[:, 1].max() == pytest.approx(0.5 * PARAMS.span_m * math.cos(math.radians(5)), rel=0.02)
    tip, root = left[left[:, 1] > 0.45], left[left[:, 1] < 0.1]
    assert tip[:, 2].mean() > root[:, 2].mean() + 0.03  # dihedral and upturned tips
    assert tip[:, 0].mean() < root[:, 0].mean() - 0.15  # swept back
    length, radius, z0 = fuselage_shape(PARAMS)
    fus = v[vp == Part.FUSELAGE]
    assert fus[:, 0].max() - fus[:, 0].min() == pytest.approx(length, rel=0.01)
    assert np.abs(fus[:, 1]).max() == pytest.approx(radius, rel=0.02)
    # outward normals: fuselage normals point away from its axis
    n = ref.vertex_normals()[vp == Part.FUSELAGE]
    mid = np.abs(fus[:, 0]) < 0.2
    radial = fus[mid] - np.array([0, 0, z0])
    radial[:, 0] = 0
    assert np.mean(np.einsum("ij,ij->i", n[mid], radial) > 0) > 0.99


def test_dents_have_their_depth_and_spare_the_other_skin(aircraft):
    ref, damages, damaged = aircraft
    moved = np.linalg.norm(damaged.vertices - ref.vertices, axis=1)
    for d in damages:
        near = np.linalg.norm(ref.vertices - d.center_m, axis=1)
        if d.kind in ("dent", "bump"):
            assert moved[near < 0.2 * d.radius_m].max() == pytest.approx(d.depth_m, rel=0.1)
            signed = (damaged.vertices - ref.vertices)[np.argmin(near)] @ d.normal
            assert np.sign(signed) == (-1 if d.kind == "dent" else 1)
    geometric = [d for d in damages if d.kind in ("dent", "bump")]
    far = np.ones(len(ref.vertices), bool)
    for d in geometric:
        far &= np.linalg.norm(ref.vertices - d.center_m, axis=1) > d.radius_m
    assert moved[far].max() == 0.0
    # texture-only damage on the left wing, geometry-only on the right
    assert {d.part for d in damages if d.kind in ("paint", "scratch")} == {Part.LEFT_WING}
    assert Part.RIGHT_WING in {d.part for d in geometric}
    lower = ref.vertex_normals() @ geometric[0].normal < 0
    assert moved[lower].max() == 0.0


def test_ply_round_trip_keeps_part_labels(aircraft, tmp_path):
    ref, _, _ = aircraft
    write_ply(tmp_path / "a.ply", ref)
    back = read_ply(tmp_path / "a.ply")
    assert np.array_equal(back.face_part, ref.face_part) and np.array_equal(back.faces, ref.faces)
    assert np.allclose(back.vertices, ref.vertices, atol=1e-6)
    import open3d as o3d
    assert len(o3d.io.read_triangle_mesh(str(tmp_path / "a.ply")).triangles) == len(ref.faces)


def _view(scene, cam, az_deg, dep_deg, dist):
    a, e = math.radians(az_deg), math.radians(dep_deg)
    eye = scene.aircraft_center + dist * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    return look_at(eye, scene.aircraft_center)


CAM = CameraModel(400, 300, [[350.0, 0, 201.0], [0, 350.0, 148.5], [0, 0, 1]], [-0.12, 0.08, 0.0005, -0.0004, -0.01])


def test_rendered_depth_agrees_with_ray_mesh_distance(scene):
    _, radius, _ = fuselage_shape(PARAMS)
    T = _view(scene, CAM, 35, 30, 1.1)
    r = render(scene, CAM, T, np.random.default_rng(0), fuselage_radius_m=radius)
    rays = pixel_rays(CAM).reshape(CAM.height, CAM.width, 3)
    ys, xs = np.nonzero(r.depth > 0)
    pick = np.random.default_rng(1).choice(len(ys), 3000, replace=False)
    ys, xs = ys[pick], xs[pick]
    p_cam = rays[ys, xs] * (r.depth[ys, xs] / rays[ys, xs, 2])[:, None]
    p_world = (p_cam - T[:3, 3]) @ T[:3, :3]
    assert distance_to_mesh(p_world, scene.mesh).max() < 2e-5 * PARAMS.span_m + 1e-6
    # the floor, independently: depth from the ray-plane intersection z = 0
    floor = r.face[ys, xs] == scene.n_aircraft_faces  # first floor triangle index
    floor |= r.face[ys, xs] == scene.n_aircraft_faces + 1
    C = -T[:3, :3].T @ T[:3, 3]
    d_world = rays[ys[floor], xs[floor]] @ T[:3, :3]
    t = -C[2] / d_world[:, 2]
    z_expected = t * rays[ys[floor], xs[floor], 2]
    assert floor.sum() > 100 and np.allclose(r.depth[ys[floor], xs[floor]], z_expected, rtol=1e-5)
    # the sensor model: noise and JPEG leave the image close to but not equal to a clean render
    clean = render(scene, CAM, T, np.random.default_rng(0), fuselage_radius_m=radius, sensor_noise=False,
                   jpeg_quality=None)
    diff = np.abs(clean.rgb.astype(int) - r.rgb.astype(int))
    assert 0.3 < diff.mean() < 4.0


def test_part_masks_agree_with_projected_face_labels(scene):
    _, radius, _ = fuselage_shape(PARAMS)
    T = _view(scene, CAM, 200, 40, 1.0)
    r = render(scene, CAM, T, np.random.default_rng(0), fuselage_radius_m=radius)
    n_air = scene.n_aircraft_faces
    centroids = scene.mesh.vertices[scene.mesh.faces[:n_air]].mean(axis=1)
    p_cam = centroids @ T[:3, :3].T + T[:3, 3]
    uv = CAM.project(p_cam)
    ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (ui >= 0) & (ui < CAM.width) & (vi >= 0) & (vi < CAM.height) & (p_cam[:, 2] > 0)
    idx = np.flatnonzero(inside)
    visible = np.abs(r.depth[vi[idx], ui[idx]] - p_cam[idx, 2]) < 0.002 * PARAMS.span_m
    idx = idx[visible]
    assert len(idx) > 2000
    labels = r.part[vi[idx], ui[idx]]
    agree = np.mean(labels == scene.mesh.face_part[idx])
    assert agree > 0.99
    assert set(np.unique(r.part)) == {0, 1, 2, 3, 4}


def test_chessboard_corners_reproject_onto_the_rendering():
    cam = CameraModel(960, 720, [[820.0, 0, 481.0], [0, 822.0, 357.0], [0, 0, 1]],
                      [-0.12, 0.08, 0.0005, -0.0004, -0.01])
    board = Board(9, 6, 0.022)
    rng = np.random.default_rng(2)
    poses = board_poses(cam, board, 12, rng)
    errors, obj, img_pts = [], [], []
    for T in poses:
        img = render_board(cam, board, T, rng, noise=False)
        corners, _ = detect_corners(img, 9, 6)  # sector-based detector + sub-pixel refinement
        assert corners is not None
        truth = project_corners(cam, board, T)
        if np.linalg.norm(corners[0] - truth[0]) > np.linalg.norm(corners[-1] - truth[0]):
            corners = corners[::-1]
        err = np.linalg.norm(corners - truth, axis=1)
        if angle_deg(T) < 20:  # detectors are unbiased only on near-fronto-parallel boards
            errors.append(err.mean())
        assert err.mean() < 0.1
        obj.append(board.corners().astype(np.float32))
        img_pts.append(corners.astype(np.float32))
    assert len(errors) >= 2 and np.mean(errors) < 0.05 and max(errors) < 0.08
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img_pts, (cam.width, cam.height), None, None)
    assert rms < 0.1
    assert np.allclose(K[[0, 1, 0, 1], [0, 1, 2, 2]], cam.K[[0, 1, 0, 1], [0, 1, 2, 2]], rtol=2e-3)
    assert dist.ravel()[0] == pytest.approx(cam.dist[0], abs=0.01)


def test_simulate_writes_bag_and_truth(tiny_run):
    truth = load_truth(tiny_run)
    for name in ("damage.json", "poses.json", "calibration.json", "aircraft_reference.ply", "aircraft_damaged.ply"):
        assert (tiny_run / "truth" / name).is_file()
    images = truth["poses"]["images"]
    assert len(images) == 12 and sorted(i["drone"] for i in images) == ["drone1"] * 6 + ["drone2"] * 6
    stamps = [i["stamp_ns"] for i in images]
    assert stamps == sorted(stamps) and images[0]["drone"] != images[1]["drone"]  # interleaved drones
    assert {i["orbit"] for i in images} == {0, 1, 2}
    with BagReader(tiny_run / "flight") as reader:
        topics = {t.name: t for t in reader.topics()}
        assert sorted(topics) == truth["scene"]["topics"]
        assert topics["/drone1/camera/image_raw"].count == 6 and topics["/drone2/calibration/image_raw"].count == 12
        shapes = {m.topic: image_msg_to_rgb8(m.msg).shape for m in reader.messages(["/drone1/camera/image_raw"])}
        assert shapes == {"/drone1/camera/image_raw": (240, 320, 3)}
        infos = [m for m in reader.messages(["/drone2/camera/camera_info"])]
    cam = camera_from_json(truth["poses"]["cameras"]["drone2"])
    got = camera_info_to_model(infos[0].msg)
    assert np.allclose(got.K, cam.K) and np.allclose(got.dist, cam.dist)
    assert not np.allclose(camera_from_json(truth["poses"]["cameras"]["drone1"]).dist, cam.dist)
    # per-image depth and masks match the stored poses: the mask is non-empty where depth says aircraft
    first = images[0]
    depth = cv2.imread(str(tiny_run / "truth" / first["depth"]), cv2.IMREAD_UNCHANGED) * truth["poses"]["depth_scale_m"]
    mask = cv2.imread(str(tiny_run / "truth" / first["mask"]), cv2.IMREAD_UNCHANGED)
    assert depth.shape == (240, 320) and (mask > 0).mean() > 0.05 and np.all(depth[mask > 0] > 0)
    dmg = truth["damage"]["damages"]
    assert {d["kind"] for d in dmg} == {"dent", "bump", "paint", "scratch"}
    assert all(d["depth_m"] < 0 for d in dmg if d["kind"] == "dent")
    coco = json.loads((tiny_run / "segmentation" / "annotations.json").read_text())
    assert [c["name"] for c in coco["categories"]] == ["left_wing", "right_wing", "fuselage", "tail"]
    ann = coco["annotations"][0]
    seg_mask = cv2.imread(str(tiny_run / "segmentation" / "masks" / f"seg_{ann['image_id'] - 1:05d}.png"),
                          cv2.IMREAD_UNCHANGED)
    assert ann["area"] == int((seg_mask == ann["category_id"]).sum())
    assert (tiny_run / "contact_sheet.png").stat().st_size > 10_000


def _digest(folder):
    h = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return h


def test_same_seed_same_bytes(tiny_run, tmp_path):
    again = tmp_path / "again"
    simulate_to_folder(SimConfig.from_preset("tiny", seed=3), again, progress=False)
    assert _digest(again) == _digest(tiny_run)
    other = tmp_path / "other"
    assert cli_main(["simulate", "--preset", "tiny", "--seed", "4", "--quiet", "--drones", "1", str(other)]) == 0
    assert _digest(other)["truth/poses.json"] != _digest(tiny_run)["truth/poses.json"]


def test_ros1_and_db3_bags(tmp_path):
    for fmt, name in (("bag", "flight.bag"), ("db3", "flight_db3")):
        cfg = SimConfig.from_preset("tiny", seed=1, drones=1, images_per_drone=3, calib_views=2, seg_images=0,
                               bag_format=fmt, write_depth=False)
        simulate_to_folder(cfg, tmp_path / fmt, progress=False)
        with BagReader(tmp_path / fmt / name) as r:
            counts = {t.name: t.count for t in r.topics()}
        assert counts == {"/drone1/calibration/image_raw": 2, "/drone1/camera/camera_info": 3,
                          "/drone1/camera/image_raw": 3}


def test_drone_cameras_differ_and_are_4_3():
    cfg = SimConfig.from_preset("demo")
    cams = [drone_camera(cfg, k) for k in range(2)]
    assert all(c.width * 3 == c.height * 4 for c in cams)
    assert cams[0].fx != cams[1].fx and not np.allclose(cams[0].dist, cams[1].dist)


def test_drone_light_moves_with_the_camera_and_falls_off_with_the_square_of_the_distance(scene):
    from wing_inspection.sim.scene import DroneLight

    _, radius, _ = fuselage_shape(PARAMS)
    lamp = DroneLight(reference_distance_m=1.0)
    kw = dict(fuselage_radius_m=radius, sensor_noise=False, jpeg_quality=None, blur_sigma_px=0)
    lin = (lambda img: (img.astype(float) / 255.0) ** 2.2)
    added = {}
    for dist in (0.9, 1.35):
        T = _view(scene, CAM, 35, 30, dist)
        off = render(scene, CAM, T, np.random.default_rng(0), **kw)
        on = render(scene, CAM, T, np.random.default_rng(0), drone_light=lamp, **kw)
        ys, xs = np.nonzero(on.part > 0)
        a, b = lin(on.rgb[ys, xs]).mean(1), lin(off.rgb[ys, xs]).mean(1)
        dark = render(scene, CAM, T, np.random.default_rng(0), drone_light=DroneLight(intensity=0.0), **kw)
        dim = lin(dark.rgb[ys, xs]).mean(1)
        assert np.median(dim) == pytest.approx(np.median(b) * 0.55, rel=0.35)   # the hangar lamp dims, ambient stays
        added[dist] = float(np.median(a - dim))
    # the lamp's share of the skin's light scales with 1 / distance^2 (the camera carries it)
    assert added[0.9] / added[1.35] == pytest.approx((1.35 / 0.9) ** 2, rel=0.2)
