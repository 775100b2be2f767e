"""Planar regions of a mesh: proposed from seed faces, split into connected pieces, refitted and grown;
and how far a mesh is from its planes."""
from __future__ import annotations

import numpy as np

from ..topology import face_adjacency, face_geometry


def plane_fit(points: np.ndarray, weights: np.ndarray):
    w = weights / weights.sum()
    c = (points * w[:, None]).sum(0)
    cov = ((points - c) * w[:, None]).T @ (points - c)
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, 0]
    return n, float(n @ c)


def find_planes(vertices, triangles, tol: float, max_angle_deg: float = 15.0, min_area: float = 0.0,
                max_planes: int = 24, seed: int = 0) -> list[dict]:
    """Planar regions of a mesh: each {normal, offset (n.x = offset), faces (indices), area, rms, max}
    where rms / max are the region's vertices' distances from its plane (before any snapping)."""
    from scipy.sparse.csgraph import connected_components

    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    normals, areas, centres = face_geometry(v, f)
    adj = face_adjacency(f)
    cos_max = np.cos(np.radians(max_angle_deg))
    free = np.ones(len(f), bool)
    rng = np.random.default_rng(seed)
    planes: list[dict] = []
    misses = 0
    while len(planes) < max_planes and misses < 8 and free.sum() >= 3:
        idx = np.nonzero(free)[0]
        # proposals from a seed face's own neighbourhood (two rings, least squares), seeds drawn by
        # area: small planes are found as readily as large ones; the proposal covering the most area
        # within tol wins
        best, best_area = None, 0.0
        if not (areas[idx] > 0).any():
            break
        p_area = areas[idx] / areas[idx].sum()
        # no more seeds than faces with area (a sliver left over cannot seed)
        for seed_face in rng.choice(idx, min(64, int((p_area > 0).sum())), replace=False, p=p_area):
            hood = np.zeros(len(f))
            hood[seed_face] = 1.0
            hood = adj @ (adj @ hood + hood) + hood > 0
            hood &= free
            if hood.sum() < 4:
                continue
            n, d = plane_fit(v[f[hood]].reshape(-1, 3), np.repeat(areas[hood], 3))
            near = (np.abs(v[f[idx]] @ n - d).max(1) < tol) & (np.abs(normals[idx] @ n) > cos_max)
            a = areas[idx][near].sum()
            if a > best_area:
                best, best_area = (n, d), a
        if best is None or best_area < min_area:
            break
        n, d = best
        cand = free & (np.abs(v[f] @ n - d).max(1) < tol) & (np.abs(normals @ n) > cos_max)
        sub = adj[cand][:, cand]
        _, lab = connected_components(sub, directed=False)
        cidx = np.nonzero(cand)[0]
        found = False
        for c in np.argsort(-np.bincount(lab, weights=areas[cidx])):
            region = cidx[lab == c]
            if areas[region].sum() < min_area:
                break
            region = grow_region(v, f, normals, areas, adj, region, free, tol, cos_max)
            if areas[region].sum() < min_area:
                continue
            n_r, d_r = plane_fit(v[f[region]].reshape(-1, 3), np.repeat(areas[region], 3))
            fitted = region
            for _ in range(2):  # refit on the region's core: its rim's faces (an edge's bevel) pull the plane
                res = np.abs(v[f[region]] @ n_r - d_r).max(1)
                # a robust scale: a lump fused onto the region (the sample's 8 mm block in a hole corner)
                # inflated the RMS enough to stay in the core, and leaned that wall 1.2 deg
                core = region[(res < 2.5 * 1.4826 * np.median(res)) & (np.abs(normals[region] @ n_r) > np.cos(np.radians(15)))]
                if len(core) < 3:
                    break
                n_r, d_r = plane_fit(v[f[core]].reshape(-1, 3), np.repeat(areas[core], 3))
                fitted = core
            dist = np.abs(v[np.unique(f[region])] @ n_r - d_r)
            w = np.repeat(areas[fitted], 3)
            planes.append({"normal": n_r, "offset": d_r, "faces": region, "area": float(areas[region].sum()),
                           "rms": float(np.sqrt(np.mean(dist ** 2))), "max": float(dist.max()),
                           "centre": (v[f[fitted]].reshape(-1, 3) * w[:, None]).sum(0) / w.sum()})
            free[region] = False
            found = True
        if not found:
            misses += 1
            free[cand] = False  # nothing large enough here: do not propose it again
    return planes


def grow_region(v, f, normals, areas, adj, region, free, tol, cos_max, rounds: int = 50):
    """Refit the region's plane and add the adjacent free faces that fit it, until nothing changes."""
    inside = np.zeros(len(f), bool)
    inside[region] = True
    for _ in range(rounds):
        n, d = plane_fit(v[f[inside]].reshape(-1, 3), np.repeat(areas[inside], 3))
        ring = (adj @ inside.astype(np.float64) > 0) & ~inside & free
        if not ring.any():
            break
        fits = ring & (np.abs(normals @ n) > cos_max) & (np.abs(v[f] @ n - d).max(1) < tol)
        if not fits.any():
            break
        inside |= fits
    return np.nonzero(inside)[0]


