"""Stage `rays`: undistorted pinhole views, the normalised scene frame, and one ray per pixel.

Artifacts in OUT/rays/:
  images/<name>.png   undistorted (and optionally downscaled) RGB views
  masks/<name>.png    the same for masks: the user's, or made here (``rays.mask_source: auto``)
  rays.json           where the masks came from (user | auto | none), per photo what the automatic
                      masking did (seeds, GrabCut's share, agreement with the visual hull, why dropped)
  rays_o.npy, rays_d.npy  (N,3) float32 origins and unit directions in the normalised frame (the depth
                      stage reads them; training makes the same rays from cameras.json per batch)
  rgb.npy (N,3) uint8, mask.npy (N,) uint8 (255 = object, or everywhere when there are no masks)
  valid.npy (N,) uint8  255 on real pixels, 0 on padding (undistortion had no source pixel, or the
                      photo's alpha marked it): later stages neither learn from, score nor fuse it
                      memory-mapped .npy, rays of view k at [offset_k, offset_k + W_k*H_k), row-major
  cameras.json        per view: name, width, height, K, c2w (normalised frame, OpenCV), near_far, offset
  scene.json          norm_from_world / world_from_norm (4x4, float64), object box (both frames),
                      how the box and near/far were chosen
  points.npy          sparse points in the normalised frame (for later stages and plots)
  split.json          training and held-out view names (``rays.holdout_every`` or --holdout)

The normalised frame is x_norm = scale * (x_world - centre): no rotation, so "up" stays where SfM put
it, and every output can go back with ``world_from_norm``.
"""
from __future__ import annotations

import json

import numpy as np

from stages.base import StageContext, StageError
from vision.geometry import pixel_centers, pixels_to_rays

from .box import normalisation, object_box, transform_c2w
from .prior import depth_prior
from .split import holdout_split, read_holdout_file
from .undistort import read_image, remap_valid, undistort_maps

NAME = "rays"
VERSION = 5
REQUIRES = ("sfm",)
SECTION = "rays"


def key_extra(run) -> dict:
    holdout = getattr(run, "holdout", None)
    return {"holdout": read_holdout_file(holdout)} if holdout else {}


