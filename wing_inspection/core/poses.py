"""Module 3: camera poses and the sparse cloud with COLMAP's incremental mapper (pycolmap).

``reconstruct`` writes our features and matches into a COLMAP database, verifies two-view geometry
with RANSAC (``pycolmap.verify_matches``), and runs incremental mapping with the calibrated
intrinsics of each camera (fixed by default, refined on request; one COLMAP camera per drone, all
in one model). ``extend`` is the online mode: it continues an existing model with the images that
arrived since (next-best-view registration, local and global bundle adjustment), which is what
COLMAP does when given an input model. Metric scale comes from pose priors or a known length.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from wing_inspection.core.camera import CameraModel
from wing_inspection.core.features import Features, Matches
from wing_inspection.core.geometry import camera_center, pose_in_frame, umeyama
from wing_inspection.errors import WingInspectionError

log = logging.getLogger(__name__)


MAPPERS = ("auto", "incremental", "global")


class PoseError(WingInspectionError):
    """Poses cannot be estimated from these inputs."""


@dataclass(frozen=True)
class PoseConfig:
    """Parameters of module 3 (``pose_node`` and ``wing-inspect sparse``)."""

    refine_intrinsics: bool = field(default=False, metadata={
        "help": "refine focal length, principal point and distortion in bundle adjustment (default: keep calibrated)"})
    min_num_matches: int = field(default=15, metadata={"help": "fewest verified matches for an image pair to count"})
    max_error_px: float = field(default=2.0, metadata={
        "help": "RANSAC, registration and point filter threshold (px); 2 rejects the matches that slip along epipolar lines"})
    seed: int = field(default=0, metadata={"help": "random seed of RANSAC and the mapper"})
    num_threads: int = field(default=1, metadata={"help": "threads (1: results repeat exactly)"})
    multiple_models: bool = field(default=False, metadata={"help": "keep several models when the images split"})
    mapper: str = field(default="auto", metadata={
        "help": "batch mapper: incremental (COLMAP), global (GLOMAP: rotation averaging and global positioning, "
                "then bundle adjustment; cost grows more slowly with the images) or auto (global from "
                "global_from_images on); a live model is always continued incrementally"})
    global_from_images: int = field(default=400, metadata={"help": "auto: the global mapper from this many images on"})

    def __post_init__(self) -> None:
        if self.mapper not in MAPPERS:
            raise ValueError(f"mapper must be one of {', '.join(MAPPERS)}, got {self.mapper!r}")

    def batch_mapper(self, n_images: int) -> str:
        """The mapper a batch reconstruction of ``n_images`` uses."""
        if self.mapper == "auto":
            return "global" if n_images >= self.global_from_images else "incremental"
        return self.mapper


@dataclass
class ImageStats:
    """Per-image statistics of a model."""

    registered: bool
    num_keypoints: int
    num_observations: int = 0
    mean_reproj_error_px: float = float("nan")


@dataclass
class SparseModel:
    """A reconstruction: ``cam_from_world`` 4x4 per registered image id, points ``[P x 3]`` (model frame),
    ``colors [P x 3]`` uint8, ``track_lengths [P]``, per-image statistics, and where the COLMAP model is."""

    cam_from_world: dict[str, np.ndarray]
    points: np.ndarray
    colors: np.ndarray
    track_lengths: np.ndarray
    errors_px: np.ndarray
    stats: dict[str, ImageStats]
    model_dir: Path
    scale: ScaleEstimate | None = None
    seconds: float = 0.0
    image_order: list[str] = field(default_factory=list)  # database order (kept stable by ``extend``)
    timings: dict[str, float] = field(default_factory=dict)   # seconds per step when run_sparse made it

    @property
    def registered(self) -> list[str]:
        return sorted(self.cam_from_world)

    @property
    def mean_reproj_error_px(self) -> float:
        return float(np.mean(self.errors_px)) if len(self.errors_px) else float("nan")

    def transformed(self, s: float, R: np.ndarray, t: np.ndarray) -> SparseModel:
        """The model in another frame: ``x' = s R x + t`` (poses and points)."""
        poses = {k: pose_in_frame(T, s, R, t) for k, T in self.cam_from_world.items()}
        pts = (s * (R @ self.points.T)).T + t if len(self.points) else self.points
        scale = self.scale if self.scale is None else ScaleEstimate(
            self.scale.metres_per_unit / s, self.scale.std / s, self.scale.source)  # units grow by s
        return dataclasses.replace(self, cam_from_world=poses, points=pts, scale=scale)


