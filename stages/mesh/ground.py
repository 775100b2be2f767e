"""Closing an object's open underside onto the ground plane it stands on."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vision.geometry import apply_transform

from .topology import boundary_loops


def refine_ground_plane(origin, normal, points, band: float, min_points: int = 100, rounds: int = 6,
                        max_tilt_deg: float = 3.0):
    """The ground plane from the many sparse points on it, starting from a rough plane (the few
    triangulated marker corners). Points within ``band`` of the plane are fitted by least squares, the
    band shrinks to 3 robust sigmas of their residuals, and the fit repeats; the plane goes through the
    inliers' median height. Returns (origin, normal, info) or None (fewer than ``min_points`` inliers,
    a plane tilted more than ``max_tilt_deg`` from the first, or moved by more than ``band``: the points
    are not that ground).

    Why: marker corners are a handful of points, each found to a fraction of a pixel at a grazing
    angle. On the built-in sample the 8 corners put the ground 0.6-0.9 mm (about 0.8 px) below the true
    one, while the 3790 SfM points on the textured ground agree with it to 0.1 mm."""
    from vision.geometry import fit_plane

    p = np.asarray(points, np.float64).reshape(-1, 3)
    o = np.asarray(origin, np.float64)
    n0 = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    n, width = n0.copy(), float(band)
    sel = np.zeros(len(p), bool)
    for _ in range(rounds):
        h = (p - o) @ n
        sel = np.abs(h) <= width
        if sel.sum() < min_points:
            return None
        o, n_fit, _ = fit_plane(p[sel])
        n = n_fit if n_fit @ n0 >= 0 else -n_fit
        r = (p[sel] - o) @ n
        sigma = 1.4826 * float(np.median(np.abs(r - np.median(r))))
        width = min(width, max(3.0 * sigma, 1e-12))
    h = (p - o) @ n
    sel = np.abs(h) <= width
    if sel.sum() < min_points:
        return None
    tilt = float(np.degrees(np.arccos(min(1.0, abs(float(n @ n0))))))
    if tilt > max_tilt_deg:
        return None
    o = o + n * float(np.median(h[sel]))
    shift = float((o - np.asarray(origin, np.float64)) @ n0)
    if abs(shift) > band:  # walked off to another plane (a tilted first guess crossing the ground far out)
        return None
    return o, n, {"points": int(sel.sum()), "band": width, "tilt_deg": tilt, "shift": shift,
                  "rms": float(np.sqrt(np.mean(((p[sel] - o) @ n) ** 2)))}


def rim_plane(vertices, triangles, centres, voxel: float, max_rms_voxels: float = 2.0,
              min_extent: float = 0.5, max_below: float = 0.01):
    """The ground an object stood on, read from its own fused surface when no marker gives it: the
    largest open rim of the surface (the underside no camera saw ends there), when that rim is flat
    (RMS within ``max_rms_voxels`` of a plane), spans at least ``min_extent`` of the surface, every
    camera looks from above it and at most ``max_below`` of the surface lies under it. Returns
    (origin, up, x_axis, info) with the origin at the rim's median height (a fused rim frays by a few
    voxels either way; its lowest point put the sample's ground 1.8 voxels low, F 0.77 against 0.88),
    or None with no such rim (a capture whose support was fused with it, or a surface seen from below)."""
    from vision.geometry import fit_plane

    v = np.asarray(vertices, np.float64)
    loops = [lp for lp in boundary_loops(len(v), triangles) if len(lp) >= 3]
    if not loops or len(v) == 0:
        return None
    extent = float(np.ptp(v, axis=0).max())
    rim = max(loops, key=lambda lp: float(np.ptp(v[lp], axis=0).max()))
    pts = v[rim]
    span = float(np.ptp(pts, axis=0).max())
    origin, normal, rms = fit_plane(pts)
    up = normal if np.dot(normal, np.asarray(centres).mean(0) - origin) >= 0 else -normal
    heights = (np.asarray(centres) - origin) @ up
    below = float((((v - origin) @ up) < -2.0 * voxel).mean())
    info = {"rim_vertices": len(rim), "rim_extent_rel": span / max(extent, 1e-12), "rms_voxels": rms / voxel,
            "cameras_below": int((heights <= 0).sum()), "surface_below": below}
    if span < min_extent * extent or rms > max_rms_voxels * voxel or (heights <= 0).any() or below > max_below:
        return None
    origin = origin + up * float(np.median((pts - origin) @ up))
    _, _, Vt = np.linalg.svd(pts - pts.mean(0), full_matrices=False)
    return origin, up, Vt[0], info


def cap_samples(points: np.ndarray, count: int = 200) -> np.ndarray:
    """Points on the fan cap a hole closing would put over a loop: between its centroid and its rim."""
    p = np.asarray(points, np.float64)
    p = p[np.linspace(0, len(p) - 1, min(count, len(p))).astype(int)]
    c = p.mean(0)
    return np.concatenate([c + s * (p - c) for s in (0.2, 0.45, 0.7, 0.9)])


def mask_see_through(cams: list, rays_dir: Path, world_from_frame: np.ndarray, min_fraction: float = 0.01,
                     margin_px: int = 1):
    """A test for close_to_ground: would a cap over these rim points (in the frame ``world_from_frame``
    maps to the SfM frame) lie where some view's mask sees background? Then the masks see through the
    loop and it must not be capped. ``margin_px``: the mask is grown by this much first, so that a cap
    on the object's own silhouette edge is not taken for background. None without masks."""
    import cv2

    views = []
    for c in cams:
        path = rays_dir / "masks" / (c["name"] + ".png")
        m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if c.get("has_mask") and path.exists() else None
        if m is not None:
            grown = cv2.dilate((m > 127).astype(np.uint8), np.ones((2 * margin_px + 1,) * 2, np.uint8)) > 0
            views.append((np.asarray(c["K"], np.float64), np.linalg.inv(np.asarray(c["c2w_world"], np.float64)), grown))
    if not views:
        return None

    def see_through(rim_points: np.ndarray) -> bool:
        p = apply_transform(world_from_frame, cap_samples(rim_points))
        for K, w2c, grown in views:
            x = p @ w2c[:3, :3].T + w2c[:3, 3]
            front = x[:, 2] > 0
            uv = x[front, :2] / x[front, 2:] @ K[:2, :2].T + K[:2, 2]
            H, W = grown.shape
            ij = np.floor(uv).astype(int)  # pixel centres at +0.5: pixel i spans [i, i + 1)
            inside = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
            # a through-hole is often seen through by a few views only, and through a slit
            if np.sum(~grown[ij[inside, 1], ij[inside, 0]]) >= max(3, min_fraction * len(p)):
                return True
        return False

    return see_through


