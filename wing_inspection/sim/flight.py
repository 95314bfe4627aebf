"""Simulated inspection flights written as real bags with exact ground truth (``wing-inspect simulate``).

Output folder layout::

    OUT/flight/                 the bag (mcap folder by default; flight_db3/ or flight.bag on request)
    OUT/truth/                  aircraft_reference.ply, aircraft_damaged.ply, scene.ply (labelled meshes),
                                damage.json, poses.json, calibration.json, scene.json,
                                depth/<drone>_<n>.png (uint16, x depth_scale_m), masks/<drone>_<n>.png (Part)
    OUT/calibration/<drone>/    chessboard images (PNG) of each drone's camera
    OUT/segmentation/           COCO set: images/, masks/, annotations.json
    OUT/contact_sheet.png       a look at what was rendered

Bag topics per drone ``dK``: ``/dK/camera/image_raw`` (sensor_msgs/Image rgb8, or
``/dK/camera/image_raw/compressed`` JPEG), ``/dK/camera/camera_info`` (with each image) and
``/dK/calibration/image_raw`` (mono8 chessboard views, before the flight). Timestamps of the drones
interleave. Everything is seeded: the same config gives the same bytes.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wing_inspection.core.camera import CameraModel
from wing_inspection.core.mesh import LabelledMesh, write_ply
from wing_inspection.core.parts import AIRCRAFT_PARTS, Part
from wing_inspection.errors import WingInspectionError
from wing_inspection.io.bag import BagWriter
from wing_inspection.io.convert import model_to_camera_info, numpy_to_image
from wing_inspection.io.kit import header_dict
from wing_inspection.sim.aircraft import (
    AircraftParams,
    DamageSpec,
    apply_geometric_damage,
    build_aircraft,
    default_damage,
    fuselage_shape,
    place_damage,
)
from wing_inspection.sim.chessboard import Board, board_poses, render_board
from wing_inspection.sim.render import look_at, render
from wing_inspection.sim.scene import DroneLight, Light, Scene, build_scene

log = logging.getLogger(__name__)

EPOCH_NS = 1_700_000_000 * 1_000_000_000  # a fixed start time keeps bags byte-identical


class SimulationError(WingInspectionError):
    """The simulation cannot be run as configured."""


# per-drone cameras: focal length / width, principal point offset (px), plumb_bob k1 k2 p1 p2 k3
_DRONE_CAMERAS = [
    (0.86, (1.5, -2.0), (-0.12, 0.08, 0.0005, -0.0004, -0.01)),
    (0.92, (-2.5, 1.0), (-0.08, 0.035, -0.0003, 0.0006, 0.0)),
    (0.80, (0.5, 3.0), (-0.15, 0.11, 0.0002, 0.0002, -0.02)),
    (0.95, (-1.0, -1.5), (-0.05, 0.01, 0.0, -0.0005, 0.0)),
]


@dataclass(frozen=True)
class SimConfig:
    """Everything a simulated flight depends on (see :meth:`from_preset`)."""

    preset: str = field(default="demo", metadata={"help": "name of the preset this config came from"})
    seed: int = field(default=0, metadata={"help": "seed of every random choice"})
    drones: int = field(default=2, metadata={"help": "number of drones, each with its own camera"})
    images_per_drone: int = field(default=36, metadata={"help": "flight images per drone (3 orbits)"})
    width: int = field(default=960, metadata={"help": "image width (px); height keeps 4:3"})
    height: int = field(default=720, metadata={"help": "image height (px)"})
    aircraft: AircraftParams = field(default_factory=AircraftParams, metadata={"help": "aircraft shape"})
    damage: tuple[DamageSpec, ...] | None = field(default=None, metadata={"help": "damage list (None: default)"})
    depression_deg: tuple[float, ...] = field(default=(45.0, 28.0, 12.0), metadata={
        "help": "depression angles of the high, middle and low orbits"})
    orbit_fill: float = field(default=0.9, metadata={"help": "aircraft half-span / half image width at the aim"})
    image_period_s: float = field(default=0.5, metadata={"help": "time between images of one drone"})
    calib_views: int = field(default=20, metadata={
        "help": "chessboard views per drone (a careful capture; the paper used 12)"})
    board_cols: int = field(default=9, metadata={"help": "chessboard inner corners across"})
    board_rows: int = field(default=6, metadata={"help": "chessboard inner corners down"})
    board_square_m: float = field(default=0.022, metadata={"help": "chessboard square size (paper: 22 mm)"})
    seg_images: int = field(default=60, metadata={"help": "images of the COCO segmentation set"})
    seg_width: int = field(default=512, metadata={"help": "segmentation image width"})
    seg_height: int = field(default=384, metadata={"help": "segmentation image height"})
    n_clutter: int = field(default=14, metadata={"help": "books, blocks and coins on the floor"})
    jpeg_quality: int = field(default=92, metadata={"help": "camera JPEG quality"})
    compressed_images: bool = field(default=False, metadata={
        "help": "write CompressedImage JPEG on image_raw/compressed instead of Image rgb8 on image_raw"})
    bag_format: str = field(default="mcap", metadata={"help": "mcap, db3 or bag (ROS 1)"})
    write_depth: bool = field(default=True, metadata={"help": "write per-image depth and part masks"})
    drone_light: bool = field(default=False, metadata={
        "help": "each drone carries a ring light at its lens (sim.scene.DroneLight); the hangar lamp dims"})

    def lamp(self) -> DroneLight | None:
        """The drones' lamp when ``drone_light`` is on (at the lens, normalised at the orbit distance)."""
        return DroneLight(reference_distance_m=self.aircraft.span_m) if self.drone_light else None

    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> SimConfig:
        """``tiny`` (tests), ``demo`` (2 drones x 36), ``paper`` (1 drone x 201, 6x6 board), ``airliner`` (35.8 m)."""
        presets = {
            "tiny": dict(drones=2, images_per_drone=6, width=320, height=240, calib_views=12, seg_images=6, seg_width=256,
                         seg_height=192, n_clutter=8, aircraft=AircraftParams(edge_length=1 / 120)),
            "demo": dict(),
            "paper": dict(drones=1, images_per_drone=201, width=1024, height=768, board_cols=6, board_rows=6,
                          calib_views=12, seg_images=209),
            "airliner": dict(aircraft=AircraftParams.airliner(), width=1280, height=960, n_clutter=10),
        }
        if name not in presets:
            raise SimulationError(f"unknown preset {name!r}; choose one of {', '.join(presets)}")
        values = {**presets[name], **{k: v for k, v in overrides.items() if v is not None}}
        cfg = cls(preset=name, **values)
        if cfg.drones < 1 or cfg.drones > len(_DRONE_CAMERAS):
            raise SimulationError(f"drones must be 1..{len(_DRONE_CAMERAS)}, got {cfg.drones}")
        if cfg.images_per_drone < len(cfg.depression_deg):
            raise SimulationError(f"images_per_drone must be at least {len(cfg.depression_deg)} (one per orbit)")
        return cfg

    def damage_specs(self) -> list[DamageSpec]:
        return list(self.damage) if self.damage is not None else default_damage(self.aircraft)

    def board(self) -> Board:
        return Board(self.board_cols, self.board_rows, self.board_square_m)


