"""The photometric stage of module 5 on shading computed from known geometry, and the detectability map."""

from __future__ import annotations

import numpy as np
import pytest

from wing_inspection.core.dense.photometric import fit_shading, integrate_normals
from wing_inspection.core.detectability import DetectabilityConfig, detectability_map, required_depth_mm
from wing_inspection.core.parts import Part
from wing_inspection.sim.aircraft import AircraftParams, build_aircraft, dent_profile

DEPTH, RADIUS = 0.003, 0.03


def _dented_patch(n: int = 61, half: float = 0.09):
    """A flat 180 mm patch at z = 0 with a dent of DEPTH, RADIUS at its centre: samples, true normals."""
    x, y = np.meshgrid(np.linspace(-half, half, n), np.linspace(-half, half, n))
    r = np.hypot(x, y)
    z = -DEPTH * dent_profile(r, RADIUS)
    pts = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    gy, gx = np.gradient(z, y[:, 0], x[0])
    normals = np.stack([-gx.ravel(), -gy.ravel(), np.ones(n * n)], 1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return pts, normals


def _shading(pts, normals, lamp_on: bool, rng):
    """Intensities of the patch under a ring light at each of 30 camera centres over it (1 m away), with an
    ambient offset, albedo grime and 0.5 % noise; also the lamp directions, irradiance and view directions."""
    az = np.linspace(0, 2 * np.pi, 10, endpoint=False)
    cams = [np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)]) for e in np.radians([45, 28, 62]) for a in az]
    albedo = 0.6 * (1 + 0.05 * np.sin(pts[:, 0] / 0.02) * np.cos(pts[:, 1] / 0.03))
    I, L, E = [], [], []
    for c in cams:
        to_l = c - pts
        d = np.linalg.norm(to_l, axis=1)
        l = to_l / d[:, None]
        lit = np.clip(np.einsum("nd,nd->n", normals, l), 0, None) / d ** 2 if lamp_on else 0.0
        val = albedo * (0.25 + 0.8 * lit)
        I.append(val * (1 + 0.005 * rng.standard_normal(len(pts))))
        L.append(l)
        E.append(1 / d ** 2)
    L = np.array(L, np.float32)
    return np.array(I, np.float32), L, np.array(E, np.float32), L.copy()


@pytest.mark.parametrize("lamp_on", [True, False])
def test_shading_under_the_lamp_measures_the_dent_that_stereo_carried_over(lamp_on):
    rng = np.random.default_rng(0)
    pts, true_n = _dented_patch()
    I, L, E, Vd = _shading(pts, true_n, lamp_on, rng)
    flat = np.zeros_like(pts)
    flat[:, 2] = 1.0
    stereo = pts.copy()
    stereo[:, 2] = 0.0   # stereo saw no texture: its surface is carried flat over the dent
    fit = fit_shading(I, L, E, Vd, flat, min_views=8, highlight_deg=0.0, max_residual=0.08)
    r = np.hypot(pts[:, 0], pts[:, 1])
    if not lamp_on:
        # without the lamp nothing varies with the view: no sample is measured and the surface stays as stereo made it
        assert fit.ok.mean() < 0.05
        h = integrate_normals(stereo, flat, fit.normal, fit.ok, np.full(len(pts), 0.01))
        assert np.abs(h).max() < 1e-4
        return
    assert fit.ok.mean() > 0.95
    ang = np.degrees(np.arccos(np.clip(np.einsum("nd,nd->n", fit.normal[fit.ok], true_n[fit.ok]), -1, 1)))
    assert np.median(ang) < 0.5                                      # normals to half a degree
    anchor = np.where(r > 2 * RADIUS, 0.1, 0.01)                       # stereo holds the rim of the patch
    h = integrate_normals(stereo, flat, fit.normal, fit.ok, anchor)
    centre = h[r < 0.2 * RADIUS].mean()
    assert -1.15 * DEPTH < centre < -0.7 * DEPTH                       # the dent comes back, 70 .. 115 % deep
    assert np.abs(h[r > 1.5 * RADIUS] - np.median(h[r > 1.5 * RADIUS])).max() < 0.25 * DEPTH   # flat skin stays flat
    truth = -DEPTH * dent_profile(r, RADIUS)
    assert np.sqrt(np.mean((h - np.median(h[r > 1.5 * RADIUS]) - truth) ** 2)) < 0.15 * DEPTH


