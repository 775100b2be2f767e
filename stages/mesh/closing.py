"""Closing the fused surface: which way (onto the ground, a screened Poisson surface, or the holes
capped), and each of them."""
from __future__ import annotations

import numpy as np

from .ground import close_to_ground
from .repair import remove_small_pieces
from .topology import boundary_loops


def poisson_depth(extent: float, voxel: float, lo: int = 5, hi: int = 10) -> int:
    """Octree depth whose cells are about 1.5 fusion voxels across ``extent``: finer adds no detail the
    fused surface has (measured on a walnut: depth 8 and 9 give the same Chamfer, 9 takes 60 % longer)."""
    import math

    return int(min(hi, max(lo, math.ceil(math.log2(max(extent / max(1.5 * voxel, 1e-12), 2.0))))))


def poisson_surface(ms, depth: int, log=None, trim_distance: float = 0.0) -> dict:
    """Replace the current mesh with the screened Poisson surface of its vertices and normals: one
    closed surface through what was fused, smooth where nothing was (the top and underside no camera
    saw, holes where no view agreed on a depth). Colours come from the nearest input vertex."""
    import pymeshlab as ml
    from scipy.spatial import cKDTree

    m = ms.current_mesh()
    src_v, src_c = m.vertex_matrix().copy(), m.vertex_color_matrix()[:, :3].copy()
    ms.compute_normal_per_vertex()
    faces_before = m.face_number()
    # one thread: with its default 16 the surface's vertex order changes from run to run (so did the
    # planes found on it, and the CAD mesh), and on 2 cores it took 40-69 s where one thread takes 3 s
    ms.generate_surface_reconstruction_screened_poisson(depth=int(depth), pointweight=4.0, preclean=True, threads=1)
    out = ms.current_mesh()
    v, f = out.vertex_matrix().copy(), out.face_matrix().copy()
    distance, nearest = cKDTree(src_v).query(v, workers=-1)
    rgba = np.concatenate([src_c[nearest], np.ones((len(v), 1))], 1)
    info = {"octree_depth": int(depth), "faces_in": int(faces_before), "faces_out": int(len(f))}
    if trim_distance > 0:
        # where no fused surface is near, Poisson invents a dome (the unseen top and underside): cut it
        # out and let the hole capping close it with the least surface instead
        unsupported = np.all(distance[f] > trim_distance, axis=1)
        f = f[~unsupported]
        info["faces_trimmed"] = int(unsupported.sum())
    ms.clear()
    ms.add_mesh(ml.Mesh(vertex_matrix=v, face_matrix=f, v_color_matrix=rgba))
    if trim_distance > 0:
        ms.meshing_remove_unreferenced_vertices()
    if log:
        log(f"[mesh] closed by a screened Poisson surface (octree depth {depth}): {info['faces_out']} faces")
    return info


def fill_small_loops(vertices, triangles, colours, max_edges: int):
    """Close the boundary loops pymeshlab left (it refuses some rims) with a fan around each loop's
    centroid, oriented against the loop's own faces. Loops longer than ``max_edges`` stay open. A rim
    vertex where two loops touch is shared by both fans: every edge then has two faces, though that
    vertex stays a pinch."""
    f = np.asarray(triangles, np.int64)
    loops = boundary_loops(len(vertices), f)
    if not loops:
        return vertices, triangles, colours, 0
    v, c, new_faces = list(np.asarray(vertices)), list(np.asarray(colours)), []
    for loop in loops:
        if len(loop) < 3 or len(loop) > max_edges:
            continue
        centre = len(v)
        v.append(np.mean([vertices[i] for i in loop], 0))
        c.append(np.mean([colours[i] for i in loop], 0))
        new_faces += [[loop[(i + 1) % len(loop)], loop[i], centre] for i in range(len(loop))]
    if not new_faces:
        return vertices, triangles, colours, 0
    return np.array(v), np.concatenate([f, np.array(new_faces)]), np.array(c), len(new_faces)


def view_concentration(centres: np.ndarray, object_points: np.ndarray) -> float:
    """Length of the mean unit vector from the object's centre to the cameras: 0 for cameras all around
    it, 1 for cameras all on one side (a facade, a forward-facing capture)."""
    c = 0.5 * (np.min(object_points, 0) + np.max(object_points, 0))
    d = np.asarray(centres, np.float64) - c
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return float(np.linalg.norm(d.mean(0)))


