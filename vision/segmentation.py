"""Object masks without learned weights: the object box and the photos' confirmed depths seed a GrabCut
per photo, and the masks' visual hull checks them against each other. Small pure functions on numpy
arrays, no I/O.

Conventions: a view is (K 3x3, c2w 4x4 OpenCV camera-to-world, H, W); pixel (row, col) has its centre at
(col + 0.5, row + 0.5); a mask is (H, W) bool, True on the object. Points are (N,3) in the cameras' frame.

Why these cues: a pixel whose confirmed depth lands inside the object box sees the object, one whose
depth lands beyond it sees the background, and everything outside the box's outline is background. The
colour model GrabCut fits from those seeds decides the pixels in between. A monochrome photo has one
colour channel to model, so its feature image carries local contrast beside the grey level: the
captures we meet are dark objects on dark backgrounds that differ by texture, not by brightness.
"""
from __future__ import annotations

import numpy as np

GC_BGD, GC_FGD, GC_PR_BGD, GC_PR_FGD = 0, 1, 2, 3  # OpenCV's GrabCut labels


def project_points(points: np.ndarray, K: np.ndarray, c2w: np.ndarray):
    """(N,3) -> (N,2) pixel coordinates (col, row) in the +0.5 frame and (N,) camera depth z."""
    w2c = np.linalg.inv(np.asarray(c2w, np.float64))
    pc = np.asarray(points, np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc @ np.asarray(K, np.float64).T)[:, :2] / z[:, None]
    return uv, z


def box_corners(lo, hi) -> np.ndarray:
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def box_silhouette(K, c2w, height: int, width: int, lo, hi) -> np.ndarray:
    """Pixels whose ray meets the box [lo, hi]: the convex outline of its projected corners (the whole
    image when a corner is behind the camera, where the outline is not the projection's)."""
    import cv2

    uv, z = project_points(box_corners(lo, hi), K, c2w)
    if (z <= 0).any():
        return np.ones((height, width), bool)
    hull = cv2.convexHull(np.round((uv - 0.5) * 16).astype(np.int32))
    out = np.zeros((height, width), np.uint8)
    cv2.fillConvexPoly(out, hull, 1, lineType=cv2.LINE_8, shift=4)
    return out.astype(bool)


def splat(uv: np.ndarray, height: int, width: int, radius_px: int = 0) -> np.ndarray:
    """(H,W) bool: True at the pixels holding the points ``uv`` (col, row), each grown to a disk."""
    import cv2

    out = np.zeros((height, width), np.uint8)
    ok = np.isfinite(uv).all(1)
    c, r = np.floor(uv[ok, 0]).astype(np.int64), np.floor(uv[ok, 1]).astype(np.int64)
    inside = (c >= 0) & (c < width) & (r >= 0) & (r < height)
    out[r[inside], c[inside]] = 1
    if radius_px > 0:
        out = cv2.dilate(out, disk(radius_px))
    return out.astype(bool)


def disk(radius_px: int) -> np.ndarray:
    import cv2

    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """The mask with every region the outside cannot reach filled (a silhouette has no inner holes
    unless the object has a hole through it, which a photo's mask cannot tell from a missed patch)."""
    from scipy import ndimage

    return ndimage.binary_fill_holes(mask)


def largest_components(mask: np.ndarray, keep_fraction: float = 0.1) -> np.ndarray:
    """The mask without the specks: connected pieces smaller than ``keep_fraction`` of the largest."""
    import cv2

    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask.astype(bool)
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(area >= keep_fraction * area.max()) + 1
    return np.isin(labels, keep)


def sharpness(gray: np.ndarray, radius_px: int = 2) -> np.ndarray:
    """(H,W) float32 local high-frequency energy: the mean absolute difference between the grey level
    and its blur at one pixel, over a (2r+1)^2 window. An object in focus is sharp where the scenery
    behind it is not (the photos of a small object are focused on it)."""
    import cv2

    g = np.asarray(gray, np.float32)
    k = 2 * radius_px + 1
    return cv2.blur(np.abs(g - cv2.GaussianBlur(g, (0, 0), 1.0)), (k, k))


