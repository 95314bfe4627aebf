"""Message <-> numpy for rclpy messages and rosbags dataclasses alike."""

from __future__ import annotations

import numpy as np
import pytest

from wing_inspection.core.camera import CameraModel
from wing_inspection.core.parts import Part
from wing_inspection.io.convert import (
    MessageConversionError,
    camera_info_to_model,
    compressed_to_numpy,
    image_msg_to_rgb8,
    image_to_numpy,
    model_to_camera_info,
    numpy_to_compressed,
    numpy_to_image,
    numpy_to_pointcloud2,
    pointcloud2_to_numpy,
    points_to_fields,
    unpack_rgb,
)
from wing_inspection.io.kit import RclpyKit, RosbagsKit
from wing_inspection.io.typestore import typestore

KITS = {"rclpy": RclpyKit(), "rosbags": RosbagsKit(typestore()), "rosbags_ros1": RosbagsKit(typestore(ros1=True))}


def smooth_rgb(h: int = 48, w: int = 64) -> np.ndarray:
    """A smooth colour image (demosaicing is exact up to interpolation on it)."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 255 // (w - 1), y * 255 // (h - 1), np.full_like(x, 128)], axis=2).astype(np.uint8)


def mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """Sample ``rgb`` through a Bayer colour filter named the ROS way (pattern of the 2x2 block at 0, 0)."""
    out = np.zeros(rgb.shape[:2], np.uint8)
    channel = {"r": 0, "g": 1, "b": 2}
    for i, c in enumerate(pattern):
        dy, dx = divmod(i, 2)
        out[dy::2, dx::2] = rgb[dy::2, dx::2, channel[c]]
    return out


@pytest.mark.parametrize("kit_name", list(KITS))
@pytest.mark.parametrize("encoding,shape,dtype", [
    ("rgb8", (3,), np.uint8), ("bgr8", (3,), np.uint8), ("mono8", (), np.uint8), ("mono16", (), np.uint16),
    ("rgba8", (4,), np.uint8), ("32FC1", (), np.float32), ("bayer_rggb8", (), np.uint8)])
def test_image_round_trip_every_encoding(kit_name, encoding, shape, dtype):
    rng = np.random.default_rng(1)
    arr = (rng.random((30, 41, *shape)) * (1000 if dtype == np.uint16 else 250)).astype(dtype)
    msg = numpy_to_image(arr, encoding, KITS[kit_name], stamp_ns=1_500_000_123, frame_id="drone1/camera")
    assert msg.header.stamp.sec == 1 and msg.header.stamp.nanosec == 500_000_123
    assert msg.header.frame_id == "drone1/camera" and msg.encoding == encoding
    back = image_to_numpy(msg)
    assert back.dtype == dtype and np.array_equal(back, arr)


def test_image_to_numpy_is_a_view_for_rosbags_messages():
    arr = np.random.default_rng(0).integers(0, 255, (20, 30, 3), dtype=np.uint8)
    msg = numpy_to_image(arr, "rgb8", KITS["rosbags"])
    assert np.shares_memory(image_to_numpy(msg), msg.data)


def test_padded_rows_and_big_endian():
    arr = np.arange(6 * 5, dtype=np.uint16).reshape(6, 5) * 300
    kit = KITS["rosbags"]
    padded = np.zeros((6, 16), np.uint8)
    padded[:, :10] = arr.astype(">u2").view(np.uint8).reshape(6, 10)
    msg = kit.new("sensor_msgs/msg/Image", {"height": 6, "width": 5, "encoding": "mono16", "is_bigendian": 1,
                                            "step": 16, "data": padded.reshape(-1)})
    assert np.array_equal(image_to_numpy(msg), arr)


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_demosaic_recovers_colour(pattern):
    rgb = smooth_rgb()
    msg = numpy_to_image(mosaic(rgb, pattern), f"bayer_{pattern}8", KITS["rosbags"])
    out = image_msg_to_rgb8(msg).astype(int)
    inner = (slice(4, -4), slice(4, -4))
    # a wrong pattern swaps red and blue: errors of ~100 grey levels on this image
    assert np.abs(out[inner] - rgb[inner].astype(int)).max() <= 6


def test_bgr_is_reordered_to_rgb():
    rgb = smooth_rgb()
    msg = numpy_to_image(np.ascontiguousarray(rgb[..., ::-1]), "bgr8", KITS["rclpy"])
    assert np.array_equal(image_msg_to_rgb8(msg), rgb)


@pytest.mark.parametrize("kit_name", ["rclpy", "rosbags"])
@pytest.mark.parametrize("fmt", ["jpeg", "png"])
def test_compressed_round_trip(kit_name, fmt):
    rgb = smooth_rgb(96, 128)
    msg = numpy_to_compressed(rgb, KITS[kit_name], fmt=fmt, quality=95)
    assert fmt in msg.format
    out = compressed_to_numpy(msg)
    err = np.abs(out.astype(int) - rgb.astype(int))
    assert out.shape == rgb.shape
    assert (err.max() == 0) if fmt == "png" else (err.mean() < 2.0)
    assert np.array_equal(image_msg_to_rgb8(msg), out)


def test_bad_images_raise_clear_errors():
    kit = KITS["rosbags"]
    with pytest.raises(MessageConversionError, match="unknown image encoding 'yuv9'"):
        image_to_numpy(kit.new("sensor_msgs/msg/Image", {"height": 2, "width": 2, "encoding": "yuv9", "step": 2,
                                                          "data": np.zeros(4, np.uint8)}))
    with pytest.raises(MessageConversionError, match="empty image"):
        image_to_numpy(kit.new("sensor_msgs/msg/Image", {"encoding": "rgb8"}))
    with pytest.raises(MessageConversionError, match="too short"):
        image_to_numpy(kit.new("sensor_msgs/msg/Image", {"height": 4, "width": 4, "encoding": "rgb8", "step": 12,
                                                          "data": np.zeros(10, np.uint8)}))
    with pytest.raises(MessageConversionError, match="corrupt"):
        compressed_to_numpy(kit.new("sensor_msgs/msg/CompressedImage", {"format": "jpeg",
                                                                        "data": np.arange(50, dtype=np.uint8)}))
    with pytest.raises(MessageConversionError, match="unknown compressed image format"):
        compressed_to_numpy(kit.new("sensor_msgs/msg/CompressedImage", {"format": "webp", "data": b"xx"}))
    with pytest.raises(MessageConversionError, match="needs 3 channel"):
        numpy_to_image(np.zeros((4, 4), np.uint8), "rgb8", kit)


@pytest.mark.parametrize("kit_name", list(KITS))
def test_camera_info_round_trip(kit_name):
    cam = CameraModel(1024, 768, [[900.5, 0, 511.2], [0, 901.5, 383.9], [0, 0, 1]], [-0.12, 0.05, 1e-4, -2e-4, 0.01])
    msg = model_to_camera_info(cam, KITS[kit_name], stamp_ns=42, frame_id="cam")
    back = camera_info_to_model(msg)
    assert (back.width, back.height, back.distortion_model) == (1024, 768, "plumb_bob")
    assert np.allclose(back.K, cam.K) and np.allclose(back.dist, cam.dist)
    with pytest.raises(MessageConversionError, match="uncalibrated"):
        camera_info_to_model(KITS[kit_name].new("sensor_msgs/msg/CameraInfo", {"width": 4, "height": 3}))


@pytest.mark.parametrize("kit_name", ["rclpy", "rosbags"])
def test_pointcloud2_round_trip_with_part_labels(kit_name):
    rng = np.random.default_rng(3)
    n = 1000
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    part = rng.integers(0, 5, n).astype(np.uint8)
    views = rng.integers(1, 9, n).astype(np.uint16)
    pts = points_to_fields(xyz, rgb=rgb, normals=normals, part=part, extra={"views": views})
    msg = numpy_to_pointcloud2(pts, KITS[kit_name], stamp_ns=5, frame_id="aircraft")
    assert [f.name for f in msg.fields] == ["x", "y", "z", "rgb", "normal_x", "normal_y", "normal_z", "part", "views"]
    back = pointcloud2_to_numpy(msg)
    assert len(back) == n
    assert np.array_equal(np.stack([back["x"], back["y"], back["z"]], 1), xyz)
    assert np.array_equal(unpack_rgb(back["rgb"]), rgb)
    assert np.array_equal(back["normal_z"], normals[:, 2])
    assert np.array_equal(back["part"], part) and set(np.unique(back["part"])) <= {int(p) for p in Part}
    assert np.array_equal(back["views"], views)
