"""Helpers the subcommands share: argument parsers, image folders, camera files, parameter options."""

from __future__ import annotations

import argparse
from pathlib import Path

from wing_inspection.errors import WingInspectionError
from wing_inspection.io.pack import IMAGE_SUFFIXES


def pair(text: str, what: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}, got {text!r}") from None
    return a, b


def parse_size(text: str) -> tuple[int, int]:
    return pair(text, "expected WxH, e.g. 2832x2128")


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: need a whole number >= 1")
    return value


def parse_board(text: str) -> tuple[int, int]:
    return pair(text, "board must look like 9x6 (inner corners)")


def load_images(source: str, topic: str | None, limit: int) -> list:
    """RGB images of a folder (sorted by name) or of an image topic of a bag (time order)."""
    import cv2

    from wing_inspection.errors import WingInspectionError

    src = Path(source)
    if src.is_dir() and not (src / "metadata.yaml").exists() and not list(src.glob("*.mcap")) and not list(src.glob("*.db3")):
        files = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)[:limit]
        if not files:
            raise WingInspectionError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {src}")
        out = []
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                raise WingInspectionError(f"{f} is not a readable image")
            out.append((f.name, cv2.cvtColor(img, cv2.COLOR_BGR2RGB)))
        return out
    from wing_inspection.io.bag import BagReader

    with BagReader(src) as reader:
        name = topic or next((t for t in reader.image_topics() if "calibration" not in t), None)
        if name is None:
            raise WingInspectionError(f"{src} has no image topic")
        out = []
        for stamp, rgb in reader.images(name):
            out.append((f"{name}@{stamp}", rgb))
            if len(out) >= limit:
                break
        return out


def read_camera(path: str, width: int, height: int):
    """A camera_info YAML, or a bare 3x3 K matrix (openMVG's K.txt: no distortion, refine it)."""
    import numpy as np

    from wing_inspection.core.calibration_output import read_camera_info_yaml
    from wing_inspection.core.camera import CameraModel, intrinsics_problem

    p = Path(path)
    if p.suffix.lower() in (".yaml", ".yml"):
        return read_camera_info_yaml(p)
    try:
        K = np.loadtxt(p)
    except (OSError, ValueError) as err:
        raise WingInspectionError(f"{p}: expected a camera_info YAML or a 3x3 matrix: {err}") from err
    if K.shape != (3, 3):
        raise WingInspectionError(f"{p}: expected a camera_info YAML or a 3x3 matrix, got shape {K.shape}")
    problem = intrinsics_problem(K, np.zeros(5), width, height)
    if problem:
        raise WingInspectionError(f"{p}: {problem}")
    return CameraModel(width, height, K, np.zeros(5))


def params_options(p: argparse.ArgumentParser) -> None:
    """``--params`` and ``--set``, read the same way by ``inspect``, ``graph`` and ``run``."""
    p.add_argument("--params", metavar="FILE",
                   help="ROS 2 parameter YAML with a section per node (feature_node: ros__parameters: ...) over "
                        "the shipped config/*.yaml")
    p.add_argument("--set", action="append", metavar="NODE.PARAM=VALUE",
                   help="override one node parameter (YAML value), e.g. feature_node.max_keypoints=1024")


def graph_options(p: argparse.ArgumentParser) -> None:
    """Options shared by ``graph`` and ``run``."""
    p.add_argument("--drones", type=int, default=0, help="drones to run (0: all in the bag)")
    p.add_argument("--reference", help="reference mesh for the deviation")
    p.add_argument("--board", type=parse_board, help="chessboard inner corners (default 9x6)")
    p.add_argument("--square-mm", type=float, default=22.0)
    p.add_argument("--no-calibrate", action="store_true", help="use the bag's camera_info instead of the chessboard")
    p.add_argument("--rate", type=float, default=1.0, help="bag playback rate (1: as recorded; 0: as fast as DDS takes it)")
    p.add_argument("--settle", type=float, default=20.0, help="quiet seconds after the bag that end the run")
    p.add_argument("--timeout", type=float, default=1800.0)
    p.add_argument("--no-record", action="store_true", help="do not record outputs.mcap")
    p.add_argument("--aircraft-id", default="aircraft")
    p.add_argument("--feature-nodes", type=positive_int, default=1, metavar="N",
                   help="feature_node instances sharing the flight, each computing its share of the images")
    params_options(p)
    p.add_argument("--overwrite", action="store_true",
                   help="replace what an earlier run left in --out (else such a folder is refused, exit 2)")