def test_the_fit_leaves_out_the_lamps_highlight():
    rng = np.random.default_rng(1)
    pts, true_n = _dented_patch(31)
    I, L, E, Vd = _shading(pts, true_n, True, rng)
    # a highlight where a lamp direction lies near the normal: the brightest views of a ring light
    cosang = np.einsum("vnd,nd->vn", L, true_n)
    I = I + np.where(cosang > np.cos(np.radians(30)), 0.5, 0.0).astype(np.float32)
    flat = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    plain = fit_shading(I, L, E, Vd, flat, 8, highlight_deg=0.0, max_residual=1.0)
    kept = fit_shading(I, L, E, Vd, flat, 8, highlight_deg=32.0, max_residual=0.08)
    err = lambda f: np.median(np.degrees(np.arccos(np.clip(np.einsum("nd,nd->n", np.nan_to_num(f.normal), true_n), -1, 1))))
    assert kept.ok.mean() > 0.9
    assert err(kept) < 1.0 < err(plain)


@pytest.fixture(scope="module")
def reference():
    return build_aircraft(AircraftParams(edge_length=1 / 90))


def test_detectability_map_follows_the_measured_noise_and_says_where_nothing_was_assessed(reference):
    rng = np.random.default_rng(2)
    n = reference.vertex_normals()
    wing = np.isin(reference.vertex_part, [int(Part.LEFT_WING), int(Part.RIGHT_WING)])
    upper = wing & (n[:, 2] > 0.5)
    sigma = np.where(reference.vertices[:, 1] > 0, 0.0002, 0.0006)   # the left wing measured 3x better
    dev = np.where(upper, sigma * rng.standard_normal(len(n)), np.nan)
    cfg = DetectabilityConfig()
    dmap = detectability_map(reference, reference, dev, 0.0012, 0.0002, 150.0, None, cfg)
    m = dmap.mdd_mm[20.0]
    assert np.all(np.isnan(m[wing & (n[:, 2] < -0.5)]))               # the lower skin: not assessed
    assert np.all(np.isnan(m[reference.vertex_part == int(Part.FUSELAGE)]))
    left = upper & (reference.vertices[:, 1] > 0.05)
    right = upper & (reference.vertices[:, 1] < -0.05)
    lv, rv = np.nanmedian(m[left]), np.nanmedian(m[right])
    assert lv == pytest.approx(required_depth_mm(1.2, 0.2, 20.0, 150.0, cfg), rel=0.15)
    assert rv == pytest.approx(required_depth_mm(1.2, 0.6, 20.0, 150.0, cfg), rel=0.15)
    assert np.nanmedian(dmap.mdd_mm[35.0][left]) < lv                  # a wider dent of the same depth shows sooner
    s = dmap.summary["left_wing"]["r20mm"]
    assert 0.35 < s["not_assessed"] < 0.75 and s["le_3mm"] > 0.2 and s["le_2mm"] == 0.0
    assert dmap.summary["fuselage"]["r20mm"]["not_assessed"] == 1.0
    assert all(c["mdd_mm"]["20"] is None for c in dmap.cells if c["part"] == "fuselage")
    # the map at a place: the upper skin's value, and None below the same wing
    p = reference.vertices[np.flatnonzero(left)[0]]
    assert dmap.at(p, reference, 20.0, np.array([0, 0, 1.0])) is not None
    assert dmap.at(p, reference, 20.0, np.array([0, 0, -1.0])) is None


