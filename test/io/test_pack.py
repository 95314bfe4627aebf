"""wing-inspect pack: photos into a flight bag the graph and the offline path read like a drone's."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from wing_inspection.core.camera import CameraModel
from wing_inspection.io.bag import BagReader
from wing_inspection.io.convert import camera_info_to_model
from wing_inspection.io.pack import PackError, pack_images, scaled_camera

CAM = CameraModel(800, 600, [[700.0, 0, 401.0], [0, 702.0, 298.0], [0, 0, 1]], [-0.1, 0.02, 0, 0, 0])


def _photos(folder, n=3, size=(800, 600)):
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(n):
        cv2.imwrite(str(folder / f"IMG_{k:03d}.jpg"), rng.integers(0, 255, (size[1], size[0], 3), np.uint8))
    (folder / "notes.txt").write_text("not an image")
    return folder


def test_pack_writes_images_and_scaled_camera_info(tmp_path):
    folder = _photos(tmp_path / "photos")
    bag = tmp_path / "stills.mcap"
    assert pack_images(folder, bag, CAM, drone="uav7", fps=2.0, long_edge=400) == 3
    with BagReader(bag) as r:
        topics = {t.name: t.count for t in r.topics()}
        assert topics == {"/uav7/camera/image_raw": 3, "/uav7/camera/camera_info": 3}
        frames = list(r.images("/uav7/camera/image_raw"))
        info = camera_info_to_model(next(r.messages(["/uav7/camera/camera_info"])).msg)
    assert [s for s, _ in frames] == [frames[0][0] + k * 500_000_000 for k in range(3)]
    assert frames[0][1].shape == (300, 400, 3)
    # half size: focal lengths halve, the principal point follows the pixel-centre convention
    assert (info.width, info.height) == (400, 300)
    assert np.allclose(info.K, scaled_camera(CAM, 400, 300).K)
    assert info.K[0, 0] == pytest.approx(350.0) and info.K[0, 2] == pytest.approx((401.0 + 0.5) / 2 - 0.5)
    assert np.allclose(info.dist, CAM.dist)


def test_pack_errors_name_the_problem(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(PackError, match="no images"):
        pack_images(empty, tmp_path / "a.mcap", CAM)
    folder = _photos(tmp_path / "square", n=1, size=(600, 600))
    with pytest.raises(PackError, match="600x600 does not match the camera's 800x600"):
        pack_images(folder, tmp_path / "b.mcap", CAM)
    ok = _photos(tmp_path / "ok", n=1)
    (tmp_path / "c.mcap").write_bytes(b"")
    with pytest.raises(PackError, match="exists"):
        pack_images(ok, tmp_path / "c.mcap", CAM)
    shutil.copy(ok / "IMG_000.jpg", ok / "IMG_001.jpg")
    (ok / "IMG_002.png").write_bytes(b"broken")
    with pytest.raises(PackError, match="IMG_002.png: not a readable image"):
        pack_images(ok, tmp_path / "d.mcap", CAM)
