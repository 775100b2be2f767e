"""TSDF fusion and the depth stage's conversions, on ideal depth maps with known surfaces."""
from __future__ import annotations

import numpy as np
import pytest

from vision.geometry import look_at, pixel_centers, pixels_to_rays
from vision.depth_maps import ray_distance_to_z, valid_depth
from stages.fuse.tsdf import auto_voxel_size, fuse_depth_maps

H, W = 120, 160
K = np.array([[150.0, 0, W / 2], [0, 150.0, H / 2], [0, 0, 1]])


def _ring(n=12, radius=2.0):
    return [look_at([radius * np.cos(a), radius * np.sin(a), 0.5 * (i % 3 - 1)], [0, 0, 0])
            for i, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False))]


def _z_of_hits(t, o, d, c2w):
    """Camera z of the hit points, computed from the points themselves (not from ray_distance_to_z)."""
    p = o + t[:, None] * d
    return ((p - c2w[:3, 3]) @ c2w[:3, 2]).reshape(H, W)


def sphere_views(radius=0.5, centre=(0.0, 0.0, 0.0)):
    views = []
    for c2w in _ring():
        c2w = c2w.copy()
        c2w[:3, 3] += centre
        o, d = pixels_to_rays(pixel_centers(H, W), K, c2w)
        oc = o - np.asarray(centre)
        a = (d * d).sum(1)
        b = (oc * d).sum(1)
        disc = b * b - a * ((oc * oc).sum(1) - radius ** 2)
        t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.nan)
        z = np.nan_to_num(_z_of_hits(t, o, d, c2w), nan=0.0)
        views.append({"z_depth": z, "K": K, "c2w": c2w, "depth_max": 4.0, "rgb": np.full((H, W, 3), 200, np.uint8),
                      "t": t, "dirs": d})
    return views


def test_ray_distance_to_z_is_the_projection_on_the_optical_axis():
    v = sphere_views()[0]
    z = ray_distance_to_z(v["t"], v["dirs"], v["c2w"]).reshape(H, W)
    ok = np.isfinite(z)
    assert ok.sum() > 1000
    np.testing.assert_allclose(z[ok], v["z_depth"][ok], rtol=1e-12)
    # off-axis the ray distance is longer than z: fusing t instead would inflate the surface
    assert np.max(v["t"].reshape(H, W)[ok] - z[ok]) > 0.01


@pytest.mark.parametrize("centre", [(0.0, 0.0, 0.0), (1e5, -2e5, 3e4)], ids=["origin", "far-from-origin"])
def test_ideal_sphere_depths_fuse_within_half_a_voxel(centre):
    voxel = 0.01
    views = sphere_views(0.5, centre)
    # fusion happens in a frame centred on the object (as the pipeline's normalised frame is)
    for v in views:
        v["c2w"] = v["c2w"].copy()
        v["c2w"][:3, 3] -= centre
    verts, tris, cols, info = fuse_depth_maps(views, voxel, 4.0, 1.0, 16, np.array([[-1, -1, -1], [1, 1, 1.0]]))
    assert info["views_used"] == 12 and len(tris) > 10_000
    err = np.abs(np.linalg.norm(verts, axis=1) - 0.5)
    # measured: mean 0.13, 99th percentile ~0.45 voxel (with a half-pixel shift of K: mean 0.30)
    assert err.mean() < 0.2 * voxel, err.mean() / voxel
    assert np.percentile(err, 99) < 0.5 * voxel, np.percentile(err, 99) / voxel
    np.testing.assert_allclose(cols.mean(0), 200 / 255, atol=0.01)


def test_ideal_plane_depths_fuse_within_half_a_voxel():
    # plane z = 0.1 x + 0.2 seen from above by tilted cameras
    voxel = 0.01
    normal = np.array([-0.1, 0.0, 1.0]) / np.linalg.norm([-0.1, 0.0, 1.0])
    views = []
    for i in range(6):
        c2w = look_at([0.4 * np.cos(i), 0.4 * np.sin(i), 1.5], [0, 0, 0.2], up=(0, 1, 0))
        o, d = pixels_to_rays(pixel_centers(H, W), K, c2w)
        t = (0.2 + 0.1 * o[:, 0] - o[:, 2]) / (d[:, 2] - 0.1 * d[:, 0])
        views.append({"z_depth": _z_of_hits(t, o, d, c2w), "K": K, "c2w": c2w, "depth_max": 3.0})
    verts, tris, _, _ = fuse_depth_maps(views, voxel, 4.0, 1.0, 16, np.array([[-1, -1, -0.5], [1, 1, 1.0]]))
    assert len(tris) > 1000
    dist = np.abs((verts - [0, 0, 0.2]) @ normal)
    assert dist.mean() < 0.2 * voxel and np.percentile(dist, 99) < 0.5 * voxel, (dist.mean(), dist.max())