def ground_outline(xy: np.ndarray, spacing: float) -> np.ndarray | None:
    """A simple counter-clockwise polygon, vertices ``spacing`` apart, around the region a loop's xy
    footprint encloses. A rim that runs up and down a wall folds back and forth when seen from above;
    its outline does not (it is traced on a raster of half the spacing)."""
    import cv2

    cell = spacing / 2
    lo = xy.min(0) - 4 * spacing
    ij = np.round((xy - lo) / cell).astype(np.int32)
    w, h = ij.max(0) + int(8 * spacing / cell)
    img = np.zeros((h, w), np.uint8)
    cv2.fillPoly(img, [ij.reshape(-1, 1, 2)], 1)
    cv2.polylines(img, [ij.reshape(-1, 1, 2)], True, 1)
    img = cv2.morphologyEx(img, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    contours, _ = cv2.findContours(img, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    c = cv2.approxPolyDP(max(contours, key=cv2.contourArea), 1.0, True)[:, 0, :].astype(np.float64) * cell + lo
    closed = np.concatenate([c, c[:1]])
    arc = _arc_lengths(c)
    n = int(round(arc[-1] / spacing))
    if n < 8:
        return None
    at = np.arange(n) * arc[-1] / n
    out = np.stack([np.interp(at, arc, closed[:, 0]), np.interp(at, arc, closed[:, 1])], 1)
    for _ in range(3):  # round off the raster's acute notches: Delaunay keeps the edges of a smooth outline
        out = 0.5 * out + 0.25 * (np.roll(out, 1, 0) + np.roll(out, -1, 0))
    return out if _signed_area(out) > 0 else out[::-1]


def _arc_lengths(xy: np.ndarray) -> np.ndarray:
    """(N+1,) distance along a closed polygon from its first vertex to each vertex, and back to it."""
    closed = np.concatenate([xy, xy[:1]])
    return np.r_[0, np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))]


