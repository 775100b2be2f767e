"""Metric scale from ArUco markers or a known distance: detection, triangulation, scale."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vision.geometry import triangulate
from stages.base import StageError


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


def known_distance_points_world(points: list, sfm_dir: Path, cams: list[dict]) -> list[dict]:
    """Triangulate the user's two points from their pixels in the original photos.

    A pixel in a photo goes through the photo's ingest scale and its COLMAP camera (distortion
    included) to a ray of the registered camera; the rays of one point meet by linear triangulation in
    the SfM frame. Raises StageError naming the photo when one is unknown or not registered."""
    import pycolmap

    from vision.geometry import triangulate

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


def plane_in_units(p: dict, unit_scale: float) -> None:
    """A snapped plane's figures (flatten_mesh's) from SfM units into the exported mesh's, in place."""
    for k in ("offset", "mesh_fit_offset", "rms_before", "max_before", "rms_after_snap", "rms_after"):
        if p.get(k) is not None:
            p[k] *= unit_scale
    p["area"] *= unit_scale ** 2
    if p.get("from_points"):
        p["from_points"] = {**p["from_points"], **{k: p["from_points"][k] * unit_scale for k in ("shift", "band", "rms")}}
    if p.get("from_photos") and "shift" in p["from_photos"]:
        p["from_photos"] = {**p["from_photos"], "shift": p["from_photos"]["shift"] * unit_scale}
    if "box" in p:
        p["box"] = (np.asarray(p["box"]) * unit_scale).tolist()


def metric_scale(cfg, cams: list, rays_dir, sfm_dir, pose_source: str, log):
    """Metres per SfM unit and where it came from, in order of preference: metric --poses ('poses'),
    ArUco markers of mesh.marker_size_mm ('aruco'), a known distance between two markers or two pixel
    points ('known_distance'); (None, 'none') without one. Returns (metres_per_unit, source, figures,
    the triangulated markers)."""
    markers = {}
    if cfg.marker_size_mm > 0 or (cfg.known_distance_mm > 0 and len(cfg.known_distance_ids) == 2):
        markers = triangulate_markers(cams, rays_dir / "images", cfg.marker_dictionary, cfg.marker_min_views, log)
        log(f"[mesh] ArUco markers triangulated: {sorted(markers) or 'none'}")
    info: dict = {}
    if pose_source != "sfm":
        metres_per_unit, source = 1.0, "poses"
    elif cfg.marker_size_mm > 0 and markers:
        metres_per_unit, info = marker_scale(markers, cfg.marker_size_mm / 1000.0)
        source = "aruco"
    elif cfg.known_distance_mm > 0 and len(cfg.known_distance_ids) == 2 and all(
            i in markers for i in cfg.known_distance_ids):
        a, b = (markers[i]["corners"].mean(0) for i in cfg.known_distance_ids)
        metres_per_unit, source = cfg.known_distance_mm / 1000.0 / float(np.linalg.norm(a - b)), "known_distance"
    elif cfg.known_distance_mm > 0 and cfg.known_distance_points:
        pts = known_distance_points_world(cfg.known_distance_points, sfm_dir, cams)
        d = float(np.linalg.norm(pts[0]["xyz"] - pts[1]["xyz"]))
        metres_per_unit, source = cfg.known_distance_mm / 1000.0 / d, "known_distance"
        info["known_points"] = [{"xyz_sfm": p["xyz"].tolist(), "reprojection_px": p["reprojection_px"]} for p in pts]
    else:
        metres_per_unit, source = None, "none"
        if cfg.marker_size_mm > 0:
            log("[mesh] warning: no ArUco marker found in two or more views; the scale stays arbitrary")
    return metres_per_unit, source, info, markers


def steps_in_units(steps: dict, unit_scale: float) -> None:
    """The cleanup's figures that are lengths (needle tips' moves, the planes' offsets and moves) from SfM
    units into the exported mesh's, in place."""
    if "despike" in steps:
        steps["despike"]["max_move"] *= unit_scale
    if "planes" in steps:
        planes = steps["planes"]
        planes["max_move"] *= unit_scale
        second = planes.get("second_pass", {})
        if second:
            second["max_move"] *= unit_scale
        for p in planes["planes"] + second.get("regions", []):
            plane_in_units(p, unit_scale)
