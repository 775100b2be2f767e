"""The CAD copy (mesh.target_faces): the full mesh decimated, its own files, and the STEP solid.

STEP export through OpenCASCADE (the OCP bindings, ``cadquery-ocp`` on PyPI): the CAD mesh as one
closed shell of planar triangular faces that share their edges, made a solid, checked with OCP's own
validity analyser, written with its units. Planar regions become one B-rep face each: their
triangles' corners are put exactly onto the regions' planes (find_planes and flatten, at a tolerance
of a few hundredths of a millimetre), and OpenCASCADE's ShapeUpgrade_UnifySameDomain merges the
coplanar faces, ShapeFix_Shape mending the merged wires; a box face is then one face with its holes, as
a CAD user picks it.

Built directly (one OCP vertex per mesh vertex, one edge per mesh edge) rather than by sewing loose
faces: sewing searches for coincident edges with a tolerance, which is slow and can merge what should
stay apart; the mesh already says which faces share an edge.
"""
from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

import numpy as np

from .export import export_cad_mesh, mesh_measures, solid_check, stl_check
from .planes.find import find_planes
from .planes.snap import flatten
from .solid import remove_crossing_faces
from .topology import face_geometry, surface_area

STEP_UNITS = {"mm": "MM", "cm": "CM", "m": "M"}


def available() -> bool:
    try:
        import OCP  # noqa: F401
    except ImportError:
        return False
    return True


@contextlib.contextmanager
def _quiet_stdout():
    """OCP's STEP translator prints its statistics to the C++ stdout; keep the pipeline's log clean."""
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(devnull)
        os.close(saved)


def mesh_to_solid(vertices, triangles):
    """A closed triangle mesh -> (OCP solid, valid). Faces keep the mesh's orientation.

    Each face is put together by BRep_Builder (its plane from the triangle's normal, its wire from the
    shared edges, a reversed edge where the triangle runs it the other way) rather than by
    BRepBuilderAPI_MakeWire / MakeFace, which check and compute per face what the mesh already says:
    the sample's 20 000 triangles took 9 s that way and 0.4 s this."""
    from OCP.BRep import BRep_Builder
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeEdge, BRepBuilderAPI_MakeSolid, BRepBuilderAPI_MakeVertex
    from OCP.BRepCheck import BRepCheck_Analyzer
    from OCP.Geom import Geom_Plane
    from OCP.gp import gp_Dir, gp_Pnt
    from OCP.ShapeFix import ShapeFix_Solid
    from OCP.TopoDS import TopoDS_Face, TopoDS_Shell, TopoDS_Wire


    v = np.asarray(vertices, np.float64)
    f = np.asarray(triangles, np.int64)
    normals, areas, _ = face_geometry(v, f)
    if not (areas > 0).all():
        raise ValueError(f"{int((areas <= 0).sum())} triangle(s) of zero area (coincident or collinear corners)")
    points = [BRepBuilderAPI_MakeVertex(gp_Pnt(*p)).Vertex() for p in v.tolist()]
    edges: dict = {}

    def edge(a: int, b: int):
        key = (a, b) if a < b else (b, a)
        e = edges.get(key)
        if e is None:
            e = edges[key] = BRepBuilderAPI_MakeEdge(points[key[0]], points[key[1]]).Edge()
        return e if a < b else e.Reversed()

    builder = BRep_Builder()
    shell = TopoDS_Shell()
    builder.MakeShell(shell)
    for (a, b, c), n in zip(f.tolist(), normals.tolist()):
        wire = TopoDS_Wire()
        builder.MakeWire(wire)
        for e in (edge(a, b), edge(b, c), edge(c, a)):
            builder.Add(wire, e)
        wire.Closed(True)
        face = TopoDS_Face()
        builder.MakeFace(face, Geom_Plane(gp_Pnt(*v[a]), gp_Dir(*n)), 1e-7)
        builder.Add(face, wire)
        builder.Add(shell, face)
    shell.Closed(True)
    solid = BRepBuilderAPI_MakeSolid(shell).Solid()
    if not BRepCheck_Analyzer(solid).IsValid():
        fix = ShapeFix_Solid(solid)  # orientation and small defects, as a CAD import would repair them
        fix.Perform()
        solid = fix.Solid()
    return solid, bool(BRepCheck_Analyzer(solid).IsValid())


