"""Depth maps as arrays: camera z from ray distance, which pixels may be fused and why the others were
dropped, and depth as a picture for people."""
from __future__ import annotations

import numpy as np


def ray_distance_to_z(t: np.ndarray, directions: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """Camera-z depth of points at distance ``t`` along rays ``directions`` (N,3) from a camera ``c2w``."""
    axis = np.asarray(c2w, np.float64)[:3, 2]
    return np.asarray(t, np.float64) * (np.asarray(directions, np.float64) @ axis)


def valid_depth(z: np.ndarray, confidence: np.ndarray, min_opacity: float, far_z: float,
                mask: np.ndarray | None = None, real: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """Pixels whose depth may be fused, and how many were dropped for which reason. ``mask``: on the
    object; ``real``: a real photo pixel, not undistortion padding."""
    finite = np.isfinite(z)
    zf = np.where(finite, z, 0.0)
    reasons = {
        "not_finite": ~finite,
        "not_positive": finite & (zf <= 0),
        "beyond_far": finite & (zf > far_z),
        "low_opacity": ~(confidence >= min_opacity),
    }
    if mask is not None:
        reasons["outside_mask"] = ~mask
    if real is not None:
        reasons["padding_pixel"] = ~real
    bad = np.zeros(z.shape, bool)
    for r in reasons.values():
        bad |= r
    return ~bad, {k: int(v.sum()) for k, v in reasons.items()}


def colourise(values: np.ndarray, valid: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    import cv2

    v = values[valid]
    lo = float(v.min()) if lo is None and v.size else (lo or 0.0)
    hi = float(v.max()) if hi is None and v.size else (hi or 1.0)
    scaled = np.clip((values - lo) / max(hi - lo, 1e-12), 0, 1)
    img = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~valid] = 0
    return img


def merge_by_score(z_a: np.ndarray, ok_a: np.ndarray, score_a: np.ndarray, z_b: np.ndarray,
                   score_b: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel, depth map b where it has a depth (> 0) and either a has none (``ok_a`` False) or b's
    photo-consistency score beats a's; a elsewhere. Without ``score_b``, b wherever it has a depth (a
    fills b's holes). Returns (z, ok, taken_from_b)."""
    better = np.ones(z_b.shape, bool) if score_b is None else (score_b > score_a)
    take = (z_b > 0) & (~ok_a | better)
    return np.where(take, z_b, z_a), ok_a | take, take
