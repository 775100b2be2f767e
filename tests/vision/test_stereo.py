"""Plane-sweep stereo, the depth-map sweep, multi-view consistency and the object box (vision.stereo),
on closed-form renders of a textured plane (tests/vision/test_photoconsistency.py) and on point sets built here."""
import numpy as np
import pytest
import torch

from vision import photoconsistency, stereo
from tests.vision.test_photoconsistency import K, REF, REF_SLANTED, SOURCES, SOURCES_SLANTED, H, W, look_at, render_plane


def _np(img):
    return img.numpy().astype(np.float32)


def test_box_filtered_ncc_equals_the_per_pixel_score():
    """One homography warp + box filters give exactly the per-pixel patch score of ncc_scores."""
    ref, z_true = render_plane(REF)
    src = render_plane(SOURCES[0])[0]
    z = float(np.median(z_true)) * 1.01  # a wrong plane too: the scores must agree off the surface as well
    for plane in (float(np.median(z_true)), z):
        Hm = photoconsistency.fronto_parallel_homography(K, REF, K, SOURCES[0], plane)
        warped, inside = photoconsistency.warp_to_reference(_np(src), Hm, (H, W))
        mu, sd = photoconsistency.window_stats(_np(ref), 2)
        box = photoconsistency.window_ncc(_np(ref), mu, sd, warped, inside, 2, 0.01)
        vv, uu = np.mgrid[8:H - 8:3, 8:W - 8:3]
        pixels = np.stack([uu.ravel(), vv.ravel()], 1)
        per_pixel = photoconsistency.ncc_scores(ref, K, REF, pixels, torch.full((len(pixels), 1), plane, dtype=torch.float64),
                                           [(src, K, SOURCES[0])], photoconsistency.patch_offsets(2, 1))[:, 0, 0].numpy()
        both = (per_pixel > photoconsistency.NO_SCORE) & (box[pixels[:, 1], pixels[:, 0]] > stereo.NO_SCORE)
        assert both.mean() > 0.9
        np.testing.assert_allclose(box[pixels[:, 1], pixels[:, 0]][both], per_pixel[both], atol=2e-3)


def test_a_nan_free_warp_does_not_poison_whole_rows():
    """Windows that leave the source are NO_SCORE, and only those (a NaN border would spread along the
    box filter's running sums and blank the rest of the row)."""
    straight = look_at((0.0, 0.0, 1.0))  # the plane z = 0 is fronto-parallel to it: one depth everywhere
    ref, z_true = render_plane(straight)
    src = _np(render_plane(SOURCES[0])[0])
    Hm = photoconsistency.fronto_parallel_homography(K, straight, K, SOURCES[0], float(np.median(z_true)))
    warped, inside = photoconsistency.warp_to_reference(src, Hm, (H, W))
    assert not inside.all() and inside.mean() > 0.5
    mu, sd = photoconsistency.window_stats(_np(ref), 2)
    ncc = photoconsistency.window_ncc(_np(ref), mu, sd, warped, inside, 2, 0.01)
    assert np.all(ncc[~inside] == stereo.NO_SCORE)
    deep = inside.copy()
    for _ in range(3):  # three pixels in from the border of the valid region: whole windows
        deep[1:-1, 1:-1] &= deep[:-2, 1:-1] & deep[2:, 1:-1] & deep[1:-1, :-2] & deep[1:-1, 2:]
    deep[:3], deep[-3:], deep[:, :3], deep[:, -3:] = False, False, False, False
    assert np.mean(ncc[deep] > 0.9) > 0.95


@pytest.mark.parametrize("ref_c2w,sources", [(REF, SOURCES), (REF_SLANTED, SOURCES_SLANTED)])
def test_plane_sweep_finds_a_textured_plane_from_the_whole_range(ref_c2w, sources):
    ref, z_true = render_plane(ref_c2w)
    srcs = [(_np(render_plane(c)[0]), K, c) for c in sources]
    planes = stereo.depth_planes(0.6 * z_true.min(), 1.5 * z_true.max(), K[0, 0])
    z, score = stereo.plane_sweep(_np(ref), K, ref_c2w, srcs, planes, radius=2, top_k=2, min_std=0.01)
    inner = np.zeros((H, W), bool)
    inner[6:-6, 6:-6] = True
    err = np.abs(z - z_true)[inner] / (z_true[inner] / K[0, 0])  # in pixel footprints
    # a fronto-parallel window on a 45-degree plane is noisier, never biased by more than a footprint
    assert np.median(err) < (0.3 if ref_c2w is REF else 1.0), np.median(err)
    assert np.median(score[inner]) > 0.8


def test_depth_map_sweep_refines_a_coarse_depth_map():
    ref, z_true = render_plane(REF)
    srcs = [(_np(render_plane(c)[0]), K, c) for c in SOURCES]
    footprint = z_true / K[0, 0]
    vv, uu = np.mgrid[0:H, 0:W]
    # a smooth depth map off by 0.5 to 1.7 footprints, as an upsampled coarse sweep is
    z0 = z_true + (1.1 + 0.6 * np.sin(uu / 9.0) * np.cos(vv / 7.0)) * footprint
    step = np.log1p(1.0 / K[0, 0])
    z, score = stereo.depth_map_sweep(_np(ref), K, REF, srcs, z0, np.linspace(-2 * step, 2 * step, 9), 2, 2, 0.01)
    inner = np.zeros((H, W), bool)
    inner[6:-6, 6:-6] = True
    before = np.abs(z0 - z_true)[inner] / footprint[inner]
    after = np.abs(z - z_true)[inner & (z > 0)] / footprint[inner & (z > 0)]
    assert np.median(after) < 0.35 and np.median(after) < 0.5 * np.median(before)
    # pixels with no depth are not asked for, and report nothing
    z0[10:20, 10:20] = 0
    z, score = stereo.depth_map_sweep(_np(ref), K, REF, srcs, z0, np.linspace(-2 * step, 2 * step, 9))
    assert np.all(z[10:20, 10:20] == 0) and np.all(score[10:20, 10:20] == stereo.NO_SCORE)


