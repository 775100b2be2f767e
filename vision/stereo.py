"""Plane-sweep stereo and multi-view depth consistency: pure functions on numpy images.

A depth hypothesis z for a reference pixel is a fronto-parallel plane at camera-z z. Carried into a
source view, that plane is a homography, so one warp of the whole source image scores every pixel's
hypothesis z at once; the normalised cross-correlation (NCC) of a window then comes from box filters
of the warped image (Collins' plane sweep; COLMAP and MVSNet score the same fronto-parallel windows).
The per-pixel version of the same score is :func:`vision.photoconsistency.ncc_scores`, which this matches
(tests compare them), and which the depth stage keeps for narrow per-pixel searches.

Conventions as everywhere: pixel centres at +0.5, ``K`` pinhole, ``c2w`` OpenCV camera-to-world,
depths are camera z, grey images float32 in 0..1.
"""
from __future__ import annotations

import math

import numpy as np

from .photoconsistency import NO_SCORE, box_mean, fronto_parallel_homography, warp_to_reference, window_ncc, window_stats



def depth_planes(z_min: float, z_max: float, focal_px: float, step_px: float = 1.0) -> np.ndarray:
    """Camera-z of planes from ``z_min`` to ``z_max``, each one pixel footprint (z / f) times ``step_px``
    beyond the last: a constant step along the ray in the reference's own pixels."""
    if not (z_max > z_min > 0):
        raise ValueError(f"depth range must satisfy 0 < z_min < z_max (got {z_min}, {z_max})")
    ratio = 1.0 + step_px / float(focal_px)
    n = int(math.ceil(math.log(z_max / z_min) / math.log(ratio))) + 1
    return z_min * ratio ** np.arange(n)


def top_k_mean(scores, k: int) -> np.ndarray:
    """(N,H,W) per-source scores (an array or a list of (H,W)) -> (H,W): the mean of the best ``k`` (the
    others may not see the point)."""
    k = min(k, len(scores))
    if k == 1:
        return np.max(np.stack(scores), 0) if isinstance(scores, list) else scores.max(0)
    if k == 2:  # a running first and second best: no sort of the whole stack
        first = np.maximum(scores[0], scores[1])
        second = np.minimum(scores[0], scores[1])
        for s in scores[2:]:
            np.maximum(second, np.minimum(first, s), out=second)
            np.maximum(first, s, out=first)
        first += second
        first *= 0.5
        return first
    part = -np.partition(-np.stack(scores) if isinstance(scores, list) else -scores, k - 1, axis=0)[:k]
    return part.mean(0)


