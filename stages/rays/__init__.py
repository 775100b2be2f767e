"""Stage `rays`: undistorted pinhole views, the normalised scene frame, and one ray per pixel.

Artifacts in OUT/rays/:
  images/<name>.png   undistorted (and optionally downscaled) RGB views
  masks/<name>.png    the same for masks, when the photos had any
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

The normalised frame is x_norm = scale * (x_world - centre): no rotation, so "up" stays where SfM put
it, and every output can go back with ``world_from_norm``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vision.geometry import pixel_centers, pixels_to_rays, robust_bounds
from stages.base import StageContext, StageError

NAME = "rays"
VERSION = 3
REQUIRES = ("sfm",)
SECTION = "rays"


def normalisation(lo: np.ndarray, hi: np.ndarray, margin: float, radius: float):
    """Box [lo, hi] grown by ``margin`` -> (centre, scale, norm_from_world 4x4)."""
    centre = (lo + hi) / 2.0
    half = (hi - lo) / 2.0 * (1.0 + margin)
    half = np.maximum(half, half.max() * 1e-3)
    scale = radius / float(half.max())
    M = np.eye(4)
    M[:3, :3] *= scale
    M[:3, 3] = -scale * centre
    return centre, scale, M, half


def transform_c2w(M: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """Apply a similarity ``M`` (uniform scale) to a camera: rotation kept orthonormal."""
    s = np.cbrt(np.linalg.det(M[:3, :3]))
    out = np.eye(4)
    out[:3, :3] = (M[:3, :3] / s) @ c2w[:3, :3]
    out[:3, 3] = M[:3, :3] @ c2w[:3, 3] + M[:3, 3]
    return out


def closest_point_to_axes(c2ws: np.ndarray) -> np.ndarray:
    """Least-squares point nearest to all optical axes (where the cameras look)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c2w in c2ws:
        d = c2w[:3, 2] / np.linalg.norm(c2w[:3, 2])
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c2w[:3, 3]
    return np.linalg.lstsq(A, b, rcond=None)[0]


