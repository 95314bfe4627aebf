"""Module 6's building blocks on meshes whose answers are known: signed distance, connected regions, vertex
areas, the local baseline a dent is judged against, and the edge zone that is not assessed."""

from __future__ import annotations

import numpy as np
import pytest

from wing_inspection.core.deviation import edge_zone, find_regions, local_baseline, vertex_areas
from wing_inspection.core.geometry import signed_distance
from wing_inspection.core.mesh import LabelledMesh


def _plate(n: int = 61, size: float = 0.6, part: int = 2, z=None) -> LabelledMesh:
    """An n x n vertex grid over [-size/2, size/2]^2 (z = 0, or ``z(x, y)``), normals +z, one part."""
    xs = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(xs, xs)
    Z = np.zeros_like(X) if z is None else z(X, Y)
    V = np.c_[X.ravel(), Y.ravel(), Z.ravel()]
    k = np.arange(n * n).reshape(n, n)
    a, b, c, d = k[:-1, :-1].ravel(), k[:-1, 1:].ravel(), k[1:, :-1].ravel(), k[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    return LabelledMesh(V, F, np.full(len(F), part, np.uint8))


def test_signed_distance_is_negative_into_the_skin_and_exact_on_a_plane():
    plate = _plate()
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.2, 0.2, (50, 2)), rng.uniform(-0.01, 0.01, 50)]
    d, face = signed_distance(pts, plate)
    np.testing.assert_allclose(d, pts[:, 2], atol=1e-6)
    assert np.all(face >= 0) and np.all(face < len(plate.faces))


def test_vertex_areas_add_up_to_the_surface_area():
    plate = _plate(size=0.6)
    assert vertex_areas(plate).sum() == pytest.approx(0.36, rel=1e-9)
    assert vertex_areas(plate).min() > 0


def test_regions_are_the_connected_flagged_patches():
    plate = _plate()
    V = plate.vertices
    flag = (np.linalg.norm(V[:, :2] - [0.1, 0.1], axis=1) < 0.04) | (np.linalg.norm(V[:, :2] + [0.15, 0.0], axis=1) < 0.03)
    regions = find_regions(plate, flag)
    assert len(regions) == 2 and sum(len(r) for r in regions) == flag.sum()
    assert find_regions(plate, np.zeros(len(V), bool)) == []


def test_the_local_baseline_follows_a_slow_bend_and_leaves_a_dent_standing_out():
    """A 2 mm bow over the plate (a reconstruction's bending) plus a 3 mm dent of radius 25 mm: the deviation less
    its baseline (radius 80 mm) keeps the dent at ~3 mm and the bow near zero."""
    plate = _plate(n=121)
    V = plate.vertices
    bow = 0.002 * (V[:, 0] / 0.3) ** 2
    r = np.linalg.norm(V[:, :2] - [0.05, -0.05], axis=1) / 0.025
    dent = np.where(r < 1, -0.003 * (1 - r**2) ** 2, 0.0)
    dev = bow + dent
    base = local_baseline(plate, dev, 0.08)
    rel = dev - base
    centre = np.argmin(r)
    assert rel[centre] == pytest.approx(-0.003, abs=0.0004)
    far = (r > 2) & (np.abs(V[:, 0]) < 0.2) & (np.abs(V[:, 1]) < 0.2)
    assert np.max(np.abs(rel[far])) < 0.0002 and np.max(np.abs(dev[far])) > 0.0008
    # without assessed vertices there is no baseline
    assert np.all(np.isnan(local_baseline(plate, np.full(len(V), np.nan), 0.08)))


def test_edges_and_junctions_are_left_out_and_the_middle_of_a_panel_is_not():
    """A plate folded down 90 degrees along x = 0.2 (a leading edge) next to a second part across y = 0: the edge
    zone holds the fold and the junction, not the panels' middles."""
    fold = _plate(n=81, z=lambda X, Y: -np.clip(X - 0.2, 0, None) * 100)   # steep past x = 0.2: a turned edge
    left = fold.select(fold.vertices[fold.faces].mean(1)[:, 1] < 0)
    right = fold.select(fold.vertices[fold.faces].mean(1)[:, 1] >= 0)
    right.face_part[:] = 3
    from wing_inspection.core.mesh import concatenate

    ref = concatenate([left, right])
    probe = np.array([[0.2, -0.15, 0.0],      # on the fold
                      [-0.1, 0.0, 0.0],       # on the junction between the parts
                      [-0.1, -0.15, 0.0],     # middle of a panel
                      [-0.1, 0.15, 0.0]])     # middle of the other
    zone = edge_zone(ref, probe, margin=0.01, radius=0.02)
    assert zone.tolist() == [True, True, False, False]
    assert not edge_zone(_plate(), probe[2:], margin=0.01).any()