@dataclass
class ScaleEstimate:
    """Metres per model unit, with its standard deviation and where it came from."""

    metres_per_unit: float
    std: float
    source: str

    def to_json(self) -> dict:
        return {"metres_per_unit": self.metres_per_unit, "std": self.std, "relative_std": self.std / self.metres_per_unit,
                "source": self.source}


def _colmap_camera(cam: CameraModel):
    import pycolmap

    K, d = cam.K, np.zeros(8)
    d[: min(8, len(cam.dist))] = cam.dist[:8]
    cx, cy = K[0, 2] + 0.5, K[1, 2] + 0.5  # COLMAP's pixel centres are at +0.5
    if cam.distortion_model == "equidistant":
        return pycolmap.Camera(model="OPENCV_FISHEYE", width=cam.width, height=cam.height,
                               params=[K[0, 0], K[1, 1], cx, cy, *d[:4]])
    if not np.any(d[4:]):  # k1 k2 p1 p2 only: OPENCV, fewer parameters for bundle adjustment to refine
        return pycolmap.Camera(model="OPENCV", width=cam.width, height=cam.height,
                               params=[K[0, 0], K[1, 1], cx, cy, *d[:4]])
    # plumb_bob k1 k2 p1 p2 k3 and rational k1 k2 p1 p2 k3 k4 k5 k6 -> FULL_OPENCV k1 k2 p1 p2 k3 k4 k5 k6
    return pycolmap.Camera(model="FULL_OPENCV", width=cam.width, height=cam.height,
                           params=[K[0, 0], K[1, 1], cx, cy, *d])


def _options(cfg: PoseConfig):
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    opts.min_num_matches = cfg.min_num_matches
    opts.random_seed = cfg.seed
    opts.num_threads = cfg.num_threads
    opts.multiple_models = cfg.multiple_models
    opts.extract_colors = False  # images are not files on disk; colours are sampled by the caller
    opts.ba_refine_focal_length = cfg.refine_intrinsics
    opts.ba_refine_principal_point = cfg.refine_intrinsics
    opts.ba_refine_extra_params = cfg.refine_intrinsics
    opts.mapper.abs_pose_max_error = cfg.max_error_px
    opts.mapper.filter_max_reproj_error = cfg.max_error_px
    opts.mapper.random_seed = cfg.seed
    opts.mapper.num_threads = cfg.num_threads
    return opts


def _global_options(cfg: PoseConfig):
    import pycolmap

    opts = pycolmap.GlobalPipelineOptions()
    opts.min_num_matches = cfg.min_num_matches
    opts.random_seed = cfg.seed
    opts.num_threads = cfg.num_threads
    opts.multiple_models = cfg.multiple_models
    opts.mapper.random_seed = cfg.seed
    opts.mapper.num_threads = cfg.num_threads
    opts.mapper.global_positioning.use_gpu = False   # the CPU solver: results repeat, no CUDA needed
    ba = opts.mapper.bundle_adjustment
    ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = cfg.refine_intrinsics
    return opts