def count_faces(shape) -> int:
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer

    explorer, n = TopExp_Explorer(shape, TopAbs_FACE), 0
    while explorer.More():
        n += 1
        explorer.Next()
    return n


def planar_faces_exact(vertices, triangles, tol: float, max_angle_deg: float = 2.0, min_area_fraction: float = 0.002):
    """The mesh's planar regions (within ``tol``, normals within ``max_angle_deg``, each at least
    ``min_area_fraction`` of the area) with their vertices moved exactly onto their planes, the edges'
    onto the intersections. Returns (vertices, planes, max_move)."""
    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    planes = find_planes(v, f, tol, max_angle_deg, min_area_fraction * surface_area(v, f))
    v2, _ = flatten(v, f, planes, tol)
    return v2, planes, float(np.linalg.norm(v2 - v, axis=1).max()) if len(v) else 0.0


def merge_coplanar_faces(solid, linear_tol: float, angular_tol_deg: float = 0.01):
    """Adjacent coplanar faces of a solid merged into one (UnifySameDomain), the result mended
    (ShapeFix_Shape: the merged faces' wires come out of the unification not valid by themselves).
    Returns (shape, valid)."""
    from OCP.BRepCheck import BRepCheck_Analyzer
    from OCP.ShapeFix import ShapeFix_Shape
    from OCP.ShapeUpgrade import ShapeUpgrade_UnifySameDomain

    unify = ShapeUpgrade_UnifySameDomain(solid, True, True, False)
    unify.SetLinearTolerance(float(linear_tol))
    unify.SetAngularTolerance(float(np.radians(angular_tol_deg)))
    unify.Build()
    fix = ShapeFix_Shape(unify.Shape())
    fix.Perform()
    merged = fix.Shape()
    return merged, bool(BRepCheck_Analyzer(merged).IsValid())


def solid_volume(shape) -> float:
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps

    props = GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, props)
    return float(props.Mass())


def write_step(path: Path, vertices, triangles, units: str, plane_tol: float = 0.0) -> dict:
    """mesh -> STEP file; the figures for the report (valid, faces, volume, seconds). With ``plane_tol``
    > 0, planar regions become one face each (planar_faces_exact, merge_coplanar_faces), kept when the
    merged solid is valid and encloses the mesh's volume to 1e-4; else the triangles are written."""
    from OCP.Interface import Interface_Static
    from OCP.STEPControl import STEPControl_AsIs, STEPControl_Writer

    t0 = time.perf_counter()
    merged = None
    if plane_tol > 0:
        flat, planes, moved = planar_faces_exact(vertices, triangles, plane_tol)
        if planes:
            try:
                solid, valid = mesh_to_solid(flat, triangles)
            except Exception as e:  # OCP refuses an edge of zero length: two corners snapped onto one
                solid, valid = None, False
                merged = {"planes": len(planes), "valid": False, "kept": False, "why": f"{type(e).__name__}: {e}"}
            if valid:
                volume = solid_volume(solid)
                shape, ok = merge_coplanar_faces(solid, 1e-3 * plane_tol)
                merged = {"planes": len(planes), "triangles_in_planes": int(sum(len(p["faces"]) for p in planes)),
                          "max_move": moved, "valid": ok}
                if ok and abs(solid_volume(shape) - volume) <= 1e-4 * abs(volume):
                    merged["faces"] = count_faces(shape)
                    solid = shape
                else:
                    merged = {**merged, "kept": False}
    if merged is None or merged.get("kept") is False:
        try:
            solid, valid = mesh_to_solid(vertices, triangles)
        except Exception as e:  # coincident vertices: a CAD kernel cannot take this mesh as it is
            return {"valid": False, "faces": 0, "triangles": int(len(triangles)), "error": f"{type(e).__name__}: {e}",
                    "seconds": round(time.perf_counter() - t0, 2)}
    info = {"valid": valid, "faces": count_faces(solid), "triangles": int(len(triangles)), "volume": solid_volume(solid),
            "units": units if units in STEP_UNITS else "sfm (written as mm)"}
    if merged is not None:
        info["planar_faces"] = {**merged, "kept": merged.get("kept", True)}
    if not valid:  # a CAD program would refuse it: say so instead of writing it
        info["seconds"] = round(time.perf_counter() - t0, 2)
        return info
    with _quiet_stdout():
        Interface_Static.SetCVal_s("write.step.unit", STEP_UNITS.get(units, "MM"))
        writer = STEPControl_Writer()
        writer.Transfer(solid, STEPControl_AsIs)
        ok = writer.Write(str(path))
    info["file"] = Path(path).name if int(ok) == 1 else None
    info["seconds"] = round(time.perf_counter() - t0, 2)
    return info


