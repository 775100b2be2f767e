"""Stage `mvs`: multi-view stereo before the field. Every view's depth from the photos alone (a plane
sweep over the object box, normalised cross-correlation with its nearest views), kept where another
view confirms it. The field starts from these depths and is supervised by them; the depth stage
fuses them where no field was trained.

Artifacts in OUT/mvs/:
  <name>.npz      z_depth (H,W) float32 camera z in normalised units, 0 where the photos do not agree
                  or no other view confirms; photometric_score (H,W) float32 the winning NCC (-1: not
                  judged); confidence (H,W) float32 the score clipped to [0, 1]; rgb (H,W,3) uint8 the
                  photo at the working size
  preview/<name>.png   colour-mapped depth | score, for people
  views.json      the working size and scale, whether it swept (``mvs.sweep``: not on a capture with
                  masks, by default); per view: name, split, K, texture threshold, sources, why pixels
                  were dropped, valid fraction

Steps: sweep.py (one view), then the confirmation across views (vision.stereo.consistent_views).
Every photo is a neighbour of every view by default, as every photo serves SfM; with
``mvs.holdout_photos`` off a training view is matched and confirmed against training views only.
"""
from __future__ import annotations

import json

import numpy as np

from stages.base import StageContext, StageError

from .sweep import sweep_view

NAME = "mvs"
VERSION = 1
REQUIRES = ("rays",)
SECTION = "mvs"


