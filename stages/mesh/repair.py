"""Repair of the fused surface with pymeshlab: duplicates, degenerate faces, small pieces, non-manifold
edges and vertices; smoothing and the face budget; needle tips and pits moved back."""
from __future__ import annotations

import numpy as np

from .topology import largest_component_faces


def _corner_angle_sums(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Per vertex of (v, f), the sum of its faces' corner angles there, in radians (a zero-area
    corner adds 0)."""
    angles = np.zeros(len(v))
    for k in range(3):
        a, b, c = f[:, k], f[:, (k + 1) % 3], f[:, (k + 2) % 3]
        u, w = v[b] - v[a], v[c] - v[a]
        # atan2 of |u x w| and u.w: exact for the near-flat corners a plain arccos of the cosine rounds off
        np.add.at(angles, a, np.arctan2(np.linalg.norm(np.cross(u, w), axis=1), np.einsum("ij,ij->i", u, w)))
    return angles


def vertex_angle_sums(vertices, triangles) -> np.ndarray:
    """Per vertex, the sum of its faces' corner angles there, in degrees, pooled over the vertices at
    the same position (marching cubes repeats a vertex where the surface passes through a grid point):
    360 on a flat or folded sheet, less at a cone's tip (270 at a cube's corner); 0 on no face."""
    positions, position = np.unique(np.asarray(vertices, np.float64), axis=0, return_inverse=True)
    position = position.ravel()
    return np.degrees(_corner_angle_sums(positions, position[np.asarray(triangles, np.int64)]))[position]


def despike(vertices, triangles, max_angle_sum_deg: float, rounds: int = 5):
    """Move each vertex off the rim whose corner angles sum under ``max_angle_sum_deg`` (a needle tip or
    a pit one vertex wide) to the centroid of its edge neighbours, and again for the tips that move
    uncovers, up to ``rounds`` times; vertices at one position move together, to their neighbours'
    centroid. Returns (vertices, {"vertices_moved", "rounds", "max_move"})."""
    import scipy.sparse as sp

    v = np.array(vertices, np.float64)
    positions, position = np.unique(v, axis=0, return_inverse=True)
    position = position.ravel()
    n = len(positions)
    fp = position[np.asarray(triangles, np.int64)]  # the mesh welded by position
    edges = np.sort(np.concatenate([fp[:, [0, 1]], fp[:, [1, 2]], fp[:, [2, 0]]]), axis=1)
    edges = edges[edges[:, 0] != edges[:, 1]]
    adjacency = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    adjacency = ((adjacency + adjacency.T) > 0).astype(np.float64).tocsr()
    valence = np.asarray(adjacency.sum(axis=1)).ravel()
    candidate = np.zeros(n, bool)
    candidate[fp.ravel()] = True
    # a rim's vertices sum to 180 or less where the surface is open: not tips
    key, count = np.unique(edges[:, 0] * n + edges[:, 1], return_counts=True)
    candidate[np.concatenate([key[count == 1] // n, key[count == 1] % n])] = False
    moved = np.zeros(n, bool)
    max_move, done = 0.0, 0
    for done in range(1, rounds + 1):
        sharp = np.nonzero(candidate & (np.degrees(_corner_angle_sums(positions, fp)) < max_angle_sum_deg))[0]
        if not len(sharp):
            done -= 1
            break
        target = (adjacency[sharp] @ positions) / valence[sharp, None]
        max_move = max(max_move, float(np.linalg.norm(target - positions[sharp], axis=1).max()))
        positions[sharp] = target
        moved[sharp] = True
    out = v.copy()  # the others bit for bit
    moved_vertices = moved[position]
    out[moved_vertices] = positions[position[moved_vertices]]
    return out, {"vertices_moved": int(moved_vertices.sum()), "rounds": done, "max_move": max_move}


def remove_small_pieces(ms, min_fraction: float) -> int:
    """Connected pieces with fewer faces than ``min_fraction`` of the largest removed from the current
    mesh of pymeshlab MeshSet ``ms``; returns how many faces went."""
    largest = largest_component_faces(ms)
    before = ms.current_mesh().face_number()
    ms.meshing_remove_connected_component_by_face_number(mincomponentsize=max(1, int(min_fraction * largest)),
                                                         removeunref=True)
    return before - ms.current_mesh().face_number()


def repair(vertices, triangles, colours, cfg):
    """The fused surface as a pymeshlab MeshSet, with duplicate vertices and faces, degenerate faces,
    pieces under mesh.min_component_fraction of the largest, and non-manifold edges and vertices
    removed or repaired. Returns (ms, figures)."""
    import pymeshlab as ml

    ms = ml.MeshSet()
    rgba = np.concatenate([np.asarray(colours, np.float64), np.ones((len(vertices), 1))], 1)
    ms.add_mesh(ml.Mesh(vertex_matrix=np.asarray(vertices, np.float64), face_matrix=np.asarray(triangles, np.int32),
                        v_color_matrix=rgba))
    figures = {"faces_in": int(len(triangles))}
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    figures["faces_in_small_pieces_removed"] = remove_small_pieces(ms, cfg.min_component_fraction)
    ms.meshing_repair_non_manifold_edges()
    ms.meshing_repair_non_manifold_vertices()
    return ms, figures


def smooth_and_budget(ms, cfg, figures: dict):
    """mesh.smooth_steps of Taubin smoothing, then quadric decimation to mesh.max_faces (topology
    kept, non-manifold edges it leaves repaired and their holes capped). Returns (vertices, triangles,
    colours) as arrays."""
    if cfg.smooth_steps > 0:
        ms.apply_coord_taubin_smoothing(stepsmoothnum=int(cfg.smooth_steps))
    if cfg.max_faces and ms.current_mesh().face_number() > cfg.max_faces:
        # preservetopology: without it a collapse can pinch two sheets into one edge (a walnut's Poisson
        # surface came out of decimation with non-manifold edges and no longer watertight)
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(cfg.max_faces), preservenormal=True,
                                                    preservetopology=True, optimalplacement=True, autoclean=True)
        figures["decimated_to"] = ms.current_mesh().face_number()
        if ms.get_topological_measures()["non_two_manifold_edges"] > 0:
            ms.meshing_repair_non_manifold_edges()
            ms.meshing_repair_non_manifold_vertices()
            if cfg.max_hole_edges > 0:
                ms.meshing_close_holes(maxholesize=int(cfg.max_hole_edges), newfaceselected=False, selfintersection=False)
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    col = m.vertex_color_matrix()[:, :3] if m.has_vertex_color() else np.full((m.vertex_number(), 3), 0.7)
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64), col
