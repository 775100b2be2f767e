"""Stage `sfm`: photos -> COLMAP sparse model (intrinsics, poses, points) with pycolmap on the CPU.

Artifacts in OUT/sfm/:
  images/          the photos as SfM saw them: EXIF orientation applied, 8-bit RGB, downscaled to
                   ``max_image_side``. Every later stage reads these, never the originals, so there
                   is one orientation convention in the whole pipeline (upright pixels).
  masks/           per-photo masks (255 = object) from alpha channels or the input masks/ folder
  valid/           per-photo valid-pixel masks (255 = a real pixel), from an alpha channel that marks
                   the region an earlier undistortion filled; the rest is padding no stage may learn from
  database.db      COLMAP database (features, matches)
  sparse/0/        COLMAP model (binary): open it in the COLMAP GUI with this images/ folder
  photos.json      per-photo ingest record: original name, size, scale factor, camera group, issues

Convention choice: we apply EXIF orientation ourselves (PIL ``exif_transpose``) and hand COLMAP
upright pixels; COLMAP itself ignores the orientation tag while cv2.imread would apply it.

The package: ingest.py (the photo folder), features.py (camera groups, SIFT), mapping.py (matching,
mapping, principal point, geometry checks), refine.py (keypoints aligned along each track, outliers
dropped, bundle adjustment again), known_poses.py (--poses); run() below ties them together.
"""
from __future__ import annotations

import json
import math
import shutil
import time

import numpy as np
from tqdm import tqdm

from stages.base import StageContext, StageError

from .features import camera_groups, sift_extraction_options, prior_params, choose_feature_images, renumber_images_by_name
from .ingest import (IMAGE_EXTENSIONS, MAX_PIXELS, alpha_is_valid_region, content_hash, ingest, ingest_photo,  # noqa: F401
                     key_extra, list_photos)
from .known_poses import known_pose_model
from .mapping import run_mapping, run_matching, refine_principal_point_last, deterministic_threads, scene_geometry
from .refine import refine_model

NAME = "sfm"
VERSION = 9
REQUIRES: tuple = ()
SECTION = "sfm"