def feature_image(bgr: np.ndarray, contrast_radius_px: int = 2) -> np.ndarray:
    """The uint8 3-channel image GrabCut models. A colour photo is itself. A monochrome one (its three
    channels equal) becomes grey level, local contrast (standard deviation over a (2r+1)^2 window) and
    sharpness (``sharpness``), each stretched to its 99th percentile."""
    import cv2

    bgr = np.asarray(bgr)
    if bgr.ndim == 2:
        bgr = np.repeat(bgr[..., None], 3, -1)
    spread = np.abs(bgr.astype(np.int16) - bgr[..., :1].astype(np.int16)).max()
    if spread > 2:
        return np.ascontiguousarray(bgr, np.uint8)
    g = bgr[..., 0].astype(np.float32)
    k = 2 * contrast_radius_px + 1
    mean = cv2.blur(g, (k, k))
    std = np.sqrt(np.maximum(cv2.blur(g * g, (k, k)) - mean * mean, 0))
    sharp = sharpness(g, contrast_radius_px)
    stretch = (lambda a: np.clip(a / max(float(np.percentile(a, 99)), 1e-3), 0, 1))
    return (np.stack([stretch(g), stretch(std), stretch(sharp)], -1) * 255 + 0.5).astype(np.uint8)


def seed_labels(box_outline: np.ndarray, object_px: np.ndarray, background_px: np.ndarray,
                object_radius_px: int = 1, probable_radius_px: int = 8) -> np.ndarray:
    """GrabCut's starting labels (H,W) uint8: outside the box's outline and where a confirmed depth lies
    beyond the box, background for sure; where one lies inside the box, object for sure (grown by
    ``object_radius_px``); inside the object seeds' convex outline (grown by ``probable_radius_px``)
    probably object, elsewhere in the box's outline probably background.

    The convex outline, because a smooth part of the object between textured ones has no seed of its own
    (DTU scan65's white crown). Measured against the seeds closed by a small disk and against the whole
    box outline as probably object (GrabCut's rectangle start): median IoU against DTU's masks 0.80 /
    0.73 / 0.50, the robovision suite against its references 0.84 / 0.84 / 0.72."""
    import cv2

    labels = np.full(box_outline.shape, GC_PR_BGD, np.uint8)
    obj = object_px.astype(np.uint8)
    if obj.any():
        # a 2x2 opening first drops lone seeds, which would stretch the outline to a stray match
        opened = cv2.morphologyEx(obj, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8)) if obj.sum() > 50 else obj
        pts = cv2.findNonZero(opened)
        if pts is None:
            pts = cv2.findNonZero(obj)
        hull = np.zeros_like(obj)
        cv2.fillConvexPoly(hull, cv2.convexHull(pts), 1)
        labels[cv2.dilate(hull, disk(probable_radius_px)) > 0] = GC_PR_FGD
    labels[background_px] = GC_BGD
    if object_radius_px > 0:
        obj = cv2.dilate(obj, disk(object_radius_px))
    labels[obj > 0] = GC_FGD
    labels[~box_outline] = GC_BGD
    return labels


def grabcut(features: np.ndarray, labels: np.ndarray, iterations: int = 5) -> np.ndarray:
    """GrabCut from ``labels`` (seed_labels); (H,W) bool object mask. Deterministic: OpenCV's GMM
    initialisation draws from cv::theRNG, reseeded here."""
    import cv2

    lab = labels.copy()
    if not ((lab == GC_FGD) | (lab == GC_PR_FGD)).any() or not ((lab == GC_BGD) | (lab == GC_PR_BGD)).any():
        return (lab == GC_FGD) | (lab == GC_PR_FGD)
    cv2.setRNGSeed(0)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(np.ascontiguousarray(features), lab, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    return (lab == GC_FGD) | (lab == GC_PR_FGD)


def dense_members(points: np.ndarray, lo, hi, res: int = 32, density_fraction: float = 0.1) -> np.ndarray:
    """(N,) bool: the points in the dense cells of a res^3 grid over [lo, hi] (cells holding at least
    ``density_fraction`` of the 99th-percentile cell count, and 3): an object's surface is dense in the
    views' agreement, a wrong match on a dark, flat background lands alone."""
    pts = np.asarray(points, np.float64)
    if len(pts) == 0:
        return np.zeros(0, bool)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    idx = np.floor((pts - lo) / ((hi - lo) / res)).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < res), axis=1)
    flat = np.where(inside, (idx[:, 0] * res + idx[:, 1]) * res + idx[:, 2], 0)
    count = np.bincount(flat[inside], minlength=res ** 3)
    threshold = max(3.0, density_fraction * float(np.percentile(count[count > 0], 99)))
    return inside & (count[flat] >= threshold)