def visual_hull_box(views: list[dict], region_lo, region_hi, res: int):
    """Bounds of the voxels inside every mask they project into (and seen by at least half the
    views); None when nothing survives.

    views: dicts with K, c2w (same frame as the region), mask (H,W) uint8.
    """
    axes = [np.linspace(region_lo[i], region_hi[i], res) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    keep = np.ones(len(grid), bool)
    seen = np.zeros(len(grid), np.int32)
    for v in views:
        w2c = np.linalg.inv(v["c2w"])
        p = grid @ w2c[:3, :3].T + w2c[:3, 3]
        z = p[:, 2]
        uv = p @ v["K"].T
        with np.errstate(divide="ignore", invalid="ignore"):
            u = uv[:, 0] / uv[:, 2]
            vv = uv[:, 1] / uv[:, 2]
        H, W = v["mask"].shape
        inside = (z > 0) & (u >= 0) & (u < W) & (vv >= 0) & (vv < H)
        m = np.zeros(len(grid), bool)
        iu = np.clip(u[inside].astype(int), 0, W - 1)
        iv = np.clip(vv[inside].astype(int), 0, H - 1)
        m[inside] = v["mask"][iv, iu] > 127
        keep &= m | ~inside
        seen += inside
    # a voxel that few cameras see is not constrained by the hull: only keep well-seen ones
    keep &= seen >= max(2, len(views) // 2)
    if not keep.any():
        return None
    step = (np.asarray(region_hi) - np.asarray(region_lo)) / (res - 1)
    pts = grid[keep]
    return pts.min(0) - step, pts.max(0) + step, int(keep.sum())


def _undistort_maps(cam, pinhole):
    """cv2.remap maps from the undistorted pinhole view into the distorted photo."""
    uv = pixel_centers(pinhole.height, pinhole.width)
    xy = pinhole.cam_from_img(uv)
    src = cam.img_from_cam(np.concatenate([xy, np.ones((len(xy), 1))], 1), check_cheirality=False)
    # COLMAP's continuous pixel frame has pixel centres at +0.5, cv2.remap at integers
    src = (src - 0.5).astype(np.float32).reshape(pinhole.height, pinhole.width, 2)
    return src[..., 0], src[..., 1]


def remap_valid(valid: np.ndarray, maps) -> np.ndarray:
    """(H,W) uint8 255/0 valid-pixel mask of a photo -> the same for its undistorted view: a pixel is
    real only when every source pixel its bilinear interpolation reads is real and inside the photo."""
    import cv2

    out = cv2.remap(valid, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return np.where(out == 255, 255, 0).astype(np.uint8)


def _read(path: Path, flags):
    import cv2

    img = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), flags)
    if img is None:
        raise StageError(f"cannot read {path}; rerun with --force sfm")
    return img


def depth_prior(views: list, cams: list, consistent: tuple | None, sfm_points: dict, min_track: int,
                norm_from_world: np.ndarray, aabb_norm: np.ndarray) -> dict:
    """Rays whose depth the photos agree on: each photo-consistent point (seen from the view it came
    from) and each sparse point with a long enough track (from every view in its track), as
    (ray index into the bundle, distance along that ray in normalised units, source: 0 photo-consistency,
    1 SfM), only inside the object box."""
    idx, dist, src = [], [], []

    def add(view_i: int, world: np.ndarray, source: int):
        if len(world) == 0:
            return
        v, c = views[view_i], cams[view_i]
        p = world @ norm_from_world[:3, :3].T + norm_from_world[:3, 3]
        inside = np.all((p >= aabb_norm[0]) & (p <= aabb_norm[1]), axis=1)
        p = p[inside]
        w2c = np.linalg.inv(v["c2w_norm"])
        pc = p @ w2c[:3, :3].T + w2c[:3, 3]
        uv = pc @ np.asarray(v["K"]).T
        with np.errstate(divide="ignore", invalid="ignore"):
            u, vv = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        ok = (pc[:, 2] > 0) & (u >= 0) & (u < c["width"]) & (vv >= 0) & (vv < c["height"])
        col, row = np.floor(u[ok]).astype(np.int64), np.floor(vv[ok]).astype(np.int64)
        ok_valid = v["valid"][row, col] > 0
        idx.append(c["offset"] + row[ok_valid] * c["width"] + col[ok_valid])
        dist.append(np.linalg.norm(p[ok][ok_valid] - v["c2w_norm"][:3, 3], axis=1))
        src.append(np.full(int(ok_valid.sum()), source, np.int8))

    if consistent is not None and len(consistent[0]):
        pts, view_of = consistent
        for i in np.unique(view_of):
            add(int(i), pts[view_of == i], 0)
    for i, v in enumerate(views):
        ids = [pid for pid in v["point_ids"] if sfm_points[pid].track.length() >= min_track]
        add(i, np.array([sfm_points[pid].xyz for pid in ids]).reshape(-1, 3), 1)
    cat = (lambda a, dt: np.concatenate(a).astype(dt) if a else np.zeros(0, dt))
    return {"ray_index": cat(idx, np.int64), "t": cat(dist, np.float32), "source": cat(src, np.int8)}


def object_box(cfg, views: list, sparse: np.ndarray, has_masks: bool, log=print):
    """The object box in the world frame and how it was found: ``(lo, hi, source, info, notes)``.

    In order: the masks' visual hull; else the photo-consistent points inside the region where the
    cameras' view cones meet (a low-resolution plane sweep of every view over that region, kept where
    other views confirm the depth: the box follows what the photos agree on, not what SfM happened to
    triangulate, and a dark capture with no sparse point still gets one); else the robust bounds of the
    sparse points; else the cones' meeting region; else a guess from where the cameras look."""
    import cv2

    from vision import photoconsistency, stereo

    notes, info = [], {}
    c2ws = np.stack([v["c2w"] for v in views])
    look_at = closest_point_to_axes(c2ws)
    reach = float(np.median(np.linalg.norm(c2ws[:, :3, 3] - look_at, axis=1)))
    Ks = [v["K"] for v in views]
    sizes = [v["rgb"].shape[:2] for v in views]
    cones = None
    if np.isfinite(look_at).all() and reach > 0:
        need = max(2, int(np.ceil(cfg.cone_min_view_fraction * len(views))))
        cones = stereo.view_cone_region(Ks, c2ws, sizes, look_at - reach, look_at + reach, 48, need)
        if cones is not None:  # a second, finer pass inside the first one's bounds
            cones = stereo.view_cone_region(Ks, c2ws, sizes, cones[0], cones[1], 64, need) or cones
    if has_masks and all(v["mask"] is not None for v in views):
        if len(sparse) >= 20:
            lo, hi = robust_bounds(sparse, cfg.bounds_percentile)
        elif cones is not None:
            lo, hi = cones[0], cones[1]
        else:
            lo, hi = look_at - 0.5 * reach, look_at + 0.5 * reach
        c = (lo + hi) / 2
        half = (hi - lo).max() * 0.75
        hull = visual_hull_box(views, c - half, c + half, cfg.visual_hull_resolution)
        if hull is not None:
            return hull[0], hull[1], "visual hull of the masks", {"hull_voxels": hull[2]}, notes
        notes.append("masks' visual hull is empty (masks and cameras disagree); box from the photos instead")
    if cones is not None:
        info["cones"] = {"lo": cones[0].tolist(), "hi": cones[1].tolist()}
    if cones is not None and cfg.box_photo_consistency:
        pick = np.linspace(0, len(views) - 1, min(len(views), cfg.box_sweep_max_views)).round().astype(int)
        pick = sorted(set(pick.tolist()))
        grays, Ks_small, c2w_small = [], [], []
        for i in pick:
            H, W = sizes[i]
            s = min(1.0, cfg.box_sweep_max_side / max(H, W))
            w, h = max(8, round(W * s)), max(8, round(H * s))
            g = cv2.cvtColor(views[i]["rgb"], cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0
            grays.append(cv2.resize(g, (w, h), interpolation=cv2.INTER_AREA))
            Ks_small.append(np.diag([w / W, h / H, 1.0]) @ views[i]["K"])
            c2w_small.append(views[i]["c2w"])
        centre = 0.5 * (cones[0] + cones[1])
        sources = [photoconsistency.choose_sources(c2w_small, i, centre, 4) for i in range(len(pick))]
        import time

        t = time.perf_counter()
        box = np.stack([cones[0], cones[1]])
        pts, kept, where = stereo.photo_consistent_points(grays, Ks_small, c2w_small, box, sources,
                                                          min_score=cfg.box_min_score,
                                                          noise_factor=cfg.texture_noise_factor)
        # where each point was seen, in the full-size views: the nerf stage's depth supervision
        info["_points"] = (pts, np.array(pick)[where[:, 0]] if len(where) else np.zeros(0, np.int64))
        info["photo_consistency"] = {"views": len(pick), "points": int(len(pts)), "seconds": round(time.perf_counter() - t, 2),
                                     "max_side": cfg.box_sweep_max_side}
        log(f"[rays] photo-consistency over the view cones' meeting region: {len(pts)} points agreed on by "
            f"3+ views of {len(pick)} ({info['photo_consistency']['seconds']:.1f} s)")
        cluster = stereo.dense_cluster_bounds(pts, box, 40, cfg.box_density_fraction) \
            if len(pts) >= cfg.box_min_points else None
        if cluster is not None:
            info["photo_consistency"]["cluster_share"] = round(cluster[2], 3)
            return cluster[0], cluster[1], "photo-consistency", info, notes
        notes.append(f"only {len(pts)} photo-consistent points in the view cones' meeting region "
                     f"(need {cfg.box_min_points})")
    if len(sparse) >= 20:
        lo, hi = robust_bounds(sparse, cfg.bounds_percentile)
        return lo, hi, "sparse points", info, notes
    if cones is not None:
        notes.append(f"only {len(sparse)} sparse points: object box from where the view cones meet")
        return cones[0], cones[1], "view cones", info, notes
    notes.append(f"only {len(sparse)} sparse points and no region all cameras see: object box guessed from "
                 "where the cameras look")
    return look_at - 0.5 * reach, look_at + 0.5 * reach, "cameras (guess)", info, notes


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
    uopts = pycolmap.UndistortCameraOptions()
    out_img = ctx.out_dir / "images"
    out_img.mkdir()
    has_masks = (sfm / "masks").is_dir()
    if has_masks:
        (ctx.out_dir / "masks").mkdir()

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
                pinholes[image.camera_id] = (pin, _undistort_maps(cam, pin))
        pin, maps = pinholes[image.camera_id]
        rgb = _read(sfm / "images" / image.name, cv2.IMREAD_COLOR)
        vpath = sfm / "valid" / (image.name + ".png")
        valid = _read(vpath, cv2.IMREAD_GRAYSCALE) if vpath.exists() else np.full(rgb.shape[:2], 255, np.uint8)
        if valid.shape != rgb.shape[:2]:
            raise StageError(f"{vpath} is {valid.shape[1]}x{valid.shape[0]} but its photo is "
                             f"{rgb.shape[1]}x{rgb.shape[0]}; rerun with --force sfm")
        valid = np.where(valid > 127, 255, 0).astype(np.uint8)
        mask = None
        mpath = sfm / "masks" / (image.name + ".png")
        if has_masks and mpath.exists():
            mask = _read(mpath, cv2.IMREAD_GRAYSCALE)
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
        "box_source": box_source, "box": box_info, "has_masks": bool(has_masks), "rays": int(total),
        "views": len(cams),
        "notes": notes,
    }
    (ctx.out_dir / "scene.json").write_text(json.dumps(scene, indent=2))
    (ctx.out_dir / "cameras.json").write_text(json.dumps(cams, indent=1))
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
        "has_masks": bool(has_masks), "notes": notes,
        "depth_prior_rays": int(len(prior["ray_index"])),
    }