def read_step(path: Path):
    """The one shape of a STEP file (for checks)."""
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.STEPControl import STEPControl_Reader

    reader = STEPControl_Reader()
    with _quiet_stdout():
        if reader.ReadFile(str(path)) != IFSelect_RetDone:
            raise ValueError(f"{path}: not a readable STEP file")
        reader.TransferRoots()
    return reader.OneShape()


def decimate(vertices, triangles, colours, target_faces: int, samples: int = 200_000, weld: bool = True):
    """A copy of the mesh with about ``target_faces`` faces (quadric edge collapse keeping the boundary,
    the normals' orientation and the topology; with pymeshlab's planar quadric only where the collapse
    without it leaves crossing faces), and how far it
    deviates from the full mesh: Hausdorff distance sampled both ways (max of the two, mean of the
    two), in the mesh's units and as a fraction of its diagonal. ``weld``: merge the vertices at one
    position first (off only to reproduce what an unwelded input does)."""
    import pymeshlab as ml

    ms = ml.MeshSet()
    rgba = np.concatenate([np.clip(np.asarray(colours, np.float64), 0, 1), np.ones((len(vertices), 1))], 1)
    full = ml.Mesh(vertex_matrix=np.asarray(vertices, np.float64), face_matrix=np.asarray(triangles, np.int32),
                   v_color_matrix=rgba)
    ms.add_mesh(full)
    # vertices at one position and the zero-area faces between them (marching cubes through exact grid
    # zeros) read to the collapse as seams: a box with a hole lost 1.6 cells off its edges, 0.0 welded
    if weld:
        ms.meshing_remove_duplicate_vertices()
        ms.meshing_remove_null_faces()
        ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    full = ml.Mesh(vertex_matrix=m.vertex_matrix(), face_matrix=m.face_matrix(), v_color_matrix=m.vertex_color_matrix())
    variant, repaired, attempts = None, None, []
    if len(triangles) > target_faces:

        # the first collapse that comes back from a float32 STL crossing nowhere, manifold, and closed
        # where the input was: neither quadric setting is safe alone (the planar quadric bridged a box's
        # through-hole; without it the sample's CAD mesh had 72 crossing faces, with it 2; 3 % more or
        # fewer faces gave the same)
        closed_in = ms.get_topological_measures()["boundary_edges"] == 0

        def collapse(target: int, planar: bool) -> None:
            ms.set_current_mesh(0)
            ms.add_mesh(full)
            ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(target), preserveboundary=True,
                                                        preservenormal=True, preservetopology=True,
                                                        planarquadric=planar, optimalplacement=True, autoclean=True)

        found = False
        for variant in (False, True):
            collapse(target_faces, variant)
            m = ms.current_mesh()
            check = solid_check(m.vertex_matrix(), m.face_matrix())
            attempts.append({"planar_quadric": variant, **{k: check[k] for k in (
                "closed", "edge_manifold", "vertex_manifold", "self_intersecting_faces")}})
            found = check["edge_manifold"] and check["vertex_manifold"] and \
                check["self_intersecting_faces"] == 0 and (check["closed"] or not closed_in)
            if found:
                break
        if not found:  # every try crossed somewhere: cut those faces out and refill
            variant = True
            collapse(target_faces, variant)
            repaired = remove_crossing_faces(ms)
            left = ms.current_mesh().face_number()
            opened = closed_in and ms.get_topological_measures()["boundary_edges"] > 0
            if left < 0.5 * target_faces or opened:
                # the repair cut out more than it could refill (an unwelded box with a hole came back as
                # one face): the collapse with the fewest crossings, which the STL check then reports
                variant = min(attempts, key=lambda a: a["self_intersecting_faces"])["planar_quadric"]
                collapse(target_faces, variant)
                repaired = {**repaired, "rejected": f"the repair left {left} faces of the {target_faces} asked"
                                                    + (", with holes in a closed mesh" if opened else "")}
    m = ms.current_mesh()
    v, f, c = m.vertex_matrix().copy(), m.face_matrix().copy(), m.vertex_color_matrix()[:, :3].copy()
    cur = ms.current_mesh_id()
    diag = float(np.linalg.norm(np.ptp(np.asarray(vertices, np.float64), axis=0)))
    # pymeshlab drops the samples farther than maxdist (by default half the diagonal): at the whole
    # diagonal none can be
    reach = ml.PercentageValue(100)
    there = ms.get_hausdorff_distance(sampledmesh=cur, targetmesh=0, samplevert=True, sampleface=True, samplenum=samples,
                                      maxdist=reach)
    back = ms.get_hausdorff_distance(sampledmesh=0, targetmesh=cur, samplevert=True, sampleface=True, samplenum=samples,
                                     maxdist=reach)
    info = {"faces": int(len(f)), "faces_full": int(len(triangles)), "planar_quadric": variant,
            "crossing_faces_repaired": repaired, "attempts": attempts,
            "deviation_max": float(max(there["max"], back["max"])),
            "deviation_mean": float(0.5 * (there["mean"] + back["mean"]))}
    info.update({"deviation_max_rel_diagonal": info["deviation_max"] / diag,
                 "deviation_mean_rel_diagonal": info["deviation_mean"] / diag})
    return v, f, c, info


