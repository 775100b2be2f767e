"""The ray bundle: pixel-centre rays, the scene normalisation, object box and near/far bounds."""
import json

import numpy as np
import open3d as o3d

from vision.geometry import project


def _load(ws):
    cams = json.loads((ws / "rays" / "cameras.json").read_text())
    scene = json.loads((ws / "rays" / "scene.json").read_text())
    arrays = {k: np.load(ws / "rays" / f"{k}.npy", mmap_mode="r") for k in ("rays_o", "rays_d", "rgb", "mask")}
    return cams, scene, arrays


def test_rays_go_through_pixel_centres(turntable_run):
    cams, scene, a = _load(turntable_run[0])
    assert isinstance(a["rays_d"], np.memmap)  # sampled lazily, never loaded whole
    assert a["rays_o"].shape == (sum(c["width"] * c["height"] for c in cams), 3)
    for c in cams[:4]:
        W, H = c["width"], c["height"]
        sl = slice(c["offset"], c["offset"] + W * H)
        o, d = np.asarray(a["rays_o"][sl], np.float64), np.asarray(a["rays_d"][sl], np.float64)
        c2w, K = np.array(c["c2w"]), np.array(c["K"])
        assert np.abs(o - c2w[:3, 3]).max() < 1e-5
        assert np.abs(np.linalg.norm(d, axis=1) - 1).max() < 1e-6
        uv, z = project(o + 2.0 * d, K, c2w)
        i, j = np.divmod(np.arange(W * H), W)
        assert np.abs(uv[:, 0] - (j + 0.5)).max() < 2e-3 and np.abs(uv[:, 1] - (i + 0.5)).max() < 2e-3


def test_normalisation_round_trips_and_box_is_unit(turntable_run):
    cams, scene, _ = _load(turntable_run[0])
    M, Minv = np.array(scene["norm_from_world"]), np.array(scene["world_from_norm"])
    assert np.allclose(M @ Minv, np.eye(4), atol=1e-12)
    aabb = np.array(scene["aabb_norm"])
    assert abs(np.abs(aabb).max() - 1.0) < 1e-9  # largest half-extent is scene_radius
    for c in cams:
        c2w, c2w_world = np.array(c["c2w"]), np.array(c["c2w_world"])
        assert np.allclose(c2w[:3, :3], c2w_world[:3, :3], atol=1e-9)  # no rotation in the normalisation
        assert np.allclose(Minv[:3, :3] @ c2w[:3, 3] + Minv[:3, 3], c2w_world[:3, 3], atol=1e-9)


def test_box_from_masks_holds_the_object_and_near_far_bracket_it(turntable, turntable_posed_run):
    ws, report = turntable_posed_run
    cams, scene, a = _load(ws)
    assert scene["box_source"].startswith("visual hull")
    gt = o3d.io.read_triangle_mesh(str(turntable / "ground_truth.ply"))
    v = np.asarray(gt.vertices)
    lo, hi = np.array(scene["aabb_world"])
    size = v.max(0) - v.min(0)
    # poses are metric, so the box is in metres: it holds the object and is not much larger
    assert np.all(lo <= v.min(0) + 1e-3) and np.all(hi >= v.max(0) - 1e-3)
    # (cameras only look down, so the hull cannot carve under the object: z is the loosest side)
    assert np.all((hi - lo) < size * 2.4 + 0.01) and np.prod(hi - lo) < 5 * np.prod(size)
    M = np.array(scene["norm_from_world"])
    vn = v @ M[:3, :3].T + M[:3, 3]
    for c in cams:
        centre = np.array(c["c2w"])[:3, 3]
        dist = np.linalg.norm(vn - centre, axis=1)
        near, far = c["near_far"]
        assert near <= dist.min() and far >= dist.max()
        assert far / near < 10
    # masks travel with the rays
    m = np.asarray(a["mask"][: cams[0]["width"] * cams[0]["height"]])
    assert 0.02 < (m > 127).mean() < 0.6


def test_undistortion_marks_pixels_without_a_real_source_as_padding():
    """A pixel of the undistorted view is real only when every photo pixel its bilinear interpolation
    reads is real: maps that reach past the photo's edge, or into its padding, give padding."""
    from stages.rays.undistort import remap_valid

    H, W = 20, 30
    valid = np.full((H, W), 255, np.uint8)
    valid[:, :4] = 0  # the photo's own padding (an alpha-marked border)
    ys, xs = np.mgrid[:H, :W].astype(np.float32)
    shift = remap_valid(valid, (xs + 2.5, ys))  # reads 2.5 px to the right
    # columns whose source x + 1 (the right neighbour) passes W - 1 read outside the photo
    assert (shift[:, W - 3:] == 0).all() and (shift[:, 2:W - 3] == 255).all()
    # source x in [1.5, 3.5] touches columns 1..4, of which 1..3 are padding
    assert (shift[:, :2] == 0).all()
    same = remap_valid(valid, (xs, ys))
    assert (same == valid).all()