def run(ctx: StageContext) -> dict:
    import time

    import cv2
    from tqdm import tqdm

    from stages.rays.bundle import WorkingPhotos
    from stages.rays.split import read_split
    from vision import stereo
    from vision.depth_maps import colourise, valid_depth

    cfg = ctx.config
    rays_dir = ctx.inputs["rays"]
    train, held = read_split(rays_dir)
    names = train + held
    if not names:
        raise StageError("the rays stage has no views; rerun rays")
    photos = WorkingPhotos(rays_dir, names, cfg.max_pixels_across_box)
    work, by_name = photos.work, photos.by_name
    if photos.scale < 1.0:
        ctx.log(f"[mvs] depth maps at {100 * photos.scale:.0f} % of the photos' size ({work[0]['width']}x"
                f"{work[0]['height']}): finer than the box's longest side / {cfg.max_pixels_across_box} is more "
                "than fusion resolves")
    min_std = [stereo.textured_threshold(g, cfg.texture_noise_factor) for g in photos.grays]
    has_masks = bool(json.loads((rays_dir / "scene.json").read_text()).get("has_masks"))
    if cfg.sweep == "auto" and has_masks:
        rows = [{"name": n, "split": "train" if i < len(train) else "holdout", "width": w["width"],
                 "height": w["height"], "K": w["K"], "texture_min_std": float(m)}
                for i, (n, w, m) in enumerate(zip(names, work, min_std))]
        (ctx.out_dir / "views.json").write_text(json.dumps(
            {"working_scale": photos.scale, "size": [work[0]["width"], work[0]["height"]], "swept": False,
             "views": rows}, indent=1))
        ctx.log("[mvs] object masks: no sweep (the masked field uses none of it; mvs.sweep=always sweeps anyway)")
        return {"views": len(names), "swept": False, "working_scale": round(photos.scale, 4),
                "size": [work[0]["width"], work[0]["height"]],
                "texture_min_std_median": round(float(np.median(min_std)), 5)}
    everyone = list(range(len(names)))
    training = list(range(len(train)))

    def pool(i: int) -> list[int]:
        """The views view i is matched and confirmed against (itself included)."""
        return training if (held and i < len(train) and not cfg.holdout_photos) else everyone

    t0 = time.perf_counter()
    depths, scores, rows = [], [], []
    for i in tqdm(everyone, unit="view", leave=False, desc="[mvs] plane sweep"):
        p = pool(i)
        z, score, figures = sweep_view(cfg, p.index(i), [photos.grays[j] for j in p], [work[j] for j in p],
                                       photos.aabb, photos.centre, min_std[i])
        figures["source_views"] = [names[p[j]] for j in figures.pop("source_index")]
        _, _, real, mask = photos.photos[i]
        ok, dropped = valid_depth(z, np.ones_like(z), 0.0, by_name[names[i]]["near_far"][1], mask, real)
        dropped["no_photo_agreement"] = dropped.pop("not_positive")
        dropped.pop("low_opacity")
        depths.append(np.where(ok, z, 0.0).astype(np.float32))
        scores.append(score.astype(np.float32))
        rows.append({"name": names[i], "split": "train" if i < len(train) else "holdout",
                     "width": work[i]["width"], "height": work[i]["height"], "K": work[i]["K"],
                     "texture_min_std": float(min_std[i]), "dropped": dropped, **figures})
    sweep_s = time.perf_counter() - t0

    # depths no other view confirms are dropped (the forward-backward check of COLMAP's fusion)
    n_unconfirmed = 0
    if cfg.consistency_min_views > 0 and len(names) > 1:
        Ks = [np.asarray(w["K"], np.float64) for w in work]
        c2ws = [np.asarray(by_name[n]["c2w"], np.float64) for n in names]
        f_mean = float(np.mean([np.sqrt(k[0, 0] * k[1, 1]) for k in Ks]))
        confirmed = []
        for i in everyone:
            p = pool(i)
            agree = stereo.consistent_views([depths[j] for j in p], [Ks[j] for j in p], [c2ws[j] for j in p],
                                            p.index(i), cfg.consistency_reprojection_px,
                                            cfg.consistency_depth_px / f_mean)
            confirmed.append(agree >= cfg.consistency_min_views)
        for i in everyone:
            lost = (depths[i] > 0) & ~confirmed[i]
            rows[i]["dropped"]["unconfirmed_by_other_views"] = int(lost.sum())
            n_unconfirmed += int(lost.sum())
            depths[i] = np.where(confirmed[i], depths[i], 0.0).astype(np.float32)

    (ctx.out_dir / "preview").mkdir()
    total_valid = total_px = 0
    for i, name in enumerate(names):
        ok = depths[i] > 0
        np.savez_compressed(ctx.out_dir / f"{name}.npz", z_depth=depths[i], photometric_score=scores[i],
                            confidence=np.clip(scores[i], 0.0, 1.0).astype(np.float32), rgb=photos.photos[i][0])
        preview = np.concatenate([colourise(depths[i], ok), colourise(scores[i], scores[i] > stereo.NO_SCORE, 0.0, 1.0)], 1)
        cv2.imwrite(str(ctx.out_dir / "preview" / f"{name}.png"), preview)
        rows[i]["valid_fraction"] = round(int(ok.sum()) / ok.size, 4)
        total_valid, total_px = total_valid + int(ok.sum()), total_px + ok.size
        if not ok.any():
            ctx.log(f"[mvs] warning: view {name}: the photos agree on no depth ({rows[i]['dropped']})")
    (ctx.out_dir / "views.json").write_text(json.dumps(
        {"working_scale": photos.scale, "size": [work[0]["width"], work[0]["height"]], "swept": True,
         "holdout_photos": cfg.holdout_photos, "views": rows}, indent=1))
    valid = total_valid / max(total_px, 1)
    ctx.log(f"[mvs] {len(names)} views swept in {sweep_s:.1f} s: {100 * valid:.1f} % of pixels with a depth the "
            f"photos agree on; {n_unconfirmed} dropped as confirmed by fewer than {cfg.consistency_min_views} "
            "other views")
    return {"views": len(names), "swept": True, "valid_fraction": round(valid, 4), "sweep_seconds": round(sweep_s, 2),
            "working_scale": round(photos.scale, 4), "size": [work[0]["width"], work[0]["height"]],
            "dropped_unconfirmed": n_unconfirmed, "holdout_photos": cfg.holdout_photos,
            "texture_min_std_median": round(float(np.median(min_std)), 5),
            "empty_views": [r["name"] for r in rows if r["valid_fraction"] == 0]}