def test_invalid_depths_are_never_fused_and_empty_views_are_skipped():
    voxel = 0.01
    clean = sphere_views()
    box = np.array([[-1, -1, -1], [1, 1, 1.0]])
    ref, ref_t, _, _ = fuse_depth_maps(clean, voxel, 4.0, 1.0, 16, box)
    dirty = []
    rng = np.random.default_rng(0)
    for v in sphere_views():
        z = v["z_depth"].copy()
        bg = z == 0
        junk = rng.choice([np.nan, np.inf, -np.inf, -1.0, 0.0, 100.0], size=int(bg.sum()))
        z[bg] = junk  # background filled with every kind of garbage, 100 beyond depth_max
        dirty.append(dict(v, z_depth=z))
    dirty.append({"name": "empty", "z_depth": np.full((H, W), np.nan), "K": K, "c2w": _ring()[0], "depth_max": 4.0,
                  "rgb": np.zeros((H, W, 3), np.uint8)})
    # every depth beyond the view's depth_max: open3d touches no block and refuses the view
    dirty.append({"name": "beyond", "z_depth": np.full((H, W), 9.0), "K": K, "c2w": _ring()[0], "depth_max": 4.0,
                  "rgb": np.zeros((H, W, 3), np.uint8)})
    logs = []
    verts, tris, _, info = fuse_depth_maps(dirty, voxel, 4.0, 1.0, 16, box, logs.append)
    assert info["views_skipped"] == ["empty", "beyond"] and any("empty has no valid depth" in s for s in logs)
    assert len(tris) == len(ref_t)
    np.testing.assert_allclose(np.sort(verts, 0), np.sort(ref, 0), atol=1e-6)


def test_no_valid_view_gives_an_empty_mesh_not_an_error():
    v = {"z_depth": np.zeros((H, W)), "K": K, "c2w": np.eye(4), "depth_max": 1.0}
    verts, tris, cols, info = fuse_depth_maps([v], 0.01)
    assert len(verts) == 0 and len(tris) == 0 and info["views_used"] == 0


def test_valid_depth_names_every_reason():
    z = np.array([[1.0, np.nan, 0.0, -2.0], [5.0, 1.0, 1.0, np.inf]])
    conf = np.array([[0.9, 0.9, 0.9, 0.9], [0.9, 0.1, 0.9, 0.9]])
    mask = np.array([[True, True, True, True], [True, True, False, True]])
    ok, dropped = valid_depth(z, conf, 0.5, 4.0, mask)
    assert ok.tolist() == [[True, False, False, False], [False, False, False, False]]
    assert dropped == {"not_finite": 2, "not_positive": 2, "beyond_far": 1, "low_opacity": 1, "outside_mask": 1}
    real = np.array([[False, True, True, True], [True, True, True, True]])
    ok, dropped = valid_depth(z, conf, 0.5, 4.0, None, real)
    # without the mask the one pixel outside it is good; the first good pixel is now padding
    assert ok.tolist() == [[False, False, False, False], [False, False, True, False]]
    assert dropped["padding_pixel"] == 1 and "outside_mask" not in dropped


def test_auto_voxel_size():
    box = np.array([[-1, -1, -1], [1, 1, 1.0]])
    assert auto_voxel_size(box, 0.02, 1.0, 320) == (0.02, "pixel footprint")
    assert auto_voxel_size(box, 0.001, 1.0, 200) == (0.01, "max_voxels_per_axis")