def plane_sweep(ref: np.ndarray, K_ref: np.ndarray, c2w_ref: np.ndarray, sources: list, planes: np.ndarray,
                radius: int = 2, top_k: int = 2, min_std: float = 0.01, z_lo: np.ndarray | None = None,
                z_hi: np.ndarray | None = None, aggregate_radius: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Best fronto-parallel depth of every reference pixel among ``planes`` (ascending camera-z), refined
    between planes by a parabola through the winner's neighbours.

    ``sources``: (grey (H',W') float32, K, c2w) per view. ``z_lo``/``z_hi`` (H,W): each pixel's allowed
    range (e.g. where its ray crosses the object box); planes outside it do not count for that pixel.
    ``aggregate_radius`` > 0 averages each plane's score over a (2a+1)^2 neighbourhood before the
    winner is taken (cost aggregation: neighbours on one surface vote together).
    Returns (z (H,W) float64, 0 where nothing was judged; score (H,W) float32, NO_SCORE there).
    """
    ref = np.ascontiguousarray(ref, np.float32)
    shape = ref.shape
    planes = np.asarray(planes, np.float64)
    ref_mu, ref_sd = window_stats(ref, radius)
    best = np.full(shape, -np.inf, np.float32)
    best_k = np.full(shape, -1, np.int32)
    before_best = np.full(shape, NO_SCORE, np.float32)  # score one plane nearer than the winner
    after_best = np.full(shape, NO_SCORE, np.float32)   # and one plane farther
    prev = np.full(shape, NO_SCORE, np.float32)
    corners = np.array([[0.0, 0.0, 1.0], [shape[1], 0, 1], [0, shape[0], 1], [shape[1], shape[0], 1]])
    for k, z in enumerate(planes):
        per_source = []
        for gray, K_src, c2w_src in sources:
            H = fronto_parallel_homography(K_ref, c2w_ref, K_src, c2w_src, float(z))
            if not bool(np.all((corners @ H.T)[:, 2] > 0)):
                # the plane crosses behind this source somewhere in the image: judge nothing with it
                per_source.append(np.full(shape, NO_SCORE, np.float32))
                continue
            warped, inside = warp_to_reference(np.ascontiguousarray(gray, np.float32), H, shape)
            per_source.append(window_ncc(ref, ref_mu, ref_sd, warped, inside, radius, min_std))
        score = top_k_mean(per_source, top_k) if per_source else np.full(shape, NO_SCORE, np.float32)
        if aggregate_radius > 0:
            score = aggregate_scores(score, aggregate_radius)
        if z_lo is not None:
            score = np.where((z >= z_lo) & (z <= z_hi), score, NO_SCORE).astype(np.float32)
        # the plane after the current winner: the winner's far neighbour
        after_best = np.where(best_k == k - 1, score, after_best)
        better = score > best
        before_best = np.where(better, prev, before_best)
        best = np.where(better, score, best)
        best_k = np.where(better, k, best_k)
        after_best = np.where(better, NO_SCORE, after_best)
        prev = score
    judged = (best_k >= 0) & (best > NO_SCORE)
    # parabola through (k-1, k, k+1); only where both neighbours were judged
    s0, s1, s2 = before_best, best, after_best
    denom = s0 - 2 * s1 + s2
    has_both = (s0 > NO_SCORE) & (s2 > NO_SCORE) & (denom < 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(has_both, 0.5 * (s0 - s2) / denom, 0.0)
    frac = np.clip(frac, -0.5, 0.5)
    idx = np.clip(best_k, 0, len(planes) - 1)
    log_ratio = math.log(planes[1] / planes[0]) if len(planes) > 1 else 0.0
    z = planes[idx] * np.exp(frac * log_ratio)
    return np.where(judged, z, 0.0), np.where(judged, best, NO_SCORE).astype(np.float32)


def ray_box_depths(K: np.ndarray, c2w: np.ndarray, height: int, width: int, box: np.ndarray):
    """(z_near, z_far) maps (H,W): camera-z where each pixel's ray enters and leaves ``box`` (2,3); both 0
    where it misses."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    p = np.stack([u.ravel() + 0.5, v.ravel() + 0.5, np.ones(u.size)], 1)
    d = (p @ np.linalg.inv(np.asarray(K, np.float64)).T) @ np.asarray(c2w, np.float64)[:3, :3].T  # z = 1 in camera
    o = np.asarray(c2w, np.float64)[:3, 3]
    lo, hi = np.asarray(box, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    inside = (o >= lo) & (o <= hi)
    zero = d == 0
    tmin = np.where(zero, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2)).max(1)
    tmax = np.where(zero, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2)).min(1)
    tmin = np.maximum(tmin, 0.0)
    hit = tmax > tmin
    return (np.where(hit, tmin, 0.0).reshape(height, width), np.where(hit, tmax, 0.0).reshape(height, width))


def backproject(z: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """(H,W) camera-z map -> (H,W,3) world points of the pixel centres."""
    H, W = z.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    p = np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1)
    cam = (p @ np.linalg.inv(np.asarray(K, np.float64)).T) * z[..., None]
    c2w = np.asarray(c2w, np.float64)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def consistent_views(depths: list, Ks: list, c2ws: list, index: int, max_reprojection_px: float = 1.0,
                     max_relative_depth: float = 0.01) -> np.ndarray:
    """How many other views confirm each depth of view ``index`` (H,W int): view j confirms a pixel when
    the point lands inside j on a pixel with a depth, and that pixel's own point, carried back, lands
    within ``max_reprojection_px`` of where it started at a depth within ``max_relative_depth`` (the
    forward-backward check of MVSNet / COLMAP's fusion)."""
    z = np.asarray(depths[index], np.float64)
    H, W = z.shape
    has = z > 0
    count = np.zeros((H, W), np.int32)
    if not has.any():
        return count
    X = backproject(z, Ks[index], c2ws[index])[has]
    rows, cols = np.nonzero(has)
    w2c_i = np.linalg.inv(np.asarray(c2ws[index], np.float64))
    K_i = np.asarray(Ks[index], np.float64)
    for j in range(len(depths)):
        if j == index:
            continue
        zj = np.asarray(depths[j], np.float64)
        Hj, Wj = zj.shape
        w2c = np.linalg.inv(np.asarray(c2ws[j], np.float64))
        pc = X @ w2c[:3, :3].T + w2c[:3, 3]
        front = pc[:, 2] > 0
        uv = pc @ np.asarray(Ks[j], np.float64).T
        with np.errstate(invalid="ignore", divide="ignore"):
            u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        iu, iv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        inside = front & (iu >= 0) & (iu < Wj) & (iv >= 0) & (iv < Hj)
        ok = np.zeros(len(X), bool)
        sel = np.nonzero(inside)[0]
        zj_at = zj[iv[sel], iu[sel]]
        sel, zj_at = sel[zj_at > 0], zj_at[zj_at > 0]
        if len(sel):
            # view j's own point at that pixel, carried back into view `index`
            pj = np.stack([iu[sel] + 0.5, iv[sel] + 0.5, np.ones(len(sel))], 1) @ np.linalg.inv(np.asarray(Ks[j])).T
            Xj = (pj * zj_at[:, None]) @ np.asarray(c2ws[j], np.float64)[:3, :3].T + np.asarray(c2ws[j])[:3, 3]
            back = Xj @ w2c_i[:3, :3].T + w2c_i[:3, 3]
            buv = back @ K_i.T
            with np.errstate(invalid="ignore", divide="ignore"):
                bu, bv = buv[:, 0] / buv[:, 2], buv[:, 1] / buv[:, 2]
            reproj = np.hypot(bu - (cols[sel] + 0.5), bv - (rows[sel] + 0.5))
            rel = np.abs(back[:, 2] - z[rows[sel], cols[sel]]) / z[rows[sel], cols[sel]]
            ok[sel] = (reproj < max_reprojection_px) & (rel < max_relative_depth)
        count[rows, cols] += ok
    return count


