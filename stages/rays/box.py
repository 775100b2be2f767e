"""The object box and the scene frame: the normalisation from the sparse points, the box the views
agree on (visual hull with masks, photo-consistent points without), camera poses carried into it."""
from __future__ import annotations


import numpy as np

from vision.geometry import robust_bounds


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
