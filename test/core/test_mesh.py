"""Labelled meshes: geometry on a sphere and a plate, selection and concatenation, the PLY round trip."""

from __future__ import annotations

import numpy as np
import pytest

from wing_inspection.core.mesh import LabelledMesh, MeshError, concatenate, read_ply, write_ply


def _sphere(radius: float = 0.5) -> LabelledMesh:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=30)
    V, F = np.asarray(m.vertices), np.asarray(m.triangles)
    part = np.where(V[F].mean(1)[:, 2] > 0, 3, 4).astype(np.uint8)      # upper half fuselage, lower half tail
    return LabelledMesh(V, F, part, np.full((len(V), 3), 90, np.uint8))


def test_a_spheres_normals_point_outwards_and_its_area_is_4_pi_r2():
    s = _sphere(0.5)
    n = s.vertex_normals()
    radial = s.vertices / np.linalg.norm(s.vertices, axis=1, keepdims=True)
    assert np.min(np.sum(n * radial, axis=1)) > 0.99
    assert np.min(np.sum(s.face_normals() * radial[s.faces].mean(1), axis=1)) > 0.98
    assert s.face_areas().sum() == pytest.approx(4 * np.pi * 0.25, rel=0.01)
    # a vertex on the equator touches both parts and takes the larger label
    eq = np.abs(s.vertices[:, 2]) < 1e-9
    assert set(s.vertex_part[eq]) == {4} and set(s.vertex_part[s.vertices[:, 2] > 0.1]) == {3}


def test_select_reindexes_and_concatenate_offsets_the_faces():
    s = _sphere()
    top = s.select(s.face_part == 3)
    assert len(top.faces) == (s.face_part == 3).sum() and top.faces.max() == len(top.vertices) - 1
    assert np.all(top.vertices[top.faces].mean(1)[:, 2] > 0)
    both = concatenate([top, s.select(s.face_part == 4)])
    assert len(both.faces) == len(s.faces) and len(both.vertices) > len(s.vertices)   # the equator twice
    assert both.face_areas().sum() == pytest.approx(s.face_areas().sum(), rel=1e-12)
    assert both.vertex_colors is not None
    with pytest.raises(MeshError, match="face labels"):
        LabelledMesh(s.vertices, s.faces, s.face_part[:-1])


def test_ply_round_trip_keeps_vertices_faces_parts_and_colours(tmp_path):
    s = _sphere()
    write_ply(tmp_path / "s.ply", s)
    back = read_ply(tmp_path / "s.ply")
    np.testing.assert_allclose(back.vertices, s.vertices, atol=1e-6)       # float32 on disk
    assert np.array_equal(back.faces, s.faces) and np.array_equal(back.face_part, s.face_part)
    assert np.array_equal(back.vertex_colors, s.vertex_colors)
    with pytest.raises(MeshError, match="not found"):
        read_ply(tmp_path / "missing.ply")
