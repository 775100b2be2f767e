"""Flat where the object is flat: planar regions found on the mesh, and (mesh.planes.flatten) their
vertices snapped onto the fitted planes, with the vertices where two or three regions meet put on
their intersection line or corner, so that edges stay sharp.

Regions: a plane is proposed from the neighbourhood of seed faces drawn by area; the faces within
``tol`` of it whose normals are within ``max_angle_deg`` of its normal are split into connected pieces; each piece large enough is
refitted (area-weighted) and grown over adjacent faces that fit it too. Repeated on the faces left.

Where the photos placed a plane (photos.py) its region is trusted further: grown over what fits
the plane where it now is, and along its edges with other known planes the surface is put onto them
(a fused groove or a corner fill is not the object's)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..topology import face_adjacency, face_geometry
from .find import enclosed_relief, find_planes, reach, regrow
from .photos import placed, ray_scene, refine_planes, relief_seen
from .square import square_planes


def _outward(v: np.ndarray, f: np.ndarray, planes: list[dict]) -> list[tuple[np.ndarray, float]]:
    """Per plane (normal, offset) with the normal turned out of the material, the way its region's
    faces are wound."""
    normals, areas, _ = face_geometry(v, f)
    out = []
    for p in planes:
        fa = np.asarray(p["faces"])
        s = float(np.sign((normals[fa] @ np.asarray(p["normal"]) * areas[fa]).sum()) or 1.0)
        out.append((s * np.asarray(p["normal"], np.float64), s * float(p["offset"])))
    return out


def corner_fills(vertices, triangles, planes: list[dict], from_photos: list, tol: float,
                 min_angle_deg: float = 30.0, max_depth_tol: float = 10.0) -> dict:
    """Regions that fill a concave corner between two planes the photos placed: {fill: (a, b)}. A fill
    is a region the photos would move beyond the offsets they tried, in towards the material (its
    plane is not where the surface is), or one no two views see enough of, whose vertices lie in front
    of (outside) both a and b, two placed planes at least ``min_angle_deg`` apart, the pair it is
    nearest (its vertices' mean distance from the two planes together, under ``max_depth_tol`` tol).
    Why: a radiance field fills a deep concave corner (the sample's through-hole corners: a 45 deg strip
    11 mm wide), and the plane finder finds the fill as a plane of its own; the photos agree on the two
    walls, and on the fill nowhere."""

    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    outward = _outward(v, f, planes)
    good = [i for i, ph in enumerate(from_photos) if placed(ph)]
    max_depth = max_depth_tol * tol
    cos_max = np.cos(np.radians(min_angle_deg))
    fills = {}
    for i, ph in enumerate(from_photos):
        if not ph or placed(ph):
            continue
        # the photos would move it beyond the sweep on the material's side, or no two views see it (deep
        # in the corner); not a face they see and agree little on (weak texture)
        if "best_shift_beyond" in ph:
            if np.sign(ph["best_shift_beyond"]) != -np.sign(outward[i][0] @ np.asarray(planes[i]["normal"])):
                continue
        elif not ph.get("unseen"):
            continue
        x = v[np.unique(f[np.asarray(planes[i]["faces"])])]
        best = None
        for ai, a in enumerate(good):
            for b in good[ai + 1:]:
                if abs(outward[a][0] @ outward[b][0]) > cos_max:
                    continue
                da, db = x @ outward[a][0] - outward[a][1], x @ outward[b][0] - outward[b][1]
                # in front of both, and near them: the corner the fill sits in, not one across the hole
                depth = float(np.mean(da + db))
                in_front = np.mean(np.minimum(da, db) > -tol) >= 0.8
                if in_front and depth < max_depth and (best is None or depth < best[0]):
                    best = (depth, a, b)
        if best is not None:
            fills[i] = best[1:]
    return fills


def edge_bands(vertices, triangles, planes: list[dict], trusted: list[bool], width: float,
               min_angle_deg: float = 30.0) -> np.ndarray:
    """(V, P) mask: for each pair of ``trusted`` planes at least ``min_angle_deg`` apart, the vertices
    within ``width`` of both (inside both regions' boxes grown by ``width``), each for the nearer of
    the two. Why: along a concave edge the fused surface strays further than the snap's tolerance,
    inwards as a groove (the sample's box sides, 1-1.7 mm deep over their lowest 4 mm, where they meet
    the ground) or outwards as a fill (its through-hole corners); where both planes are known, the
    surface there is one of them."""
    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    out = np.zeros((len(v), len(planes)), bool)
    ids = [i for i, t in enumerate(trusted) if t]
    boxes = {}
    for i in ids:
        x = v[np.unique(f[np.asarray(planes[i]["faces"])])]
        boxes[i] = (x.min(0) - width, x.max(0) + width)
    dist = {i: v @ np.asarray(planes[i]["normal"], np.float64) - float(planes[i]["offset"]) for i in ids}
    cos_max = np.cos(np.radians(min_angle_deg))
    for k, a in enumerate(ids):
        for b in ids[k + 1:]:
            if abs(np.asarray(planes[a]["normal"]) @ np.asarray(planes[b]["normal"])) > cos_max:
                continue
            band = (np.abs(dist[a]) < width) & (np.abs(dist[b]) < width)
            for i in (a, b):
                band &= np.all((v >= boxes[i][0]) & (v <= boxes[i][1]), 1)
            nearer_a = np.abs(dist[a]) <= np.abs(dist[b])
            out[band & nearer_a, a] = True
            out[band & ~nearer_a, b] = True
    return out


@dataclass
class CornerZone:
    """A concave corner two known planes make, for the solid re-extraction: each plane as (normal
    turned out of the material, offset); the box and the span along the corner's edge (``along``) where
    both regions are; ``width``, how far from either plane the corner is taken as theirs."""
    planes: tuple
    lo: np.ndarray
    hi: np.ndarray
    along: np.ndarray
    span: tuple
    width: float

    def apply(self, points: np.ndarray, sdf: np.ndarray, cell: float, floor: float) -> int:
        """Updates ``sdf`` (signed distance at ``points``, negative inside) in place with the corner's
        own: within ``width`` of both planes and not behind both, the distance to the nearer plane in
        front of both, to the plane it is behind otherwise. Returns how many values changed sign."""
        t = points @ self.along
        idx = np.nonzero(np.all((points >= self.lo) & (points <= self.hi), 1) & (t >= self.span[0])
                         & (t <= self.span[1]))[0]
        if not len(idx):
            return 0
        (na, oa), (nb, ob) = self.planes
        da, db = points[idx] @ na - oa, points[idx] @ nb - ob
        zone = (da < self.width) & (db < self.width) & (da > -2 * cell) & (db > -2 * cell) & ((da > 0) | (db > 0))
        new = sdf[idx].copy()
        air = zone & (da > 0) & (db > 0)
        new[air] = np.clip(np.minimum(da[air], db[air]), floor, 2 * cell)
        for behind, d in ((zone & (da <= 0), da), (zone & (db <= 0), db)):
            new[behind] = -np.clip(-d[behind], floor, 2 * cell)
        flipped = int((np.sign(new) != np.sign(sdf[idx])).sum())
        sdf[idx] = new
        return flipped


def corner_zones(vertices, triangles, planes: list[dict], trusted: list[bool], width: float,
                 min_angle_deg: float = 30.0) -> list[CornerZone]:
    """The concave corners of pairs of ``trusted`` planes at least ``min_angle_deg`` apart: each region
    lies in front of the other plane and reaches within 2 ``width`` of it. Why: flatten puts the
    vertices of a fill in such a corner onto the nearer plane (edge_bands), but the faces between the
    two planes' vertices still cut the corner, and the re-extraction follows them: the sample's
    through-hole corner at x = +40, y = -17.5 mm kept a 45 deg strip 3-4 mm across up its whole height
    (half the squared flatness error left after a rigid best fit). The corner itself is known."""
    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    ids = [i for i, t in enumerate(trusted) if t]
    if len(ids) < 2:
        return []
    side = dict(zip(ids, _outward(v, f, [planes[i] for i in ids])))
    own = {i: v[np.unique(f[planes[i]["faces"]])] for i in ids}
    cos_max = np.cos(np.radians(min_angle_deg))
    out = []
    for k, a in enumerate(ids):
        for b in ids[k + 1:]:
            (na, oa), (nb, ob) = side[a], side[b]
            if abs(na @ nb) > cos_max:
                continue
            a_on_b, b_on_a = own[a] @ nb - ob, own[b] @ na - oa
            # a fill in the corner keeps the regions apart by its width
            if not (np.median(a_on_b) > 0 and np.median(b_on_a) > 0 and a_on_b.min() < 2 * width
                    and b_on_a.min() < 2 * width):
                continue
            along = np.cross(na, nb) / np.linalg.norm(np.cross(na, nb))
            span = (max((own[a] @ along).min(), (own[b] @ along).min()) + width,
                    min((own[a] @ along).max(), (own[b] @ along).max()) - width)
            if span[1] > span[0]:
                lo = np.maximum(own[a].min(0), own[b].min(0)) - width
                hi = np.minimum(own[a].max(0), own[b].max(0)) + width
                out.append(CornerZone(((na, oa), (nb, ob)), lo, hi, along, span, float(width)))
    return out


def flatten(vertices, triangles, planes: list[dict], tol: float, stiffness: float = 1e6,
            min_edge_angle_deg: float = 30.0, extra=None):
    """Vertices of each region, and those within ``tol`` of a region plane that touches them within two
    rings (and those ``extra``, (V, P), gives a plane), moved onto the plane(s): one plane, its
    projection; two, the nearest point of their intersection line; three, their corner (least squares
    with a small pull to the original position, so near-parallel planes stay well posed). Returns
    (vertices, moved mask)."""
    from scipy import sparse

    v = np.asarray(vertices, np.float64)
    f = np.asarray(triangles, np.int64)
    if not planes:
        return v.copy(), np.zeros(len(v), bool)
    P = len(planes)
    label = np.full(len(f), -1)
    for i, p in enumerate(planes):
        label[p["faces"]] = i
    vf = sparse.coo_matrix((np.ones(3 * len(f)), (f.reshape(-1), np.repeat(np.arange(len(f)), 3))),
                           shape=(len(v), len(f))).tocsr()
    lab = label >= 0
    onehot = sparse.coo_matrix((np.ones(lab.sum()), (np.nonzero(lab)[0], label[lab])), shape=(len(f), P)).tocsr()
    ring1 = (vf @ onehot).toarray() > 0  # (V, P): a face of the region touches the vertex
    ring2 = (vf @ (vf.T @ (vf @ onehot))).toarray() > 0
    normals = np.stack([p["normal"] for p in planes])
    offsets = np.array([p["offset"] for p in planes])
    dist = np.abs(v @ normals.T - offsets[None])
    use = ring1 | (ring2 & (dist < tol))
    if extra is not None:  # (V, P) more vertices that belong to a plane (reach)
        use |= extra
    # two planes meet in a line only where they are far from parallel: for the others the vertex keeps
    # the nearest of them (an intersection of nearly parallel planes can lie far off)
    cos_edge = np.cos(np.radians(min_edge_angle_deg))
    for i in np.nonzero(use.sum(1) > 1)[0]:
        chosen = []
        for p in np.argsort(np.where(use[i], dist[i], np.inf)):
            if not use[i, p] or len(chosen) == 3:
                break
            if all(abs(normals[p] @ normals[q]) < cos_edge for q in chosen):
                chosen.append(p)
        use[i] = False
        use[i, chosen] = True
    moved = use.any(1)
    w = use[moved].astype(np.float64) * stiffness
    M = np.eye(3)[None] + np.einsum("vp,pi,pj->vij", w, normals, normals)
    b = v[moved] + np.einsum("vp,pi,p->vi", w, normals, offsets)
    out = v.copy()
    out[moved] = np.linalg.solve(M, b[..., None])[..., 0]
    # a corner or edge point further than 2 tol away is not this vertex's: it keeps its nearest plane
    far = np.nonzero(moved)[0][np.linalg.norm(out[moved] - v[moved], axis=1) > 2 * tol]
    if len(far):
        p = np.argmin(np.where(use[far], dist[far], np.inf), 1)
        out[far] = v[far] - ((v[far] * normals[p]).sum(1) - offsets[p])[:, None] * normals[p]
    return out, moved


def plane_offset_from_points(heights: np.ndarray, band: float, min_points: int, rounds: int = 6):
    """The offset along a known normal that points at signed ``heights`` (from the current plane) put it
    at: their median, within a band that starts at ``band`` and shrinks to 3 robust sigmas about it.
    Returns (shift, info) or None (fewer than ``min_points`` inside the band)."""
    h = np.asarray(heights, np.float64)
    centre, width = 0.0, float(band)
    for _ in range(rounds):
        sel = np.abs(h - centre) <= width
        if sel.sum() < min_points:
            return None
        centre = float(np.median(h[sel]))
        sigma = 1.4826 * float(np.median(np.abs(h[sel] - centre)))
        width = min(width, max(3.0 * sigma, 1e-12))
    sel = np.abs(h - centre) <= width
    if sel.sum() < min_points or abs(centre) > band:
        return None
    return centre, {"points": int(sel.sum()), "shift": centre, "band": width,
                    "rms": float(np.sqrt(np.mean((h[sel] - centre) ** 2)))}


def _region_rim(f: np.ndarray, adj, faces: np.ndarray, close_rings: int = 2) -> np.ndarray:
    """Vertices on a region's rim after closing its small gaps (a few faces inside it that missed the
    plane's tolerance are not its edge): dilate by ``close_rings`` face rings, erode back, and take the
    vertices the closed region shares with the rest."""
    inside = np.zeros(len(f), bool)
    inside[faces] = True
    for _ in range(close_rings):
        inside |= adj @ inside.astype(np.float64) > 0
    for _ in range(close_rings):
        inside &= ~(adj @ (~inside).astype(np.float64) > 0)
    return np.intersect1d(np.unique(f[inside]), np.unique(f[~inside]))


def planes_from_points(planes: list[dict], vertices, triangles, points, band: float, min_points: int = 20
                       ) -> list[dict | None]:
    """Each region's plane moved along its normal onto the SfM points on it: those within ``band`` of
    the plane whose projection lies on the region and at least half ``band`` inside its rim (a point
    on a neighbouring face near the common edge is that face's), their robust median
    (plane_offset_from_points). The normal stays the mesh's: thousands of vertices fix it better than a
    few dozen points, which would tilt a 50 mm face by a degree. A region keeps its plane when fewer
    than ``min_points`` are there. Updates the planes in place; returns per plane {points, shift, band,
    rms} or None.

    Why: the fused surface of a flat face sits a fraction of a voxel inside the true face (on the
    sample 0.08-0.24 mm, a quarter of a voxel), so the mesh's own best plane is offset, not merely
    rough; the face's triangulated feature points are not."""
    from scipy.spatial import cKDTree

    p_all = np.asarray(points, np.float64).reshape(-1, 3)
    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    adj = face_adjacency(f) if planes else None
    out: list[dict | None] = []
    for p in planes:
        n, d = np.asarray(p["normal"], np.float64), float(p["offset"])
        h = p_all @ n - d
        near, h = p_all[np.abs(h) <= band], h[np.abs(h) <= band]
        refined = None
        if len(near) >= min_points:
            flat = near - np.outer(h, n)
            on_region = np.isfinite(cKDTree(v[np.unique(f[p["faces"]])]).query(flat, distance_upper_bound=band)[0])
            rim = _region_rim(f, adj, np.asarray(p["faces"]))
            if len(rim):
                on_region &= ~np.isfinite(cKDTree(v[rim]).query(flat, distance_upper_bound=0.5 * band)[0])
            refined = plane_offset_from_points(h[on_region], band, min_points)
        if refined is None:
            out.append(None)
            continue
        shift, info = refined
        p["offset"] = d + shift
        out.append(info)
    return out


def flatten_mesh(vertices, triangles, colours, tol: float, max_angle_deg: float, min_area: float,
                 points=None, points_band: float = 0.0, square_deg: float = 0.0, photo=None, edge_band: float = 3.0,
                 photo_reach: float = 1.0, on_ground: bool = False):
    """find_planes, (with ``square_deg``, in a levelled frame) square_planes, (with ``points``)
    planes_from_points, (with ``photo``, a photos.PhotoPlanes)
    photos.refine_planes, then for
    the planes the photos placed regrow, reach (within ``photo_reach`` tol), the ``edge_band`` (in tol)
    along the edges between known planes (edge_bands) and corner_fills; flatten, and a cleanup of what
    the snapping collapsed (faces along a sharpened edge can become slivers of zero area). With
    ``on_ground`` (the underside was closed onto z = 0 of a levelled frame) a level region within ``tol``
    of z = 0 goes back onto it. Returns (vertices, triangles, colours, info)."""
    import pymeshlab as ml

    planes = find_planes(vertices, triangles, tol, max_angle_deg, min_area)
    turned = square_planes(planes, square_deg) if square_deg > 0 else [0.0] * len(planes)
    ground = [bool(on_ground and abs(abs(p["normal"][2]) - 1) < 1e-9 and abs(p["offset"]) < tol) for p in planes]
    mesh_fit = [(p["normal"].copy(), p["offset"]) for p in planes]
    from_points = (planes_from_points(planes, vertices, triangles, points, points_band)
                   if points is not None and len(points) and points_band > 0 else [None] * len(planes))
    for i, p in enumerate(planes):
        if ground[i]:
            # a refit would keep what the re-extraction's grid did to it (a face on a plane of grid
            # points is lifted by the distance floor): the sample's underside crept 0.14 mm up in 3 passes
            p["offset"], from_points[i] = 0.0, None
    from_photos = [None] * len(planes)
    if photo is not None and planes:
        from_photos = refine_planes(planes, vertices, triangles, photo.views, photo.span, photo.max_tilt_deg,
                                    square_deg > 0, tol, photo.square_deg if square_deg > 0 else 0.0,
                                    photo.square_ncc_drop)
        moved_by_photos = [placed(ph) for ph in from_photos]
        if square_deg > 0:  # a plane the photos turned to within square_deg of upright or level is squared
            for p, ph, t in zip(planes, from_photos, square_planes(planes, square_deg)):
                if placed(ph):
                    ph["squared_after_deg"] = t
        for ph, more in zip(from_photos, regrow(vertices, triangles, planes, moved_by_photos, tol, max_angle_deg)):
            if placed(ph):
                ph["faces_gained"] = more
    extra = None
    corners = []
    snap = list(range(len(planes)))
    if any(placed(ph) for ph in from_photos):
        extra = np.stack([reach(vertices, triangles, p, photo_reach * tol) if placed(ph)
                          else np.zeros(len(vertices), bool) for p, ph in zip(planes, from_photos)], 1)
        for ph, col in zip(from_photos, extra.T):
            if placed(ph):
                ph["vertices_reached"] = int(col.sum())
        if edge_band > 0:
            # the ground the underside was closed onto is known too
            trusted = [placed(ph) or g or (square_deg > 0 and abs(abs(p["normal"][2]) - 1) < 1e-9
                                           and abs(p["offset"]) < tol)
                       for p, ph, g in zip(planes, from_photos, ground)]
            bands = edge_bands(vertices, triangles, planes, trusted, edge_band * tol)
            corners = corner_zones(vertices, triangles, planes, trusted, edge_band * tol)
            extra |= bands
            for ph, col in zip(from_photos, bands.T):
                if placed(ph):
                    ph["vertices_in_edge_bands"] = int(col.sum())
        if photo.relief_height > 0:

            scene = ray_scene(vertices, triangles)
            for i, (p, ph) in enumerate(zip(planes, from_photos)):
                if not placed(ph):
                    continue
                snapped = extra[:, i].copy()
                snapped[np.asarray(triangles)[p["faces"]].ravel()] = True
                tested = []
                for ids in enclosed_relief(vertices, triangles, p, snapped, photo.relief_height):
                    seen = relief_seen(photo.views, vertices, triangles, p, ids, scene=scene)
                    seen["vertices"] = int(len(ids))
                    seen["centre"] = np.asarray(vertices)[ids].mean(0).tolist()
                    seen["height"] = float(np.abs(np.asarray(vertices)[ids] @ p["normal"] - p["offset"]).max())
                    # the photos agree with the plane under it as well as with the relief: not there
                    seen["flattened"] = bool("skipped" not in seen and
                                             seen["ncc_plane"] >= seen["ncc_surface"] - photo.relief_ncc_drop)
                    if seen["flattened"]:
                        extra[ids, i] = True
                    tested.append(seen)
                if tested:
                    ph["relief"] = tested
        fills = corner_fills(vertices, triangles, planes, from_photos, tol)
        for i, (a, b) in fills.items():  # the fill's vertices go onto the two walls, not onto its own plane
            ids = np.unique(np.asarray(triangles)[np.asarray(planes[i]["faces"])])
            extra[ids, a] = extra[ids, b] = True
            from_photos[i]["corner_fill_between"] = [a, b]
        snap = [i for i in snap if i not in fills]
        extra = extra[:, snap]
    v2, moved = flatten(vertices, triangles, [planes[i] for i in snap], tol, extra=extra)
    below = v2[:, 2] < 0 if on_ground else np.zeros(len(v2), bool)
    # nothing of an object closed onto the ground lies under it; the solve can push a vertex beside a
    # snapped corner a little through it, and a grid point just under the ground then cuts a pit there
    v2[below, 2] = 0.0
    after = []
    for p in planes:
        ids = np.unique(np.asarray(triangles)[p["faces"]])
        after.append(float(np.sqrt(np.mean((v2[ids] @ p["normal"] - p["offset"]) ** 2))))
    ms = ml.MeshSet()
    rgba = np.concatenate([np.clip(np.asarray(colours, np.float64), 0, 1), np.ones((len(v2), 1))], 1)
    ms.add_mesh(ml.Mesh(vertex_matrix=v2, face_matrix=np.asarray(triangles, np.int32), v_color_matrix=rgba))
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    f0 = np.asarray(triangles)
    info = {"planes": [{"normal": np.round(p["normal"], 6).tolist(), "offset": p["offset"], "area": p["area"],
                        "faces": int(len(p["faces"])), "rms_before": p["rms"], "max_before": p["max"],
                        "rms_after_snap": a, "from_points": fp, "from_photos": ph, "squared_deg": t, "on_ground": g,
                        "mesh_fit_offset": float(mf[1] * np.sign(mf[0] @ p["normal"])), "box": [np.asarray(vertices)[np.unique(f0[p["faces"]])].min(0).tolist(),
                                                np.asarray(vertices)[np.unique(f0[p["faces"]])].max(0).tolist()]}
                       for p, a, fp, ph, mf, t, g in zip(planes, after, from_points, from_photos, mesh_fit, turned,
                                                         ground)],
            "vertices_moved": int(moved.sum()), "vertices_lifted_onto_ground": int(below.sum()),
            "max_move": float(np.linalg.norm(v2 - np.asarray(vertices), axis=1).max()) if len(v2) else 0.0,
            "faces_removed": int(len(triangles) - m.face_number()), "corners": len(corners),
            "_corners": corners}  # for the re-extraction (remesh_solid); not written out
    return (m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64),
            m.vertex_color_matrix()[:, :3].copy(), info)