def _signed_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def loft(rim: list[int], rim_xyz: np.ndarray, ground: list[int], ground_xy: np.ndarray) -> list[list[int]]:
    """Triangles of a band from a boundary loop ``rim`` (vertex ids, in its border half-edges' direction)
    down to the loop ``ground`` (ids, same winding), both walked by arc length. Each triangle uses the
    rim's edges as b->a (against the faces already there) and the ground's edges as g_j->g_j+1."""
    def params(xy):
        arc = _arc_lengths(xy)
        return arc / max(arc[-1], 1e-30)

    start = int(np.argmin(np.linalg.norm(ground_xy - rim_xyz[0, :2], axis=1)))
    ground = ground[start:] + ground[:start]
    ground_xy = np.roll(ground_xy, -start, axis=0)
    t_r, t_g = params(rim_xyz[:, :2]), params(ground_xy)
    n, m = len(rim), len(ground)
    faces, i, j = [], 0, 0
    while i < n or j < m:
        if j == m or (i < n and t_r[i + 1] <= t_g[j + 1]):
            faces.append([rim[(i + 1) % n], rim[i], ground[j % m]])
            i += 1
        else:
            faces.append([rim[i % n], ground[j], ground[(j + 1) % m]])
            j += 1
    return faces


def join_pinched(loops: list[list[int]]) -> list[list[int]]:
    """Loops that share a rim vertex (boundary_loops splits a rim where it touches itself) joined back
    into one vertex sequence that passes that vertex twice: one rim, one footprint."""
    loops = [list(lp) for lp in loops]
    merged = True
    while merged:
        merged = False
        for a in range(len(loops)):
            where = {u: k for k, u in enumerate(loops[a])}
            for b in range(a + 1, len(loops)):
                shared = next((u for u in loops[b] if u in where), None)
                if shared is None:
                    continue
                i, j = where[shared], loops[b].index(shared)
                loops[a] = loops[a][i:] + loops[a][:i] + loops[b][j:] + loops[b][:j]
                del loops[b]
                merged = True
                break
            if merged:
                break
    return loops


