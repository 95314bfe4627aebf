"""Pack a folder of photos into a flight bag, so stills from any camera run through the graph like a drone bag.

``wing-inspect pack FOLDER --camera K.txt|camera_info.yaml --out BAG`` writes, in file-name order,
``/<drone>/camera/image_raw`` (rgb8) and ``/<drone>/camera/camera_info`` at ``fps`` frames per second,
optionally shrunk to a long edge (the intrinsics are scaled with the image).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from wing_inspection.core.camera import CameraModel
from wing_inspection.errors import WingInspectionError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".pgm", ".ppm")
EPOCH_NS = 1_700_000_000_000_000_000


class PackError(WingInspectionError):
    """The photos could not be packed."""


def scaled_camera(cam: CameraModel, width: int, height: int) -> CameraModel:
    """``cam`` for the same lens at another image size (pixel-centre convention)."""
    sx, sy = width / cam.width, height / cam.height
    K = np.asarray(cam.K, float).copy()
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return dataclasses.replace(cam, width=width, height=height, K=K)


def pack_images(folder: str | Path, bag: str | Path, camera: CameraModel, *, drone: str = "drone1",
                fps: float = 1.0, long_edge: int = 0, fmt: str = "mcap") -> int:
    """Write every image of ``folder`` into ``bag``; returns the number packed."""
    import cv2

    from wing_inspection.io.bag import BagWriter
    from wing_inspection.io.convert import model_to_camera_info, numpy_to_image

    folder, bag = Path(folder), Path(bag)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if folder.is_dir() else []
    if not files:
        raise PackError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)}) to pack")
    if bag.exists():
        raise PackError(f"{bag} exists: choose a new bag path")
    if fps <= 0:
        raise PackError(f"fps must be > 0, got {fps}")
    frame = f"{drone}/camera"
    n = 0
    with BagWriter(bag, fmt) as writer:
        for k, path in enumerate(files):
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise PackError(f"{path}: not a readable image")
            h, w = bgr.shape[:2]
            if abs(w / h - camera.width / camera.height) > 0.01:
                raise PackError(f"{path}: {w}x{h} does not match the camera's {camera.width}x{camera.height} "
                                "(same lens, other size is fine; another aspect ratio is not)")
            cam = scaled_camera(camera, w, h) if (w, h) != (camera.width, camera.height) else camera
            if long_edge and max(w, h) > long_edge:
                s = long_edge / max(w, h)
                nw, nh = round(w * s), round(h * s)
                bgr = cv2.resize(bgr, (nw, nh), interpolation=cv2.INTER_AREA)
                cam = scaled_camera(cam, nw, nh)
            stamp = EPOCH_NS + int(round(k * 1e9 / fps))
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            writer.write(f"/{drone}/camera/image_raw", "sensor_msgs/msg/Image",
                         numpy_to_image(rgb, "rgb8", writer.kit, stamp_ns=stamp, frame_id=frame), stamp)
            writer.write(f"/{drone}/camera/camera_info", "sensor_msgs/msg/CameraInfo",
                         model_to_camera_info(cam, writer.kit, stamp_ns=stamp, frame_id=frame), stamp)
            n += 1
    return n
