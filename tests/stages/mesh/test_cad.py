"""The CAD copy: decimation that keeps shape and planes, the crossing repair, STEP through OpenCASCADE, FreeCAD."""
from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from conftest import ROOT

from stages.mesh import cad as step_export
from stages.mesh.export import mesh_measures
from tests.stages.mesh.meshes import box_with_hole, sphere


def test_decimation_for_cad_keeps_the_shape_and_says_how_far_it_moved():
    """A fine sphere decimated tenfold: closed and manifold still, about the asked face count, and the
    reported deviation bounds the true one (the decimated vertices' distance from the sphere, and the
    sphere's chordal error at the new edge length) without being far above it."""
    from stages.mesh.cad import decimate

    v, f = sphere(20.0, 60)
    col = np.full_like(v, 0.5)
    vd, fd, _, info = decimate(v, f, col, len(f) // 10)
    assert abs(len(fd) - len(f) // 10) <= 0.02 * len(f) // 10 and info["faces_full"] == len(f)
    figures = mesh_measures(vd, fd)
    assert figures["watertight"] and figures["edge_manifold"] and figures["components"] == 1
    radial = np.abs(np.linalg.norm(vd, axis=1) - 20.0)
    assert radial.max() <= info["deviation_max"] + 1e-3
    assert 0 < info["deviation_mean"] < info["deviation_max"] < 0.01 * 40.0  # under 1 % of the size
    diag = np.linalg.norm(np.ptp(v, axis=0))
    assert info["deviation_max_rel_diagonal"] == pytest.approx(info["deviation_max"] / diag)
    # a flat face stays flat: a finely split box collapses to its planes with no deviation
    box = o3d.geometry.TriangleMesh.create_box(30, 20, 10).subdivide_midpoint(4)
    vb, fb = np.asarray(box.vertices), np.asarray(box.triangles)
    vd, fd, _, info = decimate(vb, fb, np.full_like(vb, 0.5), 200)
    assert len(fd) <= 200 and info["deviation_max"] < 1e-5 * 30 and mesh_measures(vd, fd)["watertight"]  # float32


def test_decimating_a_box_with_a_hole_keeps_it_closed_and_on_its_planes():
    """Twentyfold fewer faces: still closed with its hole (genus 1), every face within half a cell of the
    true surface (measured 0.4998: the bevels) and every full vertex on the decimated surface (1e-5).
    The input repeats vertices where marching cubes met exact grid zeros; unwelded, the collapse cut
    the edges by 1.6 cells and one sample a face did not see it."""
    from stages.mesh.cad import decimate

    v, f, sdf = box_with_hole()
    assert len(np.unique(v, axis=0)) < len(v)  # the repeated vertices this test is about
    vd, fd, _, info = decimate(v, f, np.full_like(v, 0.5), len(f) // 20)
    m = mesh_measures(vd, fd)
    assert m["watertight"] and m["genus"] == 1, m
    w = np.random.default_rng(1).dirichlet([1, 1, 1], size=(20, len(fd)))
    on_faces = np.abs(sdf((vd[fd][None] * w[..., None]).sum(2)))
    assert on_faces.max() < 0.5 + 1e-3
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vd.astype(np.float32)), o3d.core.Tensor(fd.astype(np.uint32)))
    full_to_decimated = scene.compute_distance(o3d.core.Tensor(v.astype(np.float32))).numpy()
    assert full_to_decimated.max() < 1e-3 and full_to_decimated.max() <= info["deviation_max"] + 1e-4


def test_a_crossing_repair_that_ruins_the_decimated_mesh_is_rejected_and_the_deviation_says_so():
    """Unwelded (weld=False), the box with a hole and a one-cell tip decimates with crossing faces both
    ways, and cutting them out left 1 face of the 1 014 asked. That repair is refused: the collapse with
    the fewest crossings is kept, and its reported max deviation covers how far its faces really are
    from the full mesh (7.3, sampled; pymeshlab's default maxdist had dropped such samples)."""
    from stages.mesh.cad import decimate

    v, f, _ = box_with_hole()
    top = np.nonzero((np.abs(v[:, 2] - 20) < 1e-6) & (np.abs(v[:, 0] - 8) < 0.6) & (np.abs(v[:, 1] - 6) < 0.6))[0][0]
    v = v.copy()
    v[top, 2] += 1.0
    vd, fd, _, info = decimate(v, f, np.full_like(v, 0.5), len(f) // 20, weld=False)
    assert "rejected" in info["crossing_faces_repaired"] and len(fd) > 0.5 * (len(f) // 20)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    w = np.random.default_rng(0).dirichlet([1, 1, 1], size=(20, len(fd)))
    off = scene.compute_distance(o3d.core.Tensor((vd[fd][None] * w[..., None]).sum(2).reshape(-1, 3).astype(np.float32))).numpy()
    assert off.max() > 3.0 and info["deviation_max"] >= off.max() - 0.05
    _, fw, _, welded = decimate(v, f, np.full_like(v, 0.5), len(f) // 20)
    assert welded["crossing_faces_repaired"] is None and welded["deviation_max"] < 0.05


@pytest.mark.skipif(not step_export.available(), reason="cadquery-ocp (OpenCASCADE) is not installed")
def test_step_round_trip_through_opencascade_is_a_valid_closed_solid_of_the_same_volume(tmp_path):
    """The CAD mesh as STEP: OCP reads the file back as one valid solid, closed, in the stated units,
    with the mesh's volume (pymeshlab's) within 0.5 %."""
    from OCP.BRepCheck import BRepCheck_Analyzer
    from OCP.TopAbs import TopAbs_FACE, TopAbs_SHELL
    from OCP.TopExp import TopExp_Explorer

    step = step_export
    v, f = sphere(20.0, 16)
    v = v + np.array([500.0, -300.0, 40.0])  # away from the origin, as a levelled part need not be
    info = step.write_step(tmp_path / "mesh.step", v, f, "mm")
    assert info["valid"] and info["file"] == "mesh.step" and info["faces"] == len(f)
    shape = step.read_step(tmp_path / "mesh.step")
    assert BRepCheck_Analyzer(shape).IsValid()
    shells, faces = TopExp_Explorer(shape, TopAbs_SHELL), TopExp_Explorer(shape, TopAbs_FACE)
    n_faces = 0
    while faces.More():
        n_faces += 1
        faces.Next()
    assert shells.More() and shells.Current().Closed() and n_faces == len(f)
    volume = mesh_measures(v, f)["volume"]
    assert step.solid_volume(shape) == pytest.approx(volume, rel=5e-3)
    assert b"MILLI" in (tmp_path / "mesh.step").read_bytes()  # the length unit is in the file


@pytest.mark.skipif(not step_export.available(), reason="cadquery-ocp (OpenCASCADE) is not installed")
def test_step_writes_each_planar_region_as_one_face(tmp_path):
    """The box with a hole, decimated tenfold: the STEP file read back is one valid solid of the mesh's
    volume (0.5 %) in which the six outer faces and the four hole walls are one planar B-rep face each
    (the ten faces of over 100 square units, all planes), and it has far fewer faces than the mesh has
    triangles (measured: 87 of 1 920; the bevels along the edges are strips of small faces)."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepGProp import BRepGProp
    from OCP.GeomAbs import GeomAbs_Plane
    from OCP.GProp import GProp_GProps
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS
    from skimage.measure import marching_cubes

    from stages.mesh.cad import decimate

    _, _, sdf = box_with_hole()
    axes = [np.arange(-5.3, n, 1.0) for n in (66, 46, 26)]  # no grid node on the surface: no coincident vertices
    v, f, _, _ = marching_cubes(sdf(np.stack(np.meshgrid(*axes, indexing="ij"), -1)), 0.0, spacing=(1.0,) * 3)
    v, f = v - 5.3, f.astype(np.int64)
    vd, fd, _, _ = decimate(v, f, np.full_like(v, 0.5), len(f) // 10)
    diag = float(np.linalg.norm(np.ptp(vd, axis=0)))
    info = step_export.write_step(tmp_path / "mesh.step", vd, fd, "mm", plane_tol=1e-4 * diag)
    assert info["valid"] and info["planar_faces"]["kept"], info
    shape = step_export.read_step(tmp_path / "mesh.step")
    big = []
    explorer = TopExp_Explorer(shape, TopAbs_FACE)
    while explorer.More():
        face = TopoDS.Face(explorer.Current())
        props = GProp_GProps()
        BRepGProp.SurfaceProperties_s(face, props)
        if props.Mass() > 100:
            big.append((props.Mass(), BRepAdaptor_Surface(face).GetType() == GeomAbs_Plane))
        explorer.Next()
    assert len(big) == 10 and all(is_plane for _, is_plane in big), big
    assert info["faces"] == step_export.count_faces(shape) < 0.1 * len(fd)
    assert step_export.solid_volume(shape) == pytest.approx(mesh_measures(vd, fd)["volume"], rel=5e-3)


@pytest.mark.skipif(not step_export.available(), reason="cadquery-ocp (OpenCASCADE) is not installed")
def test_step_of_a_mesh_the_kernel_refuses_says_so_instead_of_failing_the_stage(tmp_path):
    """Marching cubes on a grid whose nodes lie on the box's faces gives coincident vertices, and
    OpenCASCADE refuses their zero-length edges: write_step reports it (not valid, the error) and
    writes no file, with and without the planar faces (the pipeline's decimation welds them first)."""
    v, f, _ = box_with_hole(cell=5.0)
    assert len(np.unique(v, axis=0)) < len(v)
    for tol in (0.0, 0.01):
        info = step_export.write_step(tmp_path / "mesh.step", v, f, "mm", plane_tol=tol)
        assert info["valid"] is False and "error" in info and not (tmp_path / "mesh.step").exists(), info


@pytest.mark.skipif(not step_export.available(), reason="cadquery-ocp (OpenCASCADE) is not installed")
def test_freecad_makes_a_valid_solid_of_the_cad_stl_and_reads_the_step_file(tmp_path):
    """FreeCAD, as a CAD user would use it (bench/freecad_check.py under freecadcmd): the CAD STL through
    Part.makeShapeFromMesh to a valid solid, the STEP file (a box with a hole, its planar regions one
    face each) read back as one valid solid with those faces, each with the mesh's volume. Skips where
    Debian's freecad is not installed."""
    import os
    import shutil
    import subprocess

    from stages.mesh.export import export_cad_mesh

    exe = shutil.which("freecadcmd")
    if exe is None:
        pytest.skip("freecadcmd not installed (Debian package freecad-python3)")
    from skimage.measure import marching_cubes

    from stages.mesh.cad import decimate

    v, f = sphere(20.0, 24)
    export_cad_mesh(tmp_path, v, f, np.full_like(v, 0.5), "mm")
    _, _, sdf = box_with_hole()  # the STEP file: a box with a hole whose planar regions are one face each
    axes = [np.arange(-5.3, n, 1.0) for n in (66, 46, 26)]
    bv, bf, _, _ = marching_cubes(sdf(np.stack(np.meshgrid(*axes, indexing="ij"), -1)), 0.0, spacing=(1.0,) * 3)
    bv, bf, _, _ = decimate(bv - 5.3, bf.astype(np.int64), np.full_like(bv, 0.5), len(bf) // 10)
    written = step_export.write_step(tmp_path / "mesh.step", bv, bf, "mm", plane_tol=1e-4 * np.linalg.norm(np.ptp(bv, 0)))
    assert written["planar_faces"]["kept"]
    out = tmp_path / "fc.json"
    env = dict(os.environ, FC_STL=str(tmp_path / "mesh_cad.stl"), FC_STEP=str(tmp_path / "mesh.step"), FC_OUT=str(out))
    subprocess.run([exe, str(ROOT / "bench" / "freecad_check.py")], env=env,
                   capture_output=True, timeout=300)
    r = json.loads(out.read_text())
    volume = mesh_measures(v, f)["volume"]
    assert r["stl"]["solid_valid"] and r["stl"]["solids"] == 1 and not r["stl"]["mesh_self_intersections"], r
    assert r["stl"]["volume"] == pytest.approx(volume, rel=1e-3)
    assert r["step"]["valid"] and r["step"]["solids"] == 1 and r["step"]["faces"] == written["faces"] < len(bf) / 10
    assert r["step"]["volume"] == pytest.approx(mesh_measures(bv, bf)["volume"], rel=1e-3)
