"""sensor_msgs <-> numpy without cv_bridge, for rclpy messages and rosbags dataclasses alike.

Readers take any message that has the ROS field names; writers take a :class:`MessageKit`
(``RclpyKit()`` in nodes, ``RosbagsKit(typestore())`` for bags). Image -> numpy is a zero-copy view
whenever the row layout allows it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from wing_inspection.core.camera import CameraModel, intrinsics_problem
from wing_inspection.errors import WingInspectionError
from wing_inspection.io.kit import MessageKit, as_bytes_view, get_field, header_dict


class MessageConversionError(WingInspectionError, ValueError):
    """A message cannot be turned into an array (unknown encoding, inconsistent size, empty data)."""


@dataclass(frozen=True)
class _Enc:
    dtype: type
    channels: int


IMAGE_ENCODINGS: dict[str, _Enc] = {
    "rgb8": _Enc(np.uint8, 3), "bgr8": _Enc(np.uint8, 3), "rgba8": _Enc(np.uint8, 4),
    "bgra8": _Enc(np.uint8, 4), "mono8": _Enc(np.uint8, 1), "mono16": _Enc(np.uint16, 1),
    "rgb16": _Enc(np.uint16, 3), "bgr16": _Enc(np.uint16, 3),
    "8UC1": _Enc(np.uint8, 1), "8UC3": _Enc(np.uint8, 3), "16UC1": _Enc(np.uint16, 1),
    "32FC1": _Enc(np.float32, 1),
    "bayer_rggb8": _Enc(np.uint8, 1), "bayer_bggr8": _Enc(np.uint8, 1),
    "bayer_gbrg8": _Enc(np.uint8, 1), "bayer_grbg8": _Enc(np.uint8, 1),
    "bayer_rggb16": _Enc(np.uint16, 1), "bayer_bggr16": _Enc(np.uint16, 1),
    "bayer_gbrg16": _Enc(np.uint16, 1), "bayer_grbg16": _Enc(np.uint16, 1),
}

# OpenCV names a Bayer pattern by the 2x2 block starting at pixel (1, 1), ROS by the one at (0, 0).
_BAYER_TO_RGB = {
    "rggb": cv2.COLOR_BayerBG2RGB, "bggr": cv2.COLOR_BayerRG2RGB,
    "gbrg": cv2.COLOR_BayerGR2RGB, "grbg": cv2.COLOR_BayerGB2RGB,
}


def _encoding(encoding: str) -> _Enc:
    try:
        return IMAGE_ENCODINGS[encoding]
    except KeyError:
        known = ", ".join(sorted(IMAGE_ENCODINGS))
        raise MessageConversionError(f"unknown image encoding {encoding!r}; supported: {known}") from None


# --------------------------------------------------------------------------- sensor_msgs/Image


def image_to_numpy(msg: Any) -> np.ndarray:
    """Pixels of a sensor_msgs/Image as ``[H x W]`` or ``[H x W x C]`` in the message's encoding.

    A view on the message buffer when rows are unpadded and little-endian (no copy).
    """
    enc = _encoding(str(get_field(msg, "encoding")))
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(enc.dtype).itemsize
    row_bytes = width * enc.channels * itemsize
    buf = as_bytes_view(msg.data)
    if height == 0 or width == 0:
        raise MessageConversionError(f"empty image ({width}x{height})")
    if step < row_bytes or buf.size < step * (height - 1) + row_bytes:
        raise MessageConversionError(
            f"image data too short: {buf.size} bytes for {width}x{height} {msg.encoding} with step {step}"
        )
    if step == row_bytes:
        rows = buf[: height * step]
    else:
        rows = np.lib.stride_tricks.as_strided(buf, shape=(height, row_bytes), strides=(step, 1))
        rows = np.ascontiguousarray(rows)
    dtype = np.dtype(enc.dtype)
    if itemsize > 1 and int(msg.is_bigendian):
        dtype = dtype.newbyteorder(">")
    arr = rows.reshape(-1).view(dtype)
    if dtype.byteorder == ">":
        arr = arr.astype(dtype.newbyteorder("="))
    shape = (height, width) if enc.channels == 1 else (height, width, enc.channels)
    return arr.reshape(shape)


def numpy_to_image(arr: np.ndarray, encoding: str, kit: MessageKit, *, stamp_ns: int = 0,
                   frame_id: str = "") -> Any:
    """sensor_msgs/Image from ``[H x W]`` or ``[H x W x C]`` pixels laid out as ``encoding``."""
    enc = _encoding(encoding)
    arr = np.asarray(arr)
    if arr.ndim not in (2, 3) or arr.size == 0:
        raise MessageConversionError(f"expected a non-empty [H x W (x C)] array, got shape {arr.shape}")
    channels = 1 if arr.ndim == 2 else arr.shape[2]
    if channels != enc.channels or arr.dtype != np.dtype(enc.dtype):
        raise MessageConversionError(
            f"{encoding} needs {enc.channels} channel(s) of {np.dtype(enc.dtype).name}, "
            f"got {channels} of {arr.dtype.name}"
        )
    arr = np.ascontiguousarray(arr)
    height, width = arr.shape[:2]
    return kit.new("sensor_msgs/msg/Image", {
        "header": header_dict(stamp_ns, frame_id), "height": height, "width": width,
        "encoding": encoding, "is_bigendian": 0, "step": width * channels * arr.itemsize,
        "data": arr.reshape(-1).view(np.uint8),
    })


def to_rgb8(pixels: np.ndarray, encoding: str) -> np.ndarray:
    """Any supported encoding -> ``[H x W x 3]`` uint8 RGB (Bayer demosaiced, 16 bit scaled)."""
    enc = _encoding(encoding)
    if encoding.startswith("bayer_"):
        raw = pixels if enc.dtype == np.uint8 else (pixels >> 8).astype(np.uint8)
        return cv2.cvtColor(np.ascontiguousarray(raw), _BAYER_TO_RGB[encoding[6:10]])
    if enc.dtype == np.uint16:
        pixels = (pixels >> 8).astype(np.uint8)
    elif enc.dtype == np.float32:
        raise MessageConversionError(f"{encoding} is a depth/float image, not a colour image")
    if pixels.ndim == 2:
        return cv2.cvtColor(np.ascontiguousarray(pixels), cv2.COLOR_GRAY2RGB)
    if encoding.startswith("bgr"):
        return np.ascontiguousarray(pixels[..., 2::-1])
    return pixels[..., :3] if pixels.shape[2] == 4 else pixels


def image_msg_to_rgb8(msg: Any) -> np.ndarray:
    """``[H x W x 3]`` uint8 RGB from a sensor_msgs/Image or sensor_msgs/CompressedImage."""
    if hasattr(msg, "format") and not hasattr(msg, "encoding"):
        img = compressed_to_numpy(msg)
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB) if img.ndim == 2 else img
    return to_rgb8(image_to_numpy(msg), str(get_field(msg, "encoding")))


# ------------------------------------------------------------------ sensor_msgs/CompressedImage


def compressed_to_numpy(msg: Any) -> np.ndarray:
    """Decode a sensor_msgs/CompressedImage (jpeg or png) to RGB ``[H x W x 3]`` or mono ``[H x W]``."""
    fmt = str(get_field(msg, "format")).lower()
    if "jpeg" not in fmt and "jpg" not in fmt and "png" not in fmt:
        raise MessageConversionError(f"unknown compressed image format {fmt!r}; supported: jpeg, png")
    buf = as_bytes_view(msg.data)
    if buf.size == 0:
        raise MessageConversionError("empty compressed image")
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise MessageConversionError(f"corrupt {fmt} data ({buf.size} bytes) could not be decoded")
    if img.dtype != np.uint8:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return img


def numpy_to_compressed(rgb_or_mono: np.ndarray, kit: MessageKit, *, fmt: str = "jpeg",
                        quality: int = 90, stamp_ns: int = 0, frame_id: str = "") -> Any:
    """sensor_msgs/CompressedImage (image_transport's format strings) from RGB or mono uint8."""
    img = np.asarray(rgb_or_mono)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or img.size == 0:
        raise MessageConversionError(f"expected non-empty uint8 RGB or mono, got {img.dtype} {img.shape}")
    mono = img.ndim == 2
    bgr = img if mono else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if fmt == "jpeg":
        ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif fmt == "png":
        ok, data = cv2.imencode(".png", bgr)
    else:
        raise MessageConversionError(f"unknown compressed format {fmt!r}; use jpeg or png")
    if not ok:
        raise MessageConversionError(f"OpenCV failed to encode {fmt}")
    enc = "mono8" if mono else "rgb8"
    return kit.new("sensor_msgs/msg/CompressedImage", {
        "header": header_dict(stamp_ns, frame_id),
        "format": f"{enc}; {fmt} compressed {'mono8' if mono else 'bgr8'}", "data": data.reshape(-1),
    })


# ---------------------------------------------------------------------- sensor_msgs/CameraInfo


def camera_info_to_model(msg: Any, name: str = "camera") -> CameraModel:
    """CameraModel from a sensor_msgs/CameraInfo (ROS 1 or ROS 2 spelling)."""
    K = np.asarray(get_field(msg, "k"), dtype=np.float64)
    dist = np.asarray(get_field(msg, "d"), dtype=np.float64)
    width, height = int(msg.width), int(msg.height)
    problem = intrinsics_problem(K, dist, width, height)
    if problem:
        raise MessageConversionError(f"camera_info: {problem}")
    return CameraModel(width=width, height=height, K=K.reshape(3, 3), dist=dist,
                       distortion_model=str(msg.distortion_model) or "plumb_bob", name=name)


def model_to_camera_info(cam: CameraModel, kit: MessageKit, *, stamp_ns: int = 0,
                         frame_id: str = "") -> Any:
    """sensor_msgs/CameraInfo of an unrectified monocular camera."""
    return kit.new("sensor_msgs/msg/CameraInfo", {
        "header": header_dict(stamp_ns, frame_id), "height": cam.height, "width": cam.width,
        "distortion_model": cam.distortion_model, "d": cam.dist, "k": cam.K.reshape(-1),
        "r": np.eye(3).reshape(-1), "p": cam.projection_matrix().reshape(-1),
    })


# --------------------------------------------------------------------- sensor_msgs/PointCloud2

_POINTFIELD_DTYPES = {1: np.int8, 2: np.uint8, 3: np.int16, 4: np.uint16, 5: np.int32,
                      6: np.uint32, 7: np.float32, 8: np.float64}
_DTYPE_POINTFIELD = {np.dtype(v): k for k, v in _POINTFIELD_DTYPES.items()}


def points_to_fields(xyz: np.ndarray, *, rgb: np.ndarray | None = None,
                     normals: np.ndarray | None = None, part: np.ndarray | None = None,
                     extra: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """Structured array ``[N]`` with x y z (float32), rgb (float32-packed, the RViz/PCL convention),
    normal_x/y/z, part (uint8, :class:`~wing_inspection.core.parts.Part`) and any extra 1-D fields."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    n = len(xyz)
    cols: list[tuple[str, np.ndarray]] = [("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2])]
    if rgb is not None:
        c = np.asarray(rgb, dtype=np.uint8).reshape(n, 3).astype(np.uint32)
        packed = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
        cols.append(("rgb", packed.view(np.float32)))
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float32).reshape(n, 3)
        cols += [("normal_x", nrm[:, 0]), ("normal_y", nrm[:, 1]), ("normal_z", nrm[:, 2])]
    if part is not None:
        cols.append(("part", np.asarray(part, dtype=np.uint8).reshape(n)))
    for name, values in (extra or {}).items():
        values = np.asarray(values).reshape(n)
        if values.dtype not in _DTYPE_POINTFIELD:
            raise MessageConversionError(f"field {name!r}: dtype {values.dtype} has no PointField type")
        cols.append((name, values))
    out = np.empty(n, dtype=[(name, v.dtype) for name, v in cols])
    for name, values in cols:
        out[name] = values
    return out


def numpy_to_pointcloud2(points: np.ndarray, kit: MessageKit, *, stamp_ns: int = 0,
                         frame_id: str = "") -> Any:
    """sensor_msgs/PointCloud2 (unorganised, height 1) from a structured array, see :func:`points_to_fields`."""
    points = np.ascontiguousarray(points)
    if points.dtype.names is None:
        raise MessageConversionError("expected a structured array with named fields (x, y, z, ...)")
    fields = []
    for name in points.dtype.names:
        dt, offset = points.dtype.fields[name][:2]
        fields.append({"name": name, "offset": int(offset), "datatype": _DTYPE_POINTFIELD[np.dtype(dt)],
                       "count": 1})
    return kit.new("sensor_msgs/msg/PointCloud2", {
        "header": header_dict(stamp_ns, frame_id), "height": 1, "width": len(points), "fields": fields,
        "is_bigendian": False, "point_step": points.dtype.itemsize,
        "row_step": points.dtype.itemsize * len(points), "data": points.view(np.uint8).reshape(-1),
        "is_dense": True,
    })


def pointcloud2_to_numpy(msg: Any) -> np.ndarray:
    """Structured array ``[height*width]`` with the cloud's fields, by name (view when possible)."""
    names, formats, offsets = [], [], []
    for f in msg.fields:
        dt = _POINTFIELD_DTYPES.get(int(f.datatype))
        if dt is None:
            raise MessageConversionError(f"PointField {f.name!r} has unknown datatype {f.datatype}")
        if str(f.name) in names:
            raise MessageConversionError(f"PointCloud2 has two fields named {f.name!r}")
        names.append(str(f.name))
        count = int(f.count) or 1
        formats.append((np.dtype(dt), (count,)) if count > 1 else np.dtype(dt))
        offsets.append(int(f.offset))
    n = int(msg.height) * int(msg.width)
    step = int(msg.point_step)
    for name, fmt, off in zip(names, formats, offsets):
        if off < 0 or off + np.dtype(fmt).itemsize > step:
            raise MessageConversionError(f"PointField {name!r} at offset {off} does not fit the point step {step}")
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    if bool(msg.is_bigendian):
        dtype = dtype.newbyteorder(">")
    buf = as_bytes_view(msg.data)
    if buf.size < n * step:
        raise MessageConversionError(f"PointCloud2 data too short: {buf.size} bytes for {n} points of {step}")
    return buf[: n * step].view(dtype)


def unpack_rgb(rgb: np.ndarray) -> np.ndarray:
    """``[N x 3]`` uint8 from the float32- or uint32-packed ``rgb`` field."""
    packed = np.ascontiguousarray(rgb).view(np.uint32)
    return np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1).astype(np.uint8)


def cloud_to_pointcloud2(cloud: Any, kit: MessageKit, *, stamp_ns: int = 0, frame_id: str = "") -> Any:
    """PointCloud2 ``x y z [rgb] [normal_*] [part] [views] [confidence]`` of a
    :class:`~wing_inspection.core.cloud.LabelledCloud`."""
    extra = {}
    if cloud.views is not None:
        extra["views"] = np.asarray(cloud.views, np.uint16)
    if cloud.confidence is not None:
        extra["confidence"] = np.asarray(cloud.confidence, np.float32)
    fields = points_to_fields(cloud.points, rgb=cloud.colors, normals=cloud.normals, part=cloud.parts, extra=extra)
    return numpy_to_pointcloud2(fields, kit, stamp_ns=stamp_ns, frame_id=frame_id)


def pointcloud2_to_cloud(msg: Any) -> Any:
    """:class:`~wing_inspection.core.cloud.LabelledCloud` from a PointCloud2 with at least x y z."""
    from wing_inspection.core.cloud import LabelledCloud

    arr = pointcloud2_to_numpy(msg)
    names = set(arr.dtype.names or ())
    if not {"x", "y", "z"} <= names:
        raise MessageConversionError(f"PointCloud2 has no x y z fields (fields: {', '.join(sorted(names))})")
    pts = np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(np.float64)
    ok = np.all(np.isfinite(pts), 1)
    col = unpack_rgb(arr["rgb"])[ok] if "rgb" in names else None
    nrm = np.stack([arr["normal_x"], arr["normal_y"], arr["normal_z"]], 1).astype(np.float64)[ok] \
        if {"normal_x", "normal_y", "normal_z"} <= names else None
    one = (lambda k, t: np.asarray(arr[k]).astype(t)[ok] if k in names else None)
    return LabelledCloud(pts[ok], col, nrm, one("part", np.uint8), one("views", np.int32),
                         one("confidence", np.float32))


def cam_from_world_to_pose(T: np.ndarray) -> dict[str, Any]:
    """geometry_msgs/Pose (as a dict) of the camera in the world: its centre and ``world_from_cam`` rotation."""
    from scipy.spatial.transform import Rotation

    T = np.asarray(T, float)
    c = -T[:3, :3].T @ T[:3, 3]
    x, y, z, w = Rotation.from_matrix(T[:3, :3].T).as_quat()
    return {"position": {"x": c[0], "y": c[1], "z": c[2]}, "orientation": {"x": x, "y": y, "z": z, "w": w}}


def transform_stamped(parent: str, child: str, parent_from_child: np.ndarray, stamp_ns: int = 0) -> dict[str, Any]:
    """geometry_msgs/TransformStamped (as a dict) of the rigid ``parent_from_child`` (4x4): where ``child`` is in
    ``parent`` (tf2's convention)."""
    from scipy.spatial.transform import Rotation

    T = np.asarray(parent_from_child, float)
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return {"header": header_dict(stamp_ns, parent), "child_frame_id": child,
            "transform": {"translation": {"x": T[0, 3], "y": T[1, 3], "z": T[2, 3]},
                          "rotation": {"x": x, "y": y, "z": z, "w": w}}}


def pose_to_cam_from_world(pose: Any) -> np.ndarray:
    """4x4 ``cam_from_world`` from a geometry_msgs/Pose written by :func:`cam_from_world_to_pose`."""
    from scipy.spatial.transform import Rotation

    q, p = pose.orientation, pose.position
    quat = np.array([q.x, q.y, q.z, q.w], float)
    centre = np.array([p.x, p.y, p.z], float)
    norm = float(np.linalg.norm(quat))
    if not (np.all(np.isfinite(quat)) and np.all(np.isfinite(centre))) or abs(norm - 1.0) > 0.01:
        raise MessageConversionError(f"pose needs a unit quaternion and a finite position, got |q| = {norm:g}")
    R_wc = Rotation.from_quat(quat / norm).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -R_wc.T @ centre
    return T
