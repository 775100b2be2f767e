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

import numpy as np

from pipeline.runner import StageContext, StageError

NAME = "depth"
VERSION = 4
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


def refine_view(cfg, z: np.ndarray, ok: np.ndarray, index: int, grays: list, cams: list, centre: np.ndarray):
    """Photometric plane sweep of view ``index``'s valid depths (see pipeline.photometric). Returns the
    new z map, the winning scores and figures for the report. A depth is kept only where at least
    ``refine_top_k`` views agree (a source that cannot judge scores NO_SCORE in the mean)."""
    from pipeline import photometric

    c = cams[index]
    K = np.asarray(c["K"], np.float64)
    score = np.full(z.shape, photometric.NO_SCORE, np.float32)
    rows, cols = np.nonzero(ok)
    src = photometric.choose_sources([cc["c2w"] for cc in cams], index, centre, cfg.refine_sources)
    if len(rows) == 0 or not src:
        return z, score, {"refined_fraction": 0.0, "rejected_fraction": 0.0, "sources": len(src)}
    # one pixel footprint at the view's typical depth: the sweep's natural step
    footprint = float(np.median(z[ok])) / float(np.sqrt(K[0, 0] * K[1, 1]))
    lo, hi = cfg.refine_search_px
    along_ray = np.arange(lo, hi + 1e-9, cfg.refine_step_px) * footprint
    sources = [(grays[j], np.asarray(cams[j]["K"], np.float64), np.asarray(cams[j]["c2w"], np.float64)) for j in src]
    pixels = np.stack([cols, rows], 1)
    z_best, s_best, _ = photometric.sweep_depth(
        grays[index], K, np.asarray(c["c2w"], np.float64), pixels, z[rows, cols].astype(np.float64), sources,
        photometric.patch_offsets(cfg.refine_patch_radius, 1), along_ray, top_k=cfg.refine_top_k)
    use = s_best >= cfg.refine_min_score
    # judged and found wanting: no depth in the range looks like the photos (occluded, specular, or the
    # rendered depth is off by more than the range). Unjudged (textureless, seen by no source): the
    # rendered depth is all there is.
    reject = (s_best < cfg.refine_min_score) & (s_best > photometric.NO_SCORE)
    out = z.copy()
    out[rows[use], cols[use]] = z_best[use]
    out[rows[reject], cols[reject]] = 0.0
    score[rows, cols] = s_best
    shift = np.abs(z_best[use] - z[rows[use], cols[use]]) / footprint
    return out, score, {"refined_fraction": round(float(use.mean()), 4),
                        "rejected_fraction": round(float(reject.mean()), 4), "sources": len(src),
                        "median_shift_px": round(float(np.median(shift)), 3) if use.any() else 0.0}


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
                n[hit.cpu()] = render.density_normals(model.sigma, pts).detach().float().cpu()
            parts["normals"].append(n)
    return {k: torch.cat(v).numpy() for k, v in parts.items() if v}


