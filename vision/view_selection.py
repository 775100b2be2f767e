"""Which views a per-view stage needs: enough to see every part of the object box from several
directions, not every photo of a 300-photo folder. Pure geometry on the cameras (K, c2w in the
normalised frame, OpenCV axes) and the box; no pixels are read.

The surface is taken to be the ellipsoid the box holds (the real one is not known before the depth
stage): a point of it counts as seen by a view when it projects inside the image, in front of the
camera, and faces it. A view may be kept for a point it cannot see, never dropped for one it alone sees. Every point keeps up to ``per_point`` views whose directions to it differ
by at least ``min_angle_deg`` (as many as it has, where it has fewer), chosen greedily by how many
short points a view adds a new direction to; a view that alone sees a point is always kept."""
from __future__ import annotations

import numpy as np


def surface_samples(aabb: np.ndarray, count: int = 600) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals on the ellipsoid the box holds (Fibonacci spiral): the surface of an
    object that fills its box, which a camera sees only from the side it faces."""
    lo, hi = np.asarray(aabb, np.float64)
    c, a = 0.5 * (lo + hi), 0.5 * (hi - lo)
    k = np.arange(count) + 0.5
    z = 1 - 2 * k / count
    r = np.sqrt(np.maximum(1 - z * z, 0))
    phi = np.pi * (3 - np.sqrt(5)) * k
    unit = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    n = unit / a  # the gradient of the ellipsoid's equation
    return c + unit * a, n / np.linalg.norm(n, axis=1, keepdims=True)


def visibility(cams: list, points: np.ndarray, normals: np.ndarray,
               max_incidence_deg: float = 75.0) -> tuple[np.ndarray, np.ndarray]:
    """(V, P) bool: point inside view v's image, in front of it and facing it (within
    ``max_incidence_deg`` of its normal); (V, P, 3) unit directions from each camera centre to each point."""
    seen, dirs = [], []
    cos_inc = np.cos(np.radians(max_incidence_deg))
    for c in cams:
        K, c2w = np.asarray(c["K"], np.float64), np.asarray(c["c2w"], np.float64)
        R, t = c2w[:3, :3], c2w[:3, 3]
        cam = (points - t) @ R  # world -> camera (R orthonormal)
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * cam[:, 0] / z + K[0, 2]
            v = K[1, 1] * cam[:, 1] / z + K[1, 2]
        d = points - t
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        facing = -(d * normals).sum(1) > cos_inc
        seen.append((z > 1e-9) & (u >= 0) & (u <= c["width"]) & (v >= 0) & (v <= c["height"]) & facing)
        dirs.append(d)
    return np.array(seen), np.array(dirs)


def select_views(cams: list, aabb: np.ndarray, per_point: int = 4, min_angle_deg: float = 10.0,
                 samples: int = 600) -> tuple[list[int], dict]:
    """Indices of the views to keep (sorted) and how they were chosen."""
    points, normals = surface_samples(aabb, samples)
    seen, dirs = visibility(cams, points, normals)
    n_views = len(cams)
    counts = seen.sum(0)
    need = np.minimum(counts, per_point)
    chosen = np.zeros(n_views, bool)
    # a view that alone sees a point is kept whatever else is chosen
    chosen |= seen[:, counts == 1].any(1)
    cos_min = np.cos(np.radians(min_angle_deg))
    # per point, the directions of the chosen views that count (each at least min_angle from the others)
    kept = np.zeros((len(points), per_point, 3))
    n_kept = np.zeros(len(points), np.int64)

    def new_direction(v: int) -> np.ndarray:
        """(P,) whether view v sees the point from a direction none of its counted views has."""
        dots = np.einsum("pkc,pc->pk", kept, dirs[v])
        dots[np.arange(per_point)[None] >= n_kept[:, None]] = -2.0
        return seen[v] & (dots.max(1) < cos_min)

    def add(v: int) -> None:
        ok = new_direction(v) & (n_kept < per_point)
        kept[ok, n_kept[ok]] = dirs[v, ok]
        n_kept[ok] += 1

    for v in np.nonzero(chosen)[0]:
        add(v)
    while True:
        short = n_kept < need
        if not short.any():
            break
        gains = [(int((short & new_direction(v)).sum()), -v) for v in np.nonzero(~chosen)[0]]
        if not gains or max(gains)[0] == 0:
            break  # the views left add no new direction to any point that is short
        best = -max(gains)[1]
        chosen[best] = True
        add(best)
    keep = sorted(int(i) for i in np.nonzero(chosen)[0])
    info = {"views": n_views, "kept": len(keep), "per_point": per_point, "min_angle_deg": min_angle_deg,
            "surface_points": int(len(points)), "surface_points_unseen": int((counts == 0).sum()),
            "surface_points_short": int((n_kept < need).sum())}
    return keep, info
