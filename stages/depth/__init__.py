"""Stage `depth`: volume-rendered depth, confidence, colour and normals for every training view,
then (by default) each depth moved along its ray to where the photos agree best, and (without masks)
the mvs stage's depth wherever it has one, the field's filling its small holes (``depth.merge_mvs``);
where no field was trained, the mvs stage's depths as they are.

Artifacts in OUT/depth/:
  <name>.npz      z_depth (H,W) float32, camera z in normalised units, 0 where there is no valid depth
                  (the one `fuse` integrates, merged with the mvs depth); z_depth_rendered (H,W) float32, the same before the
                  photometric refinement; photometric_score (H,W) float32, the winning NCC (-1: not
                  judged); ray_depth_median / ray_depth_expected (H,W) float32 ray distances;
                  confidence (H,W) float32 accumulated opacity; rgb (H,W,3) uint8; normals (H,W,3)
                  float16 (scene frame); z_depth_field (H,W) float32, with the mvs depths merged: the field's
                  own refined depth before the merge
  preview/<name>.png   colour-mapped depth | confidence, for people
  views.json      per view: name, valid pixel fraction, why pixels were dropped, refinement figures, the
                  fraction of its fused depths that are the mvs stage's

Open3D's TSDF compares camera z, not distance along the ray: z = t * (d . optical axis).
"""
from __future__ import annotations

import json

import numpy as np

from stages.base import StageContext

from vision.depth_maps import colourise

from .views import DepthViews
from .workers import ray_views

NAME = "depth"
VERSION = 7
REQUIRES = ("rays", "mvs", "nerf")
SECTION = "depth"


def held_out_evidence(out_dir, views: DepthViews, names: list[str], cfg) -> dict | None:
    """evidence.compare_on_held_out on this stage's held-out views: the field's own depths (before the
    merge) and the mvs stage's, from the files just written."""
    from .evidence import compare_on_held_out

    index = {n: i for i, n in enumerate(views.names)}
    held = [index[n] for n in names if n in views.held]
    train = [index[n] for n in views.names if n not in views.held]
    field_z, mvs_z = {}, {}
    for i in held:
        with np.load(out_dir / f"{views.names[i]}.npz") as f:
            if "z_depth_field" not in f.files:
                continue
            field_z[i] = f["z_depth_field"]
        with np.load(views.mvs_dir / f"{views.names[i]}.npz") as f:
            mvs_z[i] = f["z_depth"]
    if not field_z or not train:
        return None
    return compare_on_held_out(held, train, field_z, mvs_z, views.grays_t, views.work, views.centre, views.min_std, cfg)


def run(ctx: StageContext) -> dict:
    import cv2
    from tqdm import tqdm

    from vision import stereo

    cfg = ctx.config
    rays_dir, mvs_dir, nerf_dir = ctx.inputs["rays"], ctx.inputs["mvs"], ctx.inputs["nerf"]
    trained = json.loads((nerf_dir / "model.json").read_text()).get("kind") != "none"
    if cfg.source == "auto":
        import dataclasses

        cfg = dataclasses.replace(cfg, source="nerf" if trained else "sweep")
    args = (rays_dir, mvs_dir, nerf_dir, cfg, ctx.device, trained)
    views = DepthViews(*args)
    names, work, by_name, scale, model = views.names, views.work, views.by_name, views.scale, views.model
    if scale < 1.0:
        ctx.log(f"[depth] depth maps at {100 * scale:.0f} % of the photos' size ({work[0]['width']}x{work[0]['height']}), "
                "the mvs stage's size")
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
    if cfg.ray_workers > 0 and len(selected) > 1 and model is not None:
        results = ray_views(views, args, selected, min(cfg.ray_workers, len(selected)), ctx.log)
        if results is not None:
            ctx.log(f"[depth] {len(selected)} views on {min(cfg.ray_workers, len(selected))} Ray workers")
    if results is None:
        results = (views.compute(index) for index in selected)
    rows, depths, refine_s, refined, rejected, refinable = [], [], 0.0, 0, 0, 0
    for row, z_out, arrays, tally in tqdm(results, total=len(selected), unit="view", leave=False,
                                          desc=f"[depth] {'rendering' if model else 'the mvs depths'}"):
        refine_s += tally["refine_s"]
        refined, rejected, refinable = refined + tally["refined"], rejected + tally["rejected"], refinable + tally["refinable"]
        depths.append(z_out)
        np.savez_compressed(ctx.out_dir / f"{row['name']}.npz", z_depth=z_out, **arrays)
        rows.append(row)

    # from here on, the views that got a depth map
    names, work = [names[i] for i in selected], [work[i] for i in selected]
    # depths no other view confirms are dropped (the forward-backward check of COLMAP's fusion)
    n_consistent = 0
    min_views = cfg.consistency_min_views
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
    if model is not None and cfg.photometric_refine:
        report["refine_search"] = cfg.refine_search
        report["refined_fraction"] = round(refined / max(refinable, 1), 4)
        report["rejected_fraction"] = round(rejected / max(refinable, 1), 4)
        report["refine_seconds"] = round(refine_s, 2)
        ctx.log(f"[depth] photometric refinement: {100 * report['refined_fraction']:.1f} % of the depths moved to "
                f"where the photos agree, {100 * report['rejected_fraction']:.1f} % dropped as disagreeing "
                f"({refine_s:.1f} s)")
    report["consistency_min_views"] = min_views
    merge = cfg.merge_mvs if cfg.merge_mvs != "auto" else ("off" if views.has_masks else "fill")
    if not views.mvs_swept and merge != "off":
        ctx.log(f"[depth] warning: depth.merge_mvs is '{merge}' but the mvs stage swept no depth (mvs.sweep auto "
                "on a capture with masks): the field's depths alone; set mvs.sweep=always to merge")
        merge = "off"
    report["merge_mvs"] = merge if model is not None else "off"
    if model is not None and merge != "off":
        report["from_mvs_fraction"] = round(float(np.mean([r.get("from_mvs_fraction", 0.0) for r in rows])), 4)
        ctx.log(f"[depth] {100 * report['from_mvs_fraction']:.1f} % of the fused depths are the mvs stage's ("
                + ("the field's where the photos judge it better" if merge == "score" else
                   "the field fills none of their holes: depth.fill_radius_px 0" if cfg.fill_radius_px == 0 and
                   not views.has_masks else "the field fills their holes") + ")")
    if model is not None and report["merge_mvs"] != "off":
        evidence = held_out_evidence(ctx.out_dir, views, names, cfg)
        if evidence is not None:
            report["held_out_evidence"] = evidence
            ctx.log(f"[depth] on the {evidence['views']} held-out views, judged by the training photos: depths the "
                    f"photos confirm on {100 * evidence['confirmed_fraction_field']:.1f} % of the pixels from the field, "
                    f"{100 * evidence['confirmed_fraction_mvs']:.1f} % from the mvs stage; where both have one they "
                    f"agree within 2 px on {100 * (evidence['agree_fraction'] or 0):.0f} %")
    if selection is not None:
        report["view_selection"] = selection
    if min_views > 0:
        ctx.log(f"[depth] {n_consistent} depths dropped: fewer than {min_views} other views confirm them")
    return report