def noise_sigma(gray: np.ndarray) -> float:
    """Standard deviation of a grey image's sensor noise (Immerkaer's Laplacian-difference estimator,
    with the median of |response| instead of its mean so that texture does not count as noise)."""
    import cv2

    g = np.asarray(gray, np.float32)
    if min(g.shape) < 3:
        return 0.0
    M = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)  # sum of squares 36
    r = cv2.filter2D(g, -1, M, borderType=cv2.BORDER_REFLECT)[1:-1, 1:-1]
    return float(np.median(np.abs(r)) / (0.6745 * 6.0))


def textured_threshold(gray: np.ndarray, noise_factor: float, floor: float = 1e-3) -> float:
    """The window standard deviation below which a patch is taken as textureless: ``noise_factor`` times
    the image's own noise, so that a dark or flat-lit photo is judged against its noise, not against an
    absolute contrast that only bright photos reach."""
    return max(noise_factor * noise_sigma(gray), floor)


def view_cone_region(Ks: list, c2ws: list, sizes: list, lo: np.ndarray, hi: np.ndarray, res: int = 64,
                     min_views: int | None = None):
    """Bounds of the grid points of [lo, hi] that at least ``min_views`` cameras (default: all) have in
    front of them and inside their image: where the view cones meet. Returns (lo, hi, count) grown by
    one grid step, or None when no point qualifies. ``sizes``: (H, W) per camera."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    axes = [np.linspace(lo[i], hi[i], res) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    seen = np.zeros(len(grid), np.int32)
    for K, c2w, (H, W) in zip(Ks, c2ws, sizes):
        w2c = np.linalg.inv(np.asarray(c2w, np.float64))
        p = grid @ w2c[:3, :3].T + w2c[:3, 3]
        uv = p @ np.asarray(K, np.float64).T
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        seen += (p[:, 2] > 0) & (u >= 0) & (u <= W) & (v >= 0) & (v <= H)
    need = len(Ks) if min_views is None else min_views
    keep = seen >= need
    if not keep.any():
        return None
    step = (hi - lo) / (res - 1)
    pts = grid[keep]
    return pts.min(0) - step, pts.max(0) + step, int(keep.sum())


def photo_consistent_points(grays: list, Ks: list, c2ws: list, box: np.ndarray, source_ids: list,
                            radius: int = 2, top_k: int = 2, min_score: float = 0.6, min_views: int = 2,
                            noise_factor: float = 2.5, max_relative_depth: float = 0.01,
                            step_px: float = 1.0) -> tuple[np.ndarray, list, np.ndarray]:
    """World points that the photos agree on inside ``box``: each view's plane sweep over the box
    (its ``source_ids``), depths scoring at least ``min_score``, confirmed by ``min_views`` other views.
    Returns (N,3) points, per view how many of its pixels survived, and per point (view, row, col)."""
    depths = []
    for i, (gray, K, c2w) in enumerate(zip(grays, Ks, c2ws)):
        H, W = gray.shape
        z_near, z_far = ray_box_depths(K, c2w, H, W, box)
        hit = z_far > z_near
        if not hit.any() or not source_ids[i]:
            depths.append(np.zeros((H, W)))
            continue
        planes = depth_planes(float(z_near[hit].min()), float(z_far[hit].max()), float(K[0, 0]), step_px)
        sources = [(grays[j], Ks[j], c2ws[j]) for j in source_ids[i]]
        z, score = plane_sweep(gray, K, c2w, sources, planes, radius, top_k,
                               textured_threshold(gray, noise_factor), z_near, z_far)
        depths.append(np.where(score >= min_score, z, 0.0))
    points, kept, where = [], [], []
    for i in range(len(depths)):
        ok = (consistent_views(depths, Ks, c2ws, i, 1.0, max_relative_depth) >= min_views) & (depths[i] > 0)
        kept.append(int(ok.sum()))
        if ok.any():
            points.append(backproject(depths[i], Ks[i], c2ws[i])[ok])
            rows, cols = np.nonzero(ok)
            where.append(np.stack([np.full(len(rows), i), rows, cols], 1))
    if not points:
        return np.zeros((0, 3)), kept, np.zeros((0, 3), np.int64)
    return np.concatenate(points), kept, np.concatenate(where).astype(np.int64)


def dense_cluster_bounds(points: np.ndarray, region: np.ndarray, res: int = 40, density_fraction: float = 0.1):
    """Bounds of the densest connected cluster of ``points`` inside ``region`` (2,3): points binned on a
    res^3 grid, bins holding at least ``density_fraction`` of the 99th-percentile bin count (and 3) kept,
    the 26-connected group of kept bins holding the most points taken. An object's surface is dense in
    every view's agreement; stray matches on the background scatter thinly and fall away, where
    percentile bounds would stretch to them. Returns (lo, hi, share of the points in the cluster)."""
    from scipy import ndimage

    pts = np.asarray(points, np.float64)
    region = np.asarray(region, np.float64)
    step = (region[1] - region[0]) / res
    idx = np.clip(((pts - region[0]) / step).astype(np.int64), 0, res - 1)
    count = np.zeros((res, res, res), np.int64)
    np.add.at(count, tuple(idx.T), 1)
    threshold = max(3.0, density_fraction * float(np.percentile(count[count > 0], 99)))
    labels, n = ndimage.label(count >= threshold, structure=np.ones((3, 3, 3)))
    if n == 0:
        return None
    sizes = ndimage.sum(count, labels, range(1, n + 1))
    cells = np.argwhere(labels == 1 + int(np.argmax(sizes)))
    return region[0] + cells.min(0) * step, region[0] + (cells.max(0) + 1) * step, float(sizes.max() / len(pts))


def _source_maps(K_ref, c2w_ref, K_src, c2w_src, shape):
    """Per-pixel terms of x_src ~ z A p + b for every reference pixel p: (A p) as 3 maps, and b."""
    H, W = shape
    w2c = np.linalg.inv(np.asarray(c2w_src, np.float64))
    R_ref, C_ref = np.asarray(c2w_ref, np.float64)[:3, :3], np.asarray(c2w_ref, np.float64)[:3, 3]
    A = np.asarray(K_src, np.float64) @ w2c[:3, :3] @ R_ref @ np.linalg.inv(np.asarray(K_ref, np.float64))
    b = np.asarray(K_src, np.float64) @ (w2c[:3, :3] @ C_ref + w2c[:3, 3])
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    Ap = [(A[i, 0] * (u + 0.5) + A[i, 1] * (v + 0.5) + A[i, 2]).astype(np.float32) for i in range(3)]
    return Ap, b.astype(np.float32)


def aggregate_scores(score: np.ndarray, radius: int) -> np.ndarray:
    """Cost aggregation: each judged pixel's score averaged over the judged pixels of its (2r+1)^2
    neighbourhood (neighbours on one surface vote together); NO_SCORE where fewer than half are judged."""
    judged = (score > NO_SCORE).astype(np.float32)
    n = box_mean(judged, radius)
    total = box_mean(np.where(score > NO_SCORE, score, 0.0).astype(np.float32), radius)
    return np.where((score > NO_SCORE) & (n > 0.5), total / np.maximum(n, 1e-6), NO_SCORE).astype(np.float32)


def grow_depths(z: np.ndarray, rings: int) -> np.ndarray:
    """``z`` (H,W; 0 = no depth) grown into its holes by ``rings`` pixels, each new pixel the mean of its
    3x3 neighbours' depths: a window at the rim of a depth map then lies on depths everywhere, as a
    fronto-parallel patch about the rim pixel would."""
    z = np.asarray(z, np.float32).copy()
    for _ in range(int(rings)):
        has = (z > 0).astype(np.float32)
        if has.all() or not has.any():
            break
        n = box_mean(has, 1)
        mean = box_mean(z * has, 1) / np.maximum(n, 1e-6)
        z = np.where(has > 0, z, np.where(n > 0, mean, 0.0)).astype(np.float32)
    return z


def depth_map_sweep(ref: np.ndarray, K_ref: np.ndarray, c2w_ref: np.ndarray, sources: list, z_init: np.ndarray,
                    steps: np.ndarray, radius: int = 2, top_k: int = 2, min_std: float = 0.01,
                    wanted: np.ndarray | None = None, aggregate_radius: int = 0, grow_rim: bool = False):
    """Each pixel's depth searched along its own ray around ``z_init`` (H,W; 0 = no depth): hypothesis k
    is z_init * exp(steps[k]) (``steps`` ascending log-depth offsets), scored by the NCC of windows in
    which every pixel sits at its own hypothesis (the window follows the surface ``z_init`` describes,
    not a fronto-parallel plane), best refined by a parabola. One remap per source per hypothesis, so a
    full image costs a few plane-sweep planes. ``wanted`` (H,W bool): the pixels whose depth is asked
    for (default: all with z_init > 0); the others' z_init only shapes their neighbours' windows.
    ``aggregate_radius`` > 0 averages each hypothesis's score over the neighbourhood before the winner
    is taken: hypothesis k of neighbouring pixels lies on one surface, ``z_init``'s moved by one offset.
    ``grow_rim``: the depths grown under the windows that reach past the rim of ``z_init`` (grow_depths),
    so that the rim pixels are judged too; without it their windows are incomplete and judge nothing.
    Returns (z (H,W), score (H,W)); 0 / NO_SCORE where not wanted or nothing was judged."""
    import cv2

    ref = np.ascontiguousarray(ref, np.float32)
    shape = ref.shape
    steps = np.asarray(steps, np.float64)
    has = np.asarray(z_init) > 0
    z0 = np.where(has, z_init, 0.0).astype(np.float32)
    if grow_rim:
        z0 = grow_depths(z0, radius + aggregate_radius)  # only has's pixels are still asked for
    covered = z0 > 0
    ref_mu, ref_sd = window_stats(ref, radius)
    maps = [_source_maps(K_ref, c2w_ref, K, c2w, shape) + (np.ascontiguousarray(g, np.float32),)
            for g, K, c2w in sources]
    scores = np.full((len(steps),) + shape, NO_SCORE, np.float32)
    for k, step in enumerate(steps):
        z = z0 * np.float32(np.exp(step))
        per_source = []
        for (Ap, b, gray) in maps:
            w = z * Ap[2] + b[2]
            front = w > 1e-9
            w = np.where(front, w, 1.0)
            mx = (z * Ap[0] + b[0]) / w - 0.5  # OpenCV indexes pixel centres at integers
            my = (z * Ap[1] + b[1]) / w - 0.5
            Hs, Ws = gray.shape
            inside = front & covered & (mx >= 0) & (mx <= Ws - 1) & (my >= 0) & (my <= Hs - 1)
            warped = cv2.remap(gray, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
            per_source.append(window_ncc(ref, ref_mu, ref_sd, warped, inside, radius, min_std))
        scores[k] = top_k_mean(per_source, top_k)
        if aggregate_radius > 0:
            scores[k] = aggregate_scores(scores[k], aggregate_radius)
    best_k = scores.argmax(0)
    best = np.take_along_axis(scores, best_k[None], 0)[0]
    judged = has & (best > NO_SCORE) & (True if wanted is None else np.asarray(wanted, bool))
    s1 = best
    s0 = np.take_along_axis(scores, np.clip(best_k - 1, 0, len(steps) - 1)[None], 0)[0]
    s2 = np.take_along_axis(scores, np.clip(best_k + 1, 0, len(steps) - 1)[None], 0)[0]
    inner = (best_k > 0) & (best_k < len(steps) - 1) & (s0 > NO_SCORE) & (s2 > NO_SCORE)
    denom = s0 - 2 * s1 + s2
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(inner & (denom < 0), 0.5 * (s0 - s2) / denom, 0.0)
    frac = np.clip(frac, -0.5, 0.5)
    gap = np.diff(steps).mean() if len(steps) > 1 else 0.0
    z = z0 * np.exp(steps[best_k] + frac * gap)
    return np.where(judged, z, 0.0), np.where(judged, best, NO_SCORE).astype(np.float32)
