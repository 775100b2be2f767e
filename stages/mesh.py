"""Stage `mesh`: cleanup with pymeshlab, metric scale, levelling, export for CAD.

Artifacts in OUT/mesh/:
  mesh.ply        binary PLY with vertex colours (units in a header comment)
  mesh.obj        Wavefront OBJ (units in a comment line)
  mesh.stl        binary STL (units in the 80-byte header)
  mesh.json       figures, units, scale source, and output_from_world (4x4 similarity: SfM frame -> file)
  transforms.json the cameras in the mesh's frame and units (nerfstudio convention, undistorted images)

Scale, in order of preference: metric --poses; ArUco markers of known size, triangulated with the
recovered cameras; a known distance between two markers. Without one the mesh stays in SfM units.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.geometry import apply_transform, fit_plane, frame_from_axes, triangulate
from pipeline.runner import StageContext, StageError

NAME = "mesh"
VERSION = 4
REQUIRES = ("sfm", "rays", "fuse")
SECTION = "mesh"

UNIT_PER_METRE = {"m": 1.0, "cm": 100.0, "mm": 1000.0}


# ------------------------------------------------------------------------------------------ markers


def detect_markers(image_bgr: np.ndarray, dictionary: str) -> dict[int, np.ndarray]:
    """ArUco marker corners by id, (4,2) each, in our pixel convention (centres at +0.5)."""
    import cv2

    aruco = cv2.aruco
    if not hasattr(aruco, dictionary):
        raise StageError(f"mesh.marker_dictionary {dictionary!r} is not a cv2.aruco dictionary "
                         "(e.g. DICT_4X4_50, DICT_5X5_100, DICT_APRILTAG_36h11)")
    params = aruco.DetectorParameters()
    # measured on the synthetic sample (true cameras, 320x240): side length -2.8 % with SUBPIX refinement,
    # -3.3 % with none, -0.24 % with the AprilTag refinement
    params.cornerRefinementMethod = aruco.CORNER_REFINE_APRILTAG
    detector = aruco.ArucoDetector(aruco.getPredefinedDictionary(getattr(aruco, dictionary)), params)
    grey = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY) if image_bgr.ndim == 3 else image_bgr
    corners, ids, _ = detector.detectMarkers(grey)
    if ids is None:
        return {}
    # OpenCV puts pixel centres at integer coordinates
    return {int(i): c.reshape(4, 2).astype(np.float64) + 0.5 for i, c in zip(ids.ravel(), corners)}


def triangulate_markers(cams: list, images_dir: Path, dictionary: str, min_views: int, log=None) -> dict:
    """World (SfM-frame) corners (4,3) of every marker seen in at least ``min_views`` views."""
    import cv2

    seen: dict[int, list] = {}
    for c in cams:
        img = cv2.imread(str(images_dir / (c["name"] + ".png")))
        if img is None:
            continue
        for mid, uv in detect_markers(img, dictionary).items():
            seen.setdefault(mid, []).append((uv, np.asarray(c["K"]), np.asarray(c["c2w_world"])))
    markers = {}
    for mid, obs in seen.items():
        if len(obs) < min_views:
            if log:
                log(f"[mesh] marker {mid} seen in only {len(obs)} view(s); not used")
            continue
        K = np.stack([o[1] for o in obs])
        c2w = np.stack([o[2] for o in obs])
        corners = np.stack([triangulate(np.stack([o[0][k] for o in obs]), K, c2w) for k in range(4)])
        markers[mid] = {"corners": corners, "views": len(obs)}
    return markers


def marker_scale(markers: dict, size_m: float) -> tuple[float, dict]:
    """Metres per SfM unit from the triangulated markers' side lengths."""
    sides = np.concatenate([np.linalg.norm(np.roll(m["corners"], -1, 0) - m["corners"], axis=1)
                            for m in markers.values()])
    return size_m / float(np.mean(sides)), {"side_cv": float(np.std(sides) / np.mean(sides)),
                                            "sides": len(sides)}