def run(ctx: StageContext) -> dict:
    import pycolmap

    cfg = ctx.config
    pycolmap.set_random_seed(cfg.seed)
    pycolmap.logging.minloglevel = 1  # COLMAP's per-image INFO lines drown the progress bars
    timings = {}
    t = time.perf_counter()
    kept, skipped = ingest(ctx)
    timings["ingest"] = time.perf_counter() - t
    image_dir = ctx.out_dir / "images"
    db_path = ctx.out_dir / "database.db"
    sparse_dir = ctx.out_dir / "sparse"
    sparse_dir.mkdir()
    notes = []
    n_valid_region = sum(k["alpha_valid_region"] for k in kept)
    if n_valid_region:
        notes.append(f"the alpha channel of {n_valid_region} photos is opaque along the image border: taken as the "
                     "region of valid pixels (as undistortion writes it), not as an object mask")
    # features are found at a peak threshold low enough for this photo set, on contrast-normalised copies
    # (deleted after extraction) where the photos are too dark or flat; every later stage reads the photos
    t = time.perf_counter()
    names = [k["name"] for k in kept]
    feature_dir, peak_threshold, threshold_info = choose_feature_images(image_dir, names, ctx.out_dir / "_feature_images",
                                                                        cfg)
    timings["feature_images"] = time.perf_counter() - t
    pose_verification = None
    retrieval: dict = {}
    refinement = None
    if ctx.run.poses:
        t = time.perf_counter()
        rec, matcher, pose_verification = known_pose_model(ctx, kept, db_path, image_dir, sparse_dir, feature_dir,
                                                            peak_threshold)
        timings["features_matching_triangulation"] = time.perf_counter() - t
        models_found = 1
        pose_source = "given"
    else:
        t = time.perf_counter()
        groups = camera_groups(kept, cfg.share_intrinsics)
        for gname, members in groups.items():
            ropts = pycolmap.ImageReaderOptions()
            ropts.camera_model = cfg.camera_model
            ropts.camera_params = prior_params(cfg.camera_model, members[0])
            pycolmap.extract_features(str(db_path), str(feature_dir), image_names=[m["name"] for m in members],
                                      camera_mode=pycolmap.CameraMode.SINGLE if cfg.share_intrinsics
                                      else pycolmap.CameraMode.PER_IMAGE,
                                      reader_options=ropts, extraction_options=sift_extraction_options(cfg, peak_threshold),
                                      device=pycolmap.Device.cpu)
        renumber_images_by_name(db_path)
        timings["features"] = time.perf_counter() - t
        db = pycolmap.Database.open(str(db_path))
        n_kp = {im.name: db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()}
        db.close()
        t = time.perf_counter()
        matcher, retrieval = run_matching(db_path, len(kept), cfg, from_video=any(k.get("video") for k in kept))
        db = pycolmap.Database.open(str(db_path))
        n_pairs = db.num_verified_image_pairs()
        db.close()
        timings["matching"] = time.perf_counter() - t
        median_kp = float(np.median(list(n_kp.values()))) if n_kp else 0.0
        few = (f" The photos have few features (median {median_kp:.0f} per photo): the surfaces look "
               "textureless." if median_kp < 500 else "")
        if n_pairs == 0:
            raise StageError(
                f"SfM found no image pairs with enough matching features among {len(kept)} photos "
                f"(median {median_kp:.0f} SIFT features per photo). The surfaces look textureless or the "
                "photos do not overlap. Try: more overlap between neighbouring photos (60-80 %), a "
                "textured background or markers beside the object, matte spray on shiny parts, or give "
                "known camera poses with --poses.")
        t = time.perf_counter()
        models = run_mapping(db_path, image_dir, sparse_dir, cfg)
        timings["mapping"] = time.perf_counter() - t
        models_found = len(models)
        if not models:
            raise StageError(
                f"SfM could not build a model from {len(kept)} photos ({n_pairs} matched pairs, median "
                f"{median_kp:.0f} features per photo).{few} Try: more overlap and baseline between photos, a "
                "textured background, or known poses with --poses.")
        best_id = max(models, key=lambda i: models[i].num_reg_images())
        rec = models[best_id]
        refinement = refine_model(rec, image_dir, cfg, deterministic_threads(cfg),
                                  progress=lambda it: tqdm(it, desc="[sfm] refining keypoints", unit="photo",
                                                           leave=False))
        timings["refinement"] = refinement["seconds"]
        timings["principal_point_ba"] = refine_principal_point_last(rec, cfg, notes)
        if models_found > 1:
            sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
            notes.append(f"{models_found} separate models found (sizes {sizes}); kept the largest. "
                         "The photos may show unrelated scenes or have a gap in overlap.")
            ctx.log(f"[sfm] warning: {notes[-1]}")
        # keep exactly one model, as sparse/0
        shutil.rmtree(sparse_dir)
        (sparse_dir / "0").mkdir(parents=True)
        rec.write(str(sparse_dir / "0"))
        pose_source = "sfm"
    shutil.rmtree(ctx.out_dir / "_feature_images", ignore_errors=True)
    db = pycolmap.Database.open(str(db_path))
    keypoints = {im.name: db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()}
    db.close()
    counts = list(keypoints.values()) or [0]
    features_per_photo = {"median": float(np.median(counts)), "min": int(np.min(counts)),
                          "min_photo": min(keypoints, key=keypoints.get) if keypoints else None,
                          **threshold_info}
    ctx.log(f"[sfm] features per photo: median {features_per_photo['median']:.0f}, min {features_per_photo['min']} "
            f"(SIFT peak threshold {peak_threshold:.5f}"
                + (", on contrast-normalised copies)" if threshold_info["contrast_normalised"] else ")"))
    registered = {rec.image(i).name for i in rec.reg_image_ids()}
    unregistered = [k["source"] for k in kept if k["name"] not in registered]
    n_reg = len(registered)
    pts = np.array([p.xyz for p in rec.points3D.values()]) if rec.num_points3D() else np.zeros((0, 3))
    centres = np.array([rec.image(i).projection_center() for i in rec.reg_image_ids()])
    geometry = scene_geometry(centres, pts)
    if pose_source == "sfm" and n_reg >= 2 and len(pts) < max(50, 5 * n_reg):
        # COLMAP's answer to a camera turning in place: a few images "registered" around almost no points
        raise StageError(
            f"SfM registered {n_reg} of {len(kept)} photos but triangulated only {len(pts)} points: the photos "
            "have too little baseline (the camera rotated in place or barely moved) or too little overlap, so "
            "depth cannot be recovered. Take the photos while walking around the object, moving the camera by "
            "at least a tenth of its distance between neighbouring shots, or give known poses with --poses.")
    if geometry["baseline_ratio"] is not None and geometry["baseline_ratio"] < cfg.min_baseline_ratio:
        raise StageError(
            f"the camera centres span only {100 * geometry['baseline_ratio']:.2f} % of the distance to the scene "
            f"({n_reg} registered photos): the camera rotated in place (or barely moved), so depth cannot be "
            "triangulated and any mesh would be wrong. Take the photos while walking around the object, "
            "moving the camera by at least a tenth of its distance between neighbouring shots.")
    if geometry["planar_ratio"] is not None and geometry["planar_ratio"] < cfg.planar_thickness_ratio:
        notes.append(f"degenerate geometry: the sparse points lie on one plane (thickness "
                     f"{100 * geometry['planar_ratio']:.2f} % of their extent); the focal length and the "
                     "scene's depth are weakly constrained: check the result, or give known poses with --poses.")
        ctx.log(f"[sfm] warning: {notes[-1]}")
    if n_reg < max(3, math.ceil(cfg.min_registered_fraction * len(kept))):
        raise StageError(
            f"SfM registered only {n_reg} of {len(kept)} photos (unregistered: "
            f"{', '.join(unregistered[:10])}{'...' if len(unregistered) > 10 else ''}). Try: more overlap "
            "between photos, fewer blurred photos, or known poses with --poses.")
    if unregistered:
        ctx.log(f"[sfm] warning: {len(unregistered)} photos not registered: {', '.join(unregistered)}")
    (ctx.out_dir / "photos.json").write_text(json.dumps({"kept": kept, "skipped": skipped}, indent=2, default=str))
    cams = {cid: c for cid, c in rec.cameras.items()}
    return {
        "images_total": len(kept) + len(skipped),
        "images_usable": len(kept),
        "images_registered": n_reg,
        "unregistered": unregistered,
        "skipped": skipped,
        "features_per_photo": features_per_photo,
        "pose_verified_matches": pose_verification,
        "reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "points": int(rec.num_points3D()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "cameras": [{"model": c.model_name, "width": c.width, "height": c.height,
                     "params": [float(p) for p in c.params]} for c in cams.values()],
        "models_found": models_found,
        "refinement": refinement,
        "matcher": matcher,
        "retrieval": retrieval,
        "mapper": cfg.mapper if pose_source == "sfm" else "triangulation of given poses",
        "pose_source": pose_source,
        "points_bounds": [pts.min(0).tolist(), pts.max(0).tolist()] if len(pts) else None,
        "baseline_ratio": geometry["baseline_ratio"], "planar_ratio": geometry["planar_ratio"],
        "notes": notes,
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    }
