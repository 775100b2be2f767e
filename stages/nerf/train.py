"""Training of the radiance field: data, capacity decisions, the loop, evaluation, checkpoints.

Progress is step / max_steps: every schedule (learning-rate decay, coarse-to-fine, colour capacity,
the convergence check) runs on steps, never on seconds, so the same rays and config give the same field
on a quiet or a busy machine (bit-for-bit on the CPU). The time budget only caps: a run it cuts short
says so (``stopped_by`` 'time budget', ``converged`` false) and is the one result that depends on speed.
"""
from __future__ import annotations

import copy
import json
import math
import os
import time
from dataclasses import dataclass, field as dc_field
from pathlib import Path

import numpy as np
import torch

from pipeline.metrics import psnr, ssim

from . import render
from .field import GridField, OutsideGrid, render_grid
from .vanilla import VanillaNeRF, render_vanilla


class TrainingError(RuntimeError):
    pass


# ---------------------------------------------------------------------------------- data


@dataclass
class Views:
    """Rays of a set of views on the training device: per-ray columns that are tensors, or (from
    ``load_views``) made on demand from the cameras and the photos' 8-bit pixels."""

    names: list
    origins: torch.Tensor
    directions: torch.Tensor
    rgb: torch.Tensor
    """(N,3) target colour in [0,1], composited on the background where there is a mask."""
    mask: torch.Tensor
    """(N,) 1 on the object, 0 on the background (all 1 without masks)."""
    near_far: torch.Tensor
    """(N,2) per-ray near/far (from its camera)."""
    sizes: list = dc_field(default_factory=list)
    """(H, W) per view, rays of view k contiguous."""
    valid: torch.Tensor | None = None
    """(N,) bool, False on padding pixels (no real photo behind them); None when every pixel is real."""

    def __post_init__(self):
        # int32: 4 bytes a real pixel where int64 would double a bundle's resident size
        self.valid_idx = None if self.valid is None else torch.nonzero(self.valid).squeeze(1).to(torch.int32)

    def __len__(self):
        return self.origins.shape[0]

    def sample(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """``count`` random ray indices, drawn from the valid rays only."""
        n = len(self) if self.valid_idx is None else len(self.valid_idx)
        idx = torch.randint(0, n, (count,), generator=generator).to(self.origins.device)
        return idx if self.valid_idx is None else self.valid_idx[idx].long()


def exposure_gain(rgb: np.ndarray, weight: np.ndarray, target: float, max_gain: float) -> float:
    """The gain that takes the 99th percentile of the brightest channel of the weighted pixels (rgb
    (N,3) uint8, weight (N,) > 0 where a pixel counts) to ``target`` (0-1), within [1, max_gain]."""
    sel = np.asarray(weight) > 0
    if not sel.any():
        return 1.0
    level = float(np.percentile(np.asarray(rgb)[sel].max(1), 99)) / 255.0
    return float(np.clip(target / max(level, 1e-6), 1.0, max_gain))


class _Column:
    """A per-ray column of a Views, made on demand for the rays asked for (``column[idx]``,
    ``column[a:b]``, ``column[idx, j]``) instead of held for every pixel: a bundle of many large photos
    stays at the photos' own bytes in memory. ``clone()`` makes the whole column."""

    def __init__(self, count: int, width: int | None, dtype, device):
        self.shape = (count,) if width is None else (count, width)
        self.dtype, self.device = dtype, torch.device(device)

    def __len__(self):
        return self.shape[0]

    def _rows(self, idx) -> torch.Tensor:
        raise NotImplementedError

    def __getitem__(self, key):
        col = None
        if isinstance(key, tuple):
            key, col = key
        if isinstance(key, slice):
            key = torch.arange(*key.indices(self.shape[0]), device=self.device)
        idx = torch.as_tensor(key, device=self.device)
        idx = torch.nonzero(idx).squeeze(1) if idx.dtype == torch.bool else idx.long()
        out = self._rows(idx.reshape(-1)).reshape(*idx.shape, *self.shape[1:])
        return out if col is None else out[..., col]

    def clone(self) -> torch.Tensor:
        return self[:]


class CameraRays(_Column):
    """Origins, unit directions or near/far of every pixel's ray, from its view's camera (the rays stage's
    pixel-centre rays, ``pipeline.geometry.pixels_to_rays``, computed in float64 as it does)."""

    def __init__(self, cams: list, what: str, device):
        sizes = [c["width"] * c["height"] for c in cams]
        super().__init__(sum(sizes), 2 if what == "near_far" else 3, torch.float32, device)
        self.what = what
        self.starts = torch.tensor(np.cumsum([0] + sizes[:-1]), dtype=torch.int64, device=self.device)
        self.width = torch.tensor([c["width"] for c in cams], dtype=torch.int64, device=self.device)
        self.K = torch.tensor(np.array([c["K"] for c in cams], np.float64), device=self.device)
        self.c2w = torch.tensor(np.array([c["c2w"] for c in cams], np.float64), device=self.device)
        self.near_far = torch.tensor(np.array([c["near_far"] for c in cams], np.float32), device=self.device)

    def column(self, what: str) -> "CameraRays":
        """The same cameras' ``what`` column (their tensors shared, not copied)."""
        other = copy.copy(self)
        other.what, other.shape = what, (self.shape[0], 2 if what == "near_far" else 3)
        return other

    def _rows(self, idx):
        return self.through(idx, None)

    def through(self, idx: torch.Tensor, offsets: torch.Tensor | None) -> torch.Tensor:
        """The column's rows for the rays through pixel ``idx`` (N,) moved by ``offsets`` (N,2) pixels
        (x, y) from the pixel centre (None: through the centre)."""
        idx = idx.long()
        view = torch.searchsorted(self.starts, idx, right=True) - 1
        if self.what == "near_far":
            return self.near_far[view]
        c2w = self.c2w[view]
        if self.what == "origins":
            return c2w[:, :3, 3].float()
        pix = idx - self.starts[view]
        width = self.width[view]
        u = (pix % width).double() + 0.5
        v = torch.div(pix, width, rounding_mode="floor").double() + 0.5
        if offsets is not None:
            u = u + offsets[:, 0].double()
            v = v + offsets[:, 1].double()
        K = self.K[view]
        x = (u - K[:, 0, 2] - K[:, 0, 1] * (v - K[:, 1, 2]) / K[:, 1, 1]) / K[:, 0, 0]
        y = (v - K[:, 1, 2]) / K[:, 1, 1]
        d = torch.stack([x, y, torch.ones_like(x)], 1)
        d = torch.einsum("nij,nj->ni", c2w[:, :3, :3], d)
        return (d / torch.linalg.norm(d, dim=1, keepdim=True)).float()


class PixelColours(_Column):
    """Target colours (``what`` 'rgb': photo x gain, over the background where there is a mask) or mask
    values (``what`` 'mask') from the photos' own 8-bit pixels."""

    def __init__(self, rgb_u8: torch.Tensor, mask_u8: torch.Tensor, has_masks: bool, background: float,
                 gain: float, what: str):
        super().__init__(len(rgb_u8), 3 if what == "rgb" else None, torch.float32, rgb_u8.device)
        self.rgb_u8, self.mask_u8, self.has_masks = rgb_u8, mask_u8, has_masks
        self.background, self.gain, self.what = background, gain, what

    def _rows(self, idx):
        mask = self.mask_u8[idx].float().div(255.0) if self.has_masks else torch.ones(len(idx), device=self.device)
        if self.what == "mask":
            return mask
        rgb = self.rgb_u8[idx].float().div(255.0)
        if self.gain != 1.0:
            rgb = rgb.mul(self.gain).clamp_(max=1.0)
        return rgb * mask[:, None] + self.background * (1 - mask[:, None])


def downscale_camera(cam: dict, f: int) -> dict:
    """The camera of a view averaged over f x f pixel blocks: W // f x H // f pixels, K scaled so that
    a block's centre, f (u + 0.5) in the full view, is the centre u + 0.5 of coarse pixel u."""
    out = dict(cam)
    out["width"], out["height"] = int(cam["width"]) // f, int(cam["height"]) // f
    K = np.array(cam["K"], dtype=np.float64)
    K[:2] /= f
    out["K"] = K.tolist()
    return out


def downscale_pixels(rgb: np.ndarray, mask: np.ndarray, valid: np.ndarray, f: int, has_masks: bool):
    """A view's 8-bit colours (H,W,3), mask and valid flags (H,W) averaged over f x f blocks (the last
    H % f rows and W % f columns dropped). With masks the colour is mask-weighted, so that the coarse
    pixel composited on a background is the mean of its block's composites; a block is valid only if all
    of its pixels are."""
    H, W = mask.shape
    h, w = H // f, W // f

    def block_sum(a):
        a = np.asarray(a[:h * f, :w * f], dtype=np.float64)
        return a.reshape(h, f, w, f, *a.shape[2:]).sum((1, 3))

    plain = block_sum(rgb) / (f * f)
    weight = block_sum(mask)
    colour = plain
    if has_masks:
        colour = np.where(weight[..., None] > 0, block_sum(rgb * mask[..., None].astype(np.float64))
                          / np.maximum(weight[..., None], 1e-12), plain)
    to_u8 = lambda a: np.clip(np.rint(a), 0, 255).astype(np.uint8)  # noqa: E731
    ok = np.asarray(valid[:h * f, :w * f]).reshape(h, f, w, f).min((1, 3))
    return to_u8(colour), to_u8(weight / (f * f)), ok.astype(np.uint8)


def load_views(rays_dir: Path, cams: list, names: list, device, has_masks: bool, background: float = 1.0,
               gain: float = 1.0, downscale: int = 1) -> Views:
    """The views ``names`` of the rays stage's bundle: their photos' 8-bit colours, masks and valid flags
    (5 bytes a pixel), with each ray's origin, direction and near/far made from its camera when a batch
    asks for it (the bundle's float rays are 32 bytes a pixel and are not read). ``downscale`` f > 1:
    each view averaged over f x f pixel blocks (``downscale_pixels``, ``downscale_camera``)."""
    c = np.load(rays_dir / "rgb.npy", mmap_mode="r")
    m = np.load(rays_dir / "mask.npy", mmap_mode="r")
    # bundles from before the valid-pixel flag have none: every pixel counts as real
    v = np.load(rays_dir / "valid.npy", mmap_mode="r") if (rays_dir / "valid.npy").exists() else None
    by_name = {cam["name"]: cam for cam in cams}
    chosen = [by_name[n] for n in names]
    parts = {k: [] for k in ("c", "m", "v")}
    for cam in chosen:
        sl = slice(cam["offset"], cam["offset"] + cam["width"] * cam["height"])
        rgb, mask = np.asarray(c[sl]), np.asarray(m[sl])
        valid = np.asarray(v[sl]) if v is not None else np.full(sl.stop - sl.start, 255, np.uint8)
        if downscale > 1:
            hw = (cam["height"], cam["width"])
            rgb, mask, valid = downscale_pixels(rgb.reshape(*hw, 3), mask.reshape(hw), valid.reshape(hw),
                                                downscale, has_masks)
            rgb, mask, valid = rgb.reshape(-1, 3), mask.reshape(-1), valid.reshape(-1)
        parts["c"].append(rgb)
        parts["m"].append(mask)
        parts["v"].append(valid)
    if downscale > 1:
        chosen = [downscale_camera(cam, downscale) for cam in chosen]
    cat = {k: torch.from_numpy(np.concatenate(x) if x else np.zeros((0,), np.uint8)) for k, x in parts.items()}
    rgb_u8, mask_u8 = cat["c"].reshape(-1, 3).to(device), cat["m"].to(device)
    valid = cat["v"] > 0
    everywhere = bool(valid.all())
    origins = CameraRays(chosen, "origins", device)
    return Views(list(names), origins, origins.column("directions"),
                 PixelColours(rgb_u8, mask_u8, has_masks, background, gain, "rgb"),
                 PixelColours(rgb_u8, mask_u8, has_masks, background, gain, "mask"),
                 origins.column("near_far"), [(cam["height"], cam["width"]) for cam in chosen],
                 None if everywhere else valid.to(device))


def holdout_split(names: list, every: int, listed: list | None = None):
    """Training and held-out view names: the listed names, else every ``every``-th view (0, n, 2n..)."""
    if listed:
        wanted = set(listed)
        missing = sorted(wanted - set(names))
        if missing:
            raise TrainingError(f"held-out images not among the registered views: {', '.join(missing[:5])}")
        held = [n for n in names if n in wanted]
    elif every and every > 0 and len(names) > 2:
        held = names[::every]
    else:
        held = []
    train = [n for n in names if n not in set(held)]
    if len(train) < 2:
        raise TrainingError(f"only {len(train)} training views after holding out {len(held)}; "
                            "lower nerf.holdout_every or shorten the held-out list")
    return train, held


# ---------------------------------------------------------------------------------- capacity


def pixel_footprint(cams: list, aabb: np.ndarray) -> float:
    """Median size of one pixel at the distance of the box centre (normalised units)."""
    centre = aabb.mean(0)
    f = []
    for c in cams:
        c2w = np.asarray(c["c2w"])
        dist = np.linalg.norm(c2w[:3, 3] - centre)
        K = np.asarray(c["K"])
        f.append(dist / (0.5 * (K[0, 0] + K[1, 1])))
    return float(np.median(f))


def choose_train_downscale(cfg, cams: list, aabb: np.ndarray) -> tuple[int, dict]:
    """The mip level f the field trains at (``nerf.train_downscale``; 0: the largest power of two that
    leaves ``nerf.train_pixels_per_voxel`` pixels across the grid's finest voxel, never below 32 pixels
    on a view's short side), with the pixels a voxel spans at the working size."""
    res, _ = choose_resolution(cfg, cams, aabb)
    voxel = float(np.max((aabb[1] - aabb[0]) / np.maximum(np.asarray(res) - 1, 1)))
    per_voxel = voxel / pixel_footprint(cams, aabb)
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
    footprint = pixel_footprint(cams, aabb)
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


# ---------------------------------------------------------------------------------- rendering


def subpixel_offsets(pixels: int, per_pixel: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """(pixels, per_pixel, 2) offsets from each pixel's centre, in pixels: the centres of an s x s grid
    of equal cells over the pixel (s = sqrt(per_pixel)), each moved to a uniform point of its own cell
    when a generator is given (stratified), fixed when not. per_pixel 1 without a generator: the centre."""
    s = int(round(math.sqrt(per_pixel)))
    if s * s != per_pixel or s < 1:
        raise TrainingError(f"nerf.pixel_samples must be a square (1, 4, 9, ...), not {per_pixel}")
    g = (torch.arange(s, dtype=torch.float64) + 0.5) / s - 0.5
    gv, gu = torch.meshgrid(g, g, indexing="ij")
    cells = torch.stack([gu.reshape(-1), gv.reshape(-1)], 1)
    if generator is None:
        return cells.expand(pixels, -1, -1)
    return cells + (torch.rand(pixels, per_pixel, 2, generator=generator, dtype=torch.float64) - 0.5) / s


def pixel_rays(views: Views, idx: torch.Tensor, offsets: torch.Tensor | None):
    """Origins, directions, near and far of the rays through pixels ``idx`` (N,) of ``views`` at
    ``offsets`` (N,S,2) from their centres, as (N*S, ...) rows, pixel by pixel (None: one ray through
    each centre)."""
    if offsets is None:
        return views.origins[idx], views.directions[idx], views.near_far[idx, 0], views.near_far[idx, 1]
    if not isinstance(views.directions, CameraRays):
        raise TrainingError("rays off the pixel centre (nerf.pixel_samples > 1) need views with their cameras")
    S = offsets.shape[1]
    rep = idx.long().repeat_interleave(S)
    off = offsets.reshape(-1, 2).to(rep.device)
    nf = views.near_far.through(rep, None)
    return views.origins.through(rep, None), views.directions.through(rep, off), nf[:, 0], nf[:, 1]


def pixel_mean(values: torch.Tensor, per_pixel: int) -> torch.Tensor:
    """A pixel's value from its ``per_pixel`` rays: their mean (a photo's pixel averages the light over its area)."""
    return values if per_pixel == 1 else values.reshape(-1, per_pixel, *values.shape[1:]).mean(1)


def render_rays(model, rays_o, rays_d, near, far, background, generator=None, jitter=None,
                want_depth=False, want_distortion=False):
    if isinstance(model, GridField):
        return render_grid(model, rays_o, rays_d, near, far, background, jitter=jitter, want_depth=want_depth,
                           colour_weight_threshold=1e-4 if model.training else 1e-5,
                           want_distortion=want_distortion)
    return render_vanilla(model, rays_o, rays_d, near, far, background, generator=generator, want_depth=want_depth)


PER_RAY = ("rgb", "opacity", "depth_expected", "depth_median")
DENSITY_RAW_BOUNDS = (-60.0, 60.0)
"""The grid's raw density stays in this range (RowAdam clamps what a step moves): at 60 a half-voxel step
is opaque (alpha within 1e-12 of 1), at -60 the density is about 1e-26, and past it a step could overflow."""


def probe_stride(height: int, width: int, max_pixels: int) -> int:
    """Every how many rows and columns a view is sampled so that at most ``max_pixels`` are rendered
    (1: all; 0 max_pixels: all)."""
    if max_pixels <= 0 or height * width <= max_pixels:
        return 1
    stride = max(2, int(math.sqrt(height * width / max_pixels)))
    while -(-height // stride) * -(-width // stride) > max_pixels:
        stride += 1
    return stride


def view_pixels(start: int, height: int, width: int, stride: int) -> tuple[torch.Tensor, int, int]:
    """Ray indices of a view's pixels on every ``stride``-th row and column (row-major), and that
    grid's height and width."""
    rows = torch.arange(0, height, stride)
    cols = torch.arange(0, width, stride)
    return (start + rows[:, None] * width + cols[None, :]).reshape(-1), len(rows), len(cols)


@torch.no_grad()
def _render_pixels(model, views: Views, idx: torch.Tensor, background, chunk: int, height: int, width: int,
                   want_depth=False, per_pixel: int = 1) -> dict:
    """The pixels ``idx`` of ``views`` rendered ``chunk`` rays at a time, as (height, width, ...) CPU
    tensors; with ``per_pixel`` > 1 each pixel is the mean of that many rays on a fixed s x s pattern."""
    parts = []
    step = max(1, chunk // per_pixel)
    for s in range(0, len(idx), step):
        i = idx[s:s + step]
        offsets = subpixel_offsets(len(i), per_pixel) if per_pixel > 1 else None
        r = render_rays(model, *pixel_rays(views, i, offsets), background, want_depth=want_depth)
        parts.append({k: pixel_mean(r[k], per_pixel).cpu() for k in PER_RAY if k in r})
    return {k: torch.cat([p[k] for p in parts]).reshape(height, width, *parts[0][k].shape[1:]) for k in parts[0]}


@torch.no_grad()
def render_views(model, views: Views, background, chunk: int = 8192, want_depth=False, stride: int = 1,
                 per_pixel: int = 1):
    """Render every view of ``views`` in chunks; returns a list of dicts of (H,W,...) CPU tensors
    (with ``stride`` > 1: every stride-th row and column, (ceil(H/s), ceil(W/s), ...); ``per_pixel``
    rays a pixel, averaged)."""
    was = model.training
    model.eval()
    outs, start = [], 0
    for H, W in views.sizes:
        idx, h, w = view_pixels(start, H, W, stride)
        outs.append(_render_pixels(model, views, idx, background, chunk, h, w, want_depth, per_pixel))
        start += H * W
    model.train(was)
    return outs


# ---------------------------------------------------------------------------------- checkpoints


class _DeferredInterrupt:
    """Holds Ctrl-C / SIGTERM until the training loop reaches a step boundary.

    An interrupt raised in the middle of a step (random batch drawn, half the parameters updated)
    would leave a checkpoint that does not resume to the uninterrupted result. A second signal while
    one is pending interrupts at once, for a user who really means it."""

    def __init__(self):
        import signal
        import threading

        self.requested = None
        self.forced = False
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.getsignal(sig)
                signal.signal(sig, self._handle)

    def _handle(self, signum, frame):
        if self.requested is not None:
            self.forced = True
            raise KeyboardInterrupt(f"signal {signum} (second)")
        self.requested = signum

    def check(self):
        if self.requested is not None:
            raise KeyboardInterrupt(f"signal {self.requested}")

    def restore(self):
        import signal

        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}


def save_checkpoint(path: Path, state: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, device) -> dict | None:
    if not path.exists():
        return None
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except Exception:  # a torn or foreign file: start over rather than trust it
        return None


def build_model(spec: dict):
    return GridField.from_spec(spec) if spec["kind"] == "grid" else VanillaNeRF.from_spec(spec)


# ---------------------------------------------------------------------------------- training


class Trainer:
    def __init__(self, cfg, train: Views, held: Views, cams_train: list, aabb: np.ndarray, has_masks: bool,
                 device, log, masks_train=None, checkpoint: Path | None = None, depth_prior=None):
        self.cfg, self.train, self.held, self.device, self.log = cfg, train, held, device, log
        self.has_masks = has_masks
        self.checkpoint = checkpoint
        self.decisions: list[str] = []
        self.curve: list[dict] = []
        self.events: dict = {"nonfinite_steps": 0, "lr_drops": 0}
        torch.manual_seed(cfg.seed)
        self.gen = torch.Generator(device="cpu").manual_seed(cfg.seed)
        self.bg_raw = torch.zeros(3, device=device, requires_grad=not has_masks)
        if cfg.background not in ("auto", "constant", "envmap", "grid"):
            raise TrainingError(f"nerf.background must be 'auto', 'constant', 'envmap' or 'grid', not {cfg.background!r}")
        use_env = cfg.model == "grid" and not has_masks and cfg.background == "envmap"
        use_outside = cfg.model == "grid" and not has_masks and cfg.background == "grid"
        env_res = tuple(cfg.env_resolution) if use_env else None
        if use_env or use_outside:
            self.bg_raw.requires_grad_(False)
        self.depth_prior = None
        if depth_prior is not None and cfg.depth_weight > 0 and len(depth_prior[0]):
            self.depth_prior = (depth_prior[0].to(device), depth_prior[1].to(device))
        aabb_t = torch.tensor(aabb, dtype=torch.float32, device=device)
        if cfg.model == "vanilla":
            self.model = VanillaNeRF(aabb_t, cfg.vanilla_coarse_samples, cfg.vanilla_fine_samples,
                                     cfg.vanilla_width).to(device)
            self.levels = []
            self.decide(f"vanilla NeRF: 2 x 8x{cfg.vanilla_width} MLPs, {cfg.vanilla_coarse_samples} coarse + "
                        f"{cfg.vanilla_fine_samples} fine samples per ray")
        else:
            res, why = choose_resolution(cfg, cams_train, aabb)
            self.capacity = why
            self.final_res = res
            n_levels = max(1, cfg.coarse_to_fine_levels)
            self.levels = [tuple(max(4, int(round((r - 1) / 2 ** (n_levels - 1 - i))) + 1) for r in res)
                           for i in range(n_levels)]
            self.decide(f"grid resolution {res[0]}x{res[1]}x{res[2]} from {why['resolution_limited_by']} "
                        f"(pixel footprint {why['pixel_footprint']:.4f}, voxel {why['voxel_size_target']:.4f} "
                        f"normalised units); coarse-to-fine levels {[list(l) for l in self.levels]}")
            self.model = GridField(aabb_t, self.levels[0], 0, cfg.alpha_init, cfg.step_voxels, env_res).to(device)
            if use_outside:
                self.model.outside = OutsideGrid(aabb_t, cfg.outside_resolution, cfg.outside_samples,
                                                 cfg.alpha_init).to(device)
                self.decide(f"background: a {cfg.outside_resolution}^3 grid over the contracted surroundings of the "
                            f"box, {cfg.outside_samples} samples a ray behind it (no masks: the photos show more than "
                            "the object)")
            if env_res:
                self.decide(f"background: an environment map of {env_res[0]}x{env_res[1]} directions (no masks: the "
                            "photos show more than the object)")
            if self.depth_prior is not None:
                self.decide(f"depth supervision: {len(self.depth_prior[0])} rays with a photo-consistent depth, weight "
                            f"{cfg.depth_weight:g}, {cfg.depth_rays} a step")
            self.visibility = Visibility(cams_train, masks_train, device)
            self.refresh_seen()
        self.step = 0
        self.seconds = 0.0
        self.level = 0
        self.sh_checks_done = 0
        self.lr_scale = 1.0
        self.best = (-math.inf, 0)
        self.stopped_by = None
        self.stop_reason = None
        self.make_optimizer()
        val = torch.Generator().manual_seed(cfg.seed + 1)
        pool = held.valid_idx.cpu() if held.valid_idx is not None else None
        n_pool = len(held) if pool is None else len(pool)
        n_val = min(cfg.eval_rays, n_pool)
        pick = torch.randperm(n_pool, generator=val)[:n_val]
        self.val_idx = (pick if pool is None else pool[pick].long()).to(device) if n_val else None

    def decide(self, text: str) -> None:
        self.decisions.append(text)
        self.log(f"[nerf] {text}")

    # -------------------------------------------------------------- capacity schedule
    def refresh_seen(self):
        self.seen, info = self.visibility.cells(self.model)
        self.model.occupancy = self.seen.clone()
        self.seen_info = info

    @torch.no_grad()
    def update_occupancy(self):
        self.model.occupancy = self.seen & self.model.cells_above(self.cfg.occupancy_alpha)

    @torch.no_grad()
    def occupied_box(self, margin_cells: int = 2):
        occ = self.model.occupancy
        if not bool(occ.any()):
            return None
        idx = occ.nonzero()
        lo, hi = idx.min(0).values - margin_cells, idx.max(0).values + 1 + margin_cells
        cells = torch.tensor(occ.shape, device=idx.device)
        lo, hi = lo.clamp_min(0), torch.minimum(hi, cells)
        a = self.model.aabb
        size = (a[1] - a[0]) / cells
        return torch.stack([a[0] + lo * size, a[0] + hi * size])

    def maybe_grow(self, progress: float):
        cfg = self.cfg
        if not isinstance(self.model, GridField):
            return
        while self.level + 1 < len(self.levels) and progress >= cfg.upsample_at[self.level]:
            self.level += 1
            old_box = self.model.aabb.clone()
            box = self.occupied_box()
            target = self.levels[self.level]
            if box is not None and cfg.shrink_box:
                # keep the voxel size of the target level over the shrunk box
                ext0 = (old_box[1] - old_box[0])
                frac = ((box[1] - box[0]) / ext0).clamp(max=1.0)
                target = tuple(max(4, int(math.ceil((t - 1) * float(f))) + 1) for t, f in zip(target, frac))
            else:
                box = old_box
            self.model.resample(box, target)
            self.refresh_seen()
            self.update_occupancy()
            self.make_optimizer()
            vol = float(torch.prod(box[1] - box[0]) / torch.prod(old_box[1] - old_box[0]))
            self.decide(f"step {self.step}: grid {list(target)} over the occupied box ({100 * vol:.0f} % of the "
                        f"previous box volume), {self.model.params() / 1e6:.2f} M parameters")

    def maybe_raise_sh(self, progress: float):
        cfg = self.cfg
        if not isinstance(self.model, GridField) or self.sh_checks_done >= len(cfg.sh_check_at):
            return
        if progress < cfg.sh_check_at[self.sh_checks_done] or self.model.sh_degree >= cfg.sh_degree_max:
            return
        self.sh_checks_done += 1
        idx = self.train.sample(cfg.sh_probe_rays, self.gen)
        vd = view_dependence(self.model, self.train, idx, self.background())
        raise_it = vd["share"] >= cfg.sh_min_share
        verdict = f"raise SH degree to {self.model.sh_degree + 1}" if raise_it else f"keep SH degree {self.model.sh_degree}"
        self.decide(f"step {self.step}: view-dependent share of the colour residual {100 * vd['share']:.1f} % "
                    f"(threshold {100 * cfg.sh_min_share:.0f} %, residual MSE {vd['residual_mse']:.2e}): {verdict}")
        if raise_it:
            self.model.raise_sh_degree(self.model.sh_degree + 1)
            self.make_optimizer()

    def background(self):
        return torch.ones(3, device=self.device) if self.has_masks else torch.sigmoid(self.bg_raw)

    def make_optimizer(self):
        cfg = self.cfg
        self.aux_opt = None
        if isinstance(self.model, GridField):
            from .grid import RowAdam

            # a finite but exploding density must not become inf in the next step: clamped where it moves
            self.opt = RowAdam([self.model.density, self.model.colour], [cfg.lr_density, cfg.lr_colour],
                               bounds=[DENSITY_RAW_BOUNDS, None])
            aux = [{"params": [self.bg_raw], "lr": 1e-2}] if self.bg_raw.requires_grad else []
            if self.model.env is not None:
                aux.append({"params": [self.model.env], "lr": cfg.env_lr})
            if self.model.outside is not None:
                aux.append({"params": list(self.model.outside.parameters()), "lr": cfg.outside_lr})
            if aux:
                self.aux_opt = torch.optim.Adam(aux)
        else:
            params = list(self.model.parameters()) + ([self.bg_raw] if self.bg_raw.requires_grad else [])
            self.opt = torch.optim.Adam(params, lr=cfg.vanilla_lr)

    def set_lr(self, progress: float):
        scale = self.lr_scale * self.cfg.lr_decay ** min(progress, 1.0)
        if isinstance(self.model, GridField):
            self.opt.lrs = [b * scale for b in self.opt.base_lrs]
        else:
            for g in self.opt.param_groups:
                g["lr"] = self.cfg.vanilla_lr * scale

    # -------------------------------------------------------------- steps
    def progress(self) -> float:
        by_steps = self.step / max(self.cfg.max_steps, 1)
        if self.cfg.schedule == "time":
            return max(by_steps, self.seconds / max(self.cfg.time_budget_s, 1e-9))
        return by_steps

    def train_step(self):
        cfg = self.cfg
        batch = cfg.batch_rays if isinstance(self.model, GridField) else cfg.vanilla_batch_rays
        S = cfg.pixel_samples
        # S rays a pixel: as many rays a step, 1/S the pixels
        idx = self.train.sample(max(1, batch // S), self.gen)
        tr = self.train
        offsets = subpixel_offsets(len(idx), S, self.gen) if S > 1 else None
        jitter = torch.rand(len(idx) * S, generator=self.gen).to(self.device)
        self.touched = ([], [])
        if isinstance(self.model, GridField):
            self.model.touched = self.touched
        grid = isinstance(self.model, GridField)
        distortion = grid and cfg.distortion_weight > 0
        out = render_rays(self.model, *pixel_rays(tr, idx, offsets),
                          self.background(), generator=self.gen, jitter=jitter, want_distortion=distortion)
        if S > 1:
            out = dict(out, **{k: pixel_mean(out[k], S) for k in ("rgb", "opacity", "rgb_coarse") if k in out})
        target = tr.rgb[idx]
        mse = torch.mean((out["rgb"] - target) ** 2)
        loss = mse
        if grid and self.depth_prior is not None:
            rays, t_star = self.depth_prior
            pick = torch.randint(0, len(rays), (cfg.depth_rays,), generator=self.gen).to(self.device)
            di, dt = rays[pick], t_star[pick]
            dout = render_grid(self.model, tr.origins[di], tr.directions[di], tr.near_far[di, 0], tr.near_far[di, 1],
                               self.background(), jitter=torch.rand(len(di), generator=self.gen).to(self.device),
                               depth_target=dt, depth_sigma=cfg.depth_sigma_voxels * self.model.voxel_size)
            loss = loss + cfg.depth_weight * dout["depth_loss"].mean() + torch.mean((dout["rgb"] - tr.rgb[di]) ** 2)
        if "rgb_coarse" in out:
            loss = loss + torch.mean((out["rgb_coarse"] - target) ** 2)
        if self.has_masks and cfg.opacity_weight > 0:
            loss = loss + cfg.opacity_weight * torch.mean((out["opacity"] - tr.mask[idx]) ** 2)
        if distortion:
            loss = loss + cfg.distortion_weight * out["distortion"].mean()
        self.opt.zero_grad()
        if self.aux_opt is not None:
            self.aux_opt.zero_grad()
        ok = bool(torch.isfinite(loss))
        if ok:
            loss.backward()
            if grid:
                self.add_total_variation()
                ok = self.opt.step(list(self.touched))
            else:
                ok = all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in self.model.parameters())
                if ok:
                    self.opt.step()
            if ok and self.aux_opt is not None:
                self.aux_opt.step()
        if grid:
            self.model.touched = None
        if not ok:
            self.events["nonfinite_steps"] += 1
            self.events["lr_drops"] += 1
            self.lr_scale *= 0.5
            self.opt.zero_grad()
            self.log(f"[nerf] step {self.step}: non-finite loss or gradient; step skipped, learning rate "
                     f"lowered to {self.lr_scale:g} x")
            if self.events["nonfinite_steps"] > self.cfg.max_nonfinite_steps:
                raise TrainingError(f"training diverged: {self.events['nonfinite_steps']} non-finite steps; "
                                    "lower nerf.lr_density / nerf.lr_colour (or nerf.vanilla_lr)")
            return None
        return float(mse.detach()), out["samples"] / (len(idx) * S)

    @torch.no_grad()
    def add_total_variation(self):
        """nerf.tv_density / tv_colour: a smoothing pull on the grid rows this step's render read
        (grid.tv_gradient_rows), added to their gradient before the optimiser step."""
        from .grid import _fused, tv_gradient_rows

        if self.progress() > self.cfg.tv_until:
            return
        m = self.model
        for p, weight, reads in ((m.density, self.cfg.tv_density, self.touched[0]),
                                 (m.colour, self.cfg.tv_colour, self.touched[1])):
            if weight <= 0 or not reads:
                continue
            k = _fused(p)
            if k is not None and getattr(p, "row_grad", None) is not None:
                # the render kernel's own row mask is the answer (touched_rows would scan its gradient too)
                one = len(reads) == 1 and reads[0].dtype == torch.bool and reads[0].numel() == p.shape[0]
                mark = reads[0] if one else k.touched_rows(p.row_grad, list(reads))[0]
                k.tv_add_rows(p.detach(), p.row_grad, mark, list(m.res), float(weight))
                continue
            mark = torch.zeros(p.shape[0], dtype=torch.bool, device=p.device)
            for r in reads:
                if r.dtype == torch.bool:
                    mark |= r
                else:
                    mark[r.reshape(-1)] = True
            rows = mark.nonzero().squeeze(1)
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            p.grad[rows] += tv_gradient_rows(p.detach(), m.res, rows, float(weight))

    @torch.no_grad()
    def holdout_psnr(self) -> float | None:
        if self.val_idx is None:
            return None
        self.model.eval()
        h = self.held
        vals = []
        S = self.cfg.pixel_samples
        step = max(1, 8192 // S)
        for s in range(0, len(self.val_idx), step):
            i = self.val_idx[s:s + step]
            r = render_rays(self.model, *pixel_rays(h, i, subpixel_offsets(len(i), S) if S > 1 else None),
                            self.background())
            vals.append(((pixel_mean(r["rgb"], S).clamp(0, 1) - h.rgb[i]) ** 2).sum())
        self.model.train()
        mse = float(sum(vals)) / (len(self.val_idx) * 3)
        return -10 * math.log10(max(mse, 1e-12))

    def state(self) -> dict:
        return {"spec": json.dumps(self.model.spec()), "model": self.model.state_dict(),
                "opt": self.opt.state_dict(),
                "aux_opt": self.aux_opt.state_dict() if self.aux_opt is not None else {}, "step": self.step, "seconds": self.seconds, "level": self.level,
                "sh_checks_done": self.sh_checks_done, "lr_scale": self.lr_scale, "bg_raw": self.bg_raw.detach(),
                "gen": self.gen.get_state(), "curve": json.dumps(self.curve), "decisions": json.dumps(self.decisions),
                "best": list(self.best), "events": json.dumps(self.events)}

    def restore(self, st: dict) -> None:
        spec = json.loads(st["spec"])
        self.model = build_model(spec).to(self.device)
        self.model.load_state_dict(st["model"])
        self.step, self.seconds, self.level = int(st["step"]), float(st["seconds"]), int(st["level"])
        self.sh_checks_done, self.lr_scale = int(st["sh_checks_done"]), float(st["lr_scale"])
        with torch.no_grad():
            self.bg_raw.copy_(st["bg_raw"])
        self.gen.set_state(st["gen"])
        self.curve, self.decisions = json.loads(st["curve"]), json.loads(st["decisions"])
        self.best = (float(st["best"][0]), int(st["best"][1]))
        self.events = json.loads(st["events"])
        if isinstance(self.model, GridField):
            self.seen, self.seen_info = self.visibility.cells(self.model)
        self.make_optimizer()
        self.opt.load_state_dict(st["opt"])
        if self.aux_opt is not None and st.get("aux_opt"):
            self.aux_opt.load_state_dict(st["aux_opt"])
        self.decide(f"resumed from checkpoint at step {self.step} ({self.seconds:.1f} s of training)")

    def fit(self) -> dict:
        cfg = self.cfg
        if self.checkpoint is not None:
            st = load_checkpoint(self.checkpoint, self.device)
            if st is not None:
                self.restore(st)
        from tqdm import tqdm

        bar = tqdm(total=cfg.max_steps, initial=self.step, desc="[nerf] training", unit="step", leave=False)
        last_ckpt = time.perf_counter()
        samples = []
        stop = _DeferredInterrupt()
        try:
            while True:
                stop.check()  # Ctrl-C / SIGTERM take effect here, between steps, so the checkpoint is whole
                p = self.progress()
                if self.step >= cfg.max_steps:
                    self.stopped_by, self.stop_reason = "step cap", f"reached nerf.max_steps = {cfg.max_steps}"
                    break
                if self.seconds >= cfg.time_budget_s:
                    self.stopped_by = "time budget"
                    if cfg.schedule == "time":
                        self.stop_reason = f"the {cfg.time_budget_s:g} s schedule (nerf.schedule = time) ended"
                    else:
                        self.stop_reason = (f"nerf.time_budget_s = {cfg.time_budget_s:g} s ran out at step "
                                            f"{self.step} of {cfg.max_steps} ({100 * p:.0f} % of the schedule)")
                        self.log(f"[nerf] WARNING: {self.stop_reason}: this result depends on how fast the machine "
                                 "was; raise nerf.time_budget_s or lower nerf.max_steps for a repeatable one")
                    break
                t0 = time.perf_counter()
                if isinstance(self.model, GridField):
                    self.maybe_grow(p)
                    self.maybe_raise_sh(p)
                    if self.step % cfg.occupancy_every == 0:
                        self.update_occupancy()
                self.set_lr(p)
                r = self.train_step()
                self.step += 1
                if r is not None:
                    samples.append(r[1])
                self.seconds += time.perf_counter() - t0
                bar.update(1)
                if self.step % cfg.eval_every == 0:
                    # evaluation time is not training time
                    hp = self.holdout_psnr()
                    train_psnr = -10 * math.log10(max(r[0], 1e-12)) if r else None
                    self.curve.append({"step": self.step, "seconds": round(self.seconds, 3),
                                       "train_psnr_db": train_psnr, "holdout_psnr_db": hp,
                                       "samples_per_ray": float(np.mean(samples[-cfg.eval_every:])) if samples else 0})
                    bar.set_postfix(holdout_db=f"{hp:.2f}" if hp else "-", train_db=f"{train_psnr or 0:.2f}")
                    if hp is not None:
                        if hp > self.best[0] + cfg.early_stop_min_delta_db:
                            self.best = (hp, self.step)
                        elif (p >= cfg.early_stop_after and
                              self.step - self.best[1] >= cfg.early_stop_patience * cfg.eval_every):
                            self.stopped_by = "converged"
                            self.stop_reason = (f"held-out PSNR stopped improving (best {self.best[0]:.2f} dB at "
                                                f"step {self.best[1]})")
                            break
                if self.checkpoint is not None and time.perf_counter() - last_ckpt > cfg.checkpoint_every_s:
                    save_checkpoint(self.checkpoint, self.state())
                    last_ckpt = time.perf_counter()
        except KeyboardInterrupt:
            # not after a second signal: that one may land mid-step, and a torn checkpoint would not
            # resume to the uninterrupted result (the one from the last boundary stays)
            if self.checkpoint is not None and not stop.forced:
                save_checkpoint(self.checkpoint, self.state())
                self.log(f"[nerf] interrupted at step {self.step}: checkpoint saved, a rerun resumes from it")
            raise
        finally:
            stop.restore()
            bar.close()
        self.decide(f"stopped after {self.step} steps, {self.seconds:.1f} s: {self.stop_reason}")
        return {"samples_per_ray": float(np.mean(samples[-200:])) if samples else 0.0}


def to_photo_exposure(rgb, opacity, background, gain: float, has_masks: bool):
    """A render of a field trained at ``gain`` x the photos' exposure, taken back to the photos': with
    masks only the field's own light is scaled (the white behind the object was never brightened),
    without them the whole picture."""
    if gain == 1.0:
        return rgb
    if not has_masks:
        return rgb / gain
    behind = (1 - opacity)[..., None] * torch.as_tensor(background, dtype=rgb.dtype, device=rgb.device)
    return (rgb - behind) / gain + behind


def evaluate_views(model, views: Views, background, out_dir: Path | None = None, chunk: int = 8192,
                   gain: float = 1.0, has_masks: bool = True, max_pixels: int = 0, per_pixel: int = 1):
    """Full-image PSNR and SSIM on ``views`` (photos at their own exposure: a field trained at ``gain``
    is rendered back to it); writes rendered | real side by side when out_dir is set. With
    ``max_pixels``, a larger view is scored on every s-th row and column (``stride`` s in its row): for
    figures that only show a trend, such as the training views' PSNR beside the held-out one. Each
    pixel is the mean of ``per_pixel`` rays (``nerf.pixel_samples``: rendered as it was trained)."""
    import cv2

    was = model.training
    model.eval()
    rows, start = [], 0
    for name, (H, W) in zip(views.names, views.sizes):
        stride = probe_stride(H, W, max_pixels)
        idx, h, w = view_pixels(start, H, W, stride)
        r = _render_pixels(model, views, idx, background, chunk, h, w, per_pixel=per_pixel)
        real = views.rgb[idx].cpu().reshape(h, w, 3)
        pred = to_photo_exposure(r["rgb"], r["opacity"], background, gain, has_masks).clamp(0, 1)
        row = {"name": name}
        if stride > 1:
            row["stride"] = stride
        if views.valid is not None:
            # padding pixels have no real colour: out of PSNR, and shown as the real image to SSIM
            ok = views.valid[idx.to(views.valid.device)].cpu().reshape(h, w)
            row["valid_fraction"] = round(float(ok.float().mean()), 6)
            scored = torch.where(ok[..., None], pred, real)
            row["psnr_db"] = psnr(pred[ok], real[ok]) if bool(ok.any()) else math.nan
            row["ssim"] = ssim(scored, real)
        else:
            row["psnr_db"], row["ssim"] = psnr(pred, real), ssim(pred, real)
        start += H * W
        rows.append(row)
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            pair = torch.cat([pred, real], 1).numpy()
            cv2.imwrite(str(out_dir / (Path(name).stem + ".png")), (pair[..., ::-1] * 255 + 0.5).astype(np.uint8))
    model.train(was)
    return rows