def write_database(db_path: Path, features: Mapping[str, Features], matches: Mapping[tuple[str, str], Matches],
                   cameras: Mapping[str, CameraModel], cfg: PoseConfig, order: list[str] | None = None) -> dict[str, int]:
    """Cameras (one per distinct model), images (in ``order``, default sorted), keypoints and raw matches;
    returns image id -> COLMAP id."""
    import pycolmap

    if not features:
        raise PoseError("no features: nothing to reconstruct")
    missing = sorted(set(features) - set(cameras))
    if missing:
        raise PoseError(f"no camera_info for {len(missing)} image(s), e.g. {missing[0]}: calibrate the camera "
                        "(wing-inspect calibrate) or pass --camera-info")
    db = pycolmap.Database.open(str(db_path))
    cam_ids: dict[tuple, int] = {}
    ids: dict[str, int] = {}
    try:
        for name in order or sorted(features):
            cam = cameras[name]
            key = (cam.width, cam.height, tuple(cam.K.ravel()), tuple(cam.dist.ravel()), cam.distortion_model)
            if key not in cam_ids:
                c = _colmap_camera(cam)
                c.has_prior_focal_length = True
                cam_ids[key] = db.write_camera(c)
            ids[name] = db.write_image(pycolmap.Image(name=name, camera_id=cam_ids[key]))
            # COLMAP puts pixel centres at +0.5 (top-left corner at 0); ours at integers
            db.write_keypoints(ids[name], np.ascontiguousarray(features[name].keypoints, np.float32) + 0.5)
        for (a, b), m in matches.items():
            if a in ids and b in ids and len(m):
                db.write_matches(ids[a], ids[b], np.ascontiguousarray(m.indices, np.uint32))
    finally:
        db.close()
    return ids


def _verified_database(work: Path, features, matches, cameras, cfg: PoseConfig, order: list[str]) -> Path:
    """A fresh ``work/database.db`` with our features and matches, two-view geometry verified by RANSAC."""
    import pycolmap

    work.mkdir(parents=True, exist_ok=True)
    db_path = work / "database.db"
    if db_path.exists():
        db_path.unlink()
    write_database(db_path, features, matches, cameras, cfg, order)
    pairs = work / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a, b in matches if a in features and b in features))
    tvg = pycolmap.TwoViewGeometryOptions()
    tvg.ransac.max_error = cfg.max_error_px
    tvg.ransac.random_seed = cfg.seed
    tvg.min_num_inliers = cfg.min_num_matches
    pycolmap.verify_matches(str(db_path), str(pairs), tvg)
    return db_path


