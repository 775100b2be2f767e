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
VERSION = 3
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


def clean_mesh(vertices, triangles, colours, cfg, log=None):
    """pymeshlab cleanup: duplicates, degenerate faces, small pieces, non-manifold edges, small holes,
    optional Taubin smoothing, decimation. Returns (vertices, triangles, colours, steps)."""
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


def fill_small_loops(vertices, triangles, colours, max_edges: int):
    """Close the boundary loops pymeshlab left (it refuses some rims) with a fan around each loop's
    centroid, oriented against the loop's own faces. Loops longer than ``max_edges`` stay open. A rim
    vertex where two loops touch (two border edges leave it) is shared by both fans: every edge then
    has two faces, though that vertex stays a pinch."""
    f = np.asarray(triangles, np.int64)
    half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = half[:, 0] * (len(vertices) + 1) + half[:, 1]
    twin = half[:, 1] * (len(vertices) + 1) + half[:, 0]
    border = half[~np.isin(key, twin)]
    if len(border) == 0:
        return vertices, triangles, colours, 0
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

    # 1. cleanup, in the SfM frame
    v, f, col, steps = clean_mesh(v, f, col, cfg, ctx.log)
    if len(f) == 0:
        raise StageError("cleanup removed every face (the fused surface was only small pieces); "
                         "lower mesh.min_component_fraction or check the depth previews")

    # 2. metric scale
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

    # 3. levelling: marker plane -> z = 0, else principal axes; z points towards the cameras
    levelled_by = "none"
    R_T = np.eye(4)
    if cfg.level:
        up_hint = centres.mean(0) - v.mean(0)
        if markers:
            pts = np.concatenate([m["corners"] for m in markers.values()])
            origin, normal, rms = fit_plane(pts)
            first = markers[min(markers)]["corners"]
            x_hint = first[1] - first[0]
            levelled_by = "marker plane"
            scale_info["marker_plane_rms"] = rms
        else:
            origin = 0.5 * (v.min(0) + v.max(0))
            _, _, Vt = np.linalg.svd(v - v.mean(0), full_matrices=False)
            normal, x_hint = Vt[2], Vt[0]
            levelled_by = "principal axes"
        if np.dot(normal, up_hint) < 0:
            normal = -normal
        R_T = frame_from_axes(origin, normal, x_hint)
        if levelled_by == "principal axes":  # the lowest point sits on z = 0
            R_T[2, 3] -= apply_transform(R_T, v)[:, 2].min()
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
