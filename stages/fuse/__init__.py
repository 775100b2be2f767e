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

NAME = "fuse"
VERSION = 3
REQUIRES = ("rays", "depth")
SECTION = "fuse"


def auto_voxel_size(aabb: np.ndarray, pixel_footprint: float, voxels_per_pixel: float,
                    max_voxels_per_axis: int) -> tuple[float, str]:
    """The voxel the photos can resolve, but no finer than the box's longest side / max_voxels_per_axis."""
    longest = float(np.max(np.subtract(aabb[1], aabb[0])))
    by_pixels = pixel_footprint / max(voxels_per_pixel, 1e-9)
    by_size = longest / max(max_voxels_per_axis, 1)
    return (by_pixels, "pixel footprint") if by_pixels >= by_size else (by_size, "max_voxels_per_axis")


def open3d_intrinsics(K: np.ndarray) -> np.ndarray:
    """K as open3d's TSDF wants it. Its integration reads the pixel floor(u), floor(v) for a voxel that
    projects to (u, v), the same pixel-centre-at-+0.5 convention as ours, so K goes in unchanged
    (measured on a sphere: mean error 0.13 voxel as is, 0.30 voxel with the centre moved by -0.5)."""
    return np.array(K, np.float64)


def fuse_depth_maps(views, voxel_size: float, truncation_voxels: float = 4.0, weight_threshold: float = 1.0,
                    block_resolution: int = 16, box: np.ndarray | None = None, log=None):
    """Integrate ``views`` (dicts: z_depth (H,W) camera z, 0 = no depth; optional rgb (H,W,3) uint8; K with
    pixel centres at +0.5; c2w OpenCV; depth_max) into a TSDF and return (vertices, triangles, colours,
    info) as float64/int64/float64 arrays. Views without a valid pixel are skipped and listed."""
    import open3d as o3d
    import open3d.core as o3c

    device = o3c.Device("CPU:0")
    truncation_voxels = float(truncation_voxels)
    with_colour = all(v.get("rgb") is not None for v in views)
    names = ("tsdf", "weight", "color") if with_colour else ("tsdf", "weight")
    if box is not None:
        blocks = np.ceil((np.subtract(box[1], box[0]) + 4 * truncation_voxels * voxel_size)
                         / (voxel_size * block_resolution)) + 2
        block_count = int(min(max(np.prod(blocks) * 1.5, 1000), 400_000))
    else:
        block_count = 50_000
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=names, attr_dtypes=[o3c.float32] * len(names),
        attr_channels=[[1], [1], [3]][: len(names)], voxel_size=float(voxel_size),
        block_resolution=int(block_resolution), block_count=block_count, device=device)
    used, skipped = [], []
    for v in views:
        z = np.asarray(v["z_depth"], np.float32)
        z = np.where(np.isfinite(z) & (z > 0), z, 0.0).astype(np.float32)
        if not (z > 0).any():
            skipped.append(v.get("name", "?"))
            if log:
                log(f"[fuse] warning: view {v.get('name', '?')} has no valid depth pixel; skipped")
            continue
        K = o3c.Tensor(open3d_intrinsics(v["K"]), o3c.float64)
        w2c = o3c.Tensor(np.linalg.inv(np.asarray(v["c2w"], np.float64)), o3c.float64)
        depth_max = float(v.get("depth_max", z.max() * 1.01 + 1e-6))
        depth_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(z)[..., None]))
        try:
            coords = vbg.compute_unique_block_coordinates(depth_img, K, w2c, 1.0, depth_max, truncation_voxels)
        except RuntimeError as e:  # open3d refuses a view whose depths all lie beyond depth_max
            if "No block is touched" not in str(e):
                raise
            skipped.append(v.get("name", "?"))
            if log:
                log(f"[fuse] warning: view {v.get('name', '?')} has no depth within {depth_max:.3g}; skipped")
            continue
        if with_colour:
            rgb = np.ascontiguousarray(np.asarray(v["rgb"], np.float32) / 255.0)
            vbg.integrate(coords, depth_img, o3d.t.geometry.Image(o3c.Tensor(rgb)), K, K, w2c, 1.0, depth_max,
                          truncation_voxels)
        else:
            vbg.integrate(coords, depth_img, K, w2c, 1.0, depth_max, truncation_voxels)
        used.append(v.get("name", "?"))
    info = {"views_used": len(used), "views_skipped": skipped, "block_count": block_count}
    if not used:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)), dict(info, active_blocks=0)
    info["active_blocks"] = int(vbg.hashmap().size())
    mesh = vbg.extract_triangle_mesh(weight_threshold=float(weight_threshold))
    if "positions" not in mesh.vertex or mesh.vertex.positions.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)), info
    vertices = mesh.vertex.positions.numpy().astype(np.float64)
    triangles = mesh.triangle.indices.numpy().astype(np.int64)
    colours = (mesh.vertex.colors.numpy().astype(np.float64) if with_colour and "colors" in mesh.vertex
               else np.full_like(vertices, 0.7))
    vertices, triangles, colours = canonical_order(vertices, triangles, colours)
    return vertices, triangles, np.clip(colours, 0, 1), info


def canonical_order(vertices, triangles, colours):
    """The same surface in one order whatever the threads did: the voxel hash map hands out blocks in
    the order threads reach them, so the same TSDF came out with its vertices permuted (two runs of a
    batch, one and two threads), and every step downstream that depends on order (pymeshlab's cleanup)
    then gave a different mesh file. Vertices sorted by position, each face started at its smallest
    vertex (orientation kept), faces sorted."""
    order = np.lexsort((vertices[:, 2], vertices[:, 1], vertices[:, 0]))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    t = rank[triangles]
    shift = np.argmin(t, axis=1)
    t = np.take_along_axis(t, (shift[:, None] + np.arange(3)[None]) % 3, axis=1)
    t = t[np.lexsort((t[:, 2], t[:, 1], t[:, 0]))]
    return vertices[order], t, colours[order]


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