def close_to_ground(vertices, triangles, colours, ground_tol: float, spacing: float, see_through=None):
    """Close the open underside of an object standing on the ground plane z = 0 the way it stands.

    A hole closing caps each boundary loop on its own. On an object with a through-hole that gives a
    disk under the whole footprint and a lid inside the hole. Here instead each chosen loop is joined
    by a band straight down to the outline of its footprint on the ground (ground_outline), and the
    ground is triangulated between the outlines (even-odd: the outer rim minus the through-holes).
    Chosen loops: those that come within ``ground_tol`` of the ground around a footprint (the
    underside's rim), and those ``see_through(points) -> bool`` says a cap must not close (the masks
    see through them). ``spacing``: the new vertices' spacing (the TSDF voxel).

    Returns (vertices, triangles, colours, info); the mesh unchanged with info["skipped"] saying why
    when there is no such loop or the outlines do not triangulate into a clean ground.
    """
    from matplotlib.path import Path as PolyPath
    from scipy.spatial import ConvexHull, Delaunay, cKDTree

    v = np.asarray(vertices, np.float64)
    f = np.asarray(triangles, np.int64)
    col = np.asarray(colours, np.float64)
    loops = [lp for lp in boundary_loops(len(v), f) if len(lp) >= 3]

    def compactness(lp):
        """4 pi area / perimeter^2 of the xy footprint: 1 for a disk, 0 for a hole in a vertical wall. The
        perimeter is the convex hull's: a rim that zigzags up and down a wall is long, its hull is not."""
        xy = v[lp, :2]
        try:
            perimeter = ConvexHull(xy).area  # in 2-D, scipy's "area" is the perimeter
        except Exception:  # noqa: BLE001 - QhullError: all points on a line
            return 0.0
        return 4 * np.pi * abs(_signed_area(xy)) / max(perimeter**2, 1e-30)

    near = [lp for lp in loops if v[lp, 2].min() <= ground_tol and compactness(lp) >= 0.1]
    # holes in the wall near the ground are small beside the rim (the legs of a table are alike)
    largest = max([abs(_signed_area(v[lp, :2])) for lp in near], default=0.0)
    ground = [lp for lp in near if abs(_signed_area(v[lp, :2])) >= 0.1 * largest]
    if not ground:
        return vertices, triangles, colours, {"skipped": "no boundary loop comes down to the ground"}
    # a through-hole goes down: its rim encloses a footprint (a window in a wall, seen through sideways,
    # is capped as before)
    through = join_pinched([lp for lp in loops if lp not in ground])
    through = [lp for lp in through if see_through is not None and compactness(lp) >= 0.1 and see_through(v[lp])]
    new_xy, new_col, band, outlines, ground_edges, used = [], [], [], [], [], {"ground": 0, "through": 0}
    for kind, lp in [("ground", lp) for lp in ground] + [("through", lp) for lp in through]:
        outline = ground_outline(v[lp, :2], spacing)
        if outline is None:  # a few voxels across: the hole closing caps it as it would anyway
            continue
        used[kind] += 1
        if _signed_area(v[lp, :2]) < 0:  # wind the outline the way the rim runs
            outline = outline[::-1]
        ids = list(range(len(v) + len(new_xy), len(v) + len(new_xy) + len(outline)))
        new_xy += outline.tolist()
        nearest = cKDTree(v[lp, :2]).query(outline)[1]
        new_col += col[np.asarray(lp)[nearest]].tolist()
        band += loft(lp, v[lp], ids, outline)
        outlines.append(outline)
        ground_edges += [(ids[k], ids[(k + 1) % len(ids)]) for k in range(len(ids))]
    if not outlines:
        return vertices, triangles, colours, {"skipped": "the rims on the ground are only a few voxels across"}
    rim_xy = np.array(new_xy)
    polys = [PolyPath(o) for o in outlines]

    def inside(xy):
        return (np.sum([p.contains_points(xy) for p in polys], 0) % 2) == 1

    # the ground: the outlines plus a grid inside kept clear of every outline edge's diametral circle,
    # so that Delaunay keeps the outline edges
    a_xy = np.array([new_xy[a - len(v)] for a, _ in ground_edges])
    b_xy = np.array([new_xy[b - len(v)] for _, b in ground_edges])
    clear = cKDTree(np.concatenate([rim_xy, 0.5 * (a_xy + b_xy)]))
    lo, hi = rim_xy.min(0), rim_xy.max(0)
    gx, gy = np.meshgrid(np.arange(lo[0] + spacing / 2, hi[0], spacing), np.arange(lo[1] + spacing / 2, hi[1], spacing))
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    if len(grid):
        grid = grid[inside(grid)]
        grid = grid[clear.query(grid)[0] > 0.75 * spacing]
    pts = np.concatenate([rim_xy, grid])
    try:
        dt = Delaunay(pts)
    except Exception as e:  # noqa: BLE001 - scipy raises QhullError on degenerate input
        return vertices, triangles, colours, {"skipped": f"ground triangulation failed ({e})"}
    tri = dt.simplices.astype(np.int64)
    # the outline edges cut the triangulation into regions, each wholly inside or outside; a region's
    # vote (centroids, by area) is sure where one sliver's centroid is not
    outline_edges = {(min(a, b) - len(v), max(a, b) - len(v)) for a, b in ground_edges}
    region = np.arange(len(tri))

    def find(i):
        while region[i] != i:
            region[i] = region[region[i]]
            i = region[i]
        return i

    for t in range(len(tri)):
        for k in range(3):
            nb = dt.neighbors[t, k]
            if nb < 0:
                continue
            a, b = tri[t, (k + 1) % 3], tri[t, (k + 2) % 3]  # the edge opposite vertex k
            if (min(a, b), max(a, b)) not in outline_edges:
                region[find(t)] = find(nb)
    roots = np.array([find(t) for t in range(len(tri))])
    p0, p1, p2 = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    cross = (p1[:, 0] - p0[:, 0]) * (p2[:, 1] - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (p2[:, 0] - p0[:, 0])
    vote_in = np.bincount(roots, weights=np.abs(cross) * inside(pts[tri].mean(1)), minlength=len(tri))
    vote_all = np.bincount(roots, weights=np.abs(cross), minlength=len(tri))
    keep = vote_in[roots] > 0.5 * vote_all[roots]
    tri, clockwise = tri[keep], cross[keep] < 0
    tri[clockwise] = tri[clockwise][:, [0, 2, 1]]  # all counter-clockwise seen from above, for now
    tri = tri + len(v)
    n_all = len(v) + len(pts) + 1
    wanted = {b * n_all + a for a, b in ground_edges}  # the band uses g_j -> g_j+1; the ground the reverse
    for _ in range(2):
        half = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        keys = half[:, 0] * n_all + half[:, 1]
        present = set(keys.tolist())
        border = {int(k) for k in keys.tolist() if (k % n_all) * n_all + k // n_all not in present}
        if border == wanted:
            break
        tri = tri[:, [0, 2, 1]]  # the rims run the other way: the ground looks down
    else:
        return vertices, triangles, colours, {"skipped": f"the ground does not triangulate cleanly "
                                              f"({len(wanted - border)} of {len(wanted)} outline edges missing)"}
    v_out = np.concatenate([v, np.c_[pts, np.zeros(len(pts))]])
    bottom = np.mean(new_col, 0)
    col_out = np.concatenate([col, np.array(new_col), np.tile(bottom, (len(grid), 1))])
    f_out = np.concatenate([f, np.array(band, np.int64), tri])
    return v_out, f_out, col_out, {"ground_loops": used["ground"], "through_loops": used["through"],
                                   "faces_added": int(len(band) + len(tri))}