# ------------------------------------------------------------------------------------------ pymeshlab


def known_distance_points_world(points: list, sfm_dir: Path, cams: list[dict]) -> list[dict]:
    """Triangulate the user's two points from their pixels in the original photos.

    A pixel in a photo goes through the photo's ingest scale and its COLMAP camera (distortion
    included) to a ray of the registered camera; the rays of one point meet by linear triangulation in
    the SfM frame. Raises StageError naming the photo when one is unknown or not registered."""
    import pycolmap

    from pipeline.geometry import triangulate

    if len(points) != 2:
        raise StageError(f"mesh.known_distance_points needs exactly two points, got {len(points)}")
    photos = json.loads((sfm_dir / "photos.json").read_text())["kept"]
    by_source = {p["source"]: p for p in photos} | {p["name"]: p for p in photos}
    rec = pycolmap.Reconstruction(str(sfm_dir / "sparse" / "0"))
    images = {im.name: im for im in rec.images.values()}
    by_name = {c["name"]: c for c in cams}
    out = []
    for k, obs in enumerate(points):
        if len(obs) < 2:
            raise StageError(f"known-distance point {k + 1} is seen in {len(obs)} photo(s); give it in two or more")
        uv, Ks, c2ws = [], [], []
        for photo, u, v in obs:
            kept = by_source.get(photo)
            if kept is None or kept["name"] not in images or kept["name"] not in by_name:
                raise StageError(f"known-distance point {k + 1}: photo {photo} is not among the registered photos")
            im = images[kept["name"]]
            xy = rec.cameras[im.camera_id].cam_from_img(np.array([float(u) * kept["scale"], float(v) * kept["scale"]]))
            if xy is None:
                raise StageError(f"known-distance point {k + 1}: pixel ({u}, {v}) of {photo} cannot be unprojected")
            c = by_name[kept["name"]]
            K = np.asarray(c["K"], np.float64)
            uv.append(K[:2, :2] @ np.asarray(xy).ravel() + K[:2, 2])
            Ks.append(K)
            c2ws.append(np.asarray(c["c2w_world"], np.float64))
        xyz = triangulate(np.array(uv), np.array(Ks), np.array(c2ws))
        res = []
        for q, K, m in zip(uv, Ks, c2ws):
            pc = np.linalg.inv(m) @ np.append(xyz, 1.0)
            res.append(float(np.linalg.norm((K @ pc[:3])[:2] / pc[2] - q)))
        out.append({"xyz": xyz, "reprojection_px": max(res)})
    return out