def test_the_lamp_brings_back_a_dent_on_plain_skin_in_a_rendered_flight():
    """Module 5 on a simulated flight with the drones' lamp (truth poses): stereo carries the skin over a dent
    in a plain panel; the photometric step measures it."""
    from wing_inspection.core.dense import DenseConfig, PhotometricConfig, dense_reconstruct, prepare_view
    from wing_inspection.core.dense.photometric import refine_with_lamp
    from wing_inspection.core.geometry import sample_surface, signed_distance
    from wing_inspection.sim.aircraft import DamageSpec, apply_geometric_damage
    from wing_inspection.sim.flight import SimConfig, build_flight_scene, render_flight

    dent = DamageSpec("dent", Part.LEFT_WING, 0.62, 0.5, radius_m=0.032, depth_m=0.004)
    cfg = SimConfig.from_preset("demo", seed=6, drones=1, images_per_drone=24, width=480, height=360,
                                damage=(dent,), drone_light=True)
    scene, ref, damages = build_flight_scene(cfg)
    fl = render_flight(cfg, scene)
    views = [prepare_view(f.image_id, r.rgb, cam, f.cam_from_world, r.part) for f, cam, r in fl]
    sparse, _ = sample_surface(apply_geometric_damage(ref, damages), 2000, np.random.default_rng(0))
    res = dense_reconstruct(views, sparse, DenseConfig(threads=2))
    lit, stats = refine_with_lamp(res.cloud, views, res.depth_maps, PhotometricConfig(photometric=True), res.voxel_m)
    d = damages[0]
    for cloud in (res.cloud, lit):
        assert len(cloud) == len(res.cloud)
    rel = lit.points - d.center_m
    r = np.linalg.norm(rel - np.outer(rel @ d.normal, d.normal), axis=1)
    near_top = (lit.parts == int(Part.LEFT_WING)) & (np.abs(rel @ d.normal) < 0.015)
    core = near_top & (r < 0.3 * d.radius_m)
    ring = (lit.parts == int(Part.LEFT_WING)) & (r > 1.6 * d.radius_m) & (r < 3 * d.radius_m) & (np.abs(rel @ d.normal) < 0.02)
    before = signed_distance(res.cloud.points, ref)[0]
    after = signed_distance(lit.points, ref)[0]
    measured_before = res.cloud.confidence >= 0.3
    print(f"stats {stats}; dent core: before {1000 * np.median(before[core]):.2f} mm "
          f"({measured_before[core].mean():.2f} measured), after {1000 * np.median(after[core]):.2f} mm; "
          f"skin around it: {1000 * np.median(np.abs(before[ring])):.2f} -> {1000 * np.median(np.abs(after[ring])):.2f} mm")
    assert stats["measured_share"] > 0.6
    assert core.sum() > 30 and np.median(after[core]) < -0.55 * d.depth_m             # the dent, measured
    assert np.median(after[core]) < np.median(before[core]) - 0.2 * d.depth_m         # deeper than stereo had it
    assert (lit.confidence[core] >= 0.3).mean() > 0.8                                   # and counted as measured
    assert np.median(np.abs(after[ring])) < np.median(np.abs(before[ring])) + 0.0002    # the skin around stays put
    # the masks' visual hull lies outside the skin: shading sampled on it agrees with where it was sampled, and
    # its points stay fills
    from wing_inspection.core.dense.hull import HULL_CONFIDENCE

    hull = np.isclose(res.cloud.confidence, HULL_CONFIDENCE * DenseConfig().min_ncc)
    assert hull.sum() > 50 and np.all(lit.confidence[hull] < 0.3)


def test_shaded_samples_beside_a_gap_of_the_fit_are_not_counted_as_measured():
    """Heights from the shading are integrated, so they rest on what surrounds them: samples within the coverage
    radius of a patch that neither the shading nor stereo measured (a 30 mm gap) get a low share, those on a
    fully covered panel 1."""
    from wing_inspection.core.dense.photometric import coverage_share

    pts, _ = _dented_patch(n=61, half=0.09)                # 3 mm spacing
    gap = np.hypot(pts[:, 0] - 0.04, pts[:, 1]) < 0.015
    share = coverage_share(pts, ~gap, radius=0.02)
    d = np.hypot(pts[:, 0] - 0.04, pts[:, 1])
    assert share[(d > 0.015) & (d < 0.02)].max() < 0.85          # at the gap's rim
    assert np.all(share[d > 0.04] == 1.0)                        # clear of it
    assert np.all(coverage_share(pts, np.zeros(len(pts), bool), 0.02) == 0.0)