def cad_copy(out_dir: Path, vertices, triangles, colours, cfg, units: str, log) -> dict:
    """Beside the full mesh, a right-sized copy for CAD (decimate to mesh.target_faces): its files
    (mesh_cad.*), its STL as a CAD program reads it, and mesh.step when it is closed and OCP is there.
    Returns its figures."""
    vc, fc, cc, cad = decimate(vertices, triangles, colours, cfg.target_faces)
    cad.update({k: mesh_measures(vc, fc)[k] for k in ("watertight", "edge_manifold", "components", "volume")})
    cad["files"] = export_cad_mesh(out_dir, vc, fc, cc, units)
    cad["stl_check"] = stl_check(out_dir / cad["files"]["stl"])
    if not cad["watertight"]:
        cad["step"] = {"skipped": "the CAD mesh is not closed: no solid to write"}
    elif available():
        cad["step"] = write_step(out_dir / "mesh.step", vc, fc, units,
                                 cfg.step_plane_tolerance * float(np.linalg.norm(np.ptp(vc, axis=0))))
        if "error" in cad["step"]:
            log(f"[mesh] warning: mesh.step not written: OpenCASCADE refused the CAD mesh ({cad['step']['error']})")
        else:
            log(f"[mesh] mesh.step: valid {cad['step']['valid']}, {cad['step']['faces']} faces "
                f"({cad['step'].get('planar_faces', {}).get('planes', 0)} planar regions as one face each), volume "
                f"{cad['step']['volume']:.6g} (mesh {cad['volume']:.6g}), {cad['step']['seconds']:.1f} s")
    else:
        cad["step"] = {"skipped": "OCP (cadquery-ocp) is not installed"}
    log(f"[mesh] CAD mesh: {cad['faces']} faces, deviation from the full mesh max "
        f"{100 * cad['deviation_max_rel_diagonal']:.3f} % / mean {100 * cad['deviation_mean_rel_diagonal']:.3f} % "
        "of the diagonal")
    return cad
