"""Bag round trips for every storage format and encoding; damaged bags; several drones in one bag."""

from __future__ import annotations

import json

import numpy as np
import pytest

from wing_inspection.cli import main as cli_main
from wing_inspection.core.camera import CameraModel
from wing_inspection.io.bag import BagError, BagReader, BagWriter
from wing_inspection.io.convert import (
    camera_info_to_model,
    image_msg_to_rgb8,
    image_to_numpy,
    model_to_camera_info,
    numpy_to_compressed,
    numpy_to_image,
)

ENCODINGS = ["rgb8", "bgr8", "mono8", "mono16", "bayer_rggb8"]
CAM = CameraModel(64, 48, [[60.0, 0, 32.0], [0, 61.0, 24.0], [0, 0, 1]], [0.1, -0.02, 0.001, 0.0, 0.0])


def bag_path(tmp_path, fmt):
    return tmp_path / ("flight.bag" if fmt == "bag" else f"flight_{fmt}")


def pixels(encoding: str, k: int) -> np.ndarray:
    rng = np.random.default_rng(k)
    if encoding in ("rgb8", "bgr8"):
        return rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    if encoding == "mono16":
        return rng.integers(0, 65536, (48, 64), dtype=np.uint16)
    return rng.integers(0, 256, (48, 64), dtype=np.uint8)


def smooth(k: int) -> np.ndarray:
    y, x = np.mgrid[0:48, 0:64]
    return np.stack([x * 3 + k, y * 4, np.full_like(x, 100)], axis=2).astype(np.uint8)


@pytest.mark.parametrize("fmt", ["mcap", "db3", "bag"])
def test_round_trip_every_encoding(tmp_path, fmt):
    path = bag_path(tmp_path, fmt)
    sent = {}
    with BagWriter(path, fmt) as w:
        for k in range(3):
            t = 1_000_000_000 + k * 100_000_000
            for enc in ENCODINGS:
                arr = pixels(enc, k)
                sent[(enc, k)] = arr
                w.write(f"/cam_{enc}/image_raw", "sensor_msgs/msg/Image",
                        numpy_to_image(arr, enc, w.kit, stamp_ns=t, frame_id="cam"), t)
            for comp in ("jpeg", "png"):
                rgb = smooth(k)
                w.write(f"/cam_{comp}/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
                        numpy_to_compressed(rgb, w.kit, fmt=comp, stamp_ns=t), t)
            w.write("/cam/camera_info", "sensor_msgs/msg/CameraInfo", model_to_camera_info(CAM, w.kit, stamp_ns=t), t)
    with BagReader(path) as r:
        topics = {t.name: t for t in r.topics()}
        assert len(topics) == len(ENCODINGS) + 3 and all(t.count == 3 for t in topics.values())
        assert topics["/cam_rgb8/image_raw"].rate_hz == pytest.approx(10.0)
        seen = 0
        for m in r.messages():
            k = (m.log_time_ns - 1_000_000_000) // 100_000_000
            assert m.stamp_ns == m.log_time_ns
            if m.type == "sensor_msgs/msg/Image":
                enc = m.topic.split("/")[1][4:]
                assert np.array_equal(image_to_numpy(m.msg), sent[(enc, k)])
            elif m.type == "sensor_msgs/msg/CompressedImage":
                out = image_msg_to_rgb8(m.msg).astype(int)
                err = np.abs(out - smooth(k).astype(int))
                assert err.max() == 0 if "png" in m.topic else err.mean() < 2.0
            else:
                back = camera_info_to_model(m.msg)
                assert np.allclose(back.K, CAM.K) and np.allclose(back.dist, CAM.dist)
            seen += 1
        assert seen == 3 * (len(ENCODINGS) + 3)


@pytest.mark.parametrize("fmt", ["mcap", "db3", "bag"])
def test_custom_messages_in_bags(tmp_path, fmt):
    path = bag_path(tmp_path, fmt)
    with BagWriter(path, fmt) as w:
        w.write("/drone1/features", "wing_inspection_msgs/msg/Features",
                {"header": {"stamp": {"sec": 3, "nanosec": 0}}, "image_id": "drone1/000003",
                 "keypoints": np.arange(6, dtype=np.float32), "descriptor_dim": 2,
                 "descriptors": np.ones(6, np.float32), "scores": np.ones(3, np.float32)}, 3_000_000_000)
        w.write("/inspection/report", "wing_inspection_msgs/msg/InspectionReport",
                {"schema_version": "1", "findings": [{"part": 2, "kind": "dent", "center": {"x": 1.0, "y": -2.0, "z": 0.5},
                                                      "depth_mm": -3.5, "area_mm2": 120.0}]}, 4_000_000_000)
    with BagReader(path) as r:
        msgs = list(r.messages())
    assert msgs[0].msg.image_id == "drone1/000003" and np.array_equal(msgs[0].msg.keypoints, np.arange(6))
    finding = msgs[1].msg.findings[0]
    assert (finding.part, finding.kind, finding.center.y, finding.depth_mm) == (2, "dent", -2.0, -3.5)


