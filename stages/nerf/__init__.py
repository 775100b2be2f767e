"""Stage `nerf`: a radiance field trained on the `rays` bundle, evaluated on held-out views.

Artifacts in OUT/nerf/:
  model.pt          the field's tensors (a plain state dict: loads with weights_only=True)
  model.json        what the tensors are: kind, resolution, box, SH degree, ...
  curve.json        training curve: step, seconds, training and held-out PSNR, samples per ray
  holdout/<name>.png  rendered | real, for every held-out view
  split.json        training and held-out view names (the rays stage's split, copied: what this field saw)

Steps, in run order: data.py (the views as ray and colour columns, the held-out split, the exposure
gain), capacity.py (mip level, grid resolution, view dependence), trainer.py (the loop, checkpoints),
evaluate.py (held-out renders and scores). model.py is the field's face to the other stages (build,
load, render); field.py, grid.py, render.py, sh.py, vanilla.py and kernels/ are the field itself.
"""
from __future__ import annotations

import json
import time

import numpy as np

from stages.base import StageContext, StageError

from .kernels import status as kernels_status

NAME = "nerf"
VERSION = 6
REQUIRES = ("rays", "mvs")
SECTION = "nerf"


def run(ctx: StageContext) -> dict:
    import torch

    from .field import GridField
    from .capacity import choose_train_downscale
    from stages.rays.split import read_split

    from .data import TrainingError, depth_prior, load_views, training_exposure_gain
    from .evaluate import evaluate_views
    from .trainer import Trainer

    cfg = ctx.config
    rays_dir = ctx.inputs["rays"]
    cams = json.loads((rays_dir / "cameras.json").read_text())
    scene = json.loads((rays_dir / "scene.json").read_text())
    train_names, held_names = read_split(rays_dir)
    has_masks = bool(scene.get("has_masks"))
    if cfg.model == "auto":
        import dataclasses

        cfg = dataclasses.replace(cfg, model="grid")
        why = ("object masks: the background is known" if has_masks else
               "no object masks: the outside grid takes what lies beyond the box, the mvs depths seed the field")
        ctx.log(f"[nerf] nerf.model auto: grid ({why})")
    if cfg.model == "none":
        # no field: the split is still written, so that later stages know which views are which
        (ctx.out_dir / "model.json").write_text(json.dumps({"kind": "none"}))
        (ctx.out_dir / "split.json").write_text(json.dumps({"train": train_names, "holdout": held_names}, indent=1))
        ctx.log("[nerf] nerf.model is 'none': no radiance field trained")
        return {"model": "none", "train_views": len(train_names), "holdout_views": len(held_names)}
    device = torch.device(ctx.device)
    torch.manual_seed(cfg.seed)
    t_load = time.perf_counter()
    gain = training_exposure_gain(rays_dir, cams, train_names, has_masks, cfg)
    if gain != 1.0:
        ctx.log(f"[nerf] the photos are dark: trained at {gain:.2f}x their exposure (nerf.exposure_normalise)")
    by_name = {c["name"]: c for c in cams}
    aabb = np.asarray(scene["aabb_norm"], dtype=np.float64)
    mip = {"train_downscale": 1}
    if cfg.model == "grid" and train_names:
        _, mip = choose_train_downscale(cfg, [by_name[n] for n in train_names], aabb)
        if mip["train_downscale"] > 1:
            ctx.log(f"[nerf] the grid's finest voxel spans {mip['pixels_per_voxel']:.1f} pixels: training on the photos "
                    f"averaged over {mip['train_downscale']}x{mip['train_downscale']} blocks ({mip['by']}); "
                    "held-out views are scored at the working size")
    train = load_views(rays_dir, cams, train_names, device, has_masks, gain=gain, downscale=mip["train_downscale"])
    held = load_views(rays_dir, cams, held_names, device, has_masks, gain=gain)
    eval_names = held_names
    if cfg.eval_max_views and len(held_names) > cfg.eval_max_views:
        pick = np.linspace(0, len(held_names) - 1, cfg.eval_max_views).round().astype(int)
        eval_names = [held_names[i] for i in sorted(set(pick.tolist()))]
    masks = None
    if has_masks:
        import cv2

        masks = [cv2.imread(str(rays_dir / "masks" / (n + ".png")), cv2.IMREAD_GRAYSCALE) for n in train_names]
        if any(m is None for m in masks):
            masks = None
    if device.type == "cpu":
        ctx.log(f"[nerf] grid kernels: {kernels_status()}")
    ctx.log(f"[nerf] {len(train_names)} training views ({len(train)} rays), {len(held_names)} held out, "
            f"loaded in {time.perf_counter() - t_load:.1f} s, device {device}")
    checkpoint = ctx.resume_dir / "checkpoint.pt" if ctx.resume_dir is not None else None
    try:
        sources = cfg.depth_prior_sources if cfg.depth_prior_sources != "auto" else ("none" if has_masks else "mvs")
        prior = depth_prior(rays_dir, ctx.inputs["mvs"], [by_name[n] for n in train_names], mip["train_downscale"],
                            sources) if sources != "none" and (cfg.depth_weight > 0 or cfg.seed_from_depths) else None
        mvs_swept = json.loads((ctx.inputs["mvs"] / "views.json").read_text()).get("swept", True)
        if sources in ("mvs", "mvs+sfm") and not mvs_swept:
            ctx.log("[nerf] warning: the mvs stage swept no depth (mvs.sweep auto on a capture with masks): no mvs "
                    "depth prior; set mvs.sweep=always for one")
        trainer = Trainer(cfg, train, held, [by_name[n] for n in train_names], aabb, has_masks, device, ctx.log,
                          depth_prior=prior,
                          masks_train=masks, checkpoint=checkpoint)
        fit = trainer.fit()
    except TrainingError as e:
        raise StageError(str(e)) from None
    model = trainer.model.eval()
    bg = trainer.background().detach()
    t_eval = time.perf_counter()
    # scored against the photos as they are: the field's render is taken back to their exposure
    held_eval = held if eval_names == held_names and gain == 1.0 else load_views(rays_dir, cams, eval_names, device,
                                                                                 has_masks)
    rows = evaluate_views(model, held_eval, bg, ctx.out_dir / "holdout", cfg.render_chunk, gain=gain,
                          has_masks=has_masks, per_pixel=cfg.pixel_samples) if held_names else []
    eval_seconds = time.perf_counter() - t_eval
    # a few training views too, to show over-fitting next to the held-out figure
    n_probe = max(0, cfg.train_probe_views)
    probe = train_names[:: max(1, len(train_names) // max(n_probe, 1))][:n_probe]
    train_rows = evaluate_views(model, load_views(rays_dir, cams, probe, device, has_masks), bg,
                                chunk=cfg.render_chunk, gain=gain, has_masks=has_masks,
                                max_pixels=cfg.train_probe_max_pixels, per_pixel=cfg.pixel_samples) if probe else []

    torch.save({k: v.detach().cpu() for k, v in model.state_dict().items()}, ctx.out_dir / "model.pt")
    spec = dict(model.spec(), background=bg.cpu().tolist(), has_masks=has_masks, exposure_gain=gain)
    (ctx.out_dir / "model.json").write_text(json.dumps(spec, indent=1))
    (ctx.out_dir / "curve.json").write_text(json.dumps(trainer.curve, indent=1))
    (ctx.out_dir / "split.json").write_text(json.dumps({"train": train_names, "holdout": held_names}, indent=1))
    if checkpoint is not None and checkpoint.exists():
        checkpoint.unlink()
    params = model.params()
    figures = {
        "model": cfg.model, "steps": trainer.step, "train_seconds": round(trainer.seconds, 2),
        "exposure_gain": round(gain, 4), "train_downscale": mip["train_downscale"],
        "pixels_per_voxel": mip.get("pixels_per_voxel"),
        "stopped_by": trainer.stopped_by, "stop_reason": trainer.stop_reason,
        "converged": trainer.stopped_by == "converged", "max_steps": cfg.max_steps, "params": int(params),
        "param_mb": round(params * 4 / 2**20, 2),
        "samples_per_ray": round(fit["samples_per_ray"], 1),
        "train_views": len(train_names), "holdout_views": len(held_names),
        "holdout_views_evaluated": len(rows),
        "holdout_psnr_db": float(np.mean([r["psnr_db"] for r in rows])) if rows else None,
        "holdout_ssim": float(np.mean([r["ssim"] for r in rows])) if rows else None,
        "train_psnr_db": float(np.mean([r["psnr_db"] for r in train_rows])) if train_rows else None,
        "holdout": rows, "eval_seconds": round(eval_seconds, 2),
        "decisions": trainer.decisions, "nonfinite_steps": trainer.events["nonfinite_steps"],
        "device": str(device),
        "kernels": kernels_status() if device.type == "cpu" else "pure torch on " + device.type,
    }
    if isinstance(model, GridField):
        figures.update({"resolution": list(model.res), "sh_degree": model.sh_degree,
                        "occupied_fraction": round(float(model.occupancy.float().mean()), 4),
                        "capacity": trainer.capacity, "seen_cells": trainer.seen_info, "geometry": model.kind})
    if model.kind == "sdf":
        figures.update({"sdf_beta_voxels": round(float(model.log_beta.detach().exp()), 4),
                        "sdf_eikonal_term": round(trainer.eikonal_term, 5)})
    if rows:
        train_db = f"{figures['train_psnr_db']:.2f} dB" if figures["train_psnr_db"] is not None else "not rendered"
        ctx.log(f"[nerf] held-out PSNR {figures['holdout_psnr_db']:.2f} dB, SSIM {figures['holdout_ssim']:.3f} "
                f"({len(rows)} views); training views {train_db}")
    return figures
