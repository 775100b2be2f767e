"""Errors against ground truth, computed from stage artifacts (no stage state is changed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .cameras import Frame, frames_from_reconstruction, load_transforms_json
from .geometry import pose_errors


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

    from .geometry import pixel_centers, pixels_to_rays

    # float32 in camera-centred coordinates, so far-from-origin scenes keep their precision
    centre = np.asarray(c2w, np.float64)[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((np.asarray(vertices, np.float64) - centre).astype(np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    o, d = pixels_to_rays(pixel_centers(height, width), K, c2w)
    rays = np.concatenate([o - centre, d], 1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return t.reshape(height, width).astype(np.float64)
