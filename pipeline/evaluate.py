"""Errors against ground truth, computed from stage artifacts (no stage state is changed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vision.cameras import Frame, frames_from_reconstruction, load_transforms_json
from vision.geometry import pose_errors


def compare_frames(estimated: list[Frame], truth: list[Frame]) -> dict:
    """Pose error of estimated frames against the truth, matched by image file name."""
    by_name = {Path(f.name).name: f for f in truth}
    pairs = [(e, by_name[Path(e.name).name]) for e in estimated if Path(e.name).name in by_name]
    if len(pairs) < 3:
        return {"error": f"only {len(pairs)} registered images have a ground-truth pose (need 3)"}
    est = np.stack([p[0].c2w for p in pairs])
    gt = np.stack([p[1].c2w for p in pairs])
    out = pose_errors(est, gt)
    out["images_in_truth"] = len(truth)
    return out


def sfm_pose_error(sfm_dir: Path, truth: Path) -> dict:
    import pycolmap

    rec = pycolmap.Reconstruction(str(Path(sfm_dir) / "sparse" / "0"))
    return compare_frames(frames_from_reconstruction(rec), load_transforms_json(Path(truth)))


def raycast_depth(vertices: np.ndarray, triangles: np.ndarray, K: np.ndarray, c2w: np.ndarray,
                  height: int, width: int) -> np.ndarray:
    """True ray distance (H,W) from pixel centres to a mesh (inf where the ray misses), via open3d.

    c2w is OpenCV (x right, y down, z forward), in the mesh's frame; distances in the mesh's units.
    """
    import open3d as o3d

    from vision.geometry import pixel_centers, pixels_to_rays

    # float32 in camera-centred coordinates, so far-from-origin scenes keep their precision
    centre = np.asarray(c2w, np.float64)[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((np.asarray(vertices, np.float64) - centre).astype(np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    o, d = pixels_to_rays(pixel_centers(height, width), K, c2w)
    rays = np.concatenate([o - centre, d], 1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return t.reshape(height, width).astype(np.float64)


# ------------------------------------------------------------------------- mesh against a reference


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """``count`` points uniformly by area on a triangle mesh (float64)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(triangles, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if len(f) == 0 or area.sum() <= 0:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(f), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    return (1 - s)[:, None] * a[idx] + (s * (1 - r2))[:, None] * b[idx] + (s * r2)[:, None] * c[idx]


def distance_to_mesh(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray, origin=None) -> np.ndarray:
    """Unsigned distance from (N,3) points to a triangle mesh's surface (open3d ray-casting scene).

    Coordinates are taken relative to ``origin`` (default: the mesh's centroid) so that float32 keeps
    its precision for far-from-origin data."""
    import open3d as o3d

    v = np.asarray(vertices, np.float64)
    origin = v.mean(0) if origin is None else np.asarray(origin, np.float64)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((v - origin).astype(np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    q = o3d.core.Tensor((np.asarray(points, np.float64) - origin).astype(np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def distance_to_points(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    return cKDTree(np.asarray(reference, np.float64)).query(np.asarray(points, np.float64), workers=-1)[0]


def icp_refine(points: np.ndarray, reference: np.ndarray, max_distance: float, iterations: int = 50) -> np.ndarray:
    """Rigid point-to-point ICP of ``points`` onto ``reference``; returns the 4x4 transform."""
    import open3d as o3d

    origin = np.asarray(reference, np.float64).mean(0)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64) - origin))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(reference, np.float64) - origin))
    reg = o3d.pipelines.registration.registration_icp(
        src, dst, max_distance, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations))
    T = np.asarray(reg.transformation)
    shift = np.eye(4)
    shift[:3, 3] = origin
    return shift @ T @ np.linalg.inv(shift)


