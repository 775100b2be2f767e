"""The mesh as a CAD kernel needs it: closed, manifold, no face crossing another. The closed surface
re-extracted as the boundary of the volume it encloses (remesh_solid), and faces that still cross cut
out and refilled (remove_crossing_faces), both checked with export.true_crossings."""
from __future__ import annotations

import numpy as np

from .export import true_crossings
from .topology import largest_component_faces, surface_area


def crossing_face_ids(ms) -> np.ndarray:
    """The faces of the current mesh that cross another: pymeshlab's candidates, checked
    (export.true_crossings; the selection is cleared)."""
    ms.compute_selection_by_self_intersections_per_face()
    m = ms.current_mesh()
    flagged = np.nonzero(m.face_selection_array())[0]
    ms.set_selection_none()
    return true_crossings(m.vertex_matrix(), m.face_matrix(), flagged)


def crossing_faces(ms) -> int:
    return int(len(crossing_face_ids(ms)))


def remove_crossing_faces(ms, rounds: int = 4) -> dict:
    """Faces that cross another are cut out and their holes closed (refusing new crossings), a few
    rounds, each cutting one ring of neighbours wider than the last (a refill in a hole as tight as the
    crossing pair can fold the same way again: the sample's CAD mesh kept 2 crossing faces). Marching
    cubes leaves the odd folded pair where the inside is one cell thin (a balanced robovision capture:
    2 of 265 554 faces)."""
    import pymeshlab as ml

    out = {"faces_removed": 0, "faces_added": 0, "left": 0}
    for ring in range(rounds):
        bad = np.union1d(crossing_face_ids(ms), pinched_face_ids(ms))
        if len(bad) == 0:
            break
        m = ms.current_mesh()
        before = m.face_number()
        keep = np.ones(before, bool)
        keep[bad] = False
        faces = m.face_matrix()
        for _ in range(ring):
            keep &= ~np.isin(faces, np.unique(faces[~keep])).any(axis=1)
        mesh = ml.Mesh(vertex_matrix=m.vertex_matrix(), face_matrix=m.face_matrix()[keep],
                       v_color_matrix=m.vertex_color_matrix()) if m.has_vertex_color() else \
            ml.Mesh(vertex_matrix=m.vertex_matrix(), face_matrix=m.face_matrix()[keep])
        ms.add_mesh(mesh)  # beside the others (decimate keeps the full mesh as mesh 0 for its Hausdorff)
        ms.meshing_remove_unreferenced_vertices()
        ms.meshing_repair_non_manifold_edges()
        ms.meshing_repair_non_manifold_vertices()
        removed = before - ms.current_mesh().face_number()
        # refusing new crossings first; a hole that refuses (the sample's CAD mesh: 2 faces out, none
        # back) is closed anyway, and the next round checks what that made
        for self_check in (True, False):
            try:
                ms.meshing_close_holes(maxholesize=64 * (ring + 1), newfaceselected=False,
                                       selfintersection=self_check)
            except ml.PyMeshLabException:
                pass
            if ms.get_topological_measures()["boundary_edges"] == 0:
                break
        out["faces_removed"] += removed
        out["faces_added"] += ms.current_mesh().face_number() - (before - removed)
    out["left"] = crossing_faces(ms)
    out["pinched_left"] = int(len(pinched_face_ids(ms)))
    return out


def pinched_face_ids(ms) -> np.ndarray:
    """Faces around a vertex that shares its float32 position with another: pymeshlab's repair of a
    non-manifold vertex splits it in place, and the STL reader merges it back (not a solid)."""
    m = ms.current_mesh()
    v32 = np.asarray(m.vertex_matrix(), np.float32)
    _, inverse, counts = np.unique(v32, axis=0, return_inverse=True, return_counts=True)
    shared = counts[inverse.reshape(-1)] > 1
    if not shared.any():
        return np.zeros(0, np.int64)
    return np.nonzero(shared[m.face_matrix()].any(axis=1))[0]


PARITY_DIRECTIONS = np.array([[0.5773, 0.5774, 0.5775], [-0.7071, 0.0113, 0.7070], [0.1044, -0.9945, 0.0089]])
PARITY_DIRECTIONS /= np.linalg.norm(PARITY_DIRECTIONS, axis=1, keepdims=True)
"""Not along the grid axes (a ray along a row of grid points would run in the faces of an axis-aligned
box's walls)."""


