"""Measures of the final mesh and its export (PLY, OBJ, STL with units; cameras for viewers)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vision.geometry import apply_transform


def mesh_measures(vertices, triangles) -> dict:
    """Topology and geometry figures (pymeshlab's measures)."""
    import pymeshlab as ml

    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=np.asarray(vertices, np.float64), face_matrix=np.asarray(triangles, np.int32)))
    topo = ms.get_topological_measures()
    geo = ms.get_geometric_measures()
    lo, hi = np.min(vertices, 0), np.max(vertices, 0)
    edge_manifold = int(topo.get("non_two_manifold_edges", 0)) == 0
    vertex_manifold = int(topo.get("non_two_manifold_vertices", 0)) == 0
    boundary = int(topo.get("boundary_edges", 0))
    watertight = edge_manifold and boundary == 0
    out = {
        "vertices": int(topo["vertices_number"]), "faces": int(topo["faces_number"]),
        "watertight": bool(watertight), "edge_manifold": edge_manifold, "vertex_manifold": vertex_manifold,
        "components": int(topo.get("connected_components_number", 0)),
        "boundary_edges": boundary, "boundary_loops": int(topo.get("number_holes", 0)) if boundary else 0,
        "genus": int(topo["genus"]) if watertight and "genus" in topo else None,
        "area": float(geo.get("surface_area", 0.0)),
        "volume": float(geo["mesh_volume"]) if watertight and "mesh_volume" in geo else None,
        "bbox_min": lo.tolist(), "bbox_max": hi.tolist(), "bbox_size": (hi - lo).tolist(),
    }
    return out


UNIT_PER_METRE = {"m": 1.0, "cm": 100.0, "mm": 1000.0}


def units_note(units: str) -> str:
    return f"units: {units}" if units != "sfm" else "units: arbitrary (SfM scale; no metric scale was found)"


def _o3d_mesh(vertices, triangles, colours):
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(triangles, np.int32)))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(colours, 0, 1))
    return mesh


def _write_ply(path: Path, mesh, comment: str) -> None:
    import open3d as o3d

    o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False, write_vertex_normals=False)
    _ply_comment(path, comment)


def _write_stl(path: Path, mesh, header: str) -> None:
    import open3d as o3d

    mesh.compute_triangle_normals()
    o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False)
    with open(path, "r+b") as f:  # the 80-byte header must not start with "solid" (ASCII STL)
        f.write(header[:80].ljust(80).encode("ascii"))


def export_mesh(out_dir: Path, vertices, triangles, colours, units: str) -> dict:
    """mesh.ply (colours), mesh.obj, mesh.stl (binary), each saying its units where the format allows;
    mesh.glb (colours; glTF is in metres by definition) and mesh.3mf (for printing; trimesh writes it in
    millimetres), each converted from ``units``. SfM units, which have no scale, are written as they
    are (and the 3MF then says millimetres of nothing in particular)."""
    import open3d as o3d

    mesh = _o3d_mesh(vertices, triangles, colours)
    mesh.compute_vertex_normals()
    paths = {k: out_dir / f"mesh.{k}" for k in ("ply", "obj", "stl")}
    note = units_note(units)
    _write_ply(paths["ply"], mesh, f"{note}; made by the photogrammetry pipeline")
    o3d.io.write_triangle_mesh(str(paths["obj"]), mesh, write_vertex_normals=True, write_vertex_colors=False)
    text = paths["obj"].read_text()
    paths["obj"].write_text(f"# {note}\n" + text)
    _write_stl(paths["stl"], mesh, f"binary STL, {note}")
    paths.update(_export_glb_3mf(out_dir, vertices, triangles, colours, units))
    return {k: p.name for k, p in paths.items()}


def stl_check(path: Path) -> dict:
    """The exported STL as a CAD program sees it: read back (float32, vertices merged by position), is
    it closed, manifold, free of self-intersections? The in-memory mesh can pass where this fails."""
    import pymeshlab as ml

    ms = ml.MeshSet()
    ms.load_new_mesh(str(path))
    return {"file": Path(path).name, **_solid_check(ms)}


def solid_check(vertices, triangles) -> dict:
    """stl_check on arrays: the mesh as it comes back from a float32 STL, without writing one."""
    import pymeshlab as ml

    v32 = np.asarray(vertices, np.float32)
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=v32.astype(np.float64), face_matrix=np.asarray(triangles, np.int32)))
    return _solid_check(ms)


def _solid_check(ms) -> dict:
    ms.meshing_remove_duplicate_vertices()
    topo = ms.get_topological_measures()
    ms.compute_selection_by_self_intersections_per_face()
    m = ms.current_mesh()
    flagged = np.nonzero(m.face_selection_array())[0]
    crossing = int(len(true_crossings(m.vertex_matrix(), m.face_matrix(), flagged)))
    edge_ok = int(topo.get("non_two_manifold_edges", 0)) == 0
    vertex_ok = int(topo.get("non_two_manifold_vertices", 0)) == 0
    closed = int(topo.get("boundary_edges", 0)) == 0
    return {"closed": closed, "edge_manifold": edge_ok, "vertex_manifold": vertex_ok,
            "self_intersecting_faces": crossing, "flagged_without_crossing": int(len(flagged) - crossing),
            "valid_solid": closed and edge_ok and vertex_ok and crossing == 0}


