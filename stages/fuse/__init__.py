"""Stage `fuse`: rendered depth + colour integrated into an open3d TSDF; mesh extracted.

Artifacts in OUT/fuse/:
  tsdf_mesh.ply   the extracted mesh with vertex colours, in the SfM (or --poses) frame
  fuse.json       voxel size (normalised and SfM units), truncation, views used and skipped

Fusion runs in the normalised scene frame (object of size ~1, so float32 keeps its precision even for
far-from-origin scenes); the mesh is mapped back with the stored world_from_norm transform in float64.
"""
from __future__ import annotations

import json

import numpy as np

from stages.base import StageContext, StageError
from vision.geometry import median_pixel_footprint

from .tsdf import auto_voxel_size, fuse_depth_maps

NAME = "fuse"
VERSION = 3
REQUIRES = ("rays", "depth")
SECTION = "fuse"


def run(ctx: StageContext) -> dict:
    import open3d as o3d

    cfg = ctx.config
    rays_dir, depth_dir = ctx.inputs["rays"], ctx.inputs["depth"]
    cams = {c["name"]: c for c in json.loads((rays_dir / "cameras.json").read_text())}
    scene = json.loads((rays_dir / "scene.json").read_text())
    listing = json.loads((depth_dir / "views.json").read_text())
    aabb = np.asarray(scene["aabb_norm"], np.float64)
    names = [r["name"] for r in listing["views"]]
    if not names:
        raise StageError("no depth maps to fuse: the depth stage rendered no view")
    # the depth maps may be smaller than the photos: their own intrinsics, where the depth stage wrote them
    for r in listing["views"]:
        if "K" in r:
            cams[r["name"]] = dict(cams[r["name"]], K=r["K"], width=r["width"], height=r["height"])
    footprint = median_pixel_footprint([cams[n] for n in names], aabb)
    if cfg.voxel_size > 0:
        voxel, why = cfg.voxel_size, "config fuse.voxel_size"
    else:
        voxel, why = auto_voxel_size(aabb, footprint, cfg.voxels_per_pixel, cfg.max_voxels_per_axis)
    ctx.log(f"[fuse] voxel {voxel:.5f} normalised units ({voxel / scene['scale']:.5g} SfM units) from {why}; "
            f"truncation {cfg.truncation_voxels:g} voxels")

    def views():
        from tqdm import tqdm

        for n in tqdm(names, desc="[fuse] integrating", unit="view", leave=False):
            with np.load(depth_dir / f"{n}.npz") as z:
                c = cams[n]
                yield {"name": n, "z_depth": z["z_depth"], "rgb": z["rgb"] if cfg.use_colour else None,
                       "K": c["K"], "c2w": c["c2w"], "depth_max": c["near_far"][1] * 1.01}

    import time

    t0 = time.perf_counter()
    v_norm, tri, col, info = fuse_depth_maps(list(views()), voxel, cfg.truncation_voxels, cfg.weight_threshold,
                                             cfg.block_resolution, aabb, ctx.log)
    seconds = time.perf_counter() - t0
    if len(tri) == 0:
        raise StageError("the TSDF holds no surface: no view had valid depth inside the box "
                         f"(skipped: {', '.join(info['views_skipped'][:5]) or 'none'}); check the nerf stage's "
                         "held-out PSNR and the depth previews in depth/preview/")
    world_from_norm = np.asarray(scene["world_from_norm"], np.float64)
    v_world = v_norm @ world_from_norm[:3, :3].T + world_from_norm[:3, 3]
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v_world), o3d.utility.Vector3iVector(tri))
    mesh.vertex_colors = o3d.utility.Vector3dVector(col)
    o3d.io.write_triangle_mesh(str(ctx.out_dir / "tsdf_mesh.ply"), mesh, write_ascii=False)
    figures = {"voxel_size_norm": voxel, "voxel_size_sfm": voxel / scene["scale"], "voxel_size_from": why,
               "truncation_voxels": cfg.truncation_voxels, "weight_threshold": cfg.weight_threshold,
               "vertices": int(len(v_world)), "triangles": int(len(tri)), "integrate_seconds": round(seconds, 2),
               **info}
    (ctx.out_dir / "fuse.json").write_text(json.dumps(figures, indent=1))
    return figures