def test_rendered_normals_and_depth_of_a_density_sphere():
    """A grid field holding a solid sphere: the depth stage's rendered normals point along the sphere's
    radius and its median depth lies on the sphere within a voxel, in every pixel the sphere covers."""
    import torch

    from stages.nerf.model import render_view_outputs as render_view
    from stages.nerf.field import GridField

    f = GridField(torch.tensor([[-1.0, -1, -1], [1, 1, 1]]), (65, 65, 65))
    radius = 0.5
    with torch.no_grad():
        axes = [torch.linspace(-1, 1, 65)] * 3
        p = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        sdf = p.norm(dim=1) - radius
        # a density that rises smoothly across the surface (over ~3 voxels), as a trained field's does
        f.density[:, 0] = (-300.0 * sdf).clamp(-20.0, 10.0) - f.shift
    f.eval()
    K = np.array([[120.0, 0, 32], [0, 120.0, 32], [0, 0, 1]])
    c2w = look_at(np.array([0.4, -2.5, 1.2]), np.zeros(3))
    o, d = pixels_to_rays(pixel_centers(64, 64), K, c2w)
    nf = torch.tensor([[1.0, 5.0]]).expand(len(o), 2)
    out = render_view(f, torch.tensor(o, dtype=torch.float32), torch.tensor(d, dtype=torch.float32), nf,
                      torch.ones(3), 2048, normals=True)
    hit = out["opacity"] > 0.99
    assert hit.sum() > 400
    pts = o[hit] + out["depth_median"][hit, None] * d[hit]
    voxel = 2 / 64
    assert np.abs(np.linalg.norm(pts, axis=1) - radius).max() < voxel
    true_n = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    cos = np.sum(out["normals"][hit] * true_n, axis=1)
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert np.median(angle) < 3.0 and np.percentile(angle, 95) < 10.0, (np.median(angle), np.percentile(angle, 95))


def test_ideal_depths_of_the_sample_object_fuse_and_clean_to_its_shape(turntable):
    """The fusion and cleanup path on the sample's own object (sharp edges, a through-hole), fed the true
    depth maps: what `fuse` + `mesh` lose on their own, apart from any error of the rendered depth.
    Measured: F 0.957 at 1 % of the diagonal (precision 0.933, recall 0.983), Chamfer 0.31 % of it. What
    precision loses is the cap the hole closing puts over the through-hole's bottom, whose lower walls no
    camera sees (the raw TSDF surface has precision 1.000). Fed ray distances as z, F falls to 0.69;
    depth maps half a pixel off give Chamfer 0.36 %, one pixel off 0.50 %."""
    from vision.cameras import load_transforms_json
    from pipeline.config import FuseConfig, MeshConfig
    from pipeline.evaluate import load_geometry, mesh_errors, raycast_depth
    from stages.mesh import clean_mesh
    from vision.geometry import median_pixel_footprint

    frames = load_transforms_json(turntable / "transforms.json")
    ref_v, ref_f = load_geometry(turntable / "ground_truth.ply")
    lo, hi = ref_v.min(0), ref_v.max(0)
    box = np.stack([lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo)])  # the rays stage's default margin
    cams = [{"K": fr.K, "c2w": fr.c2w, "width": fr.width, "height": fr.height} for fr in frames]
    fuse, mesh = FuseConfig(), MeshConfig()
    voxel, _ = auto_voxel_size(box, median_pixel_footprint(cams, box), fuse.voxels_per_pixel, fuse.max_voxels_per_axis)
    views = []
    for c in cams:
        t = raycast_depth(ref_v, ref_f, c["K"], c["c2w"], c["height"], c["width"]).reshape(-1)
        _, d = pixels_to_rays(pixel_centers(c["height"], c["width"]), c["K"], c["c2w"])
        z = ray_distance_to_z(np.where(np.isfinite(t), t, np.nan), d, c["c2w"]).reshape(c["height"], c["width"])
        views.append({"z_depth": np.nan_to_num(z, nan=0.0).astype(np.float32), "K": c["K"], "c2w": c["c2w"],
                      "depth_max": 1.0})
    v, f, colours, _ = fuse_depth_maps(views, voxel, fuse.truncation_voxels, fuse.weight_threshold,
                                       fuse.block_resolution, box)
    v, f, colours, _ = clean_mesh(v, f, colours, mesh)
    err = mesh_errors(v, f, ref_v, ref_f, cameras=cams)
    assert err["fscore"] > 0.94 and err["recall"] > 0.97 and err["chamfer_rel_diagonal"] < 0.0034, (voxel, err)
