"""Multi-view photometric consistency of depth hypotheses: a plane sweep along each pixel's ray.

A radiance field can explain a few pixels with the wrong surface: a region seen by few rays (the inside
of a hole) ends up behind a false floor whose colours still match the photos, and a soft density
layer puts the median depth a voxel behind a wall. The photos themselves disagree with a wrong
depth: the patch around a pixel, carried to another view at that depth, lands on different texture.
These functions score depth hypotheses by that agreement (normalised cross-correlation, NCC), the
measure classical MVS (COLMAP's PatchMatch stereo) optimises.

Conventions: pixel centres at +0.5 (the rays stage's frame); ``K`` pinhole intrinsics; ``c2w`` 4x4
camera-to-world with the camera looking down +z (OpenCV); depths are camera z.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

NO_SCORE = -1.0
"""Score of a hypothesis a source view cannot judge (behind it, outside it, textureless there)."""


def patch_offsets(radius: int, dilation: int) -> np.ndarray:
    """(S,2) pixel offsets (du, dv) of a square patch, ``dilation`` pixels apart."""
    r = np.arange(-radius, radius + 1) * dilation
    du, dv = np.meshgrid(r, r, indexing="xy")
    return np.stack([du.ravel(), dv.ravel()], 1).astype(np.float64)


def sample_image(img: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of a (H,W) image at continuous pixel coordinates (centres at +0.5)."""
    H, W = img.shape
    grid = torch.stack([2 * u / W - 1, 2 * v / H - 1], -1).reshape(1, -1, 1, 2).to(img.dtype)
    out = F.grid_sample(img[None, None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.reshape(u.shape)


def _normalise(patches: torch.Tensor, min_std: float):
    """Zero-mean, unit-variance patches along the last axis, and where they have texture enough."""
    centred = patches - patches.mean(-1, keepdim=True)
    std = centred.pow(2).mean(-1).sqrt()
    return centred / std.clamp_min(1e-12)[..., None], std > min_std


def ncc_scores(ref_gray: torch.Tensor, K_ref: np.ndarray, c2w_ref: np.ndarray, pixels: np.ndarray,
               z_hyp: torch.Tensor, sources: list, offsets: np.ndarray, min_std: float = 0.01) -> torch.Tensor:
    """NCC of each pixel's patch with each source view, for each depth hypothesis.

    ``pixels`` (P,2) integer (u, v); ``z_hyp`` (P,D) camera-z hypotheses of each pixel's centre; the
    patch is taken fronto-parallel at that depth. ``sources``: (gray (H,W) tensor, K, c2w) per view.
    Returns (P,D,N) scores in [-1, 1]; NO_SCORE where a source cannot judge, or the reference patch
    itself is textureless (below ``min_std`` in grey levels of 0..1).
    """
    dev = ref_gray.device
    uv = torch.from_numpy(pixels.astype(np.float64)[:, None, :] + offsets[None] + 0.5).to(dev)  # (P,S,2)
    ref_n, ref_ok = _normalise(sample_image(ref_gray, uv[..., 0], uv[..., 1]).float(), min_std)
    pix_h = torch.cat([uv, torch.ones_like(uv[..., :1])], -1)  # (P,S,3)
    K_inv = np.linalg.inv(K_ref)
    R_ref, C_ref = np.asarray(c2w_ref)[:3, :3], np.asarray(c2w_ref)[:3, 3]
    # float32 from here: at a few hundred pixels and depths of order 1 that is 1e-4 px
    z = z_hyp.to(dev).float()[:, :, None, None]
    pix_h = pix_h.float()
    out = []
    for gray, K_src, c2w_src in sources:
        w2c = np.linalg.inv(np.asarray(c2w_src, np.float64))
        # X_src = w2c (C_ref + z R_ref K_ref^-1 p): homogeneous source pixel = b + z * (A p)
        A = torch.from_numpy(np.asarray(K_src) @ w2c[:3, :3] @ R_ref @ K_inv).float().to(dev)
        b = torch.from_numpy(np.asarray(K_src) @ (w2c[:3, :3] @ C_ref + w2c[:3, 3])).float().to(dev)
        h = b + z * (pix_h @ A.T)[:, None]  # (P,D,S,3)
        depth = h[..., 2]
        front = (depth > 1e-9).all(-1)
        u = h[..., 0] / depth.clamp_min(1e-9)
        v = h[..., 1] / depth.clamp_min(1e-9)
        Hs, Ws = gray.shape
        inside = front & (u >= 0).all(-1) & (u <= Ws).all(-1) & (v >= 0).all(-1) & (v <= Hs).all(-1)
        src_n, src_ok = _normalise(sample_image(gray, u, v).float(), min_std)
        ncc = (ref_n[:, None] * src_n).mean(-1)
        out.append(torch.where(inside & src_ok & ref_ok[:, None], ncc, torch.full_like(ncc, NO_SCORE)))
    return torch.stack(out, -1)


def aggregate_top_k(scores: torch.Tensor, k: int) -> torch.Tensor:
    """(P,D,N) per-source scores -> (P,D): the mean of the best ``k`` sources. The best few and not all:
    a source that does not see the point (occluded) scores low at the true depth too."""
    k = min(k, scores.shape[-1])
    return scores.topk(k, dim=-1).values.mean(-1)


def depth_map_scores(ref_gray: torch.Tensor, K_ref: np.ndarray, c2w_ref: np.ndarray, z: np.ndarray, sources: list,
                     offsets: np.ndarray, top_k: int = 2, min_std: float = 0.01, chunk: int = 4096) -> np.ndarray:
    """(H,W) photo-consistency of a depth map as it is (no search): each pixel's best-``top_k`` NCC with
    the ``sources`` at its depth z (camera z, 0: no depth); NO_SCORE where there is no depth or no
    source can judge."""
    out = np.full(z.shape, NO_SCORE, np.float32)
    rows, cols = np.nonzero(z > 0)
    if len(rows) == 0 or not sources:
        return out
    pixels = np.stack([cols, rows], 1).astype(np.float64)
    z_px = torch.from_numpy(z[rows, cols].astype(np.float64))[:, None]
    scores = [aggregate_top_k(ncc_scores(ref_gray, K_ref, c2w_ref, pixels[s:s + chunk], z_px[s:s + chunk], sources,
                                         offsets, min_std), top_k)[:, 0].cpu().numpy()
              for s in range(0, len(pixels), chunk)]
    out[rows, cols] = np.concatenate(scores)
    return out


def choose_sources(c2ws: list, ref: int, centre: np.ndarray, count: int, min_angle_deg: float = 3.0,
                   max_angle_deg: float = 60.0) -> list[int]:
    """Indices of the ``count`` views whose direction to ``centre`` is closest to the reference's, but
    not so close that the baseline is nil."""
    def direction(c2w):
        d = np.asarray(c2w)[:3, 3] - centre
        return d / np.linalg.norm(d)

    a = direction(c2ws[ref])
    cand = []
    for i, c2w in enumerate(c2ws):
        if i == ref:
            continue
        ang = float(np.degrees(np.arccos(np.clip(direction(c2w) @ a, -1, 1))))
        if min_angle_deg <= ang <= max_angle_deg:
            cand.append((ang, i))
    return [i for _, i in sorted(cand)[:count]]


def sweep_depth(ref_gray, K_ref, c2w_ref, pixels, z_init: np.ndarray, sources: list, offsets: np.ndarray,
                along_ray: np.ndarray, fine_steps: int = 9, top_k: int = 2, chunk: int = 1024,
                min_std: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best-scoring camera-z of each pixel among ``z_init`` moved by ``along_ray`` (distances along the
    pixel's ray), then refined on a finer grid around the winner.

    Returns (z_best, score_best, score_init), (P,) each; score_init is the score at ``z_init`` itself.
    """
    P = len(pixels)
    K_inv = np.linalg.inv(K_ref)
    rays = np.c_[pixels + 0.5, np.ones(P)] @ K_inv.T
    z_per_t = 1.0 / np.linalg.norm(rays, axis=1)  # camera z per unit distance along the ray
    deltas = torch.from_numpy(np.asarray(along_ray, np.float64))
    step = float(np.min(np.diff(np.sort(along_ray)))) if len(along_ray) > 1 else 0.0
    fine = torch.linspace(-step, step, fine_steps, dtype=torch.float64)
    i0 = int(torch.argmin(deltas.abs()))
    z_best, s_best, s_init = np.empty(P), np.empty(P), np.empty(P)
    for s in range(0, P, chunk):
        sl = slice(s, s + chunk)
        zi = torch.from_numpy(z_init[sl].astype(np.float64))
        zt = torch.from_numpy(z_per_t[sl])
        zh = zi[:, None] + deltas[None] * zt[:, None]
        sc = aggregate_top_k(ncc_scores(ref_gray, K_ref, c2w_ref, pixels[sl], zh, sources, offsets, min_std),
                             top_k).cpu()
        zc = zh.gather(1, sc.argmax(1, keepdim=True))[:, 0]
        zf = zc[:, None] + fine[None] * zt[:, None]
        scf = aggregate_top_k(ncc_scores(ref_gray, K_ref, c2w_ref, pixels[sl], zf, sources, offsets, min_std),
                              top_k).cpu()
        k = scf.argmax(1, keepdim=True)
        z_best[sl] = zf.gather(1, k)[:, 0].numpy()
        s_best[sl] = scf.gather(1, k)[:, 0].numpy()
        s_init[sl] = sc[:, i0].numpy()
    return z_best, s_best, s_init


def fronto_parallel_homography(K_ref: np.ndarray, c2w_ref: np.ndarray, K_src: np.ndarray, c2w_src: np.ndarray,
                     z: float) -> np.ndarray:
    """3x3 map from reference pixels (centres at +0.5) to source pixels of the points on the reference's
    fronto-parallel plane at camera-z ``z``: x_src ~ z A p + b, with p = (u, v, 1)."""
    w2c = np.linalg.inv(np.asarray(c2w_src, np.float64))
    R_ref, C_ref = np.asarray(c2w_ref, np.float64)[:3, :3], np.asarray(c2w_ref, np.float64)[:3, 3]
    A = np.asarray(K_src, np.float64) @ w2c[:3, :3] @ R_ref @ np.linalg.inv(np.asarray(K_ref, np.float64))
    b = np.asarray(K_src, np.float64) @ (w2c[:3, :3] @ C_ref + w2c[:3, 3])
    return z * A + np.outer(b, [0.0, 0.0, 1.0])


_TO_CV = np.array([[1.0, 0, -0.5], [0, 1.0, -0.5], [0, 0, 1.0]])


_FROM_CV = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1.0]])


def warp_to_reference(src: np.ndarray, H: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The source image resampled (bilinear) at H p for every reference pixel p, and where it is inside
    the source (every pixel the interpolation reads is a real one). Outside is 0 and flagged, not NaN:
    OpenCV's box filter keeps running sums, so one NaN would poison the rest of its row."""
    import cv2

    M = _TO_CV @ H @ _FROM_CV  # OpenCV indexes pixel centres at integers
    size, flags = (shape[1], shape[0]), cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    warped = cv2.warpPerspective(src, M, size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    inside = cv2.warpPerspective(np.ones(src.shape, np.float32), M, size, flags=flags,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return warped, inside >= 1.0 - 1e-4


def box_mean(img: np.ndarray, radius: int) -> np.ndarray:
    import cv2

    return cv2.boxFilter(img, -1, (2 * radius + 1, 2 * radius + 1), normalize=True,
                         borderType=cv2.BORDER_ISOLATED | cv2.BORDER_REPLICATE)


def window_stats(img: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of each pixel's (2r+1)^2 window."""
    mu = box_mean(img, radius)
    var = np.maximum(box_mean(img * img, radius) - mu * mu, 0.0)
    return mu, np.sqrt(var)


def window_ncc(ref: np.ndarray, ref_mu: np.ndarray, ref_sd: np.ndarray, warped: np.ndarray,
               inside: np.ndarray, radius: int, min_std) -> np.ndarray:
    """NCC of every reference window with the same window of ``warped``; NO_SCORE where either is
    textureless (standard deviation below ``min_std``, a number or an (H,W) map) or the window leaves
    the source (``inside`` False anywhere in it)."""
    import cv2

    whole = cv2.erode(inside.astype(np.uint8), np.ones((2 * radius + 1, 2 * radius + 1), np.uint8),
                      borderType=cv2.BORDER_REPLICATE) > 0
    mu = box_mean(warped, radius)
    var = box_mean(warped * warped, radius)
    var -= mu * mu
    np.maximum(var, 0.0, out=var)
    sd = np.sqrt(var, out=var)
    cov = box_mean(ref * warped, radius)
    cov -= ref_mu * mu
    denom = ref_sd * sd
    ok = whole & (sd > min_std) & (ref_sd > min_std)
    np.maximum(denom, 1e-12, out=denom)
    cov /= denom
    np.clip(cov, -1.0, 1.0, out=cov)
    cov[~ok] = NO_SCORE
    return cov


def plane_homography(K_ref, c2w_ref, K_src, c2w_src, normal, offset: float):
    """(H, a): the 3x3 homography carrying reference pixels (homogeneous, centres at +0.5) to the source
    through the plane n . x = offset, and a = offset - n . C_ref. Derivation: X = C_ref + lam D with
    D = R_ref K_ref^-1 p and lam = a / (n . D); times n . D, K_src R_src^T (X - C_src) becomes
    H p with H = K_src R_src^T ((C_ref - C_src) n^T + a I) R_ref K_ref^-1. The third coordinate of H p
    is (n . D) times the source depth, so a point is in front of both cameras where n . D and (H p)_z
    both have the sign of a."""
    n = np.asarray(normal, np.float64)
    R_ref, C_ref = np.asarray(c2w_ref, np.float64)[:3, :3], np.asarray(c2w_ref, np.float64)[:3, 3]
    R_src, C_src = np.asarray(c2w_src, np.float64)[:3, :3], np.asarray(c2w_src, np.float64)[:3, 3]
    a = float(offset - n @ C_ref)
    H = np.asarray(K_src) @ R_src.T @ (np.outer(C_ref - C_src, n) + a * np.eye(3)) @ R_ref @ np.linalg.inv(K_ref)
    return H, a


def masked_window_ncc(a: np.ndarray, b: np.ndarray, mask: np.ndarray, win: int, min_std: float,
                 min_fill: float = 2.0 / 3.0):
    """NCC of images ``a`` and ``b`` over the ``mask`` pixels of the ``win`` x ``win`` window about
    each pixel. Returns (ncc, ok): ok where the pixel is in ``mask``, at least ``min_fill`` of its
    window is, and ``a`` is textured there (standard deviation above ``min_std``); ncc is 0 where ``b``
    is flat (under a quarter of that: it cannot agree). A face seen at a grazing angle is a strip a few
    pixels wide: whole windows alone would leave little of it."""
    import cv2

    m = mask.astype(np.float32)

    def box(x):
        return cv2.boxFilter(x, -1, (win, win), normalize=False, borderType=cv2.BORDER_CONSTANT)

    count = box(m)
    full = (count >= min_fill * win * win - 0.5) & mask
    a, b = a.astype(np.float32) * m, b.astype(np.float32) * m
    inv = 1.0 / np.maximum(count, 1.0)
    ma, mb = box(a) * inv, box(b) * inv
    va = box(a * a) * inv - ma * ma
    vb = box(b * b) * inv - mb * mb
    cab = box(a * b) * inv - ma * mb
    # float32 moments leave about 1e-7 of variance on a flat window: a quarter of min_std is flat
    ncc = np.where(vb > (0.25 * min_std) ** 2, cab / np.sqrt(np.maximum(va * vb, 1e-20)), 0.0)
    return ncc, full & (va > min_std ** 2)


def weighted_patch_ncc(patches: np.ndarray, template: np.ndarray, window: np.ndarray) -> np.ndarray:
    """(N,S) patches against their (N,S) templates: the NCC of each pair with the (S,) ``window``'s
    weights (the SfM keypoint refinement's, after its alignment), in [-1, 1]."""
    Iz = patches - (patches * window).sum(1, keepdims=True) / window.sum()
    Tz = template - (template * window).sum(1, keepdims=True) / window.sum()
    return (Iz * Tz * window).sum(1) / np.sqrt((Iz ** 2 * window).sum(1) * (Tz ** 2 * window).sum(1) + 1e-20)
