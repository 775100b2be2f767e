"""The mesh stage's repair and cleanup sequence: junk removed, small holes closed, needle tips moved back."""
from __future__ import annotations


import numpy as np
import open3d as o3d
import pytest

from stages.mesh import clean_mesh
from stages.mesh.export import mesh_measures
from tests.stages.mesh.meshes import box_with_hole, plane, sphere


def test_cleanup_removes_junk_and_closes_small_holes():
    v, f = sphere(1.0, 30)
    hole = np.nonzero((f == np.argmax(v[:, 2])).any(1))[0]  # the fan around the north pole
    f_holed = np.delete(f, hole, 0)
    speck_v, speck_f = sphere(0.01, 4, (3, 0, 0))  # a floater
    verts = np.concatenate([v, speck_v])
    faces = np.concatenate([f_holed, f_holed[:10], speck_f + len(v)])  # with duplicate faces
    assert not mesh_measures(verts, faces)["watertight"]

    from dataclasses import replace

    from pipeline.config import MeshConfig

    Cfg = MeshConfig(min_component_fraction=0.02, max_hole_edges=100, smooth_steps=0, max_faces=0)

    cv, cf, cc, steps = clean_mesh(verts, faces, np.full_like(verts, 0.5), Cfg)
    m = mesh_measures(cv, cf)
    assert m["watertight"] and m["components"] == 1 and m["edge_manifold"], m
    assert steps["faces_added_closing_holes"] > 0
    assert m["volume"] == pytest.approx(4 / 3 * np.pi, rel=0.03)

    Small = replace(Cfg, max_faces=500)
    dv, df, _, steps = clean_mesh(verts, faces, np.full_like(verts, 0.5), Small)
    assert len(df) <= 500 and mesh_measures(dv, df)["watertight"]  # decimation ran after hole closing


def test_a_needle_tip_and_a_pit_are_moved_back_and_nothing_else_moves():
    """Robovision 12_12_50's CAD max deviation was one needle tip (0.22 mm on 0.24 mm edges, its angles
    summing to 124 deg). On the box with a hole, one vertex pulled out and one pushed in two cells:
    both back on the face to 0.05 cell, every other vertex bit-identical (the bevelled edges and
    corners too, and the vertices marching cubes repeats there). A sharp box's corners (270 deg) and an open sheet's rim (90-180 deg) are left alone."""
    from stages.mesh.repair import despike, vertex_angle_sums

    v, f, sdf = box_with_hole()
    top = np.nonzero((np.abs(v[:, 2] - 20) < 1e-6) & (np.abs(v[:, 0] - 8) < 0.6) & (np.abs(v[:, 1] - 6) < 0.6))[0][0]
    side = np.nonzero((np.abs(v[:, 1]) < 1e-6) & (np.abs(v[:, 0] - 50) < 0.6) & (np.abs(v[:, 2] - 10) < 0.6))[0][0]
    spiky = v.copy()
    spiky[top, 2] += 2.0
    spiky[side, 1] += 2.0  # into the box: a pit
    angles = vertex_angle_sums(spiky, f)
    assert angles[top] < 180 and angles[side] < 180 and np.sort(angles)[2] > 180
    out, info = despike(spiky, f, 180.0)
    assert info["vertices_moved"] == 2 and info["rounds"] == 1 and info["max_move"] == pytest.approx(2.0, abs=0.3)
    assert abs(sdf(out[[top, side]])).max() < 0.05
    others = np.setdiff1d(np.arange(len(v)), [top, side])
    assert np.array_equal(out[others], v[others])

    box = o3d.geometry.TriangleMesh.create_box(30, 20, 10).subdivide_midpoint(3)
    vb, fb = np.asarray(box.vertices), np.asarray(box.triangles)
    assert vertex_angle_sums(vb, fb).min() == pytest.approx(270.0)
    assert despike(vb, fb, 180.0)[1]["vertices_moved"] == 0
    vp, fp = plane()
    assert vertex_angle_sums(vp, fp).min() == pytest.approx(90.0)
    assert despike(vp, fp, 180.0)[1]["vertices_moved"] == 0