def drone_name(k: int) -> str:
    return f"drone{k + 1}"


def drone_camera(cfg: SimConfig, k: int, width: int | None = None, height: int | None = None) -> CameraModel:
    """Camera of drone ``k`` (0-based) at ``width x height`` (default: the flight size)."""
    w, h = width or cfg.width, height or cfg.height
    f, (dx, dy), dist = _DRONE_CAMERAS[k]
    scale = w / 960
    K = np.array([[f * w, 0, (w - 1) / 2 + dx * scale], [0, f * w, (h - 1) / 2 + dy * scale], [0, 0, 1]])
    return CameraModel(w, h, K, np.array(dist), "plumb_bob", name=drone_name(k))


@dataclass
class FlightImage:
    """Truth of one flight image."""

    image_id: str
    drone: str
    index: int
    stamp_ns: int
    cam_from_world: np.ndarray
    orbit: int
    azimuth_deg: float
    depression_deg: float


def plan_flight(cfg: SimConfig, scene: Scene) -> list[FlightImage]:
    """Each drone flies the orbits (one per depression angle) in turn; drones are phase-shifted so their
    views interleave."""
    rng = np.random.default_rng([cfg.seed, 1])
    b = cfg.aircraft.span_m
    center = scene.aircraft_center
    plan = []
    for k in range(cfg.drones):
        cam = drone_camera(cfg, k)
        half_fov = math.atan(cam.width / 2 / cam.fx)
        dist = 0.5 * b / math.tan(half_fov * cfg.orbit_fill)
        n = cfg.images_per_drone
        n_orbits = len(cfg.depression_deg)
        per_orbit = [n // n_orbits + (1 if o < n % n_orbits else 0) for o in range(n_orbits)]
        i = 0
        for orbit, count in enumerate(per_orbit):
            dep = cfg.depression_deg[orbit]
            phase = 360.0 / count * (k / cfg.drones + 0.5 * orbit / n_orbits)
            for j in range(count):
                az = (phase + 360.0 * j / count) % 360
                d = dist * rng.uniform(0.95, 1.05) * (1.0 + 0.12 * (orbit == 2))
                a, e = math.radians(az), math.radians(dep + rng.normal(0, 1.0))
                aim = center + rng.normal(0, 0.02 * b, 3)
                eye = aim + d * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
                T = look_at(eye, aim, roll_rad=math.radians(rng.normal(0, 2.0)))
                stamp = EPOCH_NS + int(30e9) + int((i + k / cfg.drones) * cfg.image_period_s * 1e9)
                plan.append(FlightImage(f"{drone_name(k)}/{i:06d}", drone_name(k), i, stamp, T, orbit, az, dep))
                i += 1
    plan.sort(key=lambda f: f.stamp_ns)
    return plan


def _progress(total: int, enabled: bool, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="img")


def _coco_polygons(mask: np.ndarray) -> list[list[float]]:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return [c.reshape(-1).astype(float).round(1).tolist() for c in contours if len(c) >= 3]


def _render_segmentation_set(cfg: SimConfig, aircraft: LabelledMesh, damages, out: Path, bar) -> list[np.ndarray]:
    """COCO set of varied views, lamps and floors; one instance per visible part."""
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    b = cfg.aircraft.span_m
    _, radius, _ = fuselage_shape(cfg.aircraft)
    images, annotations, samples = [], [], []
    scene = None
    for k in range(cfg.seg_images):
        rng = np.random.default_rng([cfg.seed, 3, k])
        if k % 10 == 0 or scene is None:
            light = Light(position=np.array([rng.uniform(-1.5, 1.5) * b, rng.uniform(-1.5, 1.5) * b,
                                             rng.uniform(1.0, 2.5) * b]),
                          intensity=rng.uniform(0.6, 1.4), ambient=rng.uniform(0.12, 0.35), radius_m=0.03 * b)
            scene = build_scene(aircraft, cfg.aircraft, damages, rng, n_clutter=int(rng.integers(4, 20)), light=light)
            scene.floor_tint = rng.uniform(0.6, 1.3, 3)
        cam = drone_camera(cfg, k % cfg.drones, cfg.seg_width, cfg.seg_height)
        az, dep = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(5, 65))
        dist = b * rng.uniform(0.8, 1.7)
        aim = scene.aircraft_center + rng.normal(0, 0.08 * b, 3)
        eye = aim + dist * np.array([math.cos(dep) * math.cos(az), math.cos(dep) * math.sin(az), math.sin(dep)])
        T = look_at(eye, aim, roll_rad=math.radians(rng.normal(0, 6)))
        r = render(scene, cam, T, rng, fuselage_radius_m=radius, jpeg_quality=None,
                   exposure=float(rng.uniform(0.8, 1.2)), drone_light=cfg.lamp() if k % 2 else None)
        name = f"seg_{k:05d}"
        cv2.imwrite(str(out / "images" / f"{name}.jpg"), cv2.cvtColor(r.rgb, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        cv2.imwrite(str(out / "masks" / f"{name}.png"), r.part)
        images.append({"id": k + 1, "file_name": f"images/{name}.jpg", "width": cam.width, "height": cam.height})
        for part in AIRCRAFT_PARTS:
            m = r.part == int(part)
            area = int(m.sum())
            if area < 30:
                continue
            ys, xs = np.nonzero(m)
            polys = _coco_polygons(m)
            if not polys:
                continue
            annotations.append({"id": len(annotations) + 1, "image_id": k + 1, "category_id": int(part),
                                "segmentation": polys, "area": area, "iscrowd": 0,
                                "bbox": [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1),
                                         int(ys.max() - ys.min() + 1)]})
        if k < 2:
            samples.append(_overlay(r.rgb, r.part))
        if bar:
            bar.update(1)
    coco = {"info": {"description": "wing_inspection simulated part segmentation set", "seed": cfg.seed},
            "images": images, "annotations": annotations,
            "categories": [{"id": int(p), "name": p.label, "supercategory": "aircraft"} for p in AIRCRAFT_PARTS]}
    (out / "annotations.json").write_text(json.dumps(coco))
    return samples


_PART_COLORS = np.array([[0, 0, 0], [230, 60, 60], [60, 120, 230], [240, 200, 40], [60, 200, 90]], np.uint8)


def _overlay(rgb: np.ndarray, part: np.ndarray) -> np.ndarray:
    col = _PART_COLORS[part]
    m = (part > 0)[..., None]
    return np.where(m, (0.55 * rgb + 0.45 * col).astype(np.uint8), rgb)


def _contact_sheet(tiles: list[np.ndarray], path: Path, cols: int = 4, tile_w: int = 480) -> None:
    out = []
    for t in tiles:
        if t.ndim == 2:
            t = cv2.cvtColor(t, cv2.COLOR_GRAY2RGB)
        h = int(round(t.shape[0] * tile_w / t.shape[1]))
        out.append(cv2.resize(t, (tile_w, h), interpolation=cv2.INTER_AREA))
    h = max(t.shape[0] for t in out)
    out = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in out]
    while len(out) % cols:
        out.append(np.zeros_like(out[0]))
    rows = [np.hstack(out[i:i + cols]) for i in range(0, len(out), cols)]
    cv2.imwrite(str(path), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))