def support_plane(points: np.ndarray, camera_centres: np.ndarray, tolerance: float, min_share: float = 0.2,
                  iterations: int = 256, seed: int = 0):
    """The plane the object stands on, when the points show one: the plane (RANSAC, ``tolerance`` in the
    points' units) holding at least ``min_share`` of them, with the cameras and at least 90 % of the
    points off it on one side (a support hides what is behind it; a face of the object is seen from
    both sides of its plane). Returns (unit normal towards the cameras, offset: n.x + offset = distance,
    the inliers' robust spread sigma) or None: a point is on the plane within 3 sigma, where the
    RANSAC tolerance (a share of a box that may be mostly ground) would take the object's foot too."""
    pts = np.asarray(points, np.float64)
    cams = np.asarray(camera_centres, np.float64)
    if len(pts) < 50 or len(cams) < 2:
        return None
    rng = np.random.default_rng(seed)
    best, best_count = None, 0
    for _ in range(iterations):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        count = int((np.abs((pts - a) @ n) < tolerance).sum())
        if count > best_count:
            best, best_count = (n, -float(n @ a)), count
    if best is None or best_count < min_share * len(pts):
        return None
    n, off = best
    inl = np.abs(pts @ n + off) < tolerance
    n, off = _refit_plane(pts[inl])  # least squares on the inliers
    resid = pts[inl] @ n + off
    sigma = max(1.4826 * float(np.median(np.abs(resid - np.median(resid)))), 1e-3 * tolerance)
    side_cams = np.sign(cams @ n + off)
    if (side_cams < 0).sum() > (side_cams > 0).sum():
        n, off = -n, -off
    if (cams @ n + off <= 0).any():
        return None
    dist = pts @ n + off
    off_plane = np.abs(dist) >= 6 * sigma
    if off_plane.sum() < 20 or (dist[off_plane] > 0).mean() < 0.9:
        return None
    return n, off, sigma


def _refit_plane(points: np.ndarray):
    c = points.mean(0)
    n = np.linalg.svd(points - c, full_matrices=False)[2][-1]
    return n, -float(n @ c)


def carve_hull(masks: list, Ks: list, c2ws: list, lo, hi, res: int, min_views: int = 2,
               tolerated_misses: float = 0.0):
    """The visual hull of ``masks`` on a res^3 lattice of voxel centres over [lo, hi]: a voxel stays when
    every view that sees it has it inside its mask, and at least ``min_views`` see it. With
    ``tolerated_misses`` f, a voxel stays while at most f of the views that see it (rounded down) have it
    outside their masks: one wrong mask among many does not carve what the others agree on. Returns
    (centres (M,3) of the kept voxels, voxel size (3,))."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    step = (hi - lo) / res
    axes = [lo[i] + (np.arange(res) + 0.5) * step[i] for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    misses = np.zeros(len(grid), np.int32)
    seen = np.zeros(len(grid), np.int32)
    for m, K, c2w in zip(masks, Ks, c2ws):
        H, W = m.shape
        uv, z = project_points(grid, K, c2w)
        c, r = np.floor(uv[:, 0]), np.floor(uv[:, 1])
        inside = (z > 0) & (c >= 0) & (c < W) & (r >= 0) & (r < H)
        hit = np.zeros(len(grid), bool)
        hit[inside] = m[r[inside].astype(np.int64), c[inside].astype(np.int64)]
        misses += inside & ~hit
        seen += inside
    keep = (misses <= np.floor(tolerated_misses * seen)) & (seen >= min_views)
    return grid[keep], step


def hull_silhouette(centres: np.ndarray, voxel_size: np.ndarray, K, c2w, height: int, width: int) -> np.ndarray:
    """The hull's outline in a view: its voxels' centres splatted at their projected size, holes filled."""
    if len(centres) == 0:
        return np.zeros((height, width), bool)
    uv, z = project_points(centres, K, c2w)
    radius = int(np.ceil(0.5 * float(np.max(voxel_size)) * float(K[0, 0]) / max(float(np.median(z[z > 0])), 1e-9)))
    return fill_holes(splat(uv[z > 0], height, width, max(radius, 1)))


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two masks (1 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