def test_aggregating_each_offsets_scores_over_neighbours_beats_noise():
    """Photos with noise at 0.8 of the texture's contrast: the surface-following sweep with each offset's
    scores averaged over 5x5 neighbours lands nearer the true plane, and strays a footprint far less often."""
    rng = np.random.default_rng(0)

    def noisy(c2w):
        img = _np(render_plane(c2w)[0])
        return np.clip(img + rng.normal(0.0, 0.1, img.shape).astype(np.float32), 0, 1)

    z_true = render_plane(REF)[1]
    footprint = z_true / K[0, 0]
    ref, srcs = noisy(REF), [(noisy(c), K, c) for c in SOURCES]
    steps = np.arange(-6, 7) * np.log1p(1.0 / K[0, 0])
    inner = np.zeros((H, W), bool)
    inner[8:-8, 8:-8] = True
    errors = {}
    for radius in (0, 2):
        z, _ = stereo.depth_map_sweep(ref, K, REF, srcs, z_true + 3 * footprint, steps, 2, 2, 0.01, None, radius)
        ok = inner & (z > 0)
        assert ok.sum() > 0.3 * inner.sum()
        errors[radius] = np.abs(z - z_true)[ok] / footprint[ok]
    assert np.median(errors[2]) < 0.8 * np.median(errors[0]), (np.median(errors[0]), np.median(errors[2]))
    assert np.mean(errors[2] > 1) < 0.6 * np.mean(errors[0] > 1)


def test_grown_depths_fill_the_rim_with_their_neighbours_and_stop_after_the_rings():
    z = np.zeros((9, 9), np.float32)
    z[:, :4] = 2.0
    grown = stereo.grow_depths(z, 2)
    assert np.all(grown[:, :4] == 2.0)  # what was there stays
    np.testing.assert_allclose(grown[:, 4:6], 2.0)  # two rings, each the mean of its neighbours
    assert np.all(grown[:, 6:] == 0)
    assert np.all(stereo.grow_depths(np.zeros((5, 5)), 3) == 0)


def test_consistency_confirms_true_depths_and_not_a_wrong_one():
    cams = [REF, *SOURCES]
    depths = [render_plane(c)[1] for c in cams]
    Ks = [K] * len(cams)
    wrong = depths[0].copy()
    wrong[20:30, 20:30] *= 1.05  # 5 % too deep: no other view sees a surface there
    n_true = stereo.consistent_views(depths, Ks, cams, 0)
    n_wrong = stereo.consistent_views([wrong] + depths[1:], Ks, cams, 0)
    assert np.median(n_true[12:-12, 12:-12]) == 3
    assert np.all(n_wrong[22:28, 22:28] == 0)
    assert np.all(stereo.consistent_views([np.zeros((H, W))] + depths[1:], Ks, cams, 0) == 0)


def test_noise_estimate_follows_the_noise_not_the_texture():
    rng = np.random.default_rng(0)
    vv, uu = np.mgrid[0:120, 0:160]
    smooth = (0.3 + 0.2 * np.sin(uu / 25.0) + 0.1 * np.cos(vv / 17.0)).astype(np.float32)  # shading, no noise
    for sigma in (0.002, 0.01):
        noisy = smooth + rng.normal(0, sigma, smooth.shape).astype(np.float32)
        assert stereo.noise_sigma(noisy) == pytest.approx(sigma, rel=0.1)
    assert stereo.noise_sigma(smooth) < 1e-4
    texture, _ = render_plane(REF)
    dark = _np(texture) * 0.08 + rng.normal(0, 0.001, (H, W)).astype(np.float32)
    # a dark photo's texture is below an absolute 0.01 but above its own noise
    mu, sd = photoconsistency.window_stats(dark, 2)
    assert np.median(sd) < 0.01 < np.median(photoconsistency.window_stats(_np(texture), 2)[1])
    assert np.median(sd) > stereo.textured_threshold(dark, 2.5)


def test_view_cone_region_of_a_ring_is_where_the_cameras_look():
    ring = [look_at((np.cos(a), np.sin(a), 0.0), (0, 0, 0)) for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)]
    Kr = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])  # 53 degrees across
    lo, hi, n = stereo.view_cone_region([Kr] * 12, ring, [(100, 100)] * 12, np.full(3, -1.0), np.full(3, 1.0), 64)
    # every camera sees the centre; the image half-width at the far cameras' distance bounds the region
    assert np.all(lo < 0) and np.all(hi > 0)
    assert np.all(hi[:2] < 0.6) and np.all(lo[:2] > -0.6)


def test_dense_cluster_bounds_ignore_scattered_outliers():
    rng = np.random.default_rng(0)
    on_object = rng.normal(size=(20000, 3))
    on_object = 0.2 * on_object / np.linalg.norm(on_object, axis=1, keepdims=True)  # a sphere of radius 0.2
    stray = rng.uniform(-1, 1, (3000, 3))
    lo, hi, share = stereo.dense_cluster_bounds(np.concatenate([on_object, stray]), np.array([[-1.0] * 3, [1.0] * 3]))
    assert np.all(np.abs(lo + 0.2) < 0.08) and np.all(np.abs(hi - 0.2) < 0.08)
    assert share > 0.8
