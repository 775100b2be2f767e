"""How right is the depth prior that nerf-ds supervises with? (issue 37: why the nerf-ds row loses.)

    python -m bench.depth_prior_error            # writes bench/depth_prior.json, prints the table
    python -m bench.depth_prior_error --train SCENE [STEPS [VARIANT ...]]   # the field without / with each prior

For each robovision suite capture, the rays stage as the suite's field rows run it (true cameras,
rays.downscale=4), then every supervised ray of rays/depth_prior.npz carried to its point (origin + t
times its direction, in the true cameras' metric frame) and measured against the reference cloud: its
distance to the nearest reference point, in % of the reference's diagonal, split by where the depth came
from (the box's photo-consistent points, the SfM points). A prior whose points are off the object
teaches the field the wrong surface.
"""
from __future__ import annotations

import json
import time

import numpy as np

from bench.registry import BENCH, NERF_ON_SUITE, SCENES, SUITE_SCENES, WORK
from bench.run import prepare_scene
from pipeline.config import load_config
from pipeline.evaluate import load_geometry
from pipeline.runner import RunInputs, reconstruct

SOURCES = {0: "photo-consistent", 1: "sfm"}


def prior_errors(rays_dir, reference: np.ndarray) -> dict:
    from scipy.spatial import cKDTree

    prior = np.load(rays_dir / "depth_prior.npz")
    scene = json.loads((rays_dir / "scene.json").read_text())
    o = np.load(rays_dir / "rays_o.npy", mmap_mode="r")
    d = np.load(rays_dir / "rays_d.npy", mmap_mode="r")
    idx, t, src = prior["ray_index"], prior["t"].astype(np.float64), prior["source"]
    p_norm = np.asarray(o[idx], np.float64) + t[:, None] * np.asarray(d[idx], np.float64)
    world_from_norm = np.asarray(scene["world_from_norm"], np.float64)
    p = p_norm @ world_from_norm[:3, :3].T + world_from_norm[:3, 3]
    diag = float(np.linalg.norm(np.ptp(reference, axis=0)))
    dist = cKDTree(reference).query(p, workers=-1)[0] / diag
    out = {"rays": int(len(idx)), "reference_diagonal_m": diag}
    for s, name in [(None, "all"), *SOURCES.items()]:
        m = np.ones(len(dist), bool) if s is None else src == s
        if not m.any():
            out[name] = {"rays": 0}
            continue
        e = dist[m]
        out[name] = {"rays": int(m.sum()), "median_pct": round(100 * float(np.median(e)), 3),
                     "p90_pct": round(100 * float(np.percentile(e, 90)), 3),
                     "within_1pct": round(float((e <= 0.01).mean()), 3),
                     "beyond_5pct": round(float((e > 0.05).mean()), 3)}
    return out


DEFAULTS = ["nerf.background=auto", "nerf.depth_weight=0.01", "nerf.depth_prior_sources=auto",
            "nerf.seed_from_depths=true", "depth.merge_mvs=auto", "depth.unjudged_depths=auto"]
