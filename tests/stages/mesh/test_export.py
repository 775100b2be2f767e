"""Export: files that reload with the same counts and units, STL as a CAD program reads it, GLB and 3MF, crossing faces told from neighbours."""
from __future__ import annotations

import zipfile

import numpy as np
import open3d as o3d
import pytest

from stages.mesh.export import export_mesh, mesh_measures
from tests.stages.mesh.meshes import sphere


def test_export_round_trip_keeps_counts_and_states_units(tmp_path):
    import pymeshlab as ml

    v, f = sphere(20.0, 20)
    col = (v - v.min(0)) / np.ptp(v, 0)
    files = export_mesh(tmp_path, v, f, col, "mm")
    assert files == {"ply": "mesh.ply", "obj": "mesh.obj", "stl": "mesh.stl", "glb": "mesh.glb", "3mf": "mesh.3mf"}
    for name in ("mesh.ply", "mesh.obj", "mesh.stl"):
        path = tmp_path / name
        m = o3d.io.read_triangle_mesh(str(path))
        ms = ml.MeshSet()
        ms.load_new_mesh(str(path))
        assert len(m.triangles) == len(f) == ms.current_mesh().face_number(), name
        if name != "mesh.stl":  # STL stores each triangle's corners: the readers merge or keep them
            assert len(m.vertices) == len(v) == ms.current_mesh().vertex_number(), name
    assert b"comment units: mm" in (tmp_path / "mesh.ply").read_bytes()[:400]
    assert (tmp_path / "mesh.obj").read_text().startswith("# units: mm")
    head = (tmp_path / "mesh.stl").read_bytes()[:80]
    assert b"units: mm" in head and not head.startswith(b"solid")
    ply = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    np.testing.assert_allclose(np.asarray(ply.vertex_colors), col, atol=1 / 255)


def test_the_stl_check_reads_the_file_as_a_cad_program_does(tmp_path):
    """Closed and clean: a valid solid. Two spheres that overlap: each closed, but the file's faces cross,
    which the in-memory measures do not see."""
    from stages.mesh.export import stl_check

    v, f = sphere(20.0, 20)
    export_mesh(tmp_path, v, f, np.full_like(v, 0.5), "mm")
    ok = stl_check(tmp_path / "mesh.stl")
    assert ok["valid_solid"] and ok["self_intersecting_faces"] == 0
    v2, f2 = sphere(20.0, 20, (15.0, 0, 0))
    vv, ff = np.vstack([v, v2]), np.vstack([f, f2 + len(v)])
    assert mesh_measures(vv, ff)["watertight"]
    export_mesh(tmp_path, vv, ff, np.full_like(vv, 0.5), "mm")
    bad = stl_check(tmp_path / "mesh.stl")
    assert bad["closed"] and bad["edge_manifold"] and bad["self_intersecting_faces"] > 0 and not bad["valid_solid"]


@pytest.mark.parametrize("units", ["mm", "cm", "sfm"])
def test_glb_and_3mf_round_trip_in_their_own_units(tmp_path, units):
    """GLB is in metres (glTF's definition), 3MF says millimetres: each read back (trimesh for both, and
    open3d for the GLB, as a viewer would) holds the same triangles at the right size, GLB with colours."""
    import trimesh

    v, f = sphere(20.0, 20)  # a 40-unit sphere
    col = (v - v.min(0)) / np.ptp(v, 0)
    export_mesh(tmp_path, v, f, col, units)
    metres = {"mm": 1e-3, "cm": 1e-2, "sfm": 1.0}[units]
    glb = trimesh.load(tmp_path / "mesh.glb", force="mesh", process=False)
    three = trimesh.load(tmp_path / "mesh.3mf", force="mesh", process=False)
    for m, scale in ((glb, metres), (three, metres * 1000 if units != "sfm" else 1.0)):
        assert len(m.faces) == len(f) and len(m.vertices) == len(v)
        np.testing.assert_allclose(m.vertices, v * scale, rtol=1e-6, atol=1e-9)
        assert m.is_watertight
    np.testing.assert_allclose(glb.visual.vertex_colors[:, :3] / 255, col, atol=1 / 255)
    assert b'unit="millimeter"' in zipfile.ZipFile(tmp_path / "mesh.3mf").read("3D/3dmodel.model")
    viewer = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.glb"))
    assert len(viewer.triangles) == len(f)


def test_crossing_faces_are_told_from_coplanar_neighbours():
    """Two coplanar triangles 0.2 apart (marching cubes makes many) do not cross; two that pierce each
    other do, and so does a coplanar pair that overlaps; pairs sharing a vertex are not tested."""
    from stages.mesh.export import true_crossings

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0],            # 0: in z = 0
                  [1.2, 0, 0], [2.2, 0, 0], [1.2, 1, 0],      # 1: beside it, coplanar, disjoint
                  [0.2, 0.2, -0.5], [0.3, 0.2, 0.5], [0.2, 0.3, 0.5],  # 2: through face 0
                  [0.1, 0.1, 0], [0.6, 0.1, 0], [0.1, 0.6, 0]],  # 3: coplanar with 0, overlapping it
                 float)
    f = np.arange(12).reshape(4, 3)
    hit = set(true_crossings(v, f, [0, 1, 2, 3]).tolist())
    assert hit == {0, 2, 3}, hit
    assert set(true_crossings(v, f[:2], [0, 1]).tolist()) == set()