def grid_phase(vertices, triangles, cell: float, floor: float = 0.05, steps: int = 20,
               max_angle_deg: float = 2.0, min_area_fraction: float = 0.01) -> np.ndarray:
    """Per axis, where a grid of ``cell`` starting at the lowest vertex should start, in cells
    (0 <= phase < 1, in steps of 1 / ``steps``): as little as possible of the faces square to that axis
    within ``floor`` cell plus a step of a plane of grid points. remesh_solid never lets a grid point's
    distance fall under ``floor`` (against slivers), so such a face would come out moved by up to
    ``floor`` cell: with the grid starting at the lowest point, a snapped underside always did (0.05
    cell, the sample's 0.049 mm), and a snapped top where it happened to land near one. The grid moves
    only where more than ``min_area_fraction`` of the surface would be so moved, to the first phase with
    the least such area: a surface with no large flat face keeps the grid it had (phase 0)."""
    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    phases = np.arange(steps) / steps
    out = np.zeros(3)
    if not len(f):
        return out
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area = np.linalg.norm(n, axis=1)
    keep = area > 0
    n, area, centre = n[keep] / area[keep, None], area[keep], v[f[keep]].mean(1)
    near = floor + 1.0 / steps
    for a in range(3):
        square = np.abs(n[:, a]) >= np.cos(np.radians(max_angle_deg))
        if not square.any():
            continue
        # t: a face's place in cells above the lowest vertex; with the grid started (3 + phase) cells
        # below that vertex, the face lies (t + phase) mod 1 cells above a plane of grid points
        t = (centre[square, a] - v[:, a].min()) / cell
        off = np.abs(((t[None, :] + phases[:, None]) + 0.5) % 1.0 - 0.5)
        cost = ((off < near) * area[square][None, :]).sum(1)
        if cost[0] > min_area_fraction * area.sum():
            out[a] = phases[int(np.argmin(cost))]
    return out


def remesh_solid(vertices, triangles, colours, cell: float, min_component_fraction: float = 0.01,
                 keep_square_faces: bool = False, corners: list | None = None, on_ground: bool = False):
    """The closed surface re-extracted as the boundary of what it encloses: inside/outside from ray
    parity (a majority of three fixed directions per grid point), the zero crossing placed by
    the distance to the surface, marching cubes on a grid of ``cell``. Whatever the input's folds (the
    ground closing's walls through the surface, Poisson's bubbles), the result is the boundary of a
    volume: closed, manifold and free of crossing faces, which is what a CAD kernel asks of an STL.

    Distances are computed only where the inside changes within a grid point's 3x3x3 neighbourhood: the
    corners of the cells marching cubes cuts, a thin shell (a distance query costs ten occupancy
    queries). Colours come from the nearest input vertex. With ``keep_square_faces`` (a levelled frame,
    where the faces square to an axis are the ground and the planes squared to it) the grid starts
    where it moves none of them (grid_phase). ``corners``: planes.CornerZone, concave corners of known
    planes whose own signed distance replaces the surface's there. ``on_ground``: the object stands on
    z = 0 and nothing of it lies below (the volume is cut there). Returns (vertices, triangles, colours,
    info)."""
    import time

    import open3d as o3d
    from scipy import ndimage
    from scipy.spatial import cKDTree
    from skimage.measure import marching_cubes

    t0 = time.perf_counter()
    v = np.asarray(vertices, np.float64)
    # in any other frame a face square to an axis is chance, and moving the grid for it only reshuffles
    # the cells (robovision 12_12_50's flat cut: Chamfer 2.225 -> 2.232 %, CAD max 0.199 -> 0.342 %)
    phase = grid_phase(v, triangles, cell) if keep_square_faces else np.zeros(3)
    lo = v.min(0) - (3 + phase) * cell
    shape = np.ceil((v.max(0) + 3 * cell - lo) / cell).astype(np.int64) + 1
    # in the grid's own frame (origin at lo) so that float32 keeps sub-cell precision far from the origin
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((v - lo).astype(np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    axes = [cell * np.arange(n, dtype=np.float32) for n in shape]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    # parity along three fixed directions, the majority decides: open3d's own occupancy draws its ray
    # directions at random, and a grid point whose ray grazes an edge then flips between runs
    pts = grid.reshape(-1, 3)
    votes = np.zeros(len(pts), np.int8)
    for d in PARITY_DIRECTIONS:
        rays = np.concatenate([pts, np.broadcast_to(d, pts.shape)], 1).astype(np.float32)
        votes += (scene.count_intersections(o3d.core.Tensor(rays)).numpy() % 2).astype(np.int8)
    inside = (votes >= 2).reshape(grid.shape[:3])
    inside[[0, -1]], inside[:, [0, -1]], inside[:, :, [0, -1]] = False, False, False  # the padding is outside
    band = ndimage.maximum_filter(inside, size=3) != ndimage.minimum_filter(inside, size=3)
    dist_all = np.full(inside.shape, np.inf, np.float32)
    dist_all[band] = scene.compute_distance(o3d.core.Tensor(grid[band])).numpy()
    # the inside can change between two grid points only where the surface passes between them, within a
    # cell of both: a point further off whose neighbour disagrees has the wrong parity (the input's own
    # folds, rays through a gap); it takes its neighbours' majority. Left alone, such points made flat
    # sheets at the cells' mid-planes that crossed the surface (robovision: 8-24 crossing faces per STL)
    flipped = 0
    for _ in range(3):
        suspect = band & (dist_all > cell) & (ndimage.maximum_filter(inside, size=3)
                                              != ndimage.minimum_filter(inside, size=3))
        if not suspect.any():
            break
        vote = ndimage.uniform_filter(inside.astype(np.float32), size=3) * 27 - inside  # the 26 neighbours
        new = vote > 13
        flipped += int((new[suspect] != inside[suspect]).sum())
        inside[suspect] = new[suspect]
        band = ndimage.maximum_filter(inside, size=3) != ndimage.minimum_filter(inside, size=3)
        todo = band & np.isinf(dist_all)
        if todo.any():
            dist_all[todo] = scene.compute_distance(o3d.core.Tensor(grid[todo])).numpy()
    sdf = np.where(inside, -2.0 * cell, 2.0 * cell).astype(np.float32)
    # never near zero: a grid point on the surface gives marching cubes coincident vertices and slivers
    # (degenerate faces, and crossings once an STL rounds them to float32)
    dist = np.clip(dist_all[band], 0.05 * cell, 2.0 * cell)
    sdf[band] = np.where(inside[band], -dist, dist)
    cornered = 0
    if corners:
        flat = sdf.reshape(-1)  # a view: the corners write into sdf
        for corner in corners:
            cornered += corner.apply(pts.astype(np.float64) + lo, flat, cell, 0.05 * cell)
    below = 0
    if on_ground:
        # the volume less the half-space under the ground: a grid point there whose parity a fold near the
        # ground flipped cut a pit under it (the sample's hole corners: 0.4 mm deep, one cell wide)
        z = (grid[..., 2] + lo[2]).astype(np.float32)
        cut = np.clip(np.maximum(sdf, -z), -2.0 * cell, 2.0 * cell)
        cut = np.where(np.abs(cut) < 0.05 * cell, np.where(cut < 0, -0.05, 0.05) * cell, cut)
        below = int(((cut > 0) & (sdf < 0)).sum())
        sdf = cut.astype(np.float32)
    mv, mf, _, _ = marching_cubes(sdf, 0.0, spacing=(cell,) * 3, allow_degenerate=False)
    mf = mf.astype(np.int64)
    # bubbles where the input's parity flips inside a fold: keep the pieces that carry the surface. In
    # units where the mesh is about 100 across: pymeshlab's crossing test has absolute tolerances and
    # missed, on a 6 cm object in metres, the crossings it found once the STL was in millimetres
    import pymeshlab as ml

    k = 100.0 / max(float(np.linalg.norm(np.ptp(mv, axis=0))), 1e-300)
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=mv.astype(np.float64) * k, face_matrix=mf.astype(np.int32)))
    faces_mc = len(mf)

    largest = largest_component_faces(ms)
    ms.meshing_remove_connected_component_by_face_number(
        mincomponentsize=max(1, int(min_component_fraction * largest)), removeunref=True)
    repaired = remove_crossing_faces(ms)
    m = ms.current_mesh()
    mv, mf = m.vertex_matrix().astype(np.float64) / k + lo, m.face_matrix().astype(np.int64)
    _, nearest = cKDTree(v).query(mv, workers=-1)
    info = {"cell": float(cell), "grid": [int(n) for n in shape], "grid_phase": [round(float(x), 3) for x in phase],
            "distance_queries": int(np.isfinite(dist_all).sum()),
            "parity_flipped": flipped, "corner_cells_flipped": cornered, "cut_under_ground": below,
            "faces_marching_cubes": int(faces_mc), "faces": int(len(mf)),
            "faces_in_bubbles_removed": int(faces_mc - len(mf) - repaired["faces_added"] + repaired["faces_removed"]),
            "crossing_faces_repaired": repaired, "seconds": round(time.perf_counter() - t0, 2)}
    return mv, mf, np.asarray(colours, np.float64)[nearest], info


