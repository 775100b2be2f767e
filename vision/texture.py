"""Texture-atlas math: small pure functions on numpy arrays, no I/O.

Conventions (those of OBJ's ``vt`` and glTF once flipped by the writer):
- A UV coordinate (u, v) lies in [0, 1]^2 with v = 0 at the BOTTOM of the atlas image.
- The atlas is an (S, S) image, row 0 at the top; texel (row i, column j) has its centre at
  uv = ((j + 0.5) / S, 1 - (i + 0.5) / S).
- F faces, T texels covered by a face, V views. A texel belongs to the face whose UV triangle holds its
  centre (the first one, where an edge is shared); its 3-D point is the barycentric mix of the face's
  corners.

A view's weight at a point is the area, in photo pixels, that a unit of surface there covers:
cos(theta) (f / z)^2, theta between the surface normal and the ray to the camera, z the camera depth.
Raised to a power it prefers the view that sees a point best while blending smoothly across the seam
where the best view changes.
"""
from __future__ import annotations

import numpy as np


def texel_uv(size: int) -> tuple[np.ndarray, np.ndarray]:
    """(S,) u of each column's centre and (S,) v of each row's centre (row 0 at the top: v near 1)."""
    c = (np.arange(size) + 0.5) / size
    return c, 1.0 - c


def rasterize_uv(uv_corners: np.ndarray, size: int, chunk_texels: int = 4_000_000, count_inside: bool = False):
    """Which face covers each texel centre, and where inside it.

    uv_corners: (F,3,2) each face's corner UVs. Returns face_index (S,S) int32 (-1 where no face) and
    bary (S,S,3) float32, the barycentric weights of the texel centre in its face (they sum to 1).
    Faces of zero UV area cover nothing. With ``count_inside`` also (S,S) int32: how many faces hold
    the texel centre strictly inside (more than one: charts overlap)."""
    uv = np.asarray(uv_corners, np.float64)
    F = len(uv)
    face_index = np.full((size, size), -1, np.int32)
    bary = np.zeros((size, size, 3), np.float32)
    inside_count = np.zeros((size, size), np.int32)
    if F == 0:
        return (face_index, bary, inside_count) if count_inside else (face_index, bary)
    # texel-space coordinates: column x = u S - 0.5, row y = (1 - v) S - 0.5 (the centres are integers)
    x = uv[..., 0] * size - 0.5
    y = (1.0 - uv[..., 1]) * size - 0.5
    x0 = np.clip(np.ceil(x.min(1) - 1e-9), 0, size - 1).astype(np.int64)
    x1 = np.clip(np.floor(x.max(1) + 1e-9), 0, size - 1).astype(np.int64)
    y0 = np.clip(np.ceil(y.min(1) - 1e-9), 0, size - 1).astype(np.int64)
    y1 = np.clip(np.floor(y.max(1) + 1e-9), 0, size - 1).astype(np.int64)
    w = np.maximum(x1 - x0 + 1, 0)
    h = np.maximum(y1 - y0 + 1, 0)
    count = w * h
    # twice the signed area; the sign says the winding in texel space
    d = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    ok = np.abs(d) > 1e-12
    count = np.where(ok, count, 0)
    cum = np.cumsum(count)
    lo = 0
    while lo < F:  # chunks of whole faces, each of about chunk_texels candidate texels
        base = cum[lo - 1] if lo else 0
        hi = max(int(np.searchsorted(cum, base + chunk_texels, side="right")), lo + 1)
        fs = lo + np.flatnonzero(count[lo:hi])
        lo = hi
        if len(fs) == 0:
            continue
        n = count[fs]
        fid = np.repeat(fs, n)
        k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        px = x0[fid] + k % w[fid]
        py = y0[fid] + k // w[fid]
        # barycentric weights of (px, py) in the face's texel-space triangle
        ax, ay = x[fid, 0], y[fid, 0]
        bx, by = x[fid, 1] - ax, y[fid, 1] - ay
        cx, cy = x[fid, 2] - ax, y[fid, 2] - ay
        qx, qy = px - ax, py - ay
        inv = 1.0 / d[fid]
        b1 = (qx * cy - qy * cx) * inv
        b2 = (bx * qy - by * qx) * inv
        b0 = 1.0 - b1 - b2
        eps = 1e-7
        inside = (b0 >= -eps) & (b1 >= -eps) & (b2 >= -eps)
        if count_inside:
            strict = (b0 > 1e-6) & (b1 > 1e-6) & (b2 > 1e-6)
            np.add.at(inside_count, (py[strict], px[strict]), 1)
        px, py, fid = px[inside], py[inside], fid[inside]
        b = np.stack([b0[inside], b1[inside], b2[inside]], 1)
        free = face_index[py, px] < 0  # a texel on a shared edge keeps its first face
        face_index[py[free], px[free]] = fid[free]
        bary[py[free], px[free]] = np.clip(b[free], 0.0, 1.0)
    s = bary.sum(-1, keepdims=True)
    np.divide(bary, s, out=bary, where=s > 0)
    return (face_index, bary, inside_count) if count_inside else (face_index, bary)