def clean_mesh(vertices, triangles, colours, cfg, log=None, ground=None):
    """pymeshlab cleanup: duplicates, degenerate faces, small pieces, non-manifold edges, small holes,
    optional Taubin smoothing, decimation. Returns (vertices, triangles, colours, steps).

    ``ground``: (rim_tol, spacing, see_through) in a frame whose z = 0 is the ground the object stands
    on: the underside is closed onto it (close_to_ground) before the remaining holes are capped."""
    import pymeshlab as ml

    ms = ml.MeshSet()
    rgba = np.concatenate([np.asarray(colours, np.float64), np.ones((len(vertices), 1))], 1)
    ms.add_mesh(ml.Mesh(vertex_matrix=np.asarray(vertices, np.float64), face_matrix=np.asarray(triangles, np.int32),
                        v_color_matrix=rgba))
    steps = {"faces_in": int(len(triangles))}
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    largest = _largest_component_faces(ms)
    min_faces = max(1, int(cfg.min_component_fraction * largest))
    before = ms.current_mesh().face_number()
    ms.meshing_remove_connected_component_by_face_number(mincomponentsize=min_faces, removeunref=True)
    steps["faces_in_small_pieces_removed"] = before - ms.current_mesh().face_number()
    ms.meshing_repair_non_manifold_edges()
    ms.meshing_repair_non_manifold_vertices()
    if ground is not None:
        m = ms.current_mesh()
        gv, gf, gc, info = close_to_ground(m.vertex_matrix(), m.face_matrix(), m.vertex_color_matrix()[:, :3],
                                           *ground)
        steps["ground"] = info
        if "skipped" in info:
            if log:
                log(f"[mesh] underside not closed onto the ground: {info['skipped']}; capping holes instead")
        else:
            ms = ml.MeshSet()
            ms.add_mesh(ml.Mesh(vertex_matrix=gv, face_matrix=gf.astype(np.int32),
                                v_color_matrix=np.concatenate([gc, np.ones((len(gv), 1))], 1)))
            if log:
                log(f"[mesh] underside closed onto the ground: {info['ground_loops']} rim(s) on it, "
                    f"{info['through_loops']} through-hole rim(s) extended down to it")
    if cfg.max_hole_edges > 0:
        before = ms.current_mesh().face_number()
        # new faces must not stay selected, or a later quadric decimation silently does nothing; a
        # second pass without the self-intersection test closes the few tiny holes the first refuses
        for self_check in (True, False, False, False):
            if not self_check:  # what is left is usually a non-manifold rim: repair it, then retry
                ms.meshing_repair_non_manifold_edges()
                ms.meshing_repair_non_manifold_vertices()
            try:
                ms.meshing_close_holes(maxholesize=int(cfg.max_hole_edges), newfaceselected=False,
                                       selfintersection=self_check)
            except ml.PyMeshLabException as e:  # a non-manifold rim: keep the holes, say so
                if log:
                    log(f"[mesh] warning: holes not closed ({e})")
            if ms.get_topological_measures()["boundary_edges"] == 0:
                break
        steps["faces_added_closing_holes"] = ms.current_mesh().face_number() - before
    if cfg.smooth_steps > 0:
        ms.apply_coord_taubin_smoothing(stepsmoothnum=int(cfg.smooth_steps))
    if cfg.max_faces and ms.current_mesh().face_number() > cfg.max_faces:
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(cfg.max_faces), preservenormal=True,
                                                    optimalplacement=True, autoclean=True)
        steps["decimated_to"] = ms.current_mesh().face_number()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    col = m.vertex_color_matrix()[:, :3] if m.has_vertex_color() else np.full((m.vertex_number(), 3), 0.7)
    v, f = m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)
    if cfg.max_hole_edges > 0:
        v, f, col, added = fill_small_loops(v, f, col, int(cfg.max_hole_edges))
        steps["faces_added_fan_fill"] = added
    return v, f, col, steps


def _largest_component_faces(ms) -> int:
    import open3d as o3d

    m = ms.current_mesh()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertex_matrix()),
                                     o3d.utility.Vector3iVector(m.face_matrix()))
    _, counts, _ = mesh.cluster_connected_triangles()
    return int(np.max(counts)) if len(counts) else 0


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


def _join_pinched(loops: list[list[int]]) -> list[list[int]]:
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
    through = _join_pinched([lp for lp in loops if lp not in ground])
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


# ------------------------------------------------------------------------------------------ export


