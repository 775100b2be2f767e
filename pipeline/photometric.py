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