def texel_points(vertices: np.ndarray, triangles: np.ndarray, face_index: np.ndarray, bary: np.ndarray):
    """(T,3) 3-D points and (T,3) unit face normals of the covered texels, and (T,) their flat indices
    into the (S,S) atlas (row-major)."""
    flat = np.flatnonzero(face_index.reshape(-1) >= 0)
    f = face_index.reshape(-1)[flat]
    b = bary.reshape(-1, 3)[flat].astype(np.float64)
    tri = np.asarray(vertices, np.float64)[np.asarray(triangles)[f]]
    points = np.einsum("tk,tkc->tc", b, tri)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return points, n, flat


def view_weight(points: np.ndarray, normals: np.ndarray, K: np.ndarray, c2w: np.ndarray, width: int, height: int,
                border_px: float = 1.0):
    """How well one view sees each point: (T,) weight cos(theta) (f / z)^2 (0 where the point faces away,
    lies behind the camera or projects within ``border_px`` of the frame's edge) and (T,2) its pixel
    coordinates (continuous, pixel centres at +0.5)."""
    K = np.asarray(K, np.float64)
    c2w = np.asarray(c2w, np.float64)
    w2c = np.linalg.inv(c2w)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    zs = np.where(z > 0, z, 1.0)
    u = K[0, 0] * cam[:, 0] / zs + K[0, 1] * cam[:, 1] / zs + K[0, 2]
    v = K[1, 1] * cam[:, 1] / zs + K[1, 2]
    to_cam = c2w[:3, 3] - points
    dist = np.linalg.norm(to_cam, axis=1)
    cos = np.einsum("tc,tc->t", normals, to_cam) / np.maximum(dist, 1e-300)
    inside = (z > 0) & (u >= border_px) & (u <= width - border_px) & (v >= border_px) & (v <= height - border_px)
    f2 = K[0, 0] * K[1, 1]
    w = np.where(inside & (cos > 0), cos * f2 / zs ** 2, 0.0)
    return w, np.stack([u, v], 1)


def blend_views(samples: list, n_points: int, gains=None):
    """The weighted mean colour of sparse per-view samples: (T,C) colour (0 where unseen) and (T,) seen.

    samples[i]: (idx (K,), weight (K,), colour (K,C)) of the points view i sees; gains: (V,) factors on
    each view's colours (default 1)."""
    C = samples[0][2].shape[1] if samples and samples[0][2].ndim == 2 else 3
    num = np.zeros((n_points, C))
    den = np.zeros(n_points)
    for i, (idx, w, c) in enumerate(samples):
        g = 1.0 if gains is None else float(gains[i])
        np.add.at(num, idx, np.asarray(w, np.float64)[:, None] * np.asarray(c, np.float64) * g)
        np.add.at(den, idx, np.asarray(w, np.float64))
    seen = den > 0
    return np.where(seen[:, None], num / np.where(seen, den, 1.0)[:, None], 0.0), seen