def export_cad_mesh(out_dir: Path, vertices, triangles, colours, units: str) -> dict:
    """The decimated mesh for CAD: mesh_cad.stl (binary, units in the header) and mesh_cad.ply."""
    mesh = _o3d_mesh(vertices, triangles, colours)
    note = units_note(units)
    paths = {k: out_dir / f"mesh_cad.{k}" for k in ("stl", "ply")}
    _write_ply(paths["ply"], mesh, f"{note}; decimated for CAD")
    _write_stl(paths["stl"], mesh, f"binary STL, {note}, decimated for CAD")
    return {k: p.name for k, p in paths.items()}


def _export_glb_3mf(out_dir: Path, vertices, triangles, colours, units: str) -> dict:
    import trimesh

    metres = 1.0 / UNIT_PER_METRE[units] if units in UNIT_PER_METRE else 1.0
    rgba = np.concatenate([np.clip(np.asarray(colours, np.float64), 0, 1) * 255, np.full((len(vertices), 1), 255)], 1)
    out = {}
    for ext, scale in (("glb", metres), ("3mf", metres * 1000.0 if units in UNIT_PER_METRE else 1.0)):
        mesh = trimesh.Trimesh(vertices=np.asarray(vertices, np.float64) * scale, faces=np.asarray(triangles),
                               vertex_colors=rgba.astype(np.uint8), process=False)
        out[ext] = out_dir / f"mesh.{ext}"
        mesh.export(out[ext])
    return out


def _ply_comment(path: Path, comment: str) -> None:
    data = path.read_bytes()
    end = data.index(b"end_header")
    head = data[:end].decode("ascii")
    lines = head.split("\n")
    lines.insert(2, f"comment {comment}")
    path.write_bytes("\n".join(lines).encode("ascii") + data[end:])


def nerfstudio_transforms(cams: list, output_from_world: np.ndarray, image_prefix: str) -> dict:
    """Cameras as nerfstudio's transforms.json (OpenGL c2w), in the mesh's frame and units."""
    from vision.geometry import c2w_cv_to_gl

    s = float(np.cbrt(np.linalg.det(output_from_world[:3, :3])))
    frames = []
    for c in cams:
        c2w = np.asarray(c["c2w_world"], np.float64)
        out = np.eye(4)
        out[:3, :3] = output_from_world[:3, :3] @ c2w[:3, :3] / s
        out[:3, 3] = apply_transform(output_from_world, c2w[:3, 3])
        K = np.asarray(c["K"])
        frames.append({"file_path": f"{image_prefix}{c['name']}.png", "transform_matrix": c2w_cv_to_gl(out).tolist(),
                       "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                       "w": c["width"], "h": c["height"]})
    return {"camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}


def _separated(A: np.ndarray, B: np.ndarray, eps: float) -> np.ndarray:
    """(K,) whether triangle pairs A[k], B[k] (K, 3, 3) have a separating axis (touching counts as
    separated): both normals, the nine edge cross products, and each edge's in-plane normal for the
    coplanar case (separating axis theorem)."""
    eA = np.roll(A, -1, axis=1) - A
    eB = np.roll(B, -1, axis=1) - B
    nA = np.cross(eA[:, 0], eA[:, 1])
    nB = np.cross(eB[:, 0], eB[:, 1])
    axes = [nA, nB] + [np.cross(eA[:, i], eB[:, j]) for i in range(3) for j in range(3)]
    axes += [np.cross(nA, eA[:, i]) for i in range(3)] + [np.cross(nB, eB[:, i]) for i in range(3)]
    sep = np.zeros(len(A), bool)
    for ax in axes:
        norm = np.linalg.norm(ax, axis=1)
        ok = norm > 1e-12 * np.maximum(np.abs(A).max((1, 2)), 1.0) ** 2
        u = ax / np.maximum(norm, 1e-300)[:, None]
        pa, pb = np.einsum("kij,kj->ki", A, u), np.einsum("kij,kj->ki", B, u)
        gap = np.maximum(pb.min(1) - pa.max(1), pa.min(1) - pb.max(1))
        sep |= ok & (gap >= -eps)
    return sep


def true_crossings(vertices, triangles, candidates) -> np.ndarray:
    """Of the candidate faces (pymeshlab's selection), those that really cross another face that shares
    no vertex with them. pymeshlab also flags coplanar faces that only lie near each other: marching
    cubes makes many exactly coplanar neighbours, and its count then changed with a mere rotation of the
    same mesh (0 in one frame, 260 in another); a CAD kernel sees no crossing there."""
    from scipy.spatial import cKDTree

    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    cand = np.asarray(candidates, np.int64)
    if len(cand) == 0:
        return cand
    tri = v[f]
    centre = tri.mean(1)
    reach = np.linalg.norm(tri - centre[:, None], axis=2).max(1)
    # the few large faces (caps over holes) are checked against every candidate; a ball query as wide as
    # the largest face made every query return thousands (an open facade: 220 s for one STL check)
    r_small = float(np.percentile(reach, 99))
    small = np.nonzero(reach <= r_small)[0]
    large = np.nonzero(reach > r_small)[0]
    tree = cKDTree(centre[small])
    eps = 1e-9 * float(np.linalg.norm(np.ptp(v, axis=0)))
    hit = []
    for i in cand:
        js = np.concatenate([small[np.array(tree.query_ball_point(centre[i], reach[i] + r_small), np.int64)], large])
        near = np.linalg.norm(centre[js] - centre[i], axis=1) <= reach[i] + reach[js]
        js = js[near]
        js = js[(js != i) & ~np.isin(f[js], f[i]).any(1)]
        if len(js) and (~_separated(np.repeat(tri[i][None], len(js), 0), tri[js], eps)).any():
            hit.append(i)
    return np.array(hit, np.int64)