def _read_model(rec, features: Mapping[str, Features], model_dir: Path,
                images: Mapping[str, np.ndarray] | None) -> SparseModel:
    poses, stats = {}, {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        T = np.eye(4)
        T[:3, :] = im.cam_from_world().matrix()
        poses[im.name] = T
    pts, cols, tracks, errs = [], [], [], []
    per_image_err: dict[str, list[float]] = {}
    names = {im.image_id: im.name for im in rec.images.values()}
    for p in rec.points3D.values():
        pts.append(p.xyz)
        tracks.append(p.track.length())
        errs.append(p.error)
        color = np.zeros(3, np.uint8)
        if images is not None:
            el = p.track.elements[0]
            name = names[el.image_id]
            if name in images:
                xy = np.round(rec.images[el.image_id].points2D[el.point2D_idx].xy - 0.5).astype(int)
                img = images[name]
                color = img[np.clip(xy[1], 0, img.shape[0] - 1), np.clip(xy[0], 0, img.shape[1] - 1)][:3]
        cols.append(color)
        for el in p.track.elements:
            per_image_err.setdefault(names[el.image_id], []).append(p.error)
    for name, f in features.items():
        e = per_image_err.get(name, [])
        stats[name] = ImageStats(name in poses, len(f), len(e), float(np.mean(e)) if e else float("nan"))
    return SparseModel(poses, np.array(pts, float).reshape(-1, 3), np.array(cols, np.uint8).reshape(-1, 3),
                       np.array(tracks, int), np.array(errs, float), stats, model_dir)


def _run(db_path: Path, work: Path, out: Path, cfg: PoseConfig, input_path: Path | None = None, n_images: int = 0):
    import pycolmap

    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    if input_path is None and cfg.batch_mapper(n_images) == "global":
        recs = pycolmap.global_mapping(str(db_path), str(work), str(out), _global_options(cfg))
    else:
        recs = pycolmap.incremental_mapping(str(db_path), str(work), str(out), _options(cfg),
                                            input_path=str(input_path) if input_path else "")
    if not recs:
        return None
    best = max(recs, key=lambda k: recs[k].num_reg_images())
    model_dir = out / "model"  # COLMAP writes out/<k> for new models but not always when continuing one
    model_dir.mkdir()
    recs[best].write(str(model_dir))
    return recs[best], model_dir


def reconstruct(features: Mapping[str, Features], matches: Mapping[tuple[str, str], Matches],
                cameras: Mapping[str, CameraModel], work_dir: str | Path, cfg: PoseConfig = PoseConfig(),
                images: Mapping[str, np.ndarray] | None = None) -> SparseModel:
    """Batch reconstruction. ``features``/``cameras``: image id -> value; ``matches``: (id0, id1) -> Matches.

    The COLMAP database and model go into ``work_dir`` (``database.db``, ``sparse/<k>``). Images that do
    not register are listed in ``stats`` as not registered. Raises :class:`PoseError` when no model forms.
    """

    t0 = time.perf_counter()
    work = Path(work_dir)
    db_path = _verified_database(work, features, matches, cameras, cfg, sorted(features))
    found = _run(db_path, work, work / "sparse", cfg, n_images=len(features))
    if found is None:
        raise PoseError(f"no model could be initialised from {len(features)} images and {len(matches)} pairs: too few "
                        "verified matches, or only rotation between views (no baseline)")
    rec, model_dir = found
    model = _read_model(rec, features, model_dir, images)
    model.image_order = sorted(features)
    model.seconds = time.perf_counter() - t0
    log.info("registered %d/%d images, %d points, mean reprojection error %.3f px in %.1f s",
             len(model.registered), len(features), len(model.points), model.mean_reproj_error_px, model.seconds)
    return model


def extend(previous: SparseModel, features: Mapping[str, Features], matches: Mapping[tuple[str, str], Matches],
           cameras: Mapping[str, CameraModel], work_dir: str | Path, cfg: PoseConfig = PoseConfig(),
           images: Mapping[str, np.ndarray] | None = None) -> SparseModel:
    """Online mode: continue ``previous`` with every image in ``features`` it lacks.

    COLMAP's mapper, given the previous model as input, keeps its registered images, registers the
    new ones by next-best-view with local bundle adjustment and runs its periodic global adjustment;
    images are tied to the model by name, so the database can be rebuilt with the grown image set.
    """

    t0 = time.perf_counter()
    work = Path(work_dir)
    order = [n for n in previous.image_order if n in features]
    order += sorted(set(features) - set(order))  # frames and rigs keep the ids the previous model has
    db_path = _verified_database(work, features, matches, cameras, cfg, order)
    prev_dir = work / "previous"
    if prev_dir.exists():
        shutil.rmtree(prev_dir)
    shutil.copytree(previous.model_dir, prev_dir)
    found = _run(db_path, work, work / "sparse", cfg, input_path=prev_dir)
    if found is None:
        return previous
    rec, model_dir = found
    model = _read_model(rec, features, model_dir, images)
    model.image_order = order
    model.seconds = time.perf_counter() - t0
    log.info("online: %d -> %d registered images in %.1f s", len(previous.registered), len(model.registered), model.seconds)
    return model


def scale_from_pose_priors(model: SparseModel, prior_centers: Mapping[str, np.ndarray], n_boot: int = 200,
                           seed: int = 0) -> tuple[ScaleEstimate, tuple[float, np.ndarray, np.ndarray]]:
    """Similarity from model camera centres to prior centres (e.g. RTK-GNSS in the bag): metric scale with a
    bootstrap standard deviation, and the transform ``(s, R, t)`` into the prior frame."""
    ids = sorted(set(model.cam_from_world) & set(prior_centers))
    if len(ids) < 3:
        raise PoseError(f"{len(ids)} images with pose priors: at least 3 are needed for a metric scale")
    src = np.array([camera_center(model.cam_from_world[i]) for i in ids])
    dst = np.array([np.asarray(prior_centers[i], float) for i in ids])
    s, R, t = umeyama(src, dst)
    rng = np.random.default_rng(seed)
    boots = []
    for _ in range(n_boot):
        pick = rng.integers(0, len(ids), len(ids))
        if len(set(pick.tolist())) >= 3:
            boots.append(umeyama(src[pick], dst[pick])[0])
    return ScaleEstimate(s, float(np.std(boots)) if boots else float("nan"), f"pose priors of {len(ids)} images"), (s, R, t)


def scale_from_known_length(model_a: np.ndarray, model_b: np.ndarray, length_m: float,
                            length_std_m: float = 0.0) -> ScaleEstimate:
    """Scale from pairs of model points ``[N x 3]`` whose true separation is ``length_m`` (a scale bar,
    the chessboard's side, the wingspan between the tips); std from the spread of the pairs and the length's."""
    d = np.linalg.norm(np.atleast_2d(model_a) - np.atleast_2d(model_b), axis=1)
    if len(d) == 0 or np.any(d <= 0):
        raise PoseError("known length: the two model points must be distinct")
    s = length_m / d
    rel = np.hypot(np.std(s) / np.sqrt(len(s)) / np.mean(s) if len(s) > 1 else 0.0, length_std_m / length_m)
    return ScaleEstimate(float(np.mean(s)), float(rel * np.mean(s)), f"known length {length_m} m ({len(d)} pair(s))")


def to_metric(model: SparseModel, pose_priors: Mapping[str, np.ndarray] | None = None,
              known_length: tuple[str, str, float, float] | None = None
              ) -> tuple[SparseModel, tuple[float, np.ndarray, np.ndarray] | None]:
    """The model in metres, and the similarity ``(s, R, t)`` that took it there (None: no metric input given).

    ``pose_priors`` (image id -> camera centre in metres, e.g. RTK-GNSS): the model goes into the priors' frame
    (:func:`scale_from_pose_priors`). Else ``known_length`` ``(image_a, image_b, metres, std)``: the distance
    between two registered cameras' centres (a measured baseline) fixes the scale; the frame stays the model's.
    The result's ``scale`` is 1 m per unit with the relative standard deviation of the estimate (priors: bootstrap;
    known length: the given std only, not the centres' own error).
    """
    if pose_priors:
        est, (s, R, t) = scale_from_pose_priors(model, pose_priors)
    elif known_length is not None:
        a, b, length_m, length_std = known_length
        missing = [i for i in (a, b) if i not in model.cam_from_world]
        if missing:
            raise PoseError(f"known length: image(s) {', '.join(missing)} not registered (registered: "
                            f"{len(model.cam_from_world)}, e.g. {next(iter(sorted(model.cam_from_world)), '-')})")
        if not length_m > 0:
            raise PoseError(f"known length must be positive, got {length_m}")
        est = scale_from_known_length(camera_center(model.cam_from_world[a]), camera_center(model.cam_from_world[b]),
                                      float(length_m), float(length_std))
        est.source = f"known length {length_m} m between the cameras of {a} and {b}"
        s, R, t = est.metres_per_unit, np.eye(3), np.zeros(3)
    else:
        return model, None
    return dataclasses.replace(model, scale=est).transformed(s, R, t), (s, R, t)


def read_pose_priors(path: str | Path) -> dict[str, np.ndarray]:
    """Camera centres in metres: JSON ``{image: [x, y, z]}`` or CSV lines ``image,x,y,z`` (``#`` comments)."""
    p = Path(path)
    if not p.is_file():
        raise PoseError(f"pose priors file {p} not found")
    text = p.read_text()
    try:
        if p.suffix.lower() == ".json":
            rows = [(k, v) for k, v in json.loads(text).items()]
        else:
            rows = []
            for line in text.splitlines():
                line = line.split("#")[0].strip()
                if line:
                    name, *xyz = [c.strip() for c in line.split(",")]
                    rows.append((name, xyz))
        out = {str(k): np.asarray(v, float) for k, v in rows}
    except (ValueError, TypeError, AttributeError) as e:
        raise PoseError(f"pose priors file {p}: expected JSON {{image: [x, y, z]}} or CSV image,x,y,z lines ({e})") from e
    bad = [k for k, v in out.items() if v.shape != (3,) or not np.all(np.isfinite(v))]
    if bad:
        raise PoseError(f"pose priors file {p}: {len(bad)} entries are not 3 finite numbers, e.g. {bad[0]}")
    return out


def plot_poses(model: SparseModel, path: Path, max_points: int = 20000) -> None:
    """Paper Fig. 14: the cameras (frusta) around the sparse cloud."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(7, 6), dpi=110)
    ax = fig.add_subplot(projection="3d")
    pts = model.points
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(0).choice(len(pts), max_points, replace=False)]
    cols = model.colors[: len(pts)] / 255.0 if len(model.colors) >= len(pts) and model.colors.any() else "grey"
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=0.5, c=cols, depthshade=False)
    centres = np.array([camera_center(T) for T in model.cam_from_world.values()])
    span = np.ptp(np.concatenate([centres, pts]) if len(pts) else centres, axis=0).max() or 1.0
    groups: dict[str, list[np.ndarray]] = {}
    for name, T in model.cam_from_world.items():
        groups.setdefault(name.split("/")[0], []).append(T)
    colors = plt.get_cmap("tab10")
    for g, (group, poses) in enumerate(sorted(groups.items())):
        for T in poses:
            c = camera_center(T)
            R = T[:3, :3]
            d = 0.04 * span
            corners = [c + d * (R.T @ np.array([x, y, 1.5])) for x, y in ((-1, -0.75), (1, -0.75), (1, 0.75), (-1, 0.75))]
            for q in corners:
                ax.plot(*zip(c, q), color=colors(g), linewidth=0.5)
            loop = corners + corners[:1]
            ax.plot(*zip(*loop), color=colors(g), linewidth=0.7)
        ax.plot([], [], color=colors(g), label=group)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"{len(model.cam_from_world)} camera poses around {len(model.points)} sparse points")
    ax.set_box_aspect((1, 1, 0.6))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def in_frame_of(model: SparseModel, published: SparseModel | None) -> tuple[SparseModel, tuple | None]:
    """``model`` in the frame of ``published`` (gauge fixing for a model that keeps being updated), and the
    similarity ``(s, R, t)`` applied (None: none, with fewer than 3 common images or collinear centres).

    COLMAP's global adjustment re-normalises the gauge (centre and extent of the cameras), so each update comes in
    another similarity frame. The similarity from the new to the published camera centres (robust Umeyama over the
    images both have, without the images the adjustment really moved) keeps poses and points in one frame for a
    whole flight; what follows the poses then sees only true refinements."""
    from wing_inspection.core.geometry import robust_similarity

    common = sorted(set(model.cam_from_world) & set(published.cam_from_world)) if published is not None else []
    if len(common) < 3:
        return model, None
    src = np.array([camera_center(model.cam_from_world[i]) for i in common])
    dst = np.array([camera_center(published.cam_from_world[i]) for i in common])
    if np.linalg.matrix_rank(src - src.mean(0), tol=1e-9) < 2:
        return model, None
    sim = robust_similarity(src, dst, min_inlier=1e-12)
    return model.transformed(*sim), sim
