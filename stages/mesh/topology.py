"""Face geometry and connectivity of a triangle mesh: what the mesh stage's steps share.

Pure functions on (V, 3) float vertices and (F, 3) int triangles (and, where named, a pymeshlab
MeshSet), no config and no files.
"""
from __future__ import annotations

import numpy as np


def face_geometry(v: np.ndarray, f: np.ndarray):
    e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    n = np.cross(e1, e2)
    area2 = np.linalg.norm(n, axis=1)
    return n / np.maximum(area2, 1e-300)[:, None], 0.5 * area2, v[f].mean(1)


def surface_area(vertices, triangles) -> float:
    return float(face_geometry(np.asarray(vertices, np.float64), np.asarray(triangles, np.int64))[1].sum())


def face_adjacency(f: np.ndarray):
    """Sparse (F, F) matrix of faces sharing an edge."""
    from scipy import sparse

    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
    fid = np.tile(np.arange(len(f)), 3)
    key = e[:, 0] * (int(f.max()) + 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    k, fo = key[order], fid[order]
    same = k[1:] == k[:-1]
    a, b = fo[:-1][same], fo[1:][same]
    adj = sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(len(f), len(f))).tocsr()
    return (adj + adj.T).tocsr()


def boundary_loops(n_vertices: int, triangles) -> list[list[int]]:
    """The mesh's boundary loops, each a list of vertex indices in the direction of its faces' border
    half-edges. A rim vertex where two loops touch (two border edges leave it) splits them in two."""
    f = np.asarray(triangles, np.int64)
    if len(f) == 0:
        return []
    half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = half[:, 0] * (n_vertices + 1) + half[:, 1]
    twin = half[:, 1] * (n_vertices + 1) + half[:, 0]
    border = half[~np.isin(key, twin)]
    leaving: dict[int, list[int]] = {}
    for i, a in enumerate(border[:, 0].tolist()):
        leaving.setdefault(a, []).append(i)
    used = np.zeros(len(border), bool)
    loops = []
    for first in range(len(border)):
        if used[first]:
            continue
        path, at, e = [], {}, first
        while True:  # walk border edges head to tail; a return to a vertex on the path closes a loop
            used[e] = True
            at[int(border[e, 0])] = len(path)
            path.append(int(border[e, 0]))
            head = int(border[e, 1])
            if head in at:
                j = at[head]
                loops.append(path[j:])
                for u in path[j:]:
                    del at[u]
                path = path[:j]
                if not path:
                    break
            nxt = [k for k in leaving.get(head, []) if not used[k]]
            if not nxt:  # a rim with inconsistent orientation: what is left of it stays open
                break
            e = nxt[0]
    return loops


def largest_component_faces(ms) -> int:
    import open3d as o3d

    m = ms.current_mesh()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertex_matrix()),
                                     o3d.utility.Vector3iVector(m.face_matrix()))
    _, counts, _ = mesh.cluster_connected_triangles()
    return int(np.max(counts)) if len(counts) else 0