def choose_closing(setting: str, ground: str | None, centres: np.ndarray, vertices: np.ndarray) -> tuple[str, str]:
    """'ground', 'poisson' or 'holes' for mesh.closing, and why. ``ground``: what gave the ground plane
    ('marker plane', or 'rim plane': the fused surface's own flat open rim), None without one."""
    if ground:
        return "ground", f"the {ground} gives the ground: the underside is closed onto it"
    if setting != "auto":
        return setting, "mesh.closing"
    r = view_concentration(centres, vertices)
    if r <= 0.7:
        return "poisson", f"cameras all around the object (view concentration {r:.2f}): one closed surface"
    return "holes", f"cameras on one side (view concentration {r:.2f}): an open scene, holes capped up to mesh.max_hole_edges"


def close_by_poisson(ms, cfg, voxel: float, log=None) -> dict:
    """The current mesh replaced by its screened Poisson surface at about ``voxel`` (poisson_surface),
    trimmed by mesh.poisson_trim_voxels, and the bubbles it leaves removed. Returns its figures."""
    extent = float(np.max(np.ptp(ms.current_mesh().vertex_matrix(), axis=0)))
    info = poisson_surface(ms, poisson_depth(extent, voxel), log, cfg.poisson_trim_voxels * voxel)
    # the reconstruction can leave bubbles of its own: keep the main surface
    remove_small_pieces(ms, cfg.min_component_fraction)
    return info


def close_onto_ground(ms, cfg, ground: tuple, log=None):
    """The underside closed onto the ground z = 0 (close_to_ground with ``ground`` = (rim_tol, spacing,
    see_through)), after what the fusion frayed below it is cut off. Returns (ms, figures): a new
    MeshSet when it closed, the same one (and a 'skipped' reason) when it did not."""
    import pymeshlab as ml

    # what the fusion frayed below the ground goes: a rim that dips under z = 0 would have its band
    # to the ground fold back up through the surface (the sample's STL: ~1 100 crossing faces)
    ms.compute_selection_by_condition_per_vertex(condselect="z < 0")
    if ms.current_mesh().selected_vertex_number():
        ms.meshing_remove_selected_vertices()
        ms.meshing_remove_unreferenced_vertices()
        remove_small_pieces(ms, cfg.min_component_fraction)  # the cut can leave crumbs along the ground
    m = ms.current_mesh()
    gv, gf, gc, info = close_to_ground(m.vertex_matrix(), m.face_matrix(), m.vertex_color_matrix()[:, :3], *ground)
    if "skipped" in info:
        if log:
            log(f"[mesh] underside not closed onto the ground: {info['skipped']}; capping holes instead")
        return ms, info
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=gv, face_matrix=gf.astype(np.int32),
                        v_color_matrix=np.concatenate([gc, np.ones((len(gv), 1))], 1)))
    if log:
        log(f"[mesh] underside closed onto the ground: {info['ground_loops']} rim(s) on it, "
            f"{info['through_loops']} through-hole rim(s) extended down to it")
    return ms, info


def cap_holes(ms, max_edges: int, log=None) -> int:
    """Holes of at most ``max_edges`` edges capped (pymeshlab), retrying without the self-intersection
    test after a non-manifold repair; returns the faces added."""
    import pymeshlab as ml

    before = ms.current_mesh().face_number()
    # new faces must not stay selected, or a later quadric decimation silently does nothing; a
    # second pass without the self-intersection test closes the few tiny holes the first refuses
    for self_check in (True, False, False, False):
        if not self_check:  # what is left is usually a non-manifold rim: repair it, then retry
            ms.meshing_repair_non_manifold_edges()
            ms.meshing_repair_non_manifold_vertices()
        try:
            ms.meshing_close_holes(maxholesize=int(max_edges), newfaceselected=False, selfintersection=self_check)
        except ml.PyMeshLabException as e:  # a non-manifold rim: keep the holes, say so
            if log:
                log(f"[mesh] warning: holes not closed ({e})")
        if ms.get_topological_measures()["boundary_edges"] == 0:
            break
    return ms.current_mesh().face_number() - before