def run(ctx: StageContext) -> dict:
    import cv2
    import pycolmap
    from tqdm import tqdm

    cfg = ctx.config
    sfm = ctx.inputs["sfm"]
    rec = pycolmap.Reconstruction(str(sfm / "sparse" / "0"))
    image_ids = sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name)
    if not image_ids:
        raise StageError("the SfM model has no registered images; rerun sfm")
    listed = read_holdout_file(ctx.run.holdout) if getattr(ctx.run, "holdout", None) else None
    train_names, held_names = holdout_split([rec.image(i).name for i in image_ids], cfg.holdout_every, listed)
    uopts = pycolmap.UndistortCameraOptions()
    out_img = ctx.out_dir / "images"
    out_img.mkdir()
    has_masks = (sfm / "masks").is_dir() and cfg.mask_source != "none"

    # 1. undistort every view (world frame, float64 cameras)
    views = []
    pinholes = {}
    for iid in tqdm(image_ids, desc="[rays] undistorting", unit="view", leave=False):
        image = rec.image(iid)
        cam = rec.camera(image.camera_id)
        if image.camera_id not in pinholes:
            if cam.model_name in ("PINHOLE", "SIMPLE_PINHOLE"):
                pinholes[image.camera_id] = (cam, None)
            else:
                pin = pycolmap.undistort_camera(uopts, cam)
                pinholes[image.camera_id] = (pin, undistort_maps(cam, pin))
        pin, maps = pinholes[image.camera_id]
        rgb = read_image(sfm / "images" / image.name, cv2.IMREAD_COLOR)
        vpath = sfm / "valid" / (image.name + ".png")
        valid = read_image(vpath, cv2.IMREAD_GRAYSCALE) if vpath.exists() else np.full(rgb.shape[:2], 255, np.uint8)
        if valid.shape != rgb.shape[:2]:
            raise StageError(f"{vpath} is {valid.shape[1]}x{valid.shape[0]} but its photo is "
                             f"{rgb.shape[1]}x{rgb.shape[0]}; rerun with --force sfm")
        valid = np.where(valid > 127, 255, 0).astype(np.uint8)
        mask = None
        mpath = sfm / "masks" / (image.name + ".png")
        if has_masks and mpath.exists():
            mask = read_image(mpath, cv2.IMREAD_GRAYSCALE)
        if maps is not None:
            rgb = cv2.remap(rgb, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            valid = remap_valid(valid, maps)
            if mask is not None:
                mask = cv2.remap(mask, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        K = np.asarray(pin.calibration_matrix(), dtype=np.float64)
        if cfg.downscale > 1:
            W, H = pin.width // cfg.downscale, pin.height // cfg.downscale
            sx, sy = W / pin.width, H / pin.height
            rgb = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA)
            # a downscaled pixel is real when all of its block is
            valid = np.where(cv2.resize(valid, (W, H), interpolation=cv2.INTER_AREA) == 255, 255, 0).astype(np.uint8)
            if mask is not None:
                mask = cv2.resize(mask, (W, H), interpolation=cv2.INTER_AREA)
            K = np.diag([sx, sy, 1.0]) @ K  # exact in the +0.5 pixel frame
        if mask is not None:
            # no photo behind a padding pixel, so no evidence of background there: the nerf stage must
            # not carve the cells it sees (and never trains on it)
            mask = np.where(valid == 0, 255, mask).astype(np.uint8)
        w2c = np.eye(4)
        w2c[:3, :4] = image.cam_from_world().matrix()
        pids = [p.point3D_id for p in image.points2D if p.has_point3D()]
        views.append({"name": image.name, "K": K, "c2w": np.linalg.inv(w2c), "rgb": rgb, "mask": mask,
                      "valid": valid, "point_ids": pids})

    # 2. the object box (masks' hull, else where the view cones meet and the photos agree), then the frame
    pts_all = {pid: p for pid, p in rec.points3D.items()}
    good = np.array([p.xyz for p in pts_all.values() if p.track.length() >= cfg.min_track_length]).reshape(-1, 3)
    lo, hi, box_source, box_info, notes = object_box(cfg, views, good, has_masks, ctx.log)
    consistent_points = box_info.pop("_points", None)
    mask_record = {"source": "user" if has_masks else "none"}
    if has_masks:
        mask_record["photos_with_mask"] = sum(v["mask"] is not None for v in views)
    elif (sfm / "masks").is_dir():
        mask_record["reason"] = "rays.mask_source=none: the photos' masks are ignored"
    if cfg.mask_source == "auto" and not has_masks:
        from .masks import auto_masks

        made, mask_record = auto_masks(cfg, views, lo, hi, consistent_points, ctx.log)
        if made is not None:
            has_masks = True
            for v, m in zip(views, made):
                # padding has no photo behind it: no evidence of background (as for the user's masks)
                v["mask"] = np.where(v["valid"] == 0, 255, m).astype(np.uint8)
            # the box is the masks' visual hull, as with the user's masks (the photo-consistent box
            # holds whatever the photos agree on: the ground around the object too)
            hull_box = object_box(cfg, views, good, True, ctx.log)
            if hull_box[2].startswith("visual hull"):
                lo, hi = hull_box[0], hull_box[1]
                box_source = "visual hull of the automatic masks"
                box_info = {**box_info, **hull_box[3]}
            notes += hull_box[4]
    if has_masks:
        (ctx.out_dir / "masks").mkdir()
    centre, scale, norm_from_world, half = normalisation(lo, hi, cfg.box_margin, cfg.scene_radius)
    world_from_norm = np.linalg.inv(norm_from_world)
    aabb_norm = np.stack([-half * scale, half * scale])

    # 3. near/far per view, in normalised units (ray distance along the optical axis)
    corners = np.array([[x, y, z] for x in aabb_norm[:, 0] for y in aabb_norm[:, 1] for z in aabb_norm[:, 2]])
    total = 0
    cams = []
    for v in views:
        v["c2w_norm"] = transform_c2w(norm_from_world, v["c2w"])
        w2c = np.linalg.inv(v["c2w_norm"])
        zc = corners @ w2c[:3, :3].T + w2c[:3, 3]
        box_near = max(float(zc[:, 2].min()), 1e-3)
        box_far = max(float(zc[:, 2].max()), box_near * 1.01)
        source = "object box"
        near, far = box_near, box_far
        if box_source == "sparse points" and v["point_ids"]:
            p = np.array([pts_all[i].xyz for i in v["point_ids"]]) * scale - scale * centre
            z = (p @ w2c[:3, :3].T + w2c[:3, 3])[:, 2]
            z = z[z > 0]
            if len(z) >= 10:
                near = float(np.percentile(z, cfg.near_far_percentile)) * (1 - cfg.near_far_margin)
                far = float(np.percentile(z, 100 - cfg.near_far_percentile)) * (1 + cfg.near_far_margin)
                near = max(near, 1e-3)
                source = "sparse points"
        H, W = v["rgb"].shape[:2]
        cams.append({"name": v["name"], "width": W, "height": H, "K": v["K"].tolist(),
                     "c2w": v["c2w_norm"].tolist(), "c2w_world": v["c2w"].tolist(),
                     "near_far": [near, far], "near_far_source": source, "offset": total,
                     "has_mask": v["mask"] is not None,
                     "valid_fraction": round(float(np.mean(v["valid"] > 0)), 6)})
        total += W * H

    # 4. the ray bundle, written view by view into memory-mapped arrays
    from numpy.lib.format import open_memmap

    rays_o = open_memmap(ctx.out_dir / "rays_o.npy", "w+", np.float32, (total, 3))
    rays_d = open_memmap(ctx.out_dir / "rays_d.npy", "w+", np.float32, (total, 3))
    rgb_all = open_memmap(ctx.out_dir / "rgb.npy", "w+", np.uint8, (total, 3))
    mask_all = open_memmap(ctx.out_dir / "mask.npy", "w+", np.uint8, (total,))
    valid_all = open_memmap(ctx.out_dir / "valid.npy", "w+", np.uint8, (total,))
    for v, c in tqdm(list(zip(views, cams)), desc="[rays] writing rays", unit="view", leave=False):
        H, W = v["rgb"].shape[:2]
        o, d = pixels_to_rays(pixel_centers(H, W), v["K"], v["c2w_norm"])
        sl = slice(c["offset"], c["offset"] + W * H)
        rays_o[sl] = o
        rays_d[sl] = d
        rgb_all[sl] = v["rgb"][..., ::-1].reshape(-1, 3)
        mask_all[sl] = 255 if v["mask"] is None else v["mask"].reshape(-1)
        valid_all[sl] = v["valid"].reshape(-1)
        cv2.imwrite(str(out_img / (v["name"] + ".png")), v["rgb"])
        if v["mask"] is not None:
            cv2.imwrite(str(ctx.out_dir / "masks" / (v["name"] + ".png")), v["mask"])
    for a in (rays_o, rays_d, rgb_all, mask_all, valid_all):
        a.flush()
    del rays_o, rays_d, rgb_all, mask_all, valid_all

    prior = depth_prior(views, cams, consistent_points, pts_all, cfg.min_track_length, norm_from_world, aabb_norm)
    np.savez(ctx.out_dir / "depth_prior.npz", **prior)
    pts_norm = (np.array([p.xyz for p in pts_all.values()]).reshape(-1, 3) - centre) * scale
    np.save(ctx.out_dir / "points.npy", pts_norm.astype(np.float32))
    scene = {
        "norm_from_world": norm_from_world.tolist(), "world_from_norm": world_from_norm.tolist(),
        "scale": scale, "centre_world": centre.tolist(),
        "aabb_norm": aabb_norm.tolist(), "aabb_world": [lo.tolist(), hi.tolist()],
        "box_source": box_source, "box": box_info, "has_masks": bool(has_masks),
        "mask_source": mask_record["source"], "rays": int(total),
        "views": len(cams),
        "notes": notes,
    }
    (ctx.out_dir / "scene.json").write_text(json.dumps(scene, indent=2))
    (ctx.out_dir / "cameras.json").write_text(json.dumps(cams, indent=1))
    (ctx.out_dir / "rays.json").write_text(json.dumps({"masks": mask_record}, indent=1))
    (ctx.out_dir / "split.json").write_text(json.dumps({"train": train_names, "holdout": held_names}, indent=1))
    nf = np.array([c["near_far"] for c in cams])
    for n in notes:
        ctx.log(f"[rays] note: {n}")
    return {
        "views": len(cams), "rays": int(total),
        "bundle_mb": round(total * (12 + 12 + 3 + 1 + 1) / 2**20, 1),
        "invalid_pixels": int(sum(int((v["valid"] == 0).sum()) for v in views)),
        "box_source": box_source, "box": box_info, "scale": scale,
        "aabb_world": [lo.tolist(), hi.tolist()],
        "near_range": [float(nf[:, 0].min()), float(nf[:, 0].max())],
        "far_range": [float(nf[:, 1].min()), float(nf[:, 1].max())],
        "has_masks": bool(has_masks), "mask_source": mask_record["source"], "notes": notes,
        "depth_prior_rays": int(len(prior["ray_index"])),
        "train_views": len(train_names), "holdout_views": len(held_names),
    }
