"""Labelled clouds: consistent rows, selection and concatenation, the PLY round trip and what a bad file says."""

from __future__ import annotations

import numpy as np
import pytest

from wing_inspection.core.cloud import CloudError, LabelledCloud, read_cloud_ply, write_cloud_ply


def _cloud(n: int, seed: int, with_conf: bool = True) -> LabelledCloud:
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, 3))
    return LabelledCloud(rng.normal(size=(n, 3)), rng.integers(0, 256, (n, 3), dtype=np.uint8),
                         nrm / np.linalg.norm(nrm, axis=1, keepdims=True), rng.integers(0, 5, n).astype(np.uint8),
                         rng.integers(3, 12, n), rng.random(n).astype(np.float32) if with_conf else None)


def test_rows_must_match_and_select_keeps_every_attribute():
    c = _cloud(100, 0)
    with pytest.raises(CloudError, match="colors has 99 rows for 100 points"):
        LabelledCloud(c.points, c.colors[:99])
    keep = c.parts == 2
    s = c.select(keep)
    assert len(s) == keep.sum() and np.array_equal(s.points, c.points[keep])
    assert np.array_equal(s.confidence, c.confidence[keep]) and np.all(s.parts == 2)


def test_concatenate_drops_an_attribute_one_cloud_lacks_and_skips_empty_clouds():
    a, b = _cloud(10, 1), _cloud(7, 2, with_conf=False)
    both = LabelledCloud.concatenate([a, LabelledCloud(np.zeros((0, 3))), b])
    assert len(both) == 17 and both.confidence is None and both.parts is not None
    assert np.array_equal(both.points[10:], b.points)
    assert len(LabelledCloud.concatenate([])) == 0


def test_ply_round_trip_and_clear_errors(tmp_path):
    c = _cloud(500, 3)
    path = write_cloud_ply(tmp_path / "c.ply", c)
    back = read_cloud_ply(path)
    np.testing.assert_allclose(back.points, c.points, atol=1e-6)
    np.testing.assert_allclose(back.normals, c.normals, atol=1e-6)
    assert np.array_equal(back.colors, c.colors) and np.array_equal(back.parts, c.parts)
    assert np.array_equal(back.views, c.views) and np.allclose(back.confidence, c.confidence)
    with pytest.raises(CloudError, match="not found"):
        read_cloud_ply(tmp_path / "none.ply")
    (tmp_path / "bad.ply").write_bytes(b"not a ply at all")
    with pytest.raises(CloudError, match="not a PLY file"):
        read_cloud_ply(tmp_path / "bad.ply")
