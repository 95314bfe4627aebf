"""The COLMAP command-line sparse pipeline (Debian ``colmap``, CPU), the peer the pose benches time against."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path


def colmap_sparse(images: Path, work: Path):
    """feature_extractor, exhaustive_matcher, mapper on ``images``; (seconds, pycolmap.Reconstruction) or None
    when ``colmap`` is not installed."""
    if not shutil.which("colmap"):
        return None
    (work / "sparse").mkdir(parents=True)
    db = str(work / "db.db")
    t0 = time.perf_counter()
    for cmd in (["feature_extractor", "--database_path", db, "--image_path", str(images),
                 "--ImageReader.single_camera", "1", "--SiftExtraction.use_gpu", "0"],
                ["exhaustive_matcher", "--database_path", db, "--SiftMatching.use_gpu", "0"],
                ["mapper", "--database_path", db, "--image_path", str(images), "--output_path", str(work / "sparse")]):
        subprocess.run(["colmap", *cmd], check=True, capture_output=True)
    seconds = time.perf_counter() - t0
    import pycolmap

    return seconds, pycolmap.Reconstruction(str(work / "sparse" / "0"))


def colmap_sparse_calibrated(images: dict, cameras: dict, work: Path):
    """The same pipeline on in-memory images (id -> RGB, ids may hold a ``drone/`` folder) with their calibrated
    cameras given and kept fixed (OPENCV model, one camera per drone), as wing-inspect maps them.

    Returns (seconds without writing the images, {id: cam_from_world 4x4}, pycolmap.Reconstruction) or None when
    ``colmap`` is not installed."""
    if not shutil.which("colmap"):
        return None
    import cv2
    import numpy as np
    import pycolmap

    imgdir = work / "images"
    for name, rgb in images.items():
        p = imgdir / f"{name}.png"   # lossless: the flight's own JPEG artefacts only
        p.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(p), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    (work / "sparse").mkdir(parents=True)
    db = str(work / "db.db")
    groups: dict = {}
    for name in images:
        groups.setdefault(cameras[name].name or "camera", []).append(name)
    t0 = time.perf_counter()
    for gi, (_group, names) in enumerate(sorted(groups.items())):
        cam = cameras[names[0]]
        K, d = cam.K, np.asarray(cam.dist, float).ravel()
        d = np.concatenate([d, np.zeros(4)])[:4]
        params = ",".join(f"{x:.10g}" for x in (K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d))
        lst = work / f"list{gi}.txt"
        lst.write_text("".join(f"{n}.png\n" for n in names))
        subprocess.run(["colmap", "feature_extractor", "--database_path", db, "--image_path", str(imgdir),
                        "--image_list_path", str(lst), "--ImageReader.single_camera", "1",
                        "--ImageReader.camera_model", "OPENCV", "--ImageReader.camera_params", params,
                        "--SiftExtraction.use_gpu", "0"], check=True, capture_output=True)
    subprocess.run(["colmap", "exhaustive_matcher", "--database_path", db, "--SiftMatching.use_gpu", "0"], check=True,
                   capture_output=True)
    subprocess.run(["colmap", "mapper", "--database_path", db, "--image_path", str(imgdir), "--output_path",
                    str(work / "sparse"), "--Mapper.ba_refine_focal_length", "0", "--Mapper.ba_refine_principal_point",
                    "0", "--Mapper.ba_refine_extra_params", "0"], check=True, capture_output=True)
    seconds = time.perf_counter() - t0
    recs = [pycolmap.Reconstruction(str(m)) for m in sorted((work / "sparse").iterdir()) if m.is_dir()]
    if not recs:
        return seconds, {}, None
    rec = max(recs, key=lambda r: r.num_reg_images())
    poses = {}
    for img in rec.images.values():
        if not img.has_pose:
            continue
        T = np.eye(4)
        T[:3, :] = img.cam_from_world().matrix()
        poses[img.name[:-len(".png")]] = T
    return seconds, poses, rec
