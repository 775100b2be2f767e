"""Capacity chosen from the scene: the mip level the field trains at, the grid's resolution from the
pixel footprint and the memory budget, which cells the views see, and how much view dependence the
colours need."""
from __future__ import annotations

import math

import numpy as np
import torch

from vision.geometry import median_pixel_footprint

from .data import Views
from .field import GridField, render_grid


def choose_train_downscale(cfg, cams: list, aabb: np.ndarray) -> tuple[int, dict]:
    """The mip level f the field trains at (``nerf.train_downscale``; 0: the largest power of two that
    leaves ``nerf.train_pixels_per_voxel`` pixels across the grid's finest voxel, never below 32 pixels
    on a view's short side), with the pixels a voxel spans at the working size."""
    res, _ = choose_resolution(cfg, cams, aabb)
    voxel = float(np.max((aabb[1] - aabb[0]) / np.maximum(np.asarray(res) - 1, 1)))
    per_voxel = voxel / median_pixel_footprint(cams, aabb)
    shortest = min(min(int(c["width"]), int(c["height"])) for c in cams)
    if cfg.train_downscale > 0:
        f, why = int(cfg.train_downscale), "nerf.train_downscale"
    else:
        f, why = 1, "nerf.train_pixels_per_voxel"
        if cfg.train_pixels_per_voxel > 0:
            while per_voxel / (2 * f) >= cfg.train_pixels_per_voxel and shortest // (2 * f) >= 32:
                f *= 2
    return f, {"pixels_per_voxel": round(per_voxel, 3), "train_downscale": f, "by": why}


def choose_resolution(cfg, cams: list, aabb: np.ndarray):
    """Grid vertices per axis from the pixel footprint, capped by ``max_resolution`` and memory."""
    footprint = median_pixel_footprint(cams, aabb)
    voxel = footprint / cfg.voxels_per_pixel
    if cfg.voxel_size > 0:
        voxel = cfg.voxel_size
    extent = aabb[1] - aabb[0]
    res = np.ceil(extent / voxel).astype(int) + 1
    why = "pixel footprint" if cfg.voxel_size <= 0 else "nerf.voxel_size"
    if res.max() > cfg.max_resolution:
        res = np.ceil(res * cfg.max_resolution / res.max()).astype(int)
        why = "nerf.max_resolution"
    channels = 1 + 3 * (cfg.sh_degree_max + 1) ** 2
    # parameters, gradients and two Adam moments, float32
    bytes_needed = int(np.prod(res)) * channels * 4 * 4
    budget = cfg.memory_budget_mb * 2**20
    if bytes_needed > budget:
        res = np.floor(res * (budget / bytes_needed) ** (1 / 3)).astype(int)
        why = "nerf.memory_budget_mb"
    res = np.maximum(res, 4)
    return tuple(int(r) for r in res), {"pixel_footprint": footprint, "voxel_size_target": voxel,
                                        "resolution_limited_by": why}


class Visibility:
    """Which cells any training camera sees, and (with masks) which fall outside a mask."""

    def __init__(self, cams: list, masks: list | None, device):
        self.views = []
        import cv2

        for i, c in enumerate(cams):
            w2c = torch.tensor(np.linalg.inv(np.asarray(c["c2w"])), dtype=torch.float32, device=device)
            K = torch.tensor(c["K"], dtype=torch.float32, device=device)
            m = None
            if masks is not None:
                m = masks[i]
            self.views.append((w2c, K, c["width"], c["height"], c["near_far"][0], m))
        self._cv2 = cv2

    @torch.no_grad()
    def cells(self, field: GridField) -> tuple[torch.Tensor, dict]:
        centres = field.cell_centres()
        seen = torch.zeros(len(centres), dtype=torch.bool, device=centres.device)
        carved = torch.zeros_like(seen)
        half_diag = 0.5 * field.voxel_size * math.sqrt(3)
        for w2c, K, W, H, near, m in self.views:
            p = centres @ w2c[:3, :3].T + w2c[:3, 3]
            z = p[:, 2]
            uv = p @ K.T
            u = uv[:, 0] / uv[:, 2].clamp_min(1e-9)
            v = uv[:, 1] / uv[:, 2].clamp_min(1e-9)
            inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            seen |= inside
            if m is not None:
                # a cell is empty when its whole footprint lies outside the mask: dilate by its radius
                radius = int(math.ceil(float(K[0, 0]) * half_diag / max(near, 1e-6))) + 1
                md = self._cv2.dilate(m, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
                mt = torch.from_numpy(md > 127).to(centres.device)
                iu = u[inside].long().clamp(0, W - 1)
                iv = v[inside].long().clamp(0, H - 1)
                out = torch.zeros_like(seen)
                out[inside] = ~mt[iv, iu]
                carved |= out
        keep = seen & ~carved
        return keep.view(*[r - 1 for r in field.res]), {"cells": len(centres), "seen": int(seen.sum()),
                                                          "outside_masks": int((seen & carved).sum())}


@torch.no_grad()
def view_dependence(field: GridField, views: Views, idx: torch.Tensor, background) -> dict:
    """How much of the colour residual a per-region linear function of the view direction explains.

    Rays that hit the surface are grouped by coarse region of their surface point; in each region the
    residual is fitted by least squares on [1] and on [1, d]. The energy the direction terms add, as a
    fraction of the whole residual, is the view-dependent share that SH degree 1 could capture.
    """
    o, d = views.origins[idx], views.directions[idx]
    out = render_grid(field, o, d, views.near_far[idx, 0], views.near_far[idx, 1], background, want_depth=True)
    ok = out["opacity"] > 0.9
    if int(ok.sum()) < 64:
        return {"share": 0.0, "residual_mse": 0.0, "rays": int(ok.sum())}
    e = (views.rgb[idx] - out["rgb"])[ok].double()
    x = (o + d * out["depth_expected"][:, None])[ok]
    dd = d[ok].double()
    g = field.to_grid(x).div(8).floor().long()
    key = (g[:, 0] * 4096 + g[:, 1]) * 4096 + g[:, 2]
    _, gid = torch.unique(key, return_inverse=True)
    G = int(gid.max()) + 1
    B = torch.cat([torch.ones_like(dd[:, :1]), dd], 1)  # (M,4)
    A = torch.zeros(G, 4, 4, dtype=torch.float64, device=B.device).index_add_(0, gid, B[:, :, None] * B[:, None, :])
    b = torch.zeros(G, 4, 3, dtype=torch.float64, device=B.device).index_add_(0, gid, B[:, :, None] * e[:, None, :])
    n = torch.bincount(gid, minlength=G)
    use = n >= 12
    A = A + 1e-6 * torch.eye(4, dtype=torch.float64, device=B.device)
    coef = torch.linalg.solve(A, b)  # (G,4,3)
    pred_full = (B[:, :, None] * coef[gid]).sum(1)
    mean = b[:, 0, :] / A[:, 0, 0, None]
    pred_const = mean[gid]
    sel = use[gid]
    total = float((e ** 2).sum())
    gain = float(((e - pred_const) ** 2)[sel].sum() - ((e - pred_full) ** 2)[sel].sum())
    return {"share": gain / max(total, 1e-12), "residual_mse": float((e ** 2).mean()), "rays": int(ok.sum())}
