"""Module 4: COCO reading, the mirror augmentation, model files, training mechanics and the shipped model."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from wing_inspection.core.camera import CameraModel
from wing_inspection.core.evaluation import mask_iou
from wing_inspection.core.parts import AIRCRAFT_PARTS, Part
from wing_inspection.core.segmentation import (
    ModelSpec,
    PartSegmenter,
    SegmentationConfig,
    SegmentationError,
    build_model,
    load_model,
    masked_image,
    save_model,
)
from wing_inspection.core.segmentation_metrics import mask_ap
from wing_inspection.core.segmentation_train import TrainConfig, augment, load_coco, mirror, mirror_label, train_segmenter
from wing_inspection.sim.aircraft import AircraftParams, build_aircraft
from wing_inspection.sim.flight import SimConfig, render_flight, simulate_to_folder
from wing_inspection.sim.render import look_at, render
from wing_inspection.sim.scene import build_scene


@pytest.fixture(scope="module")
def seg_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("segsim") / "run"
    cfg = SimConfig.from_preset("tiny", seed=11, drones=1, images_per_drone=3, calib_views=1, seg_images=10)
    simulate_to_folder(cfg, out, progress=False)
    return out / "segmentation"


def test_load_coco_matches_the_simulator_masks(seg_set):
    import cv2

    samples = load_coco(seg_set / "annotations.json")
    assert len(samples) == 10
    ious = []
    for s in samples:
        truth = cv2.imread(str(seg_set / "masks" / (s.path.stem + ".png")), cv2.IMREAD_UNCHANGED)
        assert s.image().shape == (s.height, s.width, 3)
        ious.append(mask_iou(s.label(), truth)["mean"])
    # polygons traced from the masks and filled back: only the outline pixels may differ
    assert np.mean(ious) > 0.9


def _write_coco(tmp_path, seg_set, edit):
    coco = json.loads((seg_set / "annotations.json").read_text())
    edit(coco)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(coco))
    return path


def test_coco_errors_name_the_entry(tmp_path, seg_set):
    def unknown_category(c):
        c["categories"].append({"id": 9, "name": "landing_gear"})

    def unknown_category_id(c):
        c["annotations"][2]["category_id"] = 7

    def broken_polygon(c):
        c["annotations"][3]["segmentation"] = [[1.0, 2.0, 3.0, 4.0, 5.0]]

    def outside(c):
        c["annotations"][1]["segmentation"] = [[0, 0, 5000, 0, 5000, 10]]

    cases = [(unknown_category, "category id 9 name 'landing_gear'"),
             (unknown_category_id, "annotation id 3: unknown category_id 7"),
             (broken_polygon, "annotation id 4"), (outside, "annotation id 2")]
    for edit, words in cases:
        path = _write_coco(tmp_path, seg_set, edit)
        with pytest.raises(SegmentationError, match=words.replace("(", r"\(")) as err:
            load_coco(path, seg_set)
        assert "polygon" in str(err.value) or "categor" in str(err.value)
    with pytest.raises(SegmentationError, match="not found"):
        load_coco(tmp_path / "none.json")


def test_mirror_swaps_left_and_right_wing_as_the_physics_does():
    """A camera mirrored through the aircraft's symmetry plane sees the mirrored image: its truth mask must be
    the original mask flipped with left and right wing swapped, which is what the augmentation produces."""
    params = AircraftParams(edge_length=1 / 100)
    scene = build_scene(build_aircraft(params), params, [], np.random.default_rng(0), n_clutter=0)
    w, h = 200, 150
    cam = CameraModel(w, h, np.array([[150.0, 0, (w - 1) / 2], [0, 150.0, (h - 1) / 2], [0, 0, 1]]), np.zeros(5))
    c = scene.aircraft_center
    assert abs(c[1]) < 1e-9  # the aircraft is symmetric about its x-z plane
    T = look_at(c + np.array([-0.9, 0.8, 0.9]), c + np.array([0.05, 0.05, 0.0]))
    F, M = np.diag([-1.0, 1.0, 1.0, 1.0]), np.diag([1.0, -1.0, 1.0, 1.0])
    T_mirror = F @ T @ M                                          # a proper rotation: det = +1
    assert np.linalg.det(T_mirror[:3, :3]) == pytest.approx(1.0)
    kw = dict(fuselage_radius_m=0.05, sensor_noise=False, jpeg_quality=None)
    a = render(scene, cam, T, np.random.default_rng(1), **kw)
    b = render(scene, cam, T_mirror, np.random.default_rng(1), **kw)
    assert all((a.part == int(p)).sum() > 200 for p in AIRCRAFT_PARTS)
    expected = mirror_label(a.part)
    assert mask_iou(expected, b.part)["mean"] > 0.97
    assert mask_iou(a.part[:, ::-1], b.part)["left_wing"] < 0.1   # a plain flip would be wrong

    masks = np.stack([(a.part == int(p)).astype(np.uint8) for p in AIRCRAFT_PARTS])
    img, mm, parts = mirror(a.rgb, masks, list(AIRCRAFT_PARTS))
    assert parts == [Part.RIGHT_WING, Part.LEFT_WING, Part.FUSELAGE, Part.TAIL]
    assert np.array_equal(img, a.rgb[:, ::-1])
    lab = np.zeros_like(a.part)
    for m, p in zip(mm, parts):
        lab[m > 0] = int(p)
    assert np.array_equal(lab, expected)

    # augment() with only the mirror enabled: every mirrored draw swaps the wings, the others do not
    cfg = TrainConfig(zoom=(1.0, 1.0), shift=0.0, photometric=False)
    seen = set()
    for seed in range(8):
        img2, mm2, parts2 = augment(a.rgb, masks, list(AIRCRAFT_PARTS), np.random.default_rng(seed), cfg)
        flipped = np.array_equal(img2, a.rgb[:, ::-1])
        seen.add(flipped)
        lab2 = np.zeros_like(a.part)
        for m, p in zip(mm2, parts2):
            lab2[m > 0] = int(p)
        assert np.array_equal(lab2, expected if flipped else a.part)
    assert seen == {True, False}


def test_augment_keeps_masks_on_the_pixels(seg_set):
    s = load_coco(seg_set / "annotations.json")[0]
    rng = np.random.default_rng(3)
    img, masks, parts = augment(s.image(), s.masks(), list(s.parts), rng, TrainConfig(mirror=False,
                                                                                      photometric=False))
    # zoom + shift by one affine warp: the warped masks still cover the aircraft's (white) pixels
    assert img.shape == s.image().shape and len(parts) >= 1
    fg = masks.max(0) > 0
    assert img[fg].mean() > img[~fg].mean()


def test_missing_and_corrupt_weights(tmp_path):
    with pytest.raises(SegmentationError, match="model_path") as err:
        PartSegmenter(SegmentationConfig(model_path=str(tmp_path / "none.pt")))
    assert "none.pt" in str(err.value) and "train-segmenter" in str(err.value)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    with pytest.raises(SegmentationError, match="cannot be read"):
        load_model(bad)


def test_save_load_round_trip_is_small_and_exact_to_half_precision(tmp_path):
    import torch

    spec = ModelSpec()
    torch.manual_seed(0)
    model = build_model(spec)
    path = save_model(model, spec, tmp_path / "m.pt", {"note": "x"})
    assert path.stat().st_size < 8e6
    loaded, spec2, meta = load_model(path)
    assert spec2 == spec and meta == {"note": "x"}
    for k, v in model.state_dict().items():
        w = loaded.state_dict()[k]
        assert w.dtype == v.dtype
        if v.is_floating_point():
            assert torch.allclose(w, v, rtol=2e-3, atol=1e-4), k


def test_mask_ap_counts_hits_and_misses():
    m1 = np.zeros((20, 20), bool)
    m1[2:10, 2:10] = True
    m2 = np.zeros((20, 20), bool)
    m2[12:18, 12:18] = True
    truths = [[(1, m1), (3, m2)]]
    assert mask_ap([[(1, 0.9, m1), (3, 0.8, m2)]], truths)["ap"] == pytest.approx(1.0)
    half = mask_ap([[(1, 0.9, m1), (3, 0.8, np.roll(m2, 3, axis=1))]], truths)
    assert half["ap50_left_wing"] == pytest.approx(1.0) and half["ap50_fuselage"] == pytest.approx(0.0)
    assert half["ap50"] == pytest.approx(0.5)


def test_training_runs_resumes_and_writes_its_report(tmp_path, seg_set):
    cfg = TrainConfig(epochs=2, batch_size=2, eval_every=1, min_size=192, max_size=256, threads=2)
    out = tmp_path / "train"
    res = train_segmenter(seg_set / "annotations.json", None, out, cfg, progress=False, log=lambda m: None)
    assert res["train_images"] == 7 and res["val_images"] == 3
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["best"]["iou"]) <= {p.label for p in AIRCRAFT_PARTS}
    assert {"ap", "ap50", "mean_iou", "min_part_iou"} <= set(metrics["best"])
    assert (out / "loss_curves.png").stat().st_size > 10_000
    load_model(out / "segmenter.pt")
    # resume: two more epochs continue the same run from its checkpoint (the step count goes on)
    cfg4 = TrainConfig(**{**cfg.__dict__, "epochs": 4})
    with pytest.raises(SegmentationError, match="another training config"):
        train_segmenter(seg_set / "annotations.json", None, out, cfg4, resume=True, progress=False,
                        log=lambda m: None)
    import torch

    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["epoch"] == 2
    lines = []
    train_segmenter(seg_set / "annotations.json", None, out, cfg, resume=True, progress=False, log=lines.append)
    assert any("resuming run 1 at epoch 3" in ln for ln in lines)


@pytest.fixture(scope="module")
def shipped():
    return PartSegmenter(SegmentationConfig(threads=2))


def test_shipped_model_on_held_out_flight_views(shipped):
    """Views of a flight (seed and poses never used for training) at the demo's resolution."""
    cfg = SimConfig.from_preset("demo", seed=5, drones=2, images_per_drone=6, width=640, height=480)
    preds, truths = [], []
    for _, _, r in render_flight(cfg):
        seg = shipped.segment(r.rgb)
        preds.append(seg.label)
        truths.append(r.part)
        masked = masked_image(r.rgb, seg.label)
        assert not masked[seg.label == 0].any()
    iou = mask_iou(preds, truths)
    assert iou["mean"] >= 0.85, iou
    assert min(v for k, v in iou.items() if k != "mean") >= 0.7, iou


def test_no_aircraft_gives_background(shipped):
    params = AircraftParams()
    scene = build_scene(build_aircraft(AircraftParams(edge_length=1 / 60)), params, [], np.random.default_rng(2))
    cam = CameraModel(320, 240, np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]]), np.zeros(5))
    far = np.array([2.6, -2.4, 0.0])
    T = look_at(far + np.array([0.2, 0.1, 0.6]), far)
    r = render(scene, cam, T, np.random.default_rng(0), fuselage_radius_m=0.05)
    assert not r.part.any()
    seg = shipped.segment(r.rgb)
    assert seg.label.shape == (240, 240 * 4 // 3) and (seg.label > 0).mean() < 0.002
    assert not shipped.segment(np.full((100, 120), 128, np.uint8)).label.any()
    with pytest.raises(SegmentationError, match="empty"):
        shipped.segment(np.zeros((0, 0, 3), np.uint8))
    assert math.isfinite(float(seg.label.mean()))