def _mat(T: np.ndarray) -> list[list[float]]:
    return [[round(float(x), 10) for x in row] for row in T]


def build_flight_scene(cfg: SimConfig) -> tuple[Scene, LabelledMesh, list]:
    """The scene ``simulate_to_folder`` renders: (scene, reference mesh, placed damages)."""
    reference = build_aircraft(cfg.aircraft)
    damages = place_damage(reference, cfg.damage_specs())
    scene = build_scene(apply_geometric_damage(reference, damages), cfg.aircraft, damages,
                        np.random.default_rng([cfg.seed, 0]), n_clutter=cfg.n_clutter)
    return scene, reference, damages


def render_flight(cfg: SimConfig, scene: Scene | None = None, keep=lambda f: True) -> list[tuple[FlightImage, CameraModel, Any]]:
    """``(truth, camera, Render)`` of the planned images that ``keep`` accepts, in time order, without writing a bag."""
    scene = scene or build_flight_scene(cfg)[0]
    _, radius, _ = fuselage_shape(cfg.aircraft)
    out = []
    for f in plan_flight(cfg, scene):
        if not keep(f):
            continue
        cam = drone_camera(cfg, int(f.drone[5:]) - 1)
        rng = np.random.default_rng([cfg.seed, 4, int(f.drone[5:]), f.index])
        out.append((f, cam, render(scene, cam, f.cam_from_world, rng, fuselage_radius_m=radius,
                                   jpeg_quality=cfg.jpeg_quality, drone_light=cfg.lamp())))
    return out


