"""TSDF fusion of the depth maps (open3d): the voxel size from the pixel footprint, the integration of
each view's camera z and colour, and the extracted mesh in a canonical order."""
from __future__ import annotations


import numpy as np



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
