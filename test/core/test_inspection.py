"""Module 6: Poisson mesh, alignment to the reference, deviation findings and the report, on truth surfaces."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wing_inspection.core.cloud import LabelledCloud
from wing_inspection.core.deviation import DeviationConfig, DeviationError, compare_to_reference
from wing_inspection.core.evaluation import distance_to_mesh, evaluate_findings, sample_surface
from wing_inspection.core.inspection import inspect_cloud
from wing_inspection.core.mesh import LabelledMesh, read_ply
from wing_inspection.core.report import Report
from wing_inspection.core.surface import SurfaceError, poisson_mesh, write_meshes
from wing_inspection.sim.aircraft import (
    AircraftParams,
    apply_geometric_damage,
    build_aircraft,
    default_damage,
    place_damage,
)

PARAMS = AircraftParams(edge_length=1 / 150)


def _cloud(mesh: LabelledMesh, n: int, noise_m: float, seed: int) -> LabelledCloud:
    rng = np.random.default_rng(seed)
    pts, faces = sample_surface(mesh, n, rng)
    nrm = mesh.face_normals()[faces]
    pts = pts + rng.normal(0, noise_m, (n, 1)) * nrm
    return LabelledCloud(pts, np.full((n, 3), 200, np.uint8), nrm, mesh.face_part[faces], np.full(n, 6),
                         np.full(n, 0.9, np.float32))


def _similarity(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = rng.uniform(0.3, 3.0) * Rotation.from_rotvec(rng.normal(0, 1.0, 3)).as_matrix()
    T[:3, 3] = rng.normal(0, 2.0, 3)
    return T


def _move(c: LabelledCloud, T: np.ndarray) -> LabelledCloud:
    R = T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))
    return LabelledCloud(c.points @ T[:3, :3].T + T[:3, 3], c.colors, c.normals @ R.T, c.parts, c.views, c.confidence)


def _press_dent(cloud: LabelledCloud, y_frac: float, radius_m: float, depth_m: float,
                upper_wing_only: bool = True) -> np.ndarray:
    """Push a ``(1 - (r/R)^2)^2`` dent into ``cloud`` (in place) on the right wing's upper skin, mid-chord at
    ``y_frac`` of the span outboard; returns its centre. ``upper_wing_only`` False moves every point within R."""
    p, n = cloud.points, cloud.normals
    top = np.nonzero((cloud.parts == 2) & (n[:, 2] > 0.9))[0]
    centre = p[top[np.argmin(np.abs(p[top, 1] + y_frac * PARAMS.span_m) + np.abs(p[top, 0] - np.median(p[top, 0])))]]
    r = np.linalg.norm(p - centre, axis=1) / radius_m
    dent = r < 1
    if upper_wing_only:
        dent &= (cloud.parts == 2) & (n[:, 2] > 0.5)
    p[dent] -= (depth_m * (1 - r[dent] ** 2) ** 2)[:, None] * n[dent]
    return centre


@pytest.fixture(scope="module")
def aircraft():
    ref = build_aircraft(PARAMS)
    damages = place_damage(ref, default_damage(PARAMS))
    return ref, damages, apply_geometric_damage(ref, damages)


def test_mesh_findings_match_the_simulated_damage(aircraft, tmp_path):
    ref, damages, damaged = aircraft
    span = PARAMS.span_m
    cloud = _move(_cloud(damaged, 250_000, 0.0003, 0), _similarity(4))  # an unknown similarity: up to scale
    mesh, stats = poisson_mesh(cloud)
    assert stats["faces"] > 50_000 and all(stats["faces_per_part"].values())
    res = compare_to_reference(mesh, ref, DeviationConfig(), cloud)
    assert res.alignment.method == "parts" and res.alignment.overlap > 0.95 and res.alignment.rms_mm < 1.0
    dm = distance_to_mesh(res.mesh.vertices, damaged)
    assert np.median(dm) < 0.001 * span
    # wing tips are kept: the outermost reference vertices of each wing have mesh within 2 mm
    for part, sign in ((1, 1), (2, -1)):
        tip = ref.vertices[ref.vertex_part == part]
        tip = tip[sign * tip[:, 1] > 0.98 * np.max(sign * tip[:, 1])]
        assert np.median(distance_to_mesh(tip, res.mesh)) < 0.002
    truth = [d.to_json() for d in damages]
    fm = evaluate_findings(res.findings, truth, 0.01 * span)
    assert not fm.missed and not fm.false, res.findings
    assert max(fm.position_errors_m) < 0.01 * span
    for (fi, did), err in zip(fm.matched, fm.depth_errors_mm):
        t = next(d for d in truth if d["id"] == did)
        assert abs(err) <= 0.25 * abs(1000 * t["depth_m"]), (res.findings[fi], t)
        assert res.findings[fi]["part"] == t["part"]
    written = write_meshes(res.mesh, tmp_path)
    assert len(read_ply(written["ply"]).faces) == len(res.mesh.faces) and written["glb"].stat().st_size > 10_000
    assert {"left_wing", "right_wing", "fuselage", "tail"} <= set(written)


def test_undamaged_aircraft_gives_no_finding(aircraft):
    ref, _, _ = aircraft
    cloud = _cloud(ref, 250_000, 0.0003, 1)
    mesh, _ = poisson_mesh(cloud)
    res = compare_to_reference(mesh, ref, DeviationConfig(), cloud)
    assert res.findings == [] and res.stats["p90_abs_mm"] < 0.6


@pytest.fixture(scope="module")
def filled_dent(aircraft):
    """A smooth 4 mm dent (radius 35 mm) on the right wing, its points measured (confidence 0.9) or hole fills
    (0.125); for each, the mesh and the comparison with and without ``measured_only``:
    ``(centre, cloud, {conf: mesh}, {(conf, measured_only): DeviationResult})``."""
    ref, _, _ = aircraft
    cloud = _cloud(ref, 150_000, 0.0003, 5)
    wing = np.nonzero(cloud.parts == 2)[0]
    centre = cloud.points[wing[np.argmin(np.abs(cloud.points[wing, 1] + 0.25 * PARAMS.span_m))]]
    r = np.linalg.norm(cloud.points - centre, axis=1) / 0.035
    patch = r < 1
    cloud.points[patch] -= (0.004 * (1 - r[patch] ** 2) ** 2)[:, None] * cloud.normals[patch]   # a smooth dent
    meshes, results = {}, {}
    for conf in (0.9, 0.125):
        cloud.confidence[patch] = conf
        meshes[conf], _ = poisson_mesh(cloud)
        for only in (False, True):
            results[conf, only] = compare_to_reference(meshes[conf], ref, DeviationConfig(measured_only=only), cloud)
    return centre, cloud, meshes, results


def test_interpolated_points_lower_a_findings_confidence(filled_dent):
    """A smooth 4 mm dent in the dense cloud is a confident finding when its points were measured; when they are
    hole fills (confidence under measured_confidence) it is still reported without measured_only, at the depth
    the fills give, but its confidence says that stereo did not measure it."""
    centre, _, _, results = filled_dent
    found = {conf: results[conf, False].findings for conf in (0.9, 0.125)}
    print(found)
    for conf in found:
        assert len(found[conf]) == 1 and found[conf][0]["kind"] == "dent" and found[conf][0]["part"] == "right_wing"
        assert -5.0 < found[conf][0]["depth_mm"] < -2.5   # smoothed by the 5 mm support and Poisson
        assert np.linalg.norm(found[conf][0]["center_m"] - centre) < 0.01
    assert found[0.9][0]["measured_share"] == 1.0 and found[0.9][0]["confidence"] > 0.9
    assert found[0.125][0]["measured_share"] < 0.3 and found[0.125][0]["confidence"] < 0.3


def test_measured_only_assesses_only_what_stereo_measured(aircraft, filled_dent):
    """With measured_only a dent the fills carry (their confidence under measured_confidence) is no finding and its
    vertices are not assessed, while a measured one is found at the same depth as without."""
    ref, _, _ = aircraft
    centre, cloud, meshes, results = filled_dent
    both, only = results[0.9, False], results[0.9, True]
    assert len(both.findings) == len(only.findings) == 1
    assert abs(both.findings[0]["depth_mm"] - only.findings[0]["depth_mm"]) < 0.2
    assert both.stats["measured_vertices"] == only.stats["measured_vertices"]
    both, only = results[0.125, False], results[0.125, True]
    assert len(both.findings) == 1 and only.findings == []
    # the dent's ~3,800 mm2 (r 35 mm) is left unassessed, the rest of the aircraft is not
    lost = both.stats["measured_vertices"] - only.stats["measured_vertices"]
    assert 0 < lost < 0.05 * both.stats["measured_vertices"]
    hit = np.linalg.norm(only.mesh.vertices - centre, axis=1) < 0.02
    assert np.isnan(only.deviation_m[hit]).mean() > 0.9
    with pytest.raises(DeviationError, match="no measured point"):
        c = LabelledCloud(cloud.points, cloud.colors, cloud.normals, cloud.parts, cloud.views,
                          np.full(len(cloud), 0.125, np.float32))
        compare_to_reference(meshes[0.125], ref, DeviationConfig(measured_only=True), c)


def test_bad_input_becomes_a_report_error(aircraft, tmp_path):
    ref, _, damaged = aircraft
    with pytest.raises(SurfaceError, match="at least"):
        poisson_mesh(LabelledCloud(np.zeros((10, 3))))
    # a reference that is not this aircraft (a small box far away): no overlap after alignment
    box = LabelledMesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * 0.05 + 5.0,
                       np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]), np.zeros(4, np.uint8))
    cloud = _cloud(damaged, 60_000, 0.0003, 2)
    mesh, _ = poisson_mesh(cloud)
    with pytest.raises(DeviationError, match="does not overlap"):
        compare_to_reference(mesh, box, DeviationConfig(alignment="none"), cloud)
    report = Report("test")
    res = inspect_cloud(cloud, tmp_path / "a", report, box, dev_cfg=DeviationConfig(alignment="none"))
    assert res["mesh"] is not None and res["findings"] == []
    assert [e["stage"] for e in report.errors] == ["alignment"]
    empty = Report("empty")
    inspect_cloud(LabelledCloud(np.zeros((0, 3))), tmp_path / "b", empty, ref)
    paths = empty.write(tmp_path / "b")
    doc = json.loads(paths["json"].read_text())
    assert doc["findings"] == [] and "empty" in doc["errors"][0]["message"]
    assert "dense cloud is empty" in paths["html"].read_text()


def test_report_json_schema_and_self_contained_html(aircraft, tmp_path):
    ref, _, damaged = aircraft
    cloud = _cloud(damaged, 120_000, 0.0003, 3)
    report = Report("sim-1")
    report.add_section("poses", {"registered": 10})
    res = inspect_cloud(cloud, tmp_path, report, ref)
    paths = report.write(tmp_path)
    doc = json.loads(paths["json"].read_text())
    import jsonschema

    from wing_inspection.core.report import SCHEMA_PATH

    jsonschema.validate(doc, json.loads(SCHEMA_PATH.read_text()))
    assert doc["schema_version"] == "1.1" and doc["aircraft_id"] == "sim-1" and doc["frame"] == "aircraft"
    # the detectability map: every part assessed where the cloud covers it, the dents of 20 mm to a few mm
    det = doc["sections"]["detectability"]
    for part in ("left_wing", "right_wing", "fuselage", "tail"):
        s = det["parts"][part]["r20mm"]
        assert s["not_assessed"] < 0.5 and 1.0 < s["median_mm"] < 4.0, (part, s)
    assert (tmp_path / det["file"]).is_file() and len(det["cells"]) > 50
    assert len(doc["findings"]) == len(res["findings"]) >= 3
    for f in doc["findings"]:
        assert {"part", "center_m", "depth_mm", "area_mm2", "extent_mm", "confidence", "kind"} <= set(f)
        assert len(f["center_m"]) == 3 and f["kind"] in ("dent", "bump", "paint") and 0 <= f["confidence"] <= 1
    html = paths["html"].read_text()
    n_figs = sum(len(v) for v in doc["figures"].values())
    assert n_figs >= 7 and html.count("data:image/png;base64,") == n_figs
    assert all((tmp_path / f["file"]).is_file() for v in doc["figures"].values() for f in v)


def test_an_elongated_departure_is_listed_apart_from_the_findings(aircraft):
    """Stereo errors on an aircraft lie along lines (the fuselage spine, silhouettes, highlight stripes): with
    ``min_compactness`` 0.6, a 4 mm deep groove 16 mm wide and 160 mm long on top of the fuselage is listed as an
    elongated deviation, not a finding, while a round 4 mm dent on the wing is a finding; with 0 both are
    findings; the default (0.35) keeps the dent a finding."""
    ref, _, _ = aircraft
    cloud = _cloud(ref, 150_000, 0.0003, 7)
    centre = _press_dent(cloud, 0.3, 0.03, 0.004, upper_wing_only=False)
    p, n = cloud.points, cloud.normals
    top = (cloud.parts == 3) & (n[:, 2] > 0.8)
    x0 = float(np.median(p[top, 0]))
    across, along = np.abs(p[:, 1]) / 0.008, np.abs(p[:, 0] - x0) / 0.08
    groove = top & (across < 1) & (along < 1)
    p[groove] -= (0.004 * np.cos(0.5 * np.pi * across[groove]) ** 2
                  * np.clip(3 * (1 - along[groove]), 0, 1))[:, None] * n[groove]
    mesh, _ = poisson_mesh(cloud)
    res = compare_to_reference(mesh, ref, DeviationConfig(min_compactness=0.6), cloud)
    print(res.findings, res.elongated)
    assert len(res.findings) == 1 and res.findings[0]["part"] == "right_wing" and res.findings[0]["kind"] == "dent"
    assert np.linalg.norm(res.findings[0]["center_m"] - centre) < 0.01 and res.findings[0]["compactness"] > 0.8
    assert len(res.elongated) == 1 and res.elongated[0]["part"] == "fuselage" and res.elongated[0]["kind"] == "dent"
    assert res.elongated[0]["compactness"] < 0.5 and res.elongated[0]["extent_mm"] > 100
    assert res.stats["elongated_regions"] == 1
    every = compare_to_reference(mesh, ref, DeviationConfig(min_compactness=0.0), cloud)
    assert sorted(f["part"] for f in every.findings) == ["fuselage", "right_wing"] and not every.elongated
    default = compare_to_reference(mesh, ref, DeviationConfig(), cloud)
    print(default.findings, default.elongated)
    assert [f["part"] for f in default.findings if f["kind"] == "dent" and f["compactness"] > 0.8] == ["right_wing"]


def test_the_baseline_judges_a_dent_against_the_surrounding_skin(aircraft):
    """A reconstruction whose wings are bent against the reference (tips 6 mm up: a wing's flex, or pose drift)
    with a 3 mm dent (radius 25 mm) on the right wing at 60 % of the half span: against the reference as aligned
    the dent carries the bend under it (mis-sized by over 15 %) and the bend itself departs beyond the tolerance;
    with ``baseline_radius_mm`` 80 the dent, measured against the skin around it as a dent gauge does, is sized
    within 20 % and nothing else departs inboard of 80 % of the half span. Outboard of that the median's ball is
    one-sided and lags the bend (the tips keep findings: a known limit of the option, off by default)."""
    ref, _, _ = aircraft
    cloud = _cloud(ref, 200_000, 0.0003, 11)
    p, _n = cloud.points, cloud.normals
    half = 0.5 * PARAMS.span_m
    wings = np.isin(cloud.parts, (1, 2))
    p[wings, 2] += 0.006 * (np.abs(p[wings, 1]) / half) ** 2
    centre = _press_dent(cloud, 0.3, 0.025, 0.003)
    mesh, _ = poisson_mesh(cloud)
    plain = compare_to_reference(mesh, ref, DeviationConfig(baseline_radius_mm=0), cloud)
    local = compare_to_reference(mesh, ref, DeviationConfig(baseline_radius_mm=80), cloud)
    print(plain.findings, local.findings, local.elongated)

    def near(res):
        return [f for f in res.findings if np.linalg.norm(np.array(f["center_m"]) - centre) < 0.01]

    def inboard(res):
        return [f for f in res.findings + res.elongated if abs(f["center_m"][1]) < 0.8 * half]

    assert len(inboard(plain)) > len(near(plain)), "the bend alone departs beyond the tolerance"
    assert not near(plain) or abs(near(plain)[0]["depth_mm"] + 3.0) > 0.45, "on the bent wing the dent is mis-sized"
    assert len(near(local)) == 1 and near(local)[0]["kind"] == "dent" and near(local)[0]["part"] == "right_wing"
    assert abs(near(local)[0]["depth_mm"] + 3.0) < 0.6, near(local)
    assert inboard(local) == near(local)
    assert local.stats["baseline_p90_abs_mm"] > 1.0 and "baseline_radius_mm" not in plain.stats   # reported



def test_a_wide_dent_is_sized_against_the_skin_beside_it(aircraft):
    """A dent wide for the baseline (radius 70 mm, 6 mm deep, on a wing chord of ~140 mm, baseline radius 80 mm)
    fills most of its own baseline's ball, so one plain median sinks into it and the dent reads shallow (5.07 mm
    when written) and off-centre; with ``baseline_passes`` 3 (default 1: see its help) each pass leaves the
    candidate damage out of the next median, and the dent is found once, centred within 1 % of the span and
    sized within 10 % (5.70 mm)."""
    ref, _, _ = aircraft
    cloud = _cloud(ref, 200_000, 0.0003, 13)
    centre = _press_dent(cloud, 0.15, 0.07, 0.006)
    mesh, _ = poisson_mesh(cloud)

    def near(cfg):
        res = compare_to_reference(mesh, ref, cfg, cloud)
        print(cfg.baseline_passes, res.findings, res.elongated)
        return [f for f in res.findings if np.linalg.norm(np.array(f["center_m"]) - centre) < 0.07]

    found = near(DeviationConfig(baseline_passes=3))
    assert len(found) == 1 and found[0]["kind"] == "dent" and found[0]["part"] == "right_wing", found
    assert np.linalg.norm(np.array(found[0]["center_m"]) - centre) < 0.01 * PARAMS.span_m, found
    assert abs(found[0]["depth_mm"] + 6.0) < 0.6, found
    one_pass = near(DeviationConfig(baseline_passes=1))
    assert len(one_pass) == 1 and one_pass[0]["depth_mm"] > found[0]["depth_mm"] + 0.4, one_pass


def test_skin_measured_worse_than_the_rest_needs_a_deeper_departure(aircraft):
    """Where the surface is rough (a nose cone or a marking that stereo and shading measure worse: here an egg
    crate of +-2 mm, 60 mm period, over a 180 mm patch of the right wing), the whole field's tolerance makes findings of the
    roughness (11 when written); the local noise (``local_noise_radius_mm``) raises the tolerance there (2 left,
    at the patch's rim where the 80 mm ball is half quiet skin), and a 3 mm dent on quiet skin is still found."""
    ref, _, _ = aircraft
    cloud = _cloud(ref, 200_000, 0.0003, 21)
    centre = _press_dent(cloud, 0.15, 0.03, 0.003)
    p, n = cloud.points, cloud.normals
    top = np.nonzero((cloud.parts == 2) & (n[:, 2] > 0.9))[0]
    rough_c = p[top[np.argmin(np.abs(p[top, 1] + 0.36) + np.abs(p[top, 0] - np.median(p[top, 0])))]]
    patch = (cloud.parts == 2) & (n[:, 2] > 0.5) & (np.linalg.norm(p - rough_c, axis=1) < 0.09)
    q = p[patch] - rough_c
    crate = 0.002 * np.sin(2 * np.pi * q[:, 0] / 0.06) * np.sin(2 * np.pi * q[:, 1] / 0.06)
    p[patch] += crate[:, None] * n[patch]
    mesh, _ = poisson_mesh(cloud)

    def split(cfg):
        res = compare_to_reference(mesh, ref, cfg, cloud)
        rough = [f for f in res.findings if np.linalg.norm(np.array(f["center_m"]) - rough_c) < 0.1]
        dent = [f for f in res.findings if np.linalg.norm(np.array(f["center_m"]) - centre) < 0.02]
        return rough, dent, res

    rough_whole, dent, _ = split(DeviationConfig(local_noise_radius_mm=0))
    rough, dent_local, res = split(DeviationConfig(local_noise_radius_mm=80, local_noise_rings=0))
    assert len(rough_whole) >= 3 and len(dent) == 1, rough_whole      # the roughness reads as damage
    assert len(rough) <= len(rough_whole) // 3, rough                   # most of it no longer does
    assert len(dent_local) == 1 and abs(dent_local[0]["depth_mm"] + 3.0) < 0.6, dent_local
    assert res.tolerance_m is not None and res.stats["local_tolerance_median_mm"] == pytest.approx(1.2, abs=0.05)


def test_the_same_cloud_gives_the_same_mesh_every_time(aircraft):
    """Poisson meshing is deterministic: the findings of a report do not change between two runs on one cloud
    (multi-threaded, Open3D's solve differed by a face or two per run)."""
    ref, _, damaged = aircraft
    cloud = _cloud(damaged, 120_000, 0.0003, 3)
    meshes = [poisson_mesh(cloud)[0] for _ in range(3)]
    for m in meshes[1:]:
        assert np.array_equal(m.vertices, meshes[0].vertices) and np.array_equal(m.faces, meshes[0].faces)


def test_point_to_point_noise_raises_the_tolerance_where_it_is_and_a_wide_dent_is_still_found(aircraft):
    """A patch of skin measured badly from point to point (a marking, a tip: a jumble of +-2.5 mm bumps of 6 mm
    over 140 mm of the right wing, on skin whose error everywhere is ~0.25 mm of waves 10-25 mm long) makes
    findings under the whole field's tolerance; with the local noise measured
    on what varies from ring to ring (``local_noise_rings``) the tolerance rises there, while a wide smooth dent
    (6 mm, radius 60 mm: as wide as the noise ball, which the deviation's own spread would take for noise) and a
    3 mm dent of radius 30 mm on quiet skin are found at their depths."""
    ref, _, _ = aircraft
    cloud = _cloud(ref, 200_000, 0.0003, 23)
    # stereo's error is not white: 24 random waves of 10-25 mm over the whole skin, ~0.25 mm sigma
    rng = np.random.default_rng(4)
    k = rng.normal(size=(24, 3))
    k *= (2 * np.pi / rng.uniform(0.010, 0.025, 24) / np.linalg.norm(k, axis=1))[:, None]
    waves = 0.0001 * np.sin(cloud.points @ k.T + rng.uniform(0, 2 * np.pi, 24)).sum(1)
    cloud.points[:] += waves[:, None] * cloud.normals
    wide = _press_dent(cloud, 0.13, 0.06, 0.006)
    small = _press_dent(cloud, 0.25, 0.03, 0.003)
    p, n = cloud.points, cloud.normals
    top = np.nonzero((cloud.parts == 2) & (n[:, 2] > 0.9))[0]
    rough_c = p[top[np.argmin(np.abs(p[top, 1] + 0.40) + np.abs(p[top, 0] - np.median(p[top, 0])))]]
    patch = np.flatnonzero((cloud.parts == 2) & (n[:, 2] > 0.5) & (np.linalg.norm(p - rough_c, axis=1) < 0.07))
    bumps = p[rng.choice(patch, 300, replace=False)]
    heights = rng.normal(0, 0.0025, len(bumps))
    field_ = np.zeros(len(patch))
    for b, h in zip(bumps, heights, strict=True):
        r = np.linalg.norm(p[patch] - b, axis=1) / 0.006
        field_ += np.where(r < 1, h * (1 - r ** 2) ** 2, 0.0)
    p[patch] += field_[:, None] * n[patch]
    mesh, _ = poisson_mesh(cloud)

    def split(cfg):
        res = compare_to_reference(mesh, ref, cfg, cloud)
        near = lambda c, d: [f for f in res.findings if np.linalg.norm(np.array(f["center_m"]) - c) < d]  # noqa: E731
        return near(rough_c, 0.09), near(wide, 0.03), near(small, 0.02), res

    rough_whole, wide_whole, small_whole, _ = split(DeviationConfig(local_noise_radius_mm=0))
    rough, wide_f, small_f, res = split(DeviationConfig(local_noise_radius_mm=80, local_noise_rings=4))
    print(len(rough_whole), rough, wide_f, small_f, res.stats["noise_sigma_mm"], res.stats["local_tolerance_median_mm"])
    assert len(rough_whole) >= 3 and len(wide_whole) == 1 and len(small_whole) == 1, rough_whole
    assert len(rough) <= len(rough_whole) // 3, rough
    assert len(wide_f) == 1 and abs(wide_f[0]["depth_mm"] + 6.0) < 1.0, wide_f
    assert len(small_f) == 1 and abs(small_f[0]["depth_mm"] + 3.0) < 0.6, small_f
    assert 0.2 < res.stats["noise_sigma_mm"] < 0.5 and res.stats["local_tolerance_median_mm"] < 1.5, res.stats