def run(ctx: StageContext) -> dict:
    import cv2
    import torch
    from tqdm import tqdm

    from stages.nerf import load_model

    cfg = ctx.config
    if cfg.fused_depth not in ("median", "expected"):
        raise StageError(f"depth.fused_depth must be 'median' or 'expected', not {cfg.fused_depth!r}")
    rays_dir, nerf_dir = ctx.inputs["rays"], ctx.inputs["nerf"]
    cams = json.loads((rays_dir / "cameras.json").read_text())
    split = json.loads((nerf_dir / "split.json").read_text())
    names = split["train"] + (split["holdout"] if cfg.include_holdout else [])
    device = torch.device(ctx.device)
    model, spec = load_model(nerf_dir, device)
    background = torch.tensor(spec["background"], dtype=torch.float32, device=device)
    o_all = np.load(rays_dir / "rays_o.npy", mmap_mode="r")
    d_all = np.load(rays_dir / "rays_d.npy", mmap_mode="r")
    valid_path = rays_dir / "valid.npy"
    real_all = np.load(valid_path, mmap_mode="r") if valid_path.exists() else None
    by_name = {c["name"]: c for c in cams}
    grays = []
    if cfg.photometric_refine:
        rgb_all = np.load(rays_dir / "rgb.npy", mmap_mode="r")
        for name in names:
            c = by_name[name]
            px = np.asarray(rgb_all[c["offset"]:c["offset"] + c["height"] * c["width"]])
            grays.append(torch.from_numpy(gray_image(px.reshape(c["height"], c["width"], 3))).to(device))
        centre = np.asarray(json.loads((rays_dir / "scene.json").read_text())["aabb_norm"], np.float64).mean(0)
    fused_cams = [by_name[n] for n in names]
    (ctx.out_dir / "preview").mkdir()
    rows, total_valid, total_px, refine_s, refined, rejected, refinable = [], 0, 0, 0.0, 0, 0, 0
    for index, name in enumerate(tqdm(names, desc="[depth] rendering", unit="view", leave=False)):
        c = by_name[name]
        H, W = c["height"], c["width"]
        sl = slice(c["offset"], c["offset"] + H * W)
        o = torch.from_numpy(np.array(o_all[sl], np.float32)).to(device)
        d = torch.from_numpy(np.array(d_all[sl], np.float32)).to(device)
        nf = torch.tensor(c["near_far"], dtype=torch.float32, device=device).expand(H * W, 2)
        out = render_view(model, o, d, nf, background, cfg.chunk_rays, cfg.normals)
        t = out["depth_median" if cfg.fused_depth == "median" else "depth_expected"]
        t = np.where(t > 0, t, np.nan)  # 0 is "no crossing" from the renderer
        z = ray_distance_to_z(t, np.asarray(d.cpu()), np.asarray(c["c2w"])).reshape(H, W)
        conf = out["opacity"].reshape(H, W)
        mask = None
        if c.get("has_mask"):
            m = cv2.imread(str(rays_dir / "masks" / (name + ".png")), cv2.IMREAD_GRAYSCALE)
            mask = None if m is None else m > 127
        far_z = c["near_far"][1]
        real = None if real_all is None else np.asarray(real_all[sl]).reshape(H, W) > 0
        ok, dropped = valid_depth(z, conf, cfg.min_opacity, far_z, mask, real)
        z_rendered = np.where(ok, z, 0.0).astype(np.float32)
        row = {}
        if cfg.photometric_refine:
            t0 = time.perf_counter()
            z_ref, score, row = refine_view(cfg, z_rendered, ok, index, grays, fused_cams, centre)
            refine_s += time.perf_counter() - t0
            refinable += int(ok.sum())
            refined += int(round(row["refined_fraction"] * ok.sum()))
            kept = ok & (z_ref > 0)
            dropped["photometric_reject"] = int((ok & ~kept).sum())
            rejected += dropped["photometric_reject"]
            beyond = kept & (z_ref > far_z)  # the sweep may step past the far bound
            dropped["beyond_far"] += int(beyond.sum())
            ok = kept & ~beyond
            z = z_ref
        z_out = np.where(ok, z, 0.0).astype(np.float32)
        arrays = {"z_depth": z_out, "z_depth_rendered": z_rendered, "confidence": conf.astype(np.float32),
                  "ray_depth_median": out["depth_median"].reshape(H, W).astype(np.float32),
                  "ray_depth_expected": out["depth_expected"].reshape(H, W).astype(np.float32),
                  "rgb": (np.clip(out["rgb"].reshape(H, W, 3), 0, 1) * 255 + 0.5).astype(np.uint8)}
        if cfg.photometric_refine:
            arrays["photometric_score"] = score
        if "normals" in out:
            arrays["normals"] = out["normals"].reshape(H, W, 3).astype(np.float16)
        np.savez_compressed(ctx.out_dir / f"{name}.npz", **arrays)
        preview = np.concatenate([colourise(z_out, ok), colourise(conf, np.ones_like(ok), 0.0, 1.0)], 1)
        cv2.imwrite(str(ctx.out_dir / "preview" / f"{name}.png"), preview)
        n_ok = int(ok.sum())
        if n_ok == 0:
            ctx.log(f"[depth] warning: view {name} has no valid depth pixel ({dropped}); fusion will skip it")
        rows.append({"name": name, "valid_fraction": round(n_ok / (H * W), 4), "dropped": dropped, **row})
        total_valid += n_ok
        total_px += H * W
    (ctx.out_dir / "views.json").write_text(json.dumps({"fused_depth": cfg.fused_depth, "views": rows}, indent=1))
    empty = [r["name"] for r in rows if r["valid_fraction"] == 0]
    ctx.log(f"[depth] {len(rows)} views, {100 * total_valid / max(total_px, 1):.1f} % of pixels with valid depth")
    report = {"views": len(rows), "valid_fraction": round(total_valid / max(total_px, 1), 4),
              "fused_depth": cfg.fused_depth, "empty_views": empty, "normals": bool(cfg.normals),
              "photometric_refine": bool(cfg.photometric_refine)}
    if cfg.photometric_refine:
        report["refined_fraction"] = round(refined / max(refinable, 1), 4)
        report["rejected_fraction"] = round(rejected / max(refinable, 1), 4)
        report["refine_seconds"] = round(refine_s, 2)
        ctx.log(f"[depth] photometric refinement: {100 * report['refined_fraction']:.1f} % of the depths moved to "
                f"where the photos agree, {100 * report['rejected_fraction']:.1f} % dropped as disagreeing "
                f"({refine_s:.1f} s)")
    return report