"""Undoes NERF_ON_SUITE's pins of the field as it was: the product's defaults at the field rows' size."""
TRAIN_VARIANTS = {"none": [], "all": ["nerf.depth_weight=0.1"],
                  "sfm": ["nerf.depth_weight=0.1", "nerf.depth_prior_sources=sfm"],
                  "photo-consistent": ["nerf.depth_weight=0.1", "nerf.depth_prior_sources=photo-consistent"],
                  "sfm, weight 0.01": ["nerf.depth_weight=0.01", "nerf.depth_prior_sources=sfm"],
                  "sfm, weight 0.001": ["nerf.depth_weight=0.001", "nerf.depth_prior_sources=sfm"],
                  "all, weight 0.001": ["nerf.depth_weight=0.001"],
                  "all, weight 0.0003": ["nerf.depth_weight=0.0003"],
                  "all, weight 0.003": ["nerf.depth_weight=0.003"],
                  "mvs, weight 0.001": ["nerf.depth_weight=0.001", "nerf.depth_prior_sources=mvs"],
                  "mvs, weight 0.003": ["nerf.depth_weight=0.003", "nerf.depth_prior_sources=mvs"],
                  "mvs, weight 0.01": ["nerf.depth_weight=0.01", "nerf.depth_prior_sources=mvs"],
                  "mvs+sfm, weight 0.001": ["nerf.depth_weight=0.001", "nerf.depth_prior_sources=mvs+sfm"],
                  "mvs seeded": ["nerf.seed_from_depths=true", "nerf.depth_prior_sources=mvs"],
                  "mvs seeded, weight 0.001": ["nerf.seed_from_depths=true", "nerf.depth_weight=0.001",
                                               "nerf.depth_prior_sources=mvs"],
                  "mvs seeded, weight 0.01": ["nerf.seed_from_depths=true", "nerf.depth_weight=0.01",
                                              "nerf.depth_prior_sources=mvs"],
                  "mvs seeded, weight 0.001, merged": ["nerf.seed_from_depths=true", "nerf.depth_weight=0.001",
                                                       "nerf.depth_prior_sources=mvs", "depth.merge_mvs=score"],
                  "mvs seeded, weight 0.01, merged": ["nerf.seed_from_depths=true", "nerf.depth_weight=0.01",
                                                      "nerf.depth_prior_sources=mvs", "depth.merge_mvs=score"],
                  "mvs seeded, weight 0.01, merged, judged only": [
                      "nerf.seed_from_depths=true", "nerf.depth_weight=0.01", "nerf.depth_prior_sources=mvs",
                      "depth.merge_mvs=score", "depth.unjudged_depths=drop"],
                  "mvs seeded, weight 0.01, merged, judged only, confirmed": [
                      "nerf.seed_from_depths=true", "nerf.depth_weight=0.01", "nerf.depth_prior_sources=mvs",
                      "depth.merge_mvs=score", "depth.unjudged_depths=drop", "depth.consistency_min_views=1"],
                  "mvs seeded, weight 0.01, judged only": [
                      "nerf.seed_from_depths=true", "nerf.depth_weight=0.01", "nerf.depth_prior_sources=mvs",
                      "depth.unjudged_depths=drop"],
                  "mvs seeded, weight 0.01, merged, outside grid": [
                      "nerf.seed_from_depths=true", "nerf.depth_weight=0.01", "nerf.depth_prior_sources=mvs",
                      "depth.merge_mvs=score", "nerf.background=grid"],
                  "mvs seeded, weight 0.01, merged, judged only, outside grid": [
                      "nerf.seed_from_depths=true", "nerf.depth_weight=0.01", "nerf.depth_prior_sources=mvs",
                      "depth.merge_mvs=score", "depth.unjudged_depths=drop", "nerf.background=grid"],
                  "mvs seeded, weight 0.01, judged only, outside grid": [
                      "nerf.seed_from_depths=true", "nerf.depth_weight=0.01", "nerf.depth_prior_sources=mvs",
                      "depth.unjudged_depths=drop", "nerf.background=grid"],
                  "defaults": DEFAULTS,
                  "defaults, merged by score": DEFAULTS + ["depth.merge_mvs=score"],
                  "defaults, training views only": DEFAULTS + ["depth.include_holdout=never"],
                  "defaults, fill anywhere": DEFAULTS + ["depth.fill_radius_px=-1"],
                  "defaults, fill radius 4": DEFAULTS + ["depth.fill_radius_px=4"],
                  "defaults, fill radius 8": DEFAULTS + ["depth.fill_radius_px=8"],
                  "defaults, outside grid 32": DEFAULTS + ["nerf.outside_resolution=32"],
                  "defaults, outside grid 16": DEFAULTS + ["nerf.outside_resolution=16"],
                  "mvs alone, no field": ["nerf.model=none", "depth.source=sweep"],
                  "mvs alone, no field, full size": ["nerf.model=none", "depth.source=sweep", "rays.downscale=1"],
                  "mvs seeded, weight 0.001, full size": ["nerf.seed_from_depths=true", "nerf.depth_weight=0.001",
                                                          "nerf.depth_prior_sources=mvs", "rays.downscale=1",
                                                          "nerf.train_downscale=4"]}