def export_mesh(out_dir: Path, vertices, triangles, colours, units: str) -> dict:
    """mesh.ply (colours), mesh.obj, mesh.stl (binary), each saying its units where the format allows."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(triangles, np.int32)))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(colours, 0, 1))
    mesh.compute_vertex_normals()
    paths = {k: out_dir / f"mesh.{k}" for k in ("ply", "obj", "stl")}
    note = f"units: {units}" if units != "sfm" else "units: arbitrary (SfM scale; no metric scale was found)"
    o3d.io.write_triangle_mesh(str(paths["ply"]), mesh, write_ascii=False, write_vertex_normals=False)
    _ply_comment(paths["ply"], f"{note}; made by the photogrammetry pipeline")
    o3d.io.write_triangle_mesh(str(paths["obj"]), mesh, write_vertex_normals=True, write_vertex_colors=False)
    text = paths["obj"].read_text()
    paths["obj"].write_text(f"# {note}\n" + text)
    mesh.compute_triangle_normals()
    o3d.io.write_triangle_mesh(str(paths["stl"]), mesh, write_ascii=False)
    with open(paths["stl"], "r+b") as f:  # the 80-byte header must not start with "solid" (ASCII STL)
        f.write(f"binary STL, {note}"[:80].ljust(80).encode("ascii"))
    return {k: p.name for k, p in paths.items()}


def _ply_comment(path: Path, comment: str) -> None:
    data = path.read_bytes()
    end = data.index(b"end_header")
    head = data[:end].decode("ascii")
    lines = head.split("\n")
    lines.insert(2, f"comment {comment}")
    path.write_bytes("\n".join(lines).encode("ascii") + data[end:])


def nerfstudio_transforms(cams: list, output_from_world: np.ndarray, image_prefix: str) -> dict:
    """Cameras as nerfstudio's transforms.json (OpenGL c2w), in the mesh's frame and units."""
    from pipeline.geometry import c2w_cv_to_gl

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


# ------------------------------------------------------------------------------------------ stage


def run(ctx: StageContext) -> dict:
    import open3d as o3d

    cfg = ctx.config
    if cfg.units not in UNIT_PER_METRE:
        raise StageError(f"mesh.units must be one of m, cm, mm (not {cfg.units!r})")
    sfm_dir, rays_dir, fuse_dir = ctx.inputs["sfm"], ctx.inputs["rays"], ctx.inputs["fuse"]
    src = o3d.io.read_triangle_mesh(str(fuse_dir / "tsdf_mesh.ply"))
    v, f = np.asarray(src.vertices, np.float64), np.asarray(src.triangles, np.int64)
    col = np.asarray(src.vertex_colors, np.float64) if src.has_vertex_colors() else np.full_like(v, 0.7)
    if len(f) == 0:
        raise StageError(f"{fuse_dir / 'tsdf_mesh.ply'} has no faces; rerun `fuse` with a larger voxel")
    cams = json.loads((rays_dir / "cameras.json").read_text())
    sfm_figures = json.loads((sfm_dir / "manifest.json").read_text()).get("figures", {})
    centres = np.array([np.asarray(c["c2w_world"])[:3, 3] for c in cams])

    # 1. metric scale
    markers = {}
    if cfg.marker_size_mm > 0 or (cfg.known_distance_mm > 0 and len(cfg.known_distance_ids) == 2):
        markers = triangulate_markers(cams, rays_dir / "images", cfg.marker_dictionary, cfg.marker_min_views, ctx.log)
        ctx.log(f"[mesh] ArUco markers triangulated: {sorted(markers) or 'none'}")
    scale_info: dict = {}
    if sfm_figures.get("pose_source", "sfm") != "sfm":
        metres_per_unit, scale_source = 1.0, "poses"
    elif cfg.marker_size_mm > 0 and markers:
        metres_per_unit, scale_info = marker_scale(markers, cfg.marker_size_mm / 1000.0)
        scale_source = "aruco"
    elif cfg.known_distance_mm > 0 and len(cfg.known_distance_ids) == 2 and all(
            i in markers for i in cfg.known_distance_ids):
        a, b = (markers[i]["corners"].mean(0) for i in cfg.known_distance_ids)
        metres_per_unit, scale_source = cfg.known_distance_mm / 1000.0 / float(np.linalg.norm(a - b)), "known_distance"
    elif cfg.known_distance_mm > 0 and cfg.known_distance_points:
        pts = known_distance_points_world(cfg.known_distance_points, sfm_dir, cams)
        d = float(np.linalg.norm(pts[0]["xyz"] - pts[1]["xyz"]))
        metres_per_unit, scale_source = cfg.known_distance_mm / 1000.0 / d, "known_distance"
        scale_info["known_points"] = [{"xyz_sfm": p["xyz"].tolist(), "reprojection_px": p["reprojection_px"]}
                                      for p in pts]
    else:
        metres_per_unit, scale_source = None, "none"
        if cfg.marker_size_mm > 0:
            ctx.log("[mesh] warning: no ArUco marker found in two or more views; the scale stays arbitrary")
    units = cfg.units if metres_per_unit is not None else "sfm"
    unit_scale = metres_per_unit * UNIT_PER_METRE[cfg.units] if metres_per_unit is not None else 1.0
    ctx.log(f"[mesh] scale from {scale_source}" + (f": {metres_per_unit:.6g} m per SfM unit, exported in {units}"
                                                    if metres_per_unit is not None else ": arbitrary (SfM units)"))

    # 2. levelling by the marker plane (z = 0, z towards the cameras) before cleanup, which then knows
    # the ground; without markers, by the cleaned mesh's principal axes after it
    levelled_by = "none"
    R_T = np.eye(4)
    up_hint = centres.mean(0) - v.mean(0)
    if cfg.level and markers:
        pts = np.concatenate([m["corners"] for m in markers.values()])
        origin, normal, rms = fit_plane(pts)
        first = markers[min(markers)]["corners"]
        R_T = frame_from_axes(origin, normal if np.dot(normal, up_hint) >= 0 else -normal, first[1] - first[0])
        levelled_by = "marker plane"
        scale_info["marker_plane_rms"] = rms

    # 3. cleanup, in the levelled SfM-unit frame
    ground = None
    if levelled_by == "marker plane" and cfg.close_to_ground:
        voxel = json.loads((fuse_dir / "fuse.json").read_text())["voxel_size_sfm"]
        ground = (cfg.ground_rim_voxels * voxel, voxel, mask_see_through(cams, rays_dir, np.linalg.inv(R_T)))
    v, f, col, steps = clean_mesh(apply_transform(R_T, v), f, col, cfg, ctx.log, ground)
    v = apply_transform(np.linalg.inv(R_T), v)
    if len(f) == 0:
        raise StageError("cleanup removed every face (the fused surface was only small pieces); "
                         "lower mesh.min_component_fraction or check the depth previews")
    if cfg.level and not markers:  # the lowest point sits on z = 0
        origin = 0.5 * (v.min(0) + v.max(0))
        _, _, Vt = np.linalg.svd(v - v.mean(0), full_matrices=False)
        normal = Vt[2] if np.dot(Vt[2], centres.mean(0) - v.mean(0)) >= 0 else -Vt[2]
        R_T = frame_from_axes(origin, normal, Vt[0])
        R_T[2, 3] -= apply_transform(R_T, v)[:, 2].min()
        levelled_by = "principal axes"
    output_from_world = np.diag([unit_scale] * 3 + [1.0]) @ R_T
    v_out = apply_transform(output_from_world, v)

    # 4. export and figures
    files = export_mesh(ctx.out_dir, v_out, f, col, units)
    (ctx.out_dir / "transforms.json").write_text(json.dumps(
        nerfstudio_transforms(cams, output_from_world, "../rays/images/"), indent=1))
    figures = mesh_measures(v_out, f)
    figures.update({"units": units, "scale_source": scale_source, "metres_per_sfm_unit": metres_per_unit,
                    "levelled_by": levelled_by, "cleanup": steps, "files": files,
                    "markers": {str(k): m["views"] for k, m in markers.items()},
                    "output_from_world": output_from_world.tolist(), **scale_info})
    (ctx.out_dir / "mesh.json").write_text(json.dumps(figures, indent=1))
    ctx.log(f"[mesh] {figures['vertices']} vertices, {figures['faces']} faces, watertight {figures['watertight']}, "
            f"{figures['components']} piece(s); bbox {np.round(figures['bbox_size'], 3).tolist()} {units}")
    return figures
