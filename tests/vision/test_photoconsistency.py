"""The photometric plane sweep (vision.photoconsistency), on images rendered
here in closed form: a textured plane seen by pinhole cameras, pixel centres at +0.5."""
import numpy as np
import pytest
import torch

from vision import photoconsistency

W, H, F = 64, 48, 60.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
RNG = np.random.default_rng(3)
WAVES = [(RNG.uniform(0, 2 * np.pi), RNG.uniform(0.07, 0.16), RNG.uniform(0, 2 * np.pi)) for _ in range(6)]


def texture(x, y):
    """A non-repeating band-limited pattern, 4 to 10 pixels a period at the cameras' distance."""
    out = np.full(np.shape(x), 0.5)
    for angle, wavelength, phase in WAVES:
        out += 0.08 * np.sin(2 * np.pi * (np.cos(angle) * x + np.sin(angle) * y) / wavelength + phase)
    return out


def look_at(centre, target=(0.0, 0.0, 0.0)):
    """OpenCV camera-to-world (x right, y down, z forward) at ``centre`` looking at ``target``."""
    centre = np.asarray(centre, float)
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, y, z], 1)
    c2w[:3, 3] = centre
    return c2w


def render_plane(c2w, plane_z=0.0, ss=4):
    """Grey image of the plane z = plane_z (4x4 supersampled), and the true camera-z of each pixel centre."""
    def hit(u, v):
        d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ c2w[:3, :3].T
        t = (plane_z - c2w[2, 3]) / d[..., 2]
        return c2w[:3, 3] + t[..., None] * d, t

    sub = (np.arange(ss) + 0.5) / ss
    vv, uu = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    img = np.zeros((H, W))
    for a in sub:
        for b in sub:
            p, _ = hit(uu + a, vv + b)
            img += texture(p[..., 0], p[..., 1]) / ss**2
    p, _ = hit(uu + 0.5, vv + 0.5)
    z_true = ((p - c2w[:3, 3]) @ c2w[:3, :3])[..., 2]
    return torch.from_numpy(img.astype(np.float32)), z_true


REF = look_at((0.05, -0.1, 1.0))
SOURCES = [look_at(c) for c in [(0.4, 0.0, 0.9), (-0.35, 0.1, 0.95), (0.0, 0.4, 0.92)]]
# 45 degrees to the plane: its depth changes by about a footprint a pixel, so a patch read at a pixel's
# corner instead of its centre gives depths half a footprint short
REF_SLANTED = look_at((0.75, 0.0, 0.75))
SOURCES_SLANTED = [look_at(c) for c in [(0.6, 0.3, 0.8), (0.85, -0.25, 0.65), (0.5, -0.35, 0.8)]]


def sweep(ref_img, z_init, sources, top_k=2, pixels=None, ref_c2w=REF):
    if pixels is None:
        vv, uu = np.mgrid[6:H - 6, 6:W - 6]
        pixels = np.stack([uu.ravel(), vv.ravel()], 1)
    footprint = float(np.median(z_init)) / F
    along = np.arange(-4, 9) * footprint
    z0 = z_init[pixels[:, 1], pixels[:, 0]]
    z, s, s0 = photoconsistency.sweep_depth(ref_img, K, ref_c2w, pixels, z0, sources, photoconsistency.patch_offsets(2, 1),
                                       along, top_k=top_k)
    return pixels, z, s, s0, footprint


@pytest.mark.parametrize("offset_px", [3.0, -2.5])
def test_sweep_finds_the_true_depth_of_a_textured_plane(offset_px):
    ref_img, z_true = render_plane(REF)
    src = [(render_plane(c)[0], K, c) for c in SOURCES]
    footprint = float(np.median(z_true)) / F
    pixels, z, s, s0, _ = sweep(ref_img, z_true + offset_px * footprint, src)
    err = np.abs(z - z_true[pixels[:, 1], pixels[:, 0]]) / footprint
    # the fine grid is a quarter step; half a pixel wrong in the projection costs about a footprint
    assert np.median(err) < 0.15, np.median(err)
    assert np.quantile(err, 0.95) < 0.4
    assert np.median(s) > 0.95 and np.median(s) > np.median(s0) + 0.2


def test_sweep_on_a_plane_at_45_degrees_has_no_bias():
    ref_img, z_true = render_plane(REF_SLANTED)
    src = [(render_plane(c)[0], K, c) for c in SOURCES_SLANTED]
    footprint = float(np.median(z_true)) / F
    pixels, z, _, _, _ = sweep(ref_img, z_true + 3 * footprint, src, ref_c2w=REF_SLANTED)
    zt = z_true[pixels[:, 1], pixels[:, 0]]
    err = (z - zt) / (zt / F)  # in each pixel's own footprint
    # fronto-parallel patches on a slanted plane are noisier (median 0.6 footprint), but not biased
    assert abs(np.median(err)) < 0.15, np.median(err)
    assert np.median(np.abs(err)) < 0.9


def test_a_source_that_sees_something_else_does_not_move_the_answer():
    ref_img, z_true = render_plane(REF)
    src = [(render_plane(c)[0], K, c) for c in SOURCES[:2]]
    noise = torch.from_numpy(np.random.default_rng(0).uniform(0.3, 0.7, (H, W)).astype(np.float32))
    src.append((noise, K, SOURCES[2]))  # as if an occluder stood in front of the plane in that view
    footprint = float(np.median(z_true)) / F
    pixels, z, _, _, _ = sweep(ref_img, z_true + 2 * footprint, src, top_k=2)
    err = np.abs(z - z_true[pixels[:, 1], pixels[:, 0]]) / footprint
    assert np.median(err) < 0.15


def test_hypotheses_no_source_can_judge_score_no_score():
    ref_img, z_true = render_plane(REF)
    flat = torch.full((H, W), 0.5)
    pixels = np.array([[30, 20], [10, 10]])
    hyp = torch.tensor(z_true[pixels[:, 1], pixels[:, 0]])[:, None].repeat(1, 3)
    behind = look_at((0.0, 0.0, -1.0), (0.0, 0.0, -2.0))  # looks away from the plane
    scores = photoconsistency.ncc_scores(ref_img, K, REF, pixels, hyp, [(flat, K, SOURCES[0]), (ref_img, K, behind)],
                                    photoconsistency.patch_offsets(2, 1))
    assert scores.shape == (2, 3, 2)
    assert torch.all(scores == photoconsistency.NO_SCORE)  # a textureless source; a source facing away
    # a textureless reference patch cannot be judged by anyone
    scores = photoconsistency.ncc_scores(flat, K, REF, pixels, hyp, [(render_plane(SOURCES[0])[0], K, SOURCES[0])],
                                    photoconsistency.patch_offsets(2, 1))
    assert torch.all(scores == photoconsistency.NO_SCORE)
    empty = photoconsistency.sweep_depth(ref_img, K, REF, np.zeros((0, 2), int), np.zeros(0),
                                    [(ref_img, K, SOURCES[0])], photoconsistency.patch_offsets(1, 1), np.array([0.0, 0.01]))
    assert all(len(a) == 0 for a in empty)


def test_choose_sources_skips_the_reference_near_duplicates_and_far_views():
    centre = np.zeros(3)
    c2ws = [look_at((np.cos(a), np.sin(a), 0.5)) for a in np.radians([0, 1, 20, 40, 90, 180])]
    assert photoconsistency.choose_sources(c2ws, 0, centre, 3) == [2, 3]
    assert photoconsistency.choose_sources(c2ws, 0, centre, 1) == [2]
