"""The re-extraction as a solid and the crossing-face repair."""
from __future__ import annotations


import numpy as np
import open3d as o3d
import pytest

from stages.mesh.export import export_mesh, mesh_measures
from tests.stages.mesh.meshes import box_with_hole, sphere


def test_two_sheets_pinched_at_one_position_are_cut_apart_and_closed():
    """Two closed boxes touching at a corner, the corner a vertex of each: manifold in memory, but an STL
    reader merges the two corners into one non-manifold vertex (what pymeshlab's own repair of a
    non-manifold vertex leaves too). The check on arrays sees it as the STL check does; the repair cuts
    the faces around it and closes both boxes again: two valid pieces."""
    import pymeshlab as ml

    from stages.mesh.export import solid_check
    from stages.mesh.solid import pinched_face_ids, remove_crossing_faces

    box = o3d.geometry.TriangleMesh.create_box(1, 1, 1).subdivide_midpoint(3)
    v1, f1 = np.asarray(box.vertices), np.asarray(box.triangles)
    v, f = np.concatenate([v1, v1 + 1.0]), np.concatenate([f1, f1 + len(v1)])
    assert mesh_measures(v, f)["vertex_manifold"]
    assert not solid_check(v, f)["vertex_manifold"] and not solid_check(v, f)["valid_solid"]
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
    assert len(pinched_face_ids(ms)) == 9  # the faces around that corner: 6 in one box, 3 in the other
    out = remove_crossing_faces(ms)
    m = ms.current_mesh()
    assert out["pinched_left"] == 0 and solid_check(m.vertex_matrix(), m.face_matrix())["valid_solid"]
    assert mesh_measures(m.vertex_matrix(), m.face_matrix())["components"] == 2


def test_cutting_out_crossing_faces_leaves_the_other_meshes_of_the_set():
    """Two spheres through each other: their crossing band is cut out (fewer crossing faces after), and
    the mesh set still holds the mesh decimate measures its deviation against (this once cleared it)."""
    import pymeshlab as ml

    from stages.mesh.solid import crossing_faces, remove_crossing_faces

    v1, f1 = sphere(20.0, 20)
    v2, f2 = sphere(20.0, 20, (15.0, 0, 0))
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=v1, face_matrix=f1.astype(np.int32)))
    ms.add_mesh(ml.Mesh(vertex_matrix=np.vstack([v1, v2]), face_matrix=np.vstack([f1, f2 + len(v1)]).astype(np.int32)))
    before = crossing_faces(ms)
    out = remove_crossing_faces(ms)
    assert before > 0 and out["faces_removed"] >= before and out["left"] < before
    assert ms.mesh_number() >= 2 and ms.mesh(0).face_number() == len(f1)


def test_solid_remesh_keeps_a_clean_surface_and_makes_crossing_faces_a_valid_solid(tmp_path):
    """A clean sphere comes back on its surface (radial error a small fraction of the cell, volume to
    0.5 %). Two overlapping spheres in one mesh (closed, but their faces cross): the result is the
    boundary of what ray parity calls inside, the two spheres less their lens (2 V - 2 V_lens, the lens
    counted twice), and the STL as a CAD program reads it is a valid solid."""
    from stages.mesh.export import stl_check
    from stages.mesh.solid import remesh_solid

    r, cell = 20.0, 0.5
    v, f = sphere(r, 80)
    vs, fs, cs, info = remesh_solid(v, f, np.full_like(v, 0.5), cell)
    radial = np.abs(np.linalg.norm(vs, axis=1) - r)
    chord = r * (1 - np.cos(np.pi / 80))  # how far the input's faces are inside the true sphere
    assert radial.max() < chord + 0.1 * cell, (radial.max(), chord)
    m = mesh_measures(vs, fs)
    assert m["watertight"] and m["edge_manifold"] and m["components"] == 1
    assert m["volume"] == pytest.approx(mesh_measures(v, f)["volume"], rel=0.005)
    assert info["distance_queries"] < 0.2 * np.prod(info["grid"])  # distances only in the shell
    d = 15.0
    v2, f2 = sphere(r, 80, (d, 0, 0))
    vv, ff = np.vstack([v, v2]), np.vstack([f, f2 + len(v)])
    vs, fs, _, info = remesh_solid(vv, ff, np.full_like(vv, 0.5), cell)
    export_mesh(tmp_path, vs, fs, np.full_like(vs, 0.5), "mm")
    check = stl_check(tmp_path / "mesh.stl")
    assert check["valid_solid"] and check["self_intersecting_faces"] == 0, check
    ball, lens = 4 / 3 * np.pi * r ** 3, np.pi * (4 * r + d) * (2 * r - d) ** 2 / 12
    assert mesh_measures(vs, fs)["volume"] == pytest.approx(2 * ball - 2 * lens, rel=0.02)


def test_flat_faces_on_a_plane_of_grid_points_come_back_in_place_from_the_solid_re_extraction():
    """The box with a hole re-extracted on a grid whose cell puts its underside on a plane of grid
    points (the grid starts at the lowest vertex) and its top 0.01 cell below one: the distance floor
    (0.05 cell) moves them 0.048 and 0.038 cell; with the grid's start moved (grid_phase) they come back
    to 1e-3 cell (measured: 1e-8). A sphere has no large flat face and keeps the grid where it was."""
    from stages.mesh.solid import grid_phase, remesh_solid

    v, f, _ = box_with_hole()
    cell = 20.0 / 19.99
    vs, fs, _, info = remesh_solid(v, f, np.full_like(v, 0.5), cell, keep_square_faces=True)
    assert info["grid_phase"][2] > 0
    assert abs(vs[:, 2].min()) < 1e-3 * cell and abs(vs[:, 2].max() - 20.0) < 1e-3 * cell
    assert abs(vs[:, 0].min()) < 1e-3 * cell and abs(vs[:, 0].max() - 60.0) < 1e-3 * cell
    vs0, _, _, info0 = remesh_solid(v, f, np.full_like(v, 0.5), cell)  # the grid where it was
    # measured: the underside 0.048 cell up, the top 0.038 cell down
    assert info0["grid_phase"] == [0.0, 0.0, 0.0]
    assert vs0[:, 2].min() > 0.03 * cell and vs0[:, 2].max() < 20 - 0.03 * cell
    sv, sf = sphere(20.0, 80)
    assert grid_phase(sv, sf, 0.5).tolist() == [0.0, 0.0, 0.0]


def test_the_solid_re_extraction_of_an_object_on_the_ground_leaves_nothing_under_it():
    """The box with a hole standing 0.3 (0.6 cell) through the ground: with ``on_ground`` the volume is
    cut at z = 0, its underside comes out on it (measured 2e-16) and its top where it was; without, the
    underside stays under the ground."""
    from stages.mesh.solid import remesh_solid

    v, f, _ = box_with_hole()
    sunk = v - [0.0, 0.0, 0.3]
    vs, fs, _, _ = remesh_solid(sunk, f, np.full_like(v, 0.5), 0.5, keep_square_faces=True, on_ground=True)
    assert abs(vs[:, 2].min()) < 1e-3 and abs(vs[:, 2].max() - 19.7) < 1e-3
    assert mesh_measures(vs, fs)["watertight"]
    vs0, _, _, _ = remesh_solid(sunk, f, np.full_like(v, 0.5), 0.5, keep_square_faces=True)
    assert vs0[:, 2].min() == pytest.approx(-0.3, abs=1e-3)