def train(name: str, steps: int, variants: list[str] | None = None) -> dict:
    """The suite's nerf row on one capture, on a step schedule (the same steps for each variant, so that
    a cheaper or dearer step does not decide), without a prior and with each of its sources."""
    import shutil

    scene = SCENES[name]
    prep = prepare_scene(scene)
    base = WORK / name / "prior-study"
    path = BENCH / "depth_prior.json"
    out = json.loads(path.read_text()) if path.exists() else {}
    earlier = out.get("train", {}).get(name, {})
    rows = dict(earlier.get("rows", {})) if earlier.get("steps") == steps else {}
    for variant, sets in TRAIN_VARIANTS.items():
        if variants and variant not in variants:
            continue
        ws = WORK / name / f"prior-study-{variant}"
        shutil.rmtree(ws, ignore_errors=True)
        ws.mkdir(parents=True)
        for stage in ("sfm", "rays"):
            shutil.copytree(base / stage, ws / stage)
        cfg = load_config("balanced", overrides=list(scene.overrides) + NERF_ON_SUITE + sets + [
            f"nerf.max_steps={steps}", "nerf.schedule=steps", "nerf.time_budget_s=100000", "nerf.early_stop_after=1.0"])
        t0 = time.perf_counter()
        report = reconstruct(RunInputs(image_dir=prep["image_dir"], poses=prep["poses"], truth=prep["poses"],
                                       truth_mesh=prep["truth_mesh"]), ws, cfg, log=lambda s: None)
        n, e = report["nerf"], report["mesh"]["error"]
        rows[variant] = {"steps": n.get("steps"), "train_seconds": n.get("train_seconds"),
                         "psnr_heldout_db": n.get("holdout_psnr_db"), "psnr_train_db": n.get("train_psnr_db"),
                         "chamfer_pct": round(100 * e["chamfer_rel_diagonal"], 3), "fscore": round(e["fscore"], 4),
                         "seconds": round(time.perf_counter() - t0, 1)}
        print(f"{name} {variant}: {rows[variant]}", flush=True)
    out.setdefault("train", {})[name] = {"steps": steps, "measured": time.strftime("%Y-%m-%d %H:%M:%S"), "rows": rows}
    path.write_text(json.dumps(out, indent=1))
    return rows


def main(argv=None) -> int:
    import sys

    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--train":
        train(argv[1], int(argv[2]) if len(argv) > 2 else 500, argv[3:] or None)
        return 0
    rows = {}
    for name in SUITE_SCENES:
        scene = SCENES[name]
        prep = prepare_scene(scene)
        ws = WORK / name / "prior-study"
        t0 = time.perf_counter()
        reconstruct(RunInputs(image_dir=prep["image_dir"], poses=prep["poses"]), ws,
                    load_config("balanced", overrides=list(scene.overrides) + NERF_ON_SUITE), until="rays",
                    log=lambda s: None)
        reference, _ = load_geometry(prep["truth_mesh"])
        rows[name] = {**prior_errors(ws / "rays", reference), "seconds": round(time.perf_counter() - t0, 1)}
        r = rows[name]
        print(f"{name}: {r['rays']} rays; " + "; ".join(
            f"{k} {r[k]['rays']} (median {r[k].get('median_pct')} %, within 1 % {r[k].get('within_1pct')}, "
            f"beyond 5 % {r[k].get('beyond_5pct')})" for k in ("photo-consistent", "sfm")), flush=True)
    path = BENCH / "depth_prior.json"
    out = json.loads(path.read_text()) if path.exists() else {}
    out.update({"measured": time.strftime("%Y-%m-%d %H:%M:%S"), "config": "balanced + " + " ".join(NERF_ON_SUITE),
                "captures": rows})
    path.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
