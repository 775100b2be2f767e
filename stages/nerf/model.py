"""The field's one face to the other stages: build or load a trained model, and render rays or whole
views with it (colour, opacity, expected and median depth; normals where the field has a density
gradient). depth, fuse and bench use these, never the field classes themselves."""
from __future__ import annotations

import json
import math

import torch

from .data import CameraRays, TrainingError, Views
from . import render
from .field import GridField, render_grid
from .vanilla import VanillaNeRF, render_vanilla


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
def render_pixels(model, views: Views, idx: torch.Tensor, background, chunk: int, height: int, width: int,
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
        outs.append(render_pixels(model, views, idx, background, chunk, h, w, want_depth, per_pixel))
        start += H * W
    model.train(was)
    return outs


def build_model(spec: dict):
    from .field import SDFGridField

    kinds = {"grid": GridField, "sdf": SDFGridField}
    return kinds[spec["kind"]].from_spec(spec) if spec["kind"] in kinds else VanillaNeRF.from_spec(spec)


def load_model(nerf_dir, device="cpu"):
    """The trained field from a `nerf` stage folder, in eval mode."""
    spec = json.loads((nerf_dir / "model.json").read_text())
    model = build_model(spec)
    model.load_state_dict(torch.load(nerf_dir / "model.pt", map_location=device, weights_only=True))
    return model.to(device).eval(), spec


def render_view_outputs(model, origins, directions, near_far, background, chunk: int, normals: bool):
    """Per-pixel outputs of one view (``origins``, ``directions`` (N,3), ``near_far`` (N,2) tensors),
    rendered ``chunk`` rays at a time: rgb, opacity, depth_median, depth_expected (ray distance), and
    with ``normals`` the unit normal where each ray meets the surface (grid fields only). numpy arrays."""
    parts = {k: [] for k in ("rgb", "opacity", "depth_median", "depth_expected", "normals")}
    for s in range(0, len(origins), chunk):
        o, d, nf = origins[s:s + chunk], directions[s:s + chunk], near_far[s:s + chunk]
        with torch.no_grad():
            if isinstance(model, GridField):
                r = render_grid(model, o, d, nf[:, 0], nf[:, 1], background, want_depth=True,
                                colour_weight_threshold=1e-5)
            else:
                r = render_rays(model, o, d, nf[:, 0], nf[:, 1], background, want_depth=True)
        for k in ("rgb", "opacity", "depth_median", "depth_expected"):
            parts[k].append(r[k].float().cpu())
        if normals and isinstance(model, GridField):
            # the normal where the ray meets the surface (its median depth): one density gradient per
            # ray instead of one per weighted sample (fountain: depth stage 205 -> 188 s)
            t_surface = r["depth_median"]
            hit = t_surface > 0
            n = torch.zeros(len(o), 3)
            if bool(hit.any()):
                pts = o[hit] + t_surface[hit, None] * d[hit]
                n[hit.cpu()] = render.density_normals(lambda x: model.sigma(x, grid_grad=False),
                                                      pts).detach().float().cpu()
            parts["normals"].append(n)
    return {k: torch.cat(v).numpy() for k, v in parts.items() if v}