def reextract(v, f, col, cfg, voxel: float, levelled: bool, corners: list, on_ground: bool, log=None):
    """The closed surface re-extracted as the boundary of the volume it encloses (remesh_solid), on cells
    of mesh.solid_cell_voxels fusion voxels, no finer than mesh.max_faces allows. Returns (v, f, col,
    figures, cell)."""
    area = surface_area(v, f)
    cell = cfg.solid_cell_voxels * voxel
    if cfg.max_faces:  # about 3 faces per cell of area (measured on robovision's bumpy surfaces)
        cell = max(cell, float(np.sqrt(3.0 * area / cfg.max_faces)))
    vs, fs, cs, info = remesh_solid(v, f, col, cell, cfg.min_component_fraction, levelled, corners, on_ground)
    if cfg.max_faces and len(fs) > 1.1 * cfg.max_faces:  # the estimate was short: once more, coarser
        cell *= float(np.sqrt(len(fs) / cfg.max_faces))
        vs, fs, cs, info = remesh_solid(v, f, col, cell, cfg.min_component_fraction, levelled, corners, on_ground)
    if log:
        log(f"[mesh] re-extracted as the boundary of the enclosed volume (cell {cell:.4g}): "
            f"{len(fs)} faces, {info['seconds']} s")
    return vs, fs, cs, info, cell
