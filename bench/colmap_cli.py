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