def visible_from_cameras(points: np.ndarray, vertices, triangles, cameras: list, min_views: int = 1,
                         eps_rel: float = 1e-3) -> np.ndarray:
    """(N,) bool: points of a mesh's surface that at least ``min_views`` cameras see (inside the image and
    not hidden by the mesh itself). ``cameras``: dicts with K (centres at +0.5), c2w, width, height."""
    import open3d as o3d

    pts = np.asarray(points, np.float64)
    origin = pts.mean(0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((np.asarray(vertices, np.float64) - origin).astype(np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    count = np.zeros(len(pts), np.int32)
    for c in cameras:
        c2w = np.asarray(c["c2w"], np.float64)
        K = np.asarray(c["K"], np.float64)
        pc = (pts - c2w[:3, 3]) @ c2w[:3, :3]
        z = pc[:, 2]
        uv = pc[:, :2] / np.maximum(z, 1e-12)[:, None] * [K[0, 0], K[1, 1]] + K[:2, 2]
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < c["width"]) & (uv[:, 1] >= 0) & (uv[:, 1] < c["height"])
        d = pts - c2w[:3, 3]
        dist = np.linalg.norm(d, axis=1)
        rays = np.concatenate([np.broadcast_to(c2w[:3, 3] - origin, d.shape), d / dist[:, None]], 1)
        t = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        count += (inside & (t >= dist - eps_rel * diag)).astype(np.int32)
    return count >= min_views


def mesh_errors(vertices, triangles, ref_points, ref_triangles=None, threshold: float | None = None,
                samples: int = 200_000, seed: int = 0, cameras: list | None = None,
                crop_margin: float | None = None) -> dict:
    """Accuracy (mesh -> reference), completeness (reference -> mesh), Chamfer (their mean) and
    precision / recall / F-score at ``threshold`` (default 1 % of the reference's bounding-box diagonal),
    all in the reference's units. The reference is a mesh (``ref_triangles``) or a point cloud. With
    ``cameras`` (in the reference's frame) and a reference mesh, completeness counts only the part of
    the reference some camera sees: no method can recover a face that no photo shows. With
    ``crop_margin`` (a fraction of the reference's diagonal), accuracy and precision count only the
    mesh inside the reference's bounding box grown by that margin, as DTU's observation mask and the
    Tanks and Temples crop do: a reference that covers only the object says nothing about the table
    and the wall behind it. The share of the mesh left out is reported. Against a point cloud with
    ``cameras``, accuracy also counts only the mesh surface some camera sees (DTU's observation mask,
    from our side): such a cloud is what its own method saw, so it holds nothing where no camera looked
    (the top and underside of an object on a ring of cameras), while a closed mesh must have a surface
    there. The figures over the whole cropped surface are reported beside (``*_all``)."""
    ref = np.asarray(ref_points, np.float64)
    diag = float(np.linalg.norm(ref.max(0) - ref.min(0)))
    threshold = 0.01 * diag if not threshold else float(threshold)
    ours = sample_surface(vertices, triangles, samples, seed)
    if len(ours) == 0:
        return {"error": "the mesh has no surface", "threshold": threshold}
    crop = {}
    if crop_margin is not None:
        lo, hi = ref.min(0) - crop_margin * diag, ref.max(0) + crop_margin * diag
        inside = np.all((ours >= lo) & (ours <= hi), axis=1)
        crop = {"crop_margin": float(crop_margin), "mesh_outside_crop_fraction": float(1.0 - inside.mean())}
        ours = ours[inside]
        if len(ours) == 0:
            return {"error": "no part of the mesh lies inside the reference's box", "threshold": threshold, **crop}
    if ref_triangles is not None and len(ref_triangles):
        ref_s = sample_surface(ref, ref_triangles, samples, seed + 1)
        acc = distance_to_mesh(ours, ref, ref_triangles)
        if cameras:
            seen = visible_from_cameras(ref_s, ref, ref_triangles, cameras)
            observed_fraction = float(seen.mean())
            ref_s = ref_s[seen]
    else:
        ref_s = ref
        acc = distance_to_points(ours, ref)
        if cameras:
            seen = visible_from_cameras(ours, vertices, triangles, cameras)
            crop["mesh_unseen_fraction"] = float(1.0 - seen.mean())
            crop["accuracy_mean_all"] = float(acc.mean())
            crop["precision_all"] = float(np.mean(acc < threshold))
            if seen.any():
                acc = acc[seen]
    comp = distance_to_mesh(ref_s, vertices, triangles)
    precision = float(np.mean(acc < threshold))
    recall = float(np.mean(comp < threshold))
    out = {
        "accuracy_mean": float(acc.mean()), "accuracy_median": float(np.median(acc)),
        "completeness_mean": float(comp.mean()), "completeness_median": float(np.median(comp)),
        "chamfer": float(0.5 * (acc.mean() + comp.mean())),
        "precision": precision, "recall": recall,
        "fscore": 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0,
        "threshold": threshold, "reference_diagonal": diag,
        "chamfer_rel_diagonal": float(0.5 * (acc.mean() + comp.mean()) / diag) if diag > 0 else None,
        **({"reference_observed_fraction": observed_fraction} if cameras and ref_triangles is not None else {}),
        **crop,
    }
    if "accuracy_mean_all" in out:
        out["chamfer_rel_diagonal_all"] = float(0.5 * (out["accuracy_mean_all"] + comp.mean()) / diag) if diag > 0 else None
    return out


def load_geometry(path: Path):
    """(vertices, triangles or None) of a mesh or point-cloud file (PLY, OBJ, STL, ...)."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) > 0:
        return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.triangles, np.int64)
    pcd = o3d.io.read_point_cloud(str(path))
    if len(pcd.points) == 0:
        raise ValueError(f"{path} holds neither triangles nor points")
    return np.asarray(pcd.points, np.float64), None


def mesh_error_against_truth(workspace: Path, truth_mesh: Path, truth_cameras: Path,
                             threshold: float = 0.0, cloud_crop_margin: float | None = 0.05) -> dict:
    """Error of the exported mesh against a ground-truth mesh or cloud in the truth cameras' frame.

    The mesh file is mapped back to the SfM frame with its stored output_from_world, then into the
    truth frame by the Sim(3) that aligns the SfM camera centres with the true ones (identity up to
    noise when the true cameras were given as --poses). The scale the mesh stage chose is compared
    with that Sim(3)'s scale: for a metric truth this is the error of the metric scale. A reference
    point cloud (a cleaned MVS result of the object alone) crops the mesh to its box grown by
    ``cloud_crop_margin`` of its diagonal before accuracy; a reference mesh is the whole truth."""
    import json

    from vision.geometry import apply_transform, umeyama_sim3

    workspace = Path(workspace)
    info = json.loads((workspace / "mesh" / "mesh.json").read_text())
    out_from_world = np.asarray(info["output_from_world"], np.float64)
    v, f = load_geometry(workspace / "mesh" / "mesh.ply")
    v_world = apply_transform(np.linalg.inv(out_from_world), v)
    cams = {Path(c["name"]).name: np.asarray(c["c2w_world"])[:3, 3]
            for c in json.loads((workspace / "rays" / "cameras.json").read_text())}
    truth_frames = {Path(fr.name).name: fr for fr in load_transforms_json(Path(truth_cameras))}
    truth = {n: fr.c2w[:3, 3] for n, fr in truth_frames.items()}
    common = sorted(set(cams) & set(truth))
    if len(common) < 3:
        return {"error": f"only {len(common)} cameras have a true pose (need 3)"}
    s, R, t = umeyama_sim3(np.stack([cams[n] for n in common]), np.stack([truth[n] for n in common]))
    v_truth = s * v_world @ R.T + t
    ref_v, ref_f = load_geometry(Path(truth_mesh))
    views = [{"K": truth_frames[n].K, "c2w": truth_frames[n].c2w, "width": truth_frames[n].width,
              "height": truth_frames[n].height} for n in common]
    out = mesh_errors(v_truth, f, ref_v, ref_f, threshold or None, cameras=views,
                      crop_margin=cloud_crop_margin if ref_f is None else None)
    out["truth_from_sfm_scale"] = s
    if info.get("metres_per_sfm_unit"):
        out["metric_scale_error_rel"] = abs(info["metres_per_sfm_unit"] / s - 1.0)
    return out


def reference_silhouette(points: np.ndarray, K, c2w, height: int, width: int) -> np.ndarray:
    """The reference cloud's outline in a view: points splatted, gaps the size of its spacing closed."""
    import cv2

    from vision import segmentation as seg

    uv, z = seg.project_points(points, K, c2w)
    sil = seg.splat(uv[z > 0], height, width).astype(np.uint8)
    # gaps of up to 6 pixels between the splatted points closed (the clouds' spacing at 320x256)
    sil = cv2.morphologyEx(sil, cv2.MORPH_CLOSE, seg.disk(3))
    return seg.largest_components(seg.fill_holes(sil > 0), 0.05)