def test_two_drones_interleaved_in_time_order(tmp_path):
    path = tmp_path / "two"
    with BagWriter(path) as w:
        for k in range(6):
            for d, offset in ((1, 0), (2, 50_000_000)):
                t = k * 100_000_000 + offset
                w.write(f"/drone{d}/camera/image_raw", "sensor_msgs/msg/Image",
                        numpy_to_image(np.full((8, 8), d, np.uint8), "mono8", w.kit, stamp_ns=t), t)
        w.write("/drone1/camera/camera_info", "sensor_msgs/msg/CameraInfo", model_to_camera_info(CAM, w.kit), 0)
    with BagReader(path) as r:
        order = [(m.topic, m.log_time_ns) for m in r.messages()]
        assert [t for _, t in order] == sorted(t for _, t in order)
        assert r.image_topics() == ["/drone1/camera/image_raw", "/drone2/camera/image_raw"]
        assert sum(1 for _ in r.images("/drone2/camera/image_raw")) == 6
    assert cli_main(["info", str(path), "--json"]) == 0


def test_info_json(tmp_path, capsys):
    path = tmp_path / "two"
    with BagWriter(path) as w:
        for k in range(4):
            w.write("/drone1/camera/image_raw", "sensor_msgs/msg/Image",
                    numpy_to_image(np.zeros((48, 64, 3), np.uint8), "rgb8", w.kit, stamp_ns=k * 10**9), k * 10**9)
    assert cli_main(["info", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["topics"] == [{"name": "/drone1/camera/image_raw", "type": "sensor_msgs/msg/Image", "count": 4,
                              "rate_hz": 1.0, "start_s": 0.0, "end_s": 3.0, "width": 64, "height": 48,
                              "encoding": "rgb8"}]
    assert out["cameras"] == [{"image_topic": "/drone1/camera/image_raw", "camera_info_topic": None}]


def test_truncated_mcap_yields_every_complete_message(tmp_path):
    path = tmp_path / "full"
    with BagWriter(path) as w:
        for k in range(40):
            w.write("/drone1/camera/image_raw", "sensor_msgs/msg/Image",
                    numpy_to_image(np.full((120, 160, 3), k, np.uint8), "rgb8", w.kit, stamp_ns=k), k)
    data = next(path.glob("*.mcap")).read_bytes()
    for keep in (0.35, 0.8):
        cut = tmp_path / f"cut{keep}.mcap"
        cut.write_bytes(data[: int(len(data) * keep)])
        with BagReader(cut) as r:
            assert r.damage and "damaged" in r.damage
            values = [int(image_to_numpy(m.msg)[0, 0, 0]) for m in r.messages()]
        # every message whose bytes are complete: 57.6 kB per message, a few bytes of framing
        expected = int(len(data) * keep) // (120 * 160 * 3 + 100)
        assert values == list(range(len(values))) and abs(len(values) - expected) <= 1


def test_bad_bags_raise_bag_error(tmp_path):
    with pytest.raises(BagError, match="bag not found"):
        BagReader(tmp_path / "nope.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 1000)
    with pytest.raises(BagError, match="junk.mcap"):
        BagReader(junk).open()
    ros1 = tmp_path / "junk.bag"
    ros1.write_bytes(b"#ROSBAG V2.0\n" + b"\x01" * 100)
    with pytest.raises(BagError, match="junk.bag"):
        BagReader(ros1).open()
    path = tmp_path / "ok"
    with BagWriter(path) as w:
        w.write("/a", "sensor_msgs/msg/CameraInfo", model_to_camera_info(CAM, w.kit), 1)
    with BagReader(path) as r, pytest.raises(BagError, match=r"topic\(s\) /b not in bag .* it has: /a"):
        list(r.messages(["/b"]))
    with BagWriter(tmp_path / "badenc") as w:
        w.write("/img", "sensor_msgs/msg/Image", {"height": 2, "width": 2, "encoding": "yuv9", "step": 2,
                                                  "data": np.zeros(4, np.uint8)}, 1)
    with BagReader(tmp_path / "badenc") as r, pytest.raises(BagError, match="/img .*unknown image encoding 'yuv9'"):
        list(r.images("/img"))
    with pytest.raises(BagError, match="refusing to overwrite"):
        BagWriter(path)
    assert cli_main(["info", str(junk)]) == 2
