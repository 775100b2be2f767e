"""Stage `depth`: volume-rendered depth, confidence, colour and normals for every training view,
then (by default) each depth moved along its ray to where the photos agree best.

Artifacts in OUT/depth/:
  <name>.npz      z_depth (H,W) float32, camera z in normalised units, 0 where there is no valid depth
                  (the one `fuse` integrates); z_depth_rendered (H,W) float32, the same before the
                  photometric refinement; photometric_score (H,W) float32, the winning NCC (-1: not
                  judged); ray_depth_median / ray_depth_expected (H,W) float32 ray distances;
                  confidence (H,W) float32 accumulated opacity; rgb (H,W,3) uint8; normals (H,W,3)
                  float16 (scene frame)
  preview/<name>.png   colour-mapped depth | confidence, for people
  views.json      per view: name, valid pixel fraction, why pixels were dropped, refinement figures

Open3D's TSDF compares camera z, not distance along the ray: z = t * (d . optical axis).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from stages.base import StageContext, StageError
from vision.geometry import pixel_footprint

NAME = "depth"
VERSION = 5
REQUIRES = ("rays", "nerf")
SECTION = "depth"


def ray_distance_to_z(t: np.ndarray, directions: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """Camera-z depth of points at distance ``t`` along rays ``directions`` (N,3) from a camera ``c2w``."""
    axis = np.asarray(c2w, np.float64)[:3, 2]
    return np.asarray(t, np.float64) * (np.asarray(directions, np.float64) @ axis)


def valid_depth(z: np.ndarray, confidence: np.ndarray, min_opacity: float, far_z: float,
                mask: np.ndarray | None = None, real: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """Pixels whose depth may be fused, and how many were dropped for which reason. ``mask``: on the
    object; ``real``: a real photo pixel, not undistortion padding."""
    finite = np.isfinite(z)
    zf = np.where(finite, z, 0.0)
    reasons = {
        "not_finite": ~finite,
        "not_positive": finite & (zf <= 0),
        "beyond_far": finite & (zf > far_z),
        "low_opacity": ~(confidence >= min_opacity),
    }
    if mask is not None:
        reasons["outside_mask"] = ~mask
    if real is not None:
        reasons["padding_pixel"] = ~real
    bad = np.zeros(z.shape, bool)
    for r in reasons.values():
        bad |= r
    return ~bad, {k: int(v.sum()) for k, v in reasons.items()}


def colourise(values: np.ndarray, valid: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    import cv2

    v = values[valid]
    lo = float(v.min()) if lo is None and v.size else (lo or 0.0)
    hi = float(v.max()) if hi is None and v.size else (hi or 1.0)
    scaled = np.clip((values - lo) / max(hi - lo, 1e-12), 0, 1)
    img = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~valid] = 0
    return img


def gray_image(rgb_u8: np.ndarray) -> np.ndarray:
    """(H,W,3) uint8 -> (H,W) float32 luminance in 0..1 (Rec. 601 weights)."""
    return (np.asarray(rgb_u8, np.float32) / 255.0) @ np.array([0.299, 0.587, 0.114], np.float32)


def refine_view(cfg, z: np.ndarray, ok: np.ndarray, index: int, grays: list, cams: list, centre: np.ndarray,
                min_std: float = 0.01):
    """Photometric plane sweep of view ``index``'s valid depths (see vision.photoconsistency). Returns the
    new z map, the winning scores and figures for the report. A depth is kept only where at least
    ``refine_top_k`` views agree (a source that cannot judge scores NO_SCORE in the mean); a patch is
    textureless below ``min_std`` (the depth stage passes a multiple of the photo's own noise)."""
    from vision import photoconsistency

    c = cams[index]
    K = np.asarray(c["K"], np.float64)
    score = np.full(z.shape, photoconsistency.NO_SCORE, np.float32)
    rows, cols = np.nonzero(ok)
    src = photoconsistency.choose_sources([cc["c2w"] for cc in cams], index, centre, cfg.refine_sources)
    if len(rows) == 0 or not src:
        return z, score, {"refined_fraction": 0.0, "rejected_fraction": 0.0, "sources": len(src)}
    # one pixel footprint at the view's typical depth: the sweep's natural step
    footprint = pixel_footprint(np.median(z[ok]), K)
    lo, hi = cfg.refine_search_px
    along_ray = np.arange(lo, hi + 1e-9, cfg.refine_step_px) * footprint
    sources = [(grays[j], np.asarray(cams[j]["K"], np.float64), np.asarray(cams[j]["c2w"], np.float64)) for j in src]
    pixels = np.stack([cols, rows], 1)
    z_best, s_best, _ = photoconsistency.sweep_depth(
        grays[index], K, np.asarray(c["c2w"], np.float64), pixels, z[rows, cols].astype(np.float64), sources,
        photoconsistency.patch_offsets(cfg.refine_patch_radius, 1), along_ray, top_k=cfg.refine_top_k, min_std=min_std)
    use = s_best >= cfg.refine_min_score
    # judged and found wanting: no depth in the range looks like the photos (occluded, specular, or the
    # rendered depth is off by more than the range). Unjudged (textureless, seen by no source): the
    # rendered depth is all there is.
    reject = (s_best < cfg.refine_min_score) & (s_best > photoconsistency.NO_SCORE)
    out = z.copy()
    out[rows[use], cols[use]] = z_best[use]
    out[rows[reject], cols[reject]] = 0.0
    score[rows, cols] = s_best
    shift = np.abs(z_best[use] - z[rows[use], cols[use]]) / footprint
    return out, score, {"refined_fraction": round(float(use.mean()), 4),
                        "rejected_fraction": round(float(reject.mean()), 4), "sources": len(src),
                        "median_shift_px": round(float(np.median(shift)), 3) if use.any() else 0.0}


def sweep_view(cfg, index: int, grays: list, cams: list, box: np.ndarray, centre: np.ndarray, min_std: float):
    """Depth of view ``index`` from the photos alone: a plane sweep over where each pixel's ray crosses
    the object box (see vision.stereo), kept where the best score reaches ``sweep_min_score``. With
    ``sweep_coarse_factor`` f > 1 the sweep runs on images f times smaller (f^2 fewer pixels, f fewer
    planes), and each depth is then refined at full size along its ray (vision.photoconsistency).
    Returns (z (H,W), score (H,W), figures)."""
    import cv2

    from vision import photoconsistency, stereo

    c = cams[index]
    K, c2w = np.asarray(c["K"], np.float64), np.asarray(c["c2w"], np.float64)
    H, W = grays[index].shape
    src = photoconsistency.choose_sources([cc["c2w"] for cc in cams], index, centre, cfg.refine_sources)
    f = max(1, int(cfg.sweep_coarse_factor))
    Hc, Wc = max(8, H // f), max(8, W // f)

    def small(j):
        g = grays[j] if f == 1 else cv2.resize(grays[j], (Wc, Hc), interpolation=cv2.INTER_AREA)
        Kj = np.asarray(cams[j]["K"], np.float64)
        return g, (Kj if f == 1 else np.diag([Wc / W, Hc / H, 1.0]) @ Kj), np.asarray(cams[j]["c2w"], np.float64)

    g0, K0, _ = small(index)
    z_near, z_far = stereo.ray_box_depths(K0, c2w, Hc, Wc, box)
    hit = z_far > z_near
    if not hit.any() or not src:
        return np.zeros((H, W)), np.full((H, W), stereo.NO_SCORE, np.float32), {"sources": len(src), "planes": 0}
    focal = float(np.sqrt(K0[0, 0] * K0[1, 1]))
    planes = stereo.depth_planes(float(z_near[hit].min()), float(z_far[hit].max()), focal, cfg.sweep_step_px)
    z, score = stereo.plane_sweep(g0, K0, c2w, [small(j) for j in src], planes, cfg.refine_patch_radius,
                                  cfg.refine_top_k, min_std, z_near, z_far, cfg.sweep_aggregate_radius)
    figures = {"sources": len(src), "planes": int(len(planes)), "coarse_factor": f,
               "judged_fraction": round(float((score > stereo.NO_SCORE).mean()), 4)}
    keep = score >= cfg.sweep_min_score
    if f > 1:
        # back to full size: each coarse depth searched again along its own ray, +-2 coarse steps
        # every judged coarse depth shapes the windows; only the kept ones are asked for
        z_up = cv2.resize(z.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
        judged = cv2.resize((score > stereo.NO_SCORE).astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
        z_up = np.where(judged > 1 - 1e-6, z_up, 0.0)  # bilinear would mix in the 0 of unjudged pixels
        wanted = cv2.resize(keep.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
        coarse_step = np.log1p(cfg.sweep_step_px / focal)
        steps = np.linspace(-2 * coarse_step, 2 * coarse_step, 4 * f + 1)
        sources = [(grays[j], np.asarray(cams[j]["K"], np.float64), np.asarray(cams[j]["c2w"], np.float64))
                   for j in src]
        z, score = stereo.depth_map_sweep(grays[index], K, c2w, sources, z_up, steps, cfg.refine_patch_radius,
                                          cfg.refine_top_k, min_std, wanted)
        keep = score >= cfg.sweep_min_score
    return np.where(keep, z, 0.0), score, figures


def render_view(model, origins, directions, near_far, background, chunk: int, normals: bool):
    """Per-pixel outputs of one view, rendered ``chunk`` rays at a time."""
    import torch

    from stages.nerf import render
    from stages.nerf.field import GridField, render_grid
    from stages.nerf.train import render_rays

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


def working_scale(cam: dict, aabb: np.ndarray, max_pixels_across: int) -> float:
    """Factor (<= 1) for a view's depth map: no finer than the box's longest side / ``max_pixels_across``
    at the box centre (fusion cannot use more, and every pixel costs rendering and matching time)."""
    if max_pixels_across <= 0:
        return 1.0
    K, c2w = np.asarray(cam["K"], np.float64), np.asarray(cam["c2w"], np.float64)
    footprint = pixel_footprint(np.linalg.norm(c2w[:3, 3] - aabb.mean(0)), K)
    needed = float(np.max(aabb[1] - aabb[0])) / max_pixels_across
    return min(1.0, footprint / needed) if needed > 0 else 1.0


def scaled_camera(cam: dict, scale: float) -> dict:
    """The camera of a view resampled by ``scale``: size rounded, K scaled per axis (exact in the +0.5 frame)."""
    if scale >= 1.0:
        return dict(cam)
    W, H = max(8, round(cam["width"] * scale)), max(8, round(cam["height"] * scale))
    K = np.diag([W / cam["width"], H / cam["height"], 1.0]) @ np.asarray(cam["K"], np.float64)
    return dict(cam, width=W, height=H, K=K.tolist())


def _resize(img: np.ndarray, size: tuple[int, int], all_of_block: bool = False) -> np.ndarray:
    """Area-average resize to (W, H); with ``all_of_block`` a boolean map stays True only where its whole
    block was (a padding pixel anywhere under a depth pixel makes it padding)."""
    import cv2

    if img.shape[1] == size[0] and img.shape[0] == size[1]:
        return img
    if img.dtype == bool:
        out = cv2.resize(img.astype(np.float32), size, interpolation=cv2.INTER_AREA)
        return out >= (1.0 - 1e-6 if all_of_block else 0.5)
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


class DepthViews:
    """What one view's depth needs, loaded once per process (the stage's own, or each Ray worker's):
    the field, the photos at the working size and their noise levels. ``compute(index)`` is the
    per-view work (render, photometric refinement or plane sweep); it reads, and writes nothing."""

    def __init__(self, rays_dir: Path, nerf_dir: Path, cfg, device: str, trained: bool):
        import cv2
        import torch

        from vision import stereo
        from stages.nerf import load_model

        self.cfg, self.rays_dir = cfg, Path(rays_dir)
        cams = json.loads((self.rays_dir / "cameras.json").read_text())
        scene = json.loads((self.rays_dir / "scene.json").read_text())
        self.aabb = np.asarray(scene["aabb_norm"], np.float64)
        self.centre = self.aabb.mean(0)
        split = json.loads((Path(nerf_dir) / "split.json").read_text())
        self.device = torch.device(device)
        self.model = spec = self.background = None
        self.exposure_gain = 1.0
        if cfg.source == "nerf":
            if not trained:
                raise StageError("nerf.model is 'none' (no radiance field was trained): set depth.source=sweep, "
                                 "or train one (nerf.model=grid)")
            self.model, spec = load_model(Path(nerf_dir), self.device)
            self.background = torch.tensor(spec["background"], dtype=torch.float32, device=self.device)
            self.exposure_gain = float(spec.get("exposure_gain", 1.0))  # the field's colours / the photos
        # the sweep trains nothing, so nothing is held out from it: every view takes part
        self.names = split["train"] + (split["holdout"] if cfg.include_holdout or cfg.source == "sweep" else [])
        self.o_all = np.load(self.rays_dir / "rays_o.npy", mmap_mode="r")
        self.d_all = np.load(self.rays_dir / "rays_d.npy", mmap_mode="r")
        rgb_all = np.load(self.rays_dir / "rgb.npy", mmap_mode="r")
        valid_path = self.rays_dir / "valid.npy"
        real_all = np.load(valid_path, mmap_mode="r") if valid_path.exists() else None
        self.by_name = {c["name"]: c for c in cams}
        self.scale = min(working_scale(self.by_name[n], self.aabb, cfg.max_pixels_across_box) for n in self.names)
        self.work = [scaled_camera(self.by_name[n], self.scale) for n in self.names]

        def photo(i):
            """(rgb uint8, grey float32, real bool or None, mask bool or None) of view i at the working size."""
            c, wc = self.by_name[self.names[i]], self.work[i]
            size = (wc["width"], wc["height"])
            px = np.asarray(rgb_all[c["offset"]:c["offset"] + c["height"] * c["width"]]).reshape(c["height"], c["width"], 3)
            rgb = _resize(px, size)
            real = None
            if real_all is not None:
                r = np.asarray(real_all[c["offset"]:c["offset"] + c["height"] * c["width"]]).reshape(c["height"], c["width"]) > 0
                real = None if r.all() else _resize(r, size, all_of_block=True)
            mask = None
            if c.get("has_mask"):
                m = cv2.imread(str(self.rays_dir / "masks" / (self.names[i] + ".png")), cv2.IMREAD_GRAYSCALE)
                mask = None if m is None else _resize(m, size) > 127
            return rgb, gray_image(rgb), real, mask

        self.photos = [photo(i) for i in range(len(self.names))]
        self.grays = [p[1] for p in self.photos]
        self.grays_t = [torch.from_numpy(g) for g in self.grays]
        self.min_std = [stereo.textured_threshold(g, cfg.texture_noise_factor) for g in self.grays]

    def compute(self, index: int) -> tuple[dict, np.ndarray, dict, dict]:
        """View ``index``: (its views.json row, z_depth, the arrays of its .npz, seconds and counts)."""
        import torch

        from vision.geometry import pixel_centers, pixels_to_rays

        cfg, model, device = self.cfg, self.model, self.device
        name = self.names[index]
        c, wc = self.by_name[name], self.work[index]
        H, W = wc["height"], wc["width"]
        rgb_photo, _, real, mask = self.photos[index]
        far_z = c["near_far"][1]
        row, arrays, tally = {}, {}, {"refine_s": 0.0, "refined": 0, "rejected": 0, "refinable": 0}
        if model is not None:
            if self.scale >= 1.0:
                sl = slice(c["offset"], c["offset"] + H * W)
                o = torch.from_numpy(np.array(self.o_all[sl], np.float32))
                d = torch.from_numpy(np.array(self.d_all[sl], np.float32))
            else:
                o_np, d_np = pixels_to_rays(pixel_centers(H, W), np.asarray(wc["K"]), np.asarray(c["c2w"]))
                o, d = torch.from_numpy(o_np.astype(np.float32)), torch.from_numpy(d_np.astype(np.float32))
            o, d = o.to(device), d.to(device)
            nf = torch.tensor(c["near_far"], dtype=torch.float32, device=device).expand(H * W, 2)
            out = render_view(model, o, d, nf, self.background, cfg.chunk_rays, cfg.normals)
            t = out["depth_median" if cfg.fused_depth == "median" else "depth_expected"]
            t = np.where(t > 0, t, np.nan)  # 0 is "no crossing" from the renderer
            z = ray_distance_to_z(t, np.asarray(d.cpu()), np.asarray(c["c2w"])).reshape(H, W)
            conf = out["opacity"].reshape(H, W)
            ok, dropped = valid_depth(z, conf, cfg.min_opacity, far_z, mask, real)
            z_rendered = np.where(ok, z, 0.0).astype(np.float32)
            arrays.update(z_depth_rendered=z_rendered, ray_depth_median=out["depth_median"].reshape(H, W).astype(np.float32),
                          ray_depth_expected=out["depth_expected"].reshape(H, W).astype(np.float32),
                          rgb=(np.clip(out["rgb"].reshape(H, W, 3) / self.exposure_gain, 0, 1) * 255 + 0.5
                               ).astype(np.uint8))
            if "normals" in out:
                arrays["normals"] = out["normals"].reshape(H, W, 3).astype(np.float16)
            if cfg.photometric_refine:
                t0 = time.perf_counter()
                z_ref, score, row = refine_view(cfg, z_rendered, ok, index, self.grays_t, self.work, self.centre,
                                                self.min_std[index])
                tally["refine_s"] = time.perf_counter() - t0
                tally["refinable"] = int(ok.sum())
                tally["refined"] = int(round(row["refined_fraction"] * ok.sum()))
                kept = ok & (z_ref > 0)
                dropped["photometric_reject"] = int((ok & ~kept).sum())
                tally["rejected"] = dropped["photometric_reject"]
                beyond = kept & (z_ref > far_z)  # the sweep may step past the far bound
                dropped["beyond_far"] += int(beyond.sum())
                ok = kept & ~beyond
                z = z_ref
                arrays["photometric_score"] = score
        else:
            t0 = time.perf_counter()
            z, score, row = sweep_view(cfg, index, self.grays, self.work, self.aabb, self.centre, self.min_std[index])
            tally["refine_s"] = time.perf_counter() - t0
            conf = np.clip(score, 0.0, 1.0).astype(np.float32)
            ok, dropped = valid_depth(z, np.ones_like(z), 0.0, far_z, mask, real)
            dropped["no_photo_agreement"] = dropped.pop("not_positive")
            dropped.pop("low_opacity")
            arrays.update(photometric_score=score, rgb=rgb_photo)
        arrays["confidence"] = np.asarray(conf, np.float32)
        z_out = np.where(ok, z, 0.0).astype(np.float32)
        return {"name": name, "width": W, "height": H, "K": wc["K"], "dropped": dropped, **row}, z_out, arrays, tally


def _ray_views(views: DepthViews, args: tuple, selected: list[int], workers: int, log):
    """Each selected view's ``compute`` on Ray actors (one per worker, each loading the field and the
    photos once), yielded in the order asked whatever order they finish in; ``None`` where Ray is not
    installed. An actor that dies is restarted and its view retried by Ray (max_restarts, max_task_retries)."""
    try:
        import ray
    except ImportError:
        log("[depth] warning: depth.ray_workers is set but Ray is not installed: rendering in this process")
        return None

    def results():
        import os

        started_here = not ray.is_initialized()
        if started_here:
            address = os.environ.get("RAY_ADDRESS") or None
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     **({} if address else {"num_cpus": workers}))
        try:
            gpus = 1.0 / workers if views.device.type == "cuda" else 0
            actor = ray.remote(num_cpus=1, num_gpus=gpus, max_restarts=3, max_task_retries=3)(_DepthActor)
            actors = [actor.remote(*args) for _ in range(workers)]
            refs = [actors[k % workers].compute.remote(index) for k, index in enumerate(selected)]
            for ref in refs:
                yield ray.get(ref)
        finally:
            if started_here:
                ray.shutdown()

    return results()


class _DepthActor:
    def __init__(self, *args):
        import torch

        torch.set_num_threads(1)  # one core per actor: Ray places them
        self.views = DepthViews(*args)

    def compute(self, index):
        return self.views.compute(index)


def run(ctx: StageContext) -> dict:
    import cv2
    from tqdm import tqdm

    from vision import stereo

    cfg = ctx.config
    rays_dir, nerf_dir = ctx.inputs["rays"], ctx.inputs["nerf"]
    trained = json.loads((nerf_dir / "model.json").read_text()).get("kind") != "none"
    if cfg.source == "auto":
        import dataclasses

        cfg = dataclasses.replace(cfg, source="nerf" if trained else "sweep")
    args = (rays_dir, nerf_dir, cfg, ctx.device, trained)
    views = DepthViews(*args)
    names, work, by_name, scale, model = views.names, views.work, views.by_name, views.scale, views.model
    if scale < 1.0:
        ctx.log(f"[depth] depth maps at {100 * scale:.0f} % of the photos' size ({work[0]['width']}x{work[0]['height']}): "
                f"finer than the box's longest side / {cfg.max_pixels_across_box} is more than fusion resolves")
    min_std = views.min_std
    (ctx.out_dir / "preview").mkdir()
    selected, selection = list(range(len(names))), None
    if cfg.view_selection:
        from vision.view_selection import select_views

        selected, selection = select_views(work, views.aabb, cfg.views_per_point, cfg.view_min_angle_deg)
        ctx.log(f"[depth] view selection: depth maps for {len(selected)} of {len(names)} views (each part of the "
                f"box from up to {cfg.views_per_point} directions {cfg.view_min_angle_deg:g} deg apart); all of "
                "them serve as photometric neighbours")
    results = None
    if cfg.ray_workers > 0 and len(selected) > 1:
        results = _ray_views(views, args, selected, min(cfg.ray_workers, len(selected)), ctx.log)
        if results is not None:
            ctx.log(f"[depth] {len(selected)} views on {min(cfg.ray_workers, len(selected))} Ray workers")
    if results is None:
        results = (views.compute(index) for index in selected)
    rows, depths, refine_s, refined, rejected, refinable = [], [], 0.0, 0, 0, 0
    for row, z_out, arrays, tally in tqdm(results, total=len(selected), unit="view", leave=False,
                                          desc=f"[depth] {'rendering' if model else 'plane sweep'}"):
        refine_s += tally["refine_s"]
        refined, rejected, refinable = refined + tally["refined"], rejected + tally["rejected"], refinable + tally["refinable"]
        depths.append(z_out)
        np.savez_compressed(ctx.out_dir / f"{row['name']}.npz", z_depth=z_out, **arrays)
        rows.append(row)

    # from here on, the views that got a depth map
    names, work = [names[i] for i in selected], [work[i] for i in selected]
    # depths no other view confirms are dropped (the forward-backward check of COLMAP's fusion)
    n_consistent = 0
    min_views = cfg.consistency_min_views if cfg.consistency_min_views >= 0 else (0 if model is not None else 1)
    if min_views > 0 and len(names) > 1:
        Ks = [np.asarray(w["K"], np.float64) for w in work]
        c2ws = [np.asarray(by_name[n]["c2w"], np.float64) for n in names]
        f_mean = float(np.mean([np.sqrt(k[0, 0] * k[1, 1]) for k in Ks]))
        confirmed = [stereo.consistent_views(depths, Ks, c2ws, i, cfg.consistency_reprojection_px,
                                             cfg.consistency_depth_px / f_mean) >= min_views
                     for i in range(len(names))]
        for i, name in enumerate(names):
            lost = (depths[i] > 0) & ~confirmed[i]
            rows[i]["dropped"]["unconfirmed_by_other_views"] = int(lost.sum())
            if lost.any():
                with np.load(ctx.out_dir / f"{name}.npz") as f:
                    arrays = {k: f[k] for k in f.files}
                arrays["z_depth"] = np.where(confirmed[i], depths[i], 0.0).astype(np.float32)
                np.savez_compressed(ctx.out_dir / f"{name}.npz", **arrays)
            depths[i] = np.where(confirmed[i], depths[i], 0.0).astype(np.float32)
            n_consistent += int(lost.sum())
    total_valid = total_px = 0
    for i, name in enumerate(names):
        ok = depths[i] > 0
        with np.load(ctx.out_dir / f"{name}.npz") as f:
            conf = f["confidence"]
        preview = np.concatenate([colourise(depths[i], ok), colourise(conf, np.ones_like(ok), 0.0, 1.0)], 1)
        cv2.imwrite(str(ctx.out_dir / "preview" / f"{name}.png"), preview)
        n_ok = int(ok.sum())
        if n_ok == 0:
            ctx.log(f"[depth] warning: view {name} has no valid depth pixel ({rows[i]['dropped']}); fusion will skip it")
        rows[i]["valid_fraction"] = round(n_ok / ok.size, 4)
        total_valid += n_ok
        total_px += ok.size
    (ctx.out_dir / "views.json").write_text(json.dumps({"fused_depth": cfg.fused_depth if model else "plane sweep",
                                                        "source": cfg.source, "views": rows}, indent=1))
    empty = [r["name"] for r in rows if r["valid_fraction"] == 0]
    ctx.log(f"[depth] {len(rows)} views, {100 * total_valid / max(total_px, 1):.1f} % of pixels with valid depth")
    report = {"views": len(rows), "valid_fraction": round(total_valid / max(total_px, 1), 4), "source": cfg.source,
              "fused_depth": cfg.fused_depth if model else "plane sweep", "empty_views": empty,
              "normals": bool(cfg.normals and model is not None), "photometric_refine": bool(cfg.photometric_refine),
              "working_scale": round(scale, 4), "size": [work[0]["width"], work[0]["height"]],
              "texture_min_std_median": round(float(np.median(min_std)), 5),
              "dropped_unconfirmed": n_consistent}
    if model is None:
        report["sweep_seconds"] = round(refine_s, 2)
        ctx.log(f"[depth] plane sweep over the object box: {refine_s:.1f} s")
    elif cfg.photometric_refine:
        report["refined_fraction"] = round(refined / max(refinable, 1), 4)
        report["rejected_fraction"] = round(rejected / max(refinable, 1), 4)
        report["refine_seconds"] = round(refine_s, 2)
        ctx.log(f"[depth] photometric refinement: {100 * report['refined_fraction']:.1f} % of the depths moved to "
                f"where the photos agree, {100 * report['rejected_fraction']:.1f} % dropped as disagreeing "
                f"({refine_s:.1f} s)")
    report["consistency_min_views"] = min_views
    if selection is not None:
        report["view_selection"] = selection
    if min_views > 0:
        ctx.log(f"[depth] {n_consistent} depths dropped: fewer than {min_views} other views confirm them")
    return report
