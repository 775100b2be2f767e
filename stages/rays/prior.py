"""A depth prior for the field: the sparse points (and the photo-consistent ones) as ray distances of
the views that see them."""
from __future__ import annotations


import numpy as np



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