def bag_path_for(out: Path, fmt: str) -> Path:
    return out / ("flight.bag" if fmt == "bag" else ("flight" if fmt == "mcap" else "flight_db3"))


def simulate_to_folder(cfg: SimConfig, out: Path, progress: bool = True) -> dict[str, str]:
    """Render the flight, calibration and segmentation sets into ``out`` (see the module doc)."""
    out = Path(out)
    bag_path = bag_path_for(out, cfg.bag_format)
    if bag_path.exists():
        raise SimulationError(f"{bag_path} exists: choose an empty output folder")
    truth = out / "truth"
    for sub in ("depth", "masks"):
        (truth / sub).mkdir(parents=True, exist_ok=True)
    scene, reference, damages = build_flight_scene(cfg)
    damaged = apply_geometric_damage(reference, damages)  # the aircraft part of the scene, on its own
    _, radius, _ = fuselage_shape(cfg.aircraft)
    plan = plan_flight(cfg, scene)
    cams = {drone_name(k): drone_camera(cfg, k) for k in range(cfg.drones)}
    board = cfg.board()
    depth_scale = 8.0 * cfg.aircraft.span_m / 65000.0

    total = len(plan) + cfg.drones * cfg.calib_views + cfg.seg_images
    bar = _progress(total, progress, "simulate")
    sheet: list[np.ndarray] = []
    calib_truth: dict[str, Any] = {}
    with BagWriter(bag_path, cfg.bag_format) as bag:
        # calibration views first (the drones are calibrated before take-off)
        for k in range(cfg.drones):
            name = drone_name(k)
            cam = cams[name]
            crng = np.random.default_rng([cfg.seed, 2, k])
            folder = out / "calibration" / name
            folder.mkdir(parents=True, exist_ok=True)
            views = []
            for v, T in enumerate(board_poses(cam, board, cfg.calib_views, crng)):
                img = render_board(cam, board, T, crng)
                stamp = EPOCH_NS + int(1e9) + int((v * cfg.drones + k) * 0.5e9)
                fname = f"view_{v:02d}.png"
                cv2.imwrite(str(folder / fname), img)
                bag.write(f"/{name}/calibration/image_raw", "sensor_msgs/msg/Image",
                          numpy_to_image(img, "mono8", bag.kit, stamp_ns=stamp, frame_id=f"{name}/camera"), stamp)
                views.append({"file": f"calibration/{name}/{fname}", "stamp_ns": stamp, "cam_from_board": _mat(T)})
                if v == 0 and k == 0:
                    sheet.append(img)
                if bar:
                    bar.update(1)
            calib_truth[name] = {"camera": _camera_json(cam), "views": views}
        images_truth = []
        for f in plan:
            cam = cams[f.drone]
            r = render(scene, cam, f.cam_from_world, np.random.default_rng([cfg.seed, 4, int(f.drone[5:]), f.index]),
                       fuselage_radius_m=radius, jpeg_quality=cfg.jpeg_quality, drone_light=cfg.lamp())
            frame = f"{f.drone}/camera"
            if cfg.compressed_images:
                ok, buf = cv2.imencode(".jpg", cv2.cvtColor(r.rgb, cv2.COLOR_RGB2BGR),
                                       [cv2.IMWRITE_JPEG_QUALITY, 98])
                bag.write(f"/{f.drone}/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
                          {"header": header_dict(f.stamp_ns, frame), "format": "rgb8; jpeg compressed bgr8",
                           "data": buf.reshape(-1)}, f.stamp_ns)
            else:
                bag.write(f"/{f.drone}/camera/image_raw", "sensor_msgs/msg/Image",
                          numpy_to_image(r.rgb, "rgb8", bag.kit, stamp_ns=f.stamp_ns, frame_id=frame), f.stamp_ns)
            bag.write(f"/{f.drone}/camera/camera_info", "sensor_msgs/msg/CameraInfo",
                      model_to_camera_info(cam, bag.kit, stamp_ns=f.stamp_ns, frame_id=frame), f.stamp_ns)
            stem = f.image_id.replace("/", "_")
            entry = {"image_id": f.image_id, "drone": f.drone, "index": f.index, "stamp_ns": f.stamp_ns,
                     "cam_from_world": _mat(f.cam_from_world), "orbit": f.orbit,
                     "azimuth_deg": round(f.azimuth_deg, 4), "depression_deg": f.depression_deg}
            if cfg.write_depth:
                d16 = np.clip(np.round(r.depth / depth_scale), 0, 65535).astype(np.uint16)
                cv2.imwrite(str(truth / "depth" / f"{stem}.png"), d16)
                cv2.imwrite(str(truth / "masks" / f"{stem}.png"), r.part)
                entry.update(depth=f"depth/{stem}.png", mask=f"masks/{stem}.png")
            images_truth.append(entry)
            if len(sheet) < 9 and f.index % max(1, cfg.images_per_drone // 4) == 0:
                sheet.append(r.rgb if len(sheet) % 3 else _overlay(r.rgb, r.part))
            if bar:
                bar.update(1)
    seg_samples = _render_segmentation_set(cfg, damaged, damages, out / "segmentation", bar) if cfg.seg_images else []
    if bar:
        bar.close()

    write_ply(truth / "aircraft_reference.ply", reference)
    write_ply(truth / "aircraft_damaged.ply", damaged)
    full = replace(scene.mesh, face_part=np.where(np.arange(len(scene.mesh.faces)) < scene.n_aircraft_faces,
                                                   scene.mesh.face_part, 0).astype(np.uint8))
    write_ply(truth / "scene.ply", full)
    _write_json(truth / "damage.json", {"frame": "aircraft", "units": "m",
                                        "note": "depth_m < 0: dent into the skin; geometry false: texture only",
                                        "damages": [d.to_json() for d in damages]})
    _write_json(truth / "poses.json", {
        "frame": "aircraft", "convention": "cam_from_world, 4x4 row-major; optical frame x right, y down, z forward",
        "depth_scale_m": depth_scale, "depth": "z in the optical frame; 0 where nothing is hit",
        "cameras": {name: _camera_json(cam) for name, cam in cams.items()}, "images": images_truth})
    _write_json(truth / "calibration.json", {"board": {"cols": board.cols, "rows": board.rows,
                                                       "square_m": board.square_m},
                                             "drones": calib_truth})
    _write_json(truth / "scene.json", {
        "preset": cfg.preset, "seed": cfg.seed, "aircraft": cfg.aircraft.to_dict(),
        "light": {"position_m": scene.light.position.round(6).tolist(), "ambient": scene.light.ambient},
        "drone_light": asdict(cfg.lamp()) if cfg.drone_light else None,
        "aircraft_center_m": scene.aircraft_center.round(6).tolist(), "span_m": cfg.aircraft.span_m,
        "bag": bag_path.name, "topics": sorted({f"/{d}/camera/{'image_raw/compressed' if cfg.compressed_images else 'image_raw'}"
                                                for d in cams} | {f"/{d}/camera/camera_info" for d in cams}
                                               | {f"/{d}/calibration/image_raw" for d in cams}),
        "config": _config_json(cfg)})
    sheet_path = out / "contact_sheet.png"
    _contact_sheet(sheet + seg_samples, sheet_path)
    log.info("simulated %d images from %d drone(s) into %s", len(plan), cfg.drones, out)
    return {"bag": str(bag_path), "truth": str(truth), "contact_sheet": str(sheet_path)}


def _camera_json(cam: CameraModel) -> dict[str, Any]:
    return {"width": cam.width, "height": cam.height, "K": _mat(cam.K), "dist": [float(x) for x in cam.dist],
            "distortion_model": cam.distortion_model}


def _config_json(cfg: SimConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["damage"] = [{**asdict(s), "part": Part(s.part).label} for s in cfg.damage_specs()]
    return d


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=1, sort_keys=False) + "\n")


def load_truth(out: Path) -> dict[str, Any]:
    """poses.json, damage.json, calibration.json and scene.json of a simulation folder."""
    truth = Path(out) / "truth"
    if not truth.is_dir():
        raise SimulationError(f"{truth} not found: not a simulation output folder")
    return {name: json.loads((truth / f"{name}.json").read_text())
            for name in ("poses", "damage", "calibration", "scene")}


def camera_from_json(d: dict[str, Any], name: str = "camera") -> CameraModel:
    return CameraModel(d["width"], d["height"], np.array(d["K"]), np.array(d["dist"]), d["distortion_model"], name)