def regrow(vertices, triangles, planes: list[dict], moved: list, tol: float, max_angle_deg: float,
           rounds: int = 50) -> list[int]:
    """The regions whose plane was ``moved`` (a truthy entry) grown over the adjacent faces that fit the
    plane where it is now (corners within ``tol``, normal within ``max_angle_deg``), faces of other
    regions excepted; the plane is not refitted. Updates ``faces`` and ``area`` in place; returns the
    faces each gained. Why: a region found by fitting a rough surface is the part that fitted its
    first plane; placed by other evidence, its plane fits more of the face."""
    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    gained = [0] * len(planes)
    if not any(moved):
        return gained
    normals, areas, _ = face_geometry(v, f)
    adj = face_adjacency(f)
    free = np.ones(len(f), bool)
    for p in planes:
        free[np.asarray(p["faces"])] = False
    cos_max = np.cos(np.radians(max_angle_deg))
    for i, p in enumerate(planes):
        if not moved[i]:
            continue
        n, d = np.asarray(p["normal"], np.float64), float(p["offset"])
        fits = free & (np.abs(normals @ n) > cos_max) & (np.abs(v[f] @ n - d).max(1) < tol)
        inside = np.zeros(len(f), bool)
        inside[np.asarray(p["faces"])] = True
        for _ in range(rounds):
            ring = (adj @ inside.astype(np.float64) > 0) & ~inside & fits
            if not ring.any():
                break
            inside |= ring
        new = inside & free
        free &= ~new
        gained[i] = int(new.sum())
        p["faces"] = np.nonzero(inside)[0]
        p["area"] = float(areas[inside].sum())
    return gained


def reach(vertices, triangles, plane: dict, tol: float) -> np.ndarray:
    """(V,) mask: the vertices within ``tol`` of a region's plane, inside the box of its faces grown by
    ``tol``, and joined to the region's own vertices through such vertices. For a plane placed by other
    evidence than the faces (the photos): a rough face has many triangles turned too far to join the
    region, and their vertices would keep their scatter."""
    from scipy import sparse
    from scipy.sparse.csgraph import connected_components

    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    own = np.unique(f[np.asarray(plane["faces"])])
    lo, hi = v[own].min(0) - tol, v[own].max(0) + tol
    near = (np.abs(v @ np.asarray(plane["normal"]) - plane["offset"]) < tol) & np.all((v >= lo) & (v <= hi), 1)
    near[own] = True
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = e[near[e[:, 0]] & near[e[:, 1]]]
    graph = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(v), len(v)))
    _, comp = connected_components(graph, directed=False)
    return near & np.isin(comp, np.unique(comp[own]))


def enclosed_relief(vertices, triangles, plane: dict, near: np.ndarray, max_height: float,
                    min_vertices: int = 5) -> list[np.ndarray]:
    """Relief on a region that its plane's snap left: the connected sets of vertices not in ``near``
    (the snap's own), within ``max_height`` of the plane on either side, whose every neighbour outside
    the set is in ``near``: a lump or a pit the snapped face surrounds. A set joined to anything else (a
    wall rising from the face, the next face past an edge) is not relief of this plane. Returns the
    sets' vertex indices, each of ``min_vertices`` or more. A lump fused onto a face (the sample's hole
    walls carry density blobs 3-5 mm proud of them) is one; so is a real boss, which the photos then
    keep (photos.relief_seen)."""
    from scipy import sparse
    from scipy.sparse.csgraph import connected_components

    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    near = np.asarray(near, bool)
    height = np.abs(v @ np.asarray(plane["normal"], np.float64) - plane["offset"])
    cand = ~near & (height <= max_height)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    inner = e[cand[e[:, 0]] & cand[e[:, 1]]]
    graph = sparse.coo_matrix((np.ones(len(inner)), (inner[:, 0], inner[:, 1])), shape=(len(v), len(v)))
    _, comp = connected_components(graph, directed=False)
    # a set with a neighbour that is neither in it nor snapped is joined to something else
    leaks = e[cand[e[:, 0]] & ~cand[e[:, 1]] & ~near[e[:, 1]], 0]
    joined = np.zeros(comp.max() + 1, bool)
    joined[comp[leaks]] = True
    sets = np.unique(comp[cand])
    sizes = np.bincount(comp[cand], minlength=comp.max() + 1)
    return [np.nonzero(cand & (comp == c))[0] for c in sets if not joined[c] and sizes[c] >= min_vertices]


def plane_residuals(vertices, triangles, planes: list[dict], tol: float, max_angle_deg: float = 10.0) -> list:
    """Per plane (as flatten_mesh reports them), for a mesh re-extracted after the snapping: RMS distance
    from it of the vertices on it (within ``tol``, inside its region's box grown by ``tol``, vertex normal
    within ``max_angle_deg`` of the plane's: the rounded edges the re-extraction leaves are not the plane)."""
    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
    out = []
    for p in planes:
        n = np.asarray(p["normal"])
        lo, hi = np.asarray(p["box"][0]) - tol, np.asarray(p["box"][1]) + tol
        d = v @ n - p["offset"]
        sel = (np.abs(d) < tol) & np.all((v >= lo) & (v <= hi), 1) & (np.abs(vn @ n) > np.cos(np.radians(max_angle_deg)))
        out.append(float(np.sqrt(np.mean(d[sel] ** 2))) if sel.any() else None)
    return out
