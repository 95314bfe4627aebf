"""Ray workers (core/workers.py): the per-image and per-pair work in actor processes gives what this process gives."""

from __future__ import annotations

import os

import numpy as np
import pytest

from wing_inspection.core.features import FeatureConfig, make_extractor
from wing_inspection.core.matching import match_features
from wing_inspection.core.workers import RayWorkers, WorkersConfig, WorkersError
from wing_inspection.sim.flight import SimConfig, render_flight


def test_ray_workers_extract_and_match_as_this_process_does():
    cfg = SimConfig.from_preset("demo", width=480, height=360)   # consecutive views 15 degrees apart
    images = [r.rgb for _, _, r in render_flight(cfg, keep=lambda f: f.orbit == 1)[:4]]
    fc = FeatureConfig(max_keypoints=256)
    ext = make_extractor(fc)
    serial = [ext.extract(im, None) for im in images]
    pairs = [(0, 1), (1, 2), (0, 2), (2, 3)]
    serial_m = [match_features(serial[a], serial[b], fc) for a, b in pairs]
    with RayWorkers(WorkersConfig(workers=2), fc) as pool:
        pids = pool.pids()
        feats = pool.extract(images, [None] * len(images))
        matches = pool.match([(feats[a], feats[b]) for a, b in pairs])
    assert len(set(pids)) == 2 and os.getpid() not in pids   # two actor processes, not this one
    for f, g in zip(feats, serial, strict=True):
        assert len(f) == len(g) > 50
        assert np.abs(f.keypoints - g.keypoints).max() < 0.05 and np.abs(f.descriptors - g.descriptors).max() < 1e-3
    for m, n in zip(matches, serial_m, strict=True):
        assert len(m) > 20
        same = {tuple(r) for r in m.indices} & {tuple(r) for r in n.indices}
        assert len(same) >= 0.95 * max(len(m), len(n)), (len(same), len(m), len(n))


def test_an_unreachable_cluster_is_a_clear_error():
    with pytest.raises(WorkersError, match="cannot start or reach the Ray cluster at 127.0.0.1:1"):
        RayWorkers(WorkersConfig(workers=1, address="127.0.0.1:1"))