def exposure_gains(samples: list, n_points: int, min_points: int = 100) -> np.ndarray:
    """(V,) one brightness gain per view that brings its samples to the weighted consensus of all views
    (the median ratio on the points it sees; the gains' geometric mean is 1). ``samples`` as for
    blend_views. A view that sees fewer than ``min_points`` points keeps gain 1."""
    V = len(samples)
    gains = np.ones(V)
    for _ in range(2):  # the consensus moves with the gains; a second pass settles it
        consensus = blend_views(samples, n_points, gains)[0].mean(1)
        for i, (idx, _, c) in enumerate(samples):
            lum = np.asarray(c, np.float64).mean(1)
            ok = lum > 1e-3
            if ok.sum() >= min_points:
                gains[i] = float(np.median(consensus[idx][ok] / lum[ok]))
        gains /= np.exp(np.mean(np.log(np.maximum(gains, 1e-6))))
    return gains


def face_adjacency(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (a, b) of faces that share an edge, each pair once per direction: (E,) a, (E,) b."""
    f = np.asarray(triangles, np.int64)
    F = len(f)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(F), 3)
    key = edges[:, 0] * (int(f.max(initial=0)) + 1) + edges[:, 1]
    order = np.argsort(key, kind="stable")
    key, owner = key[order], owner[order]
    same = key[1:] == key[:-1]
    a, b = owner[:-1][same], owner[1:][same]
    return np.concatenate([a, b]), np.concatenate([b, a])


def fill_unseen_faces(face_colour: np.ndarray, seen: np.ndarray, adjacency, max_rounds: int = 1000) -> np.ndarray:
    """Faces no view sees take the mean colour of their seen (or already filled) neighbours, ring by
    ring; faces cut off from every seen face take the mean of all seen faces.

    face_colour: (F,C); seen: (F,) bool. Returns (F,C)."""
    col = np.asarray(face_colour, np.float64).copy()
    known = np.asarray(seen, bool).copy()
    if not known.any():
        return col
    a, b = adjacency
    for _ in range(max_rounds):
        todo = ~known
        if not todo.any():
            break
        take = todo[a] & known[b]
        if not take.any():
            break
        acc = np.zeros_like(col)
        cnt = np.zeros(len(col))
        np.add.at(acc, a[take], col[b[take]])
        np.add.at(cnt, a[take], 1.0)
        new = cnt > 0
        col[new] = acc[new] / cnt[new, None]
        known |= new
    col[~known] = col[seen].mean(0)
    return col


def dilate_atlas(atlas: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """Every empty texel takes the colour of the nearest filled one, so that bilinear lookups and
    mipmaps at a chart's edge never blend in the empty gutter's colour. atlas (S,S,C), filled (S,S)."""
    import cv2

    if filled.all() or not filled.any():
        return atlas
    _, labels = cv2.distanceTransformWithLabels((~filled).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    # label k (1-based) is the k-th zero pixel of the input in row-major order: here the filled texels
    src = np.flatnonzero(filled.reshape(-1))
    out = atlas.reshape(-1, atlas.shape[-1])[src[labels.reshape(-1) - 1]]
    return out.reshape(atlas.shape)


def sample_atlas(atlas: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of (N,2) UVs in an (S,S,C) atlas (clamped at the edges): (N,C) float64."""
    S = atlas.shape[0]
    x = np.clip(uv[:, 0] * S - 0.5, 0, S - 1)
    y = np.clip((1.0 - uv[:, 1]) * S - 0.5, 0, S - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, S - 1), np.minimum(y0 + 1, S - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    a = atlas.astype(np.float64)
    return ((1 - fx) * (1 - fy) * a[y0, x0] + fx * (1 - fy) * a[y0, x1]
            + (1 - fx) * fy * a[y1, x0] + fx * fy * a[y1, x1])


def masked_psnr(rendered: np.ndarray, photo: np.ndarray, mask: np.ndarray, peak: float = 1.0) -> float:
    """PSNR (dB) of ``rendered`` against ``photo`` over the pixels of ``mask`` (nan where it is empty)."""
    m = np.asarray(mask, bool)
    if not m.any():
        return float("nan")
    err = np.mean((np.asarray(rendered, np.float64)[m] - np.asarray(photo, np.float64)[m]) ** 2)
    return float(10.0 * np.log10(peak ** 2 / max(err, 1e-12)))
