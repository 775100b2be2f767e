"""Planes placed by the photos: each planar region's plane moved (and turned) to where the photos agree
on it best.

Why: the fused surface of a face inherits the depth maps' bias, and a region the radiance field saw
badly (the sample's through-hole walls, behind a soft density layer) comes out 0.1-0.2 % of the
diagonal off and tilted by degrees; a face with few triangulated points cannot be placed by them
either. A plane is a strong hypothesis: every pixel that sees the face carries its texture to every
other view through one homography, so thousands of pixels vote on three numbers. On the sample with
its true cameras this puts every face within 0.02 % of the diagonal of the truth.

Score of a plane hypothesis: for pairs of views that both see the region (a reference and the sources
nearest to it in direction), the source image is carried onto the reference through the plane
(plane_homography) and compared in small windows (masked_window_ncc); the mean NCC over a fixed set of
reference pixels, averaged over the pairs. The set: the reference's pixels on the region that every
hypothesis of a narrow sweep (the start plane, for a wide one) carries onto the region in the source,
two pixels in from its edge there. A set that changed with the hypothesis would favour the hypotheses
that keep more pixels; a pixel carried onto an occluder by some hypotheses pulls the sweep away from
it (pair_pixels). Visibility comes from the current mesh, ray cast in every view (region_labels).

Conventions: pixel centres at +0.5; ``K`` pinhole; ``c2w`` OpenCV camera-to-world, in the frame the
planes are in (n . x = offset).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vision.photoconsistency import masked_window_ncc, plane_homography

from .square import nearest_square, sides_azimuth


@dataclass
class PhotoPlanes:
    """What placing planes by the photos takes (mesh.planes.photometric and the keys it names)."""
    views: list
    span: float
    """Offsets tried either side, in the frame's units."""
    max_tilt_deg: float
    square_deg: float = 0.0
    """refine_planes's square test: within this of square (0: none)."""
    square_ncc_drop: float = 0.0
    relief_height: float = 0.0
    """Relief up to this high on a placed plane is tested by the photos (relief_seen; 0: none)."""
    relief_ncc_drop: float = 0.0
    """The NCC the plane may score under the relief's own surface, and still take it."""


@dataclass
class View:
    K: np.ndarray
    c2w: np.ndarray
    gray: np.ndarray
    """(H, W) float32 in 0..1."""


def load_views(cams: list, images_dir, frame_from_world: np.ndarray) -> list[View]:
    """The rays stage's undistorted images as grey, with their cameras moved by the rigid
    ``frame_from_world`` (the cleanup's levelled frame)."""
    import cv2

    from stages.base import StageError

    T = np.asarray(frame_from_world, np.float64)
    views = []
    for c in cams:
        path = images_dir / (c["name"] + ".png")
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise StageError(f"{path}: cannot be read as an image; rerun the `rays` stage (--from rays)")
        views.append(View(np.asarray(c["K"], np.float64), T @ np.asarray(c["c2w_world"], np.float64),
                          img.astype(np.float32) / 255.0))
    return views


def _ray_directions(K, c2w, u, v):
    """Rays' directions (not unit) in the frame for pixel coordinates (u, v), centres at +0.5: the ray
    parameter along them is the camera's z depth."""
    return np.stack([u, v, np.ones_like(u)], -1) @ (np.asarray(c2w)[:3, :3] @ np.linalg.inv(K)).T


def _plane_depth(C, d, normal, offset: float):
    """The ray parameter where rays C + t d meet the plane normal . x = offset (huge where parallel)."""
    n = np.asarray(normal, np.float64)
    denom = d @ n
    return (offset - n @ C) / np.where(np.abs(denom) > 1e-12, denom, 1e-12)


def _direction_to(view, centre):
    """Unit vector from ``centre`` to the view's camera."""
    d = view.c2w[:3, 3] - centre
    return d / np.linalg.norm(d)


def plane_to_pixels(K_ref, c2w_ref, K_src, c2w_src, normal, offset, u, v):
    """Reference pixel coordinates (u, v) (continuous, centres at +0.5) carried through the plane
    n . x = offset into the source view: (u_src, v_src, ok), ok where the point is in front of both
    cameras."""
    d = _ray_directions(K_ref, c2w_ref, u, v)
    C = np.asarray(c2w_ref)[:3, 3]
    lam = _plane_depth(C, d, normal, offset)
    X = C + lam[..., None] * d
    w2c = np.linalg.inv(np.asarray(c2w_src, np.float64))
    p = (X @ w2c[:3, :3].T + w2c[:3, 3]) @ np.asarray(K_src).T
    z = p[..., 2]
    ok = (lam > 0) & (z > 1e-12)
    z = np.where(ok, z, 1.0)
    return p[..., 0] / z, p[..., 1] / z, ok


def ray_scene(vertices, triangles):
    """An open3d RaycastingScene of the mesh."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(triangles).astype(np.uint32)))
    return scene


def region_labels(views: list[View], vertices, triangles, planes: list[dict], tol: float,
                  max_angle_deg: float = 45.0, box_grow: float = 4.0) -> list[np.ndarray]:
    """Per view, (H, W) int32: the region each pixel sees, -1 for none. The mesh is ray cast; a pixel
    sees a region when the point it hits lies within ``tol`` of the region's plane and inside the box
    of the region's faces (grown by ``box_grow`` tol: the faces found are often only the face's
    smoother part), on a face turned within ``max_angle_deg`` of the plane
    (the nearest plane where two qualify). By position and not by face: a rough face the plane finder
    left out still shows the region's texture."""
    import open3d as o3d

    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    scene = ray_scene(v, f)
    grow = box_grow * tol
    boxes = [(v[np.unique(f[p["faces"]])].min(0) - grow, v[np.unique(f[p["faces"]])].max(0) + grow) for p in planes]
    cos_max = np.cos(np.radians(max_angle_deg))
    out = []
    for view in views:
        H, W = view.gray.shape
        u, w = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        d = _ray_directions(view.K, view.c2w, u, w).reshape(-1, 3)
        rays = np.concatenate([np.broadcast_to(view.c2w[:3, 3], d.shape), d], 1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        ok = np.nonzero(np.isfinite(t))[0]
        X = view.c2w[:3, 3] + d[ok] * t[ok, None].astype(np.float64)
        fn = hit["primitive_normals"].numpy()[ok].astype(np.float64)
        best = np.full(len(ok), np.inf)
        lab_hit = np.full(len(ok), -1, np.int32)
        for i, (p, (lo, hi)) in enumerate(zip(planes, boxes)):
            n = np.asarray(p["normal"], np.float64)
            dist = np.abs(X @ n - p["offset"])
            sel = (dist < tol) & (dist < best)
            sel[sel] &= np.all((X[sel] >= lo) & (X[sel] <= hi), 1) & (np.abs(fn[sel] @ n) > cos_max)
            lab_hit[sel], best[sel] = i, dist[sel]
        lab = np.full(len(t), -1, np.int32)
        lab[ok] = lab_hit
        out.append(lab.reshape(H, W))
    return out


def view_pairs(views: list[View], labels: list[np.ndarray], region: int, centre: np.ndarray, min_pixels: int,
               max_refs: int, sources: int, min_angle_deg: float = 3.0, max_angle_deg: float = 60.0):
    """(ref, src) pairs for a region: the ``max_refs`` views that see most of it, each with the
    ``sources`` views seeing it whose direction to ``centre`` is nearest its own (in that order, round
    the references)."""
    counts = np.array([(lab == region).sum() for lab in labels])
    seeing = [i for i in np.argsort(-counts, kind="stable") if counts[i] >= min_pixels]

    def direction(i):
        return _direction_to(views[i], centre)

    per_ref = []
    for r in seeing[:max_refs]:
        near = []
        for s in seeing:
            ang = float(np.degrees(np.arccos(np.clip(direction(s) @ direction(r), -1, 1))))
            if s != r and min_angle_deg <= ang <= max_angle_deg:
                near.append((ang, s))
        per_ref.append([(r, s) for _, s in sorted(near)[:sources]])
    # each reference's nearest source first, then the second nearest...: a budget of pixels that stops
    # early still spans many views
    return [pr[k] for k in range(sources) for pr in per_ref if k < len(pr)]


@dataclass
class PairPixels:
    """What one (reference, source) pair judges a region's hypotheses on: the reference crop and its
    pixel centres, and the fixed pixels (see score_hypotheses)."""
    ref: View
    src: View
    gray: np.ndarray
    u: np.ndarray
    v: np.ndarray
    mask: np.ndarray
    fixed: np.ndarray


def pair_pixels(views, labels, pairs, region: int, visibility: list, win: int, min_std: float, min_pixels: int,
                max_pixels: int, edge_px: int = 2, masks: dict | None = None) -> list[PairPixels]:
    """The pairs' fixed pixels: the reference's pixels on the region, textured, that every plane in
    ``visibility`` carries onto the region in the source; pairs with fewer than ``min_pixels`` dropped,
    and no more pairs taken once ``max_pixels`` are reached (a large face has plenty). Why every plane
    of a sweep: a pixel that one hypothesis carries onto an occluder in the source (the rim in front of
    a hole's wall) scores low there and nowhere else, and pulls the sweep away from that side (0.2 %
    of the diagonal on the sample's walls with visibility from one plane only). ``masks``: a dict kept
    between calls for one region, holding each view's region masks once made."""
    import cv2

    masks = {} if masks is None else masks

    def region_masks(i):
        if i not in masks:
            closed = _closed(labels[i] == region, edge_px)
            # two pixels in from the region's edge, for a source: a pixel there mixes the region with what
            # is next to it (an occluding rim: the sample's hole walls read 0.1 % of the diagonal into the hole)
            inner = cv2.erode(closed, np.ones((2 * edge_px + 1,) * 2, np.uint8), borderType=cv2.BORDER_CONSTANT,
                              borderValue=0).astype(np.float32)
            masks[i] = (closed > 0, inner)
        return masks[i]

    out, total = [], 0
    for r, s in pairs:
        if total >= max_pixels:
            break
        ref, src = views[r], views[s]
        on = region_masks(r)[0]
        ys, xs = np.nonzero(on)
        H, W = on.shape
        y0, y1 = max(ys.min() - win, 0), min(ys.max() + win + 1, H)
        x0, x1 = max(xs.min() - win, 0), min(xs.max() + win + 1, W)
        u, v = np.meshgrid(np.arange(x0, x1) + 0.5, np.arange(y0, y1) + 0.5)
        src_on = region_masks(s)[1]
        mask = on[y0:y1, x0:x1].copy()
        for plane in visibility:
            mx, my, front = _carried(ref, src, plane, u, v)
            seen = cv2.remap(src_on, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
            mask &= front & (seen > 0.5)
        gray = ref.gray[y0:y1, x0:x1]
        _, fixed = masked_window_ncc(gray, gray, mask, win, min_std)
        if fixed.sum() < min_pixels:
            continue
        out.append(PairPixels(ref, src, gray, u, v, mask, fixed))
        total += int(fixed.sum())
    return out


def _closed(mask: np.ndarray, px: int) -> np.ndarray:
    """A region's pixels with its gaps up to 2 ``px`` wide closed (uint8): the rough surface a region was
    found on leaves holes in it where its faces turn too far or stray from the plane."""
    import cv2

    k = np.ones((2 * px + 1,) * 2, np.uint8)
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, k, borderType=cv2.BORDER_CONSTANT, borderValue=0)


def _carried(ref: View, src: View, plane, u, v):
    us, vs, front = plane_to_pixels(ref.K, ref.c2w, src.K, src.c2w, plane[0], plane[1], u, v)
    # cv2 puts pixel centres at integers
    return (us - 0.5).astype(np.float32), (vs - 0.5).astype(np.float32), front


def _warped(pp: "PairPixels", plane) -> np.ndarray:
    """The source carried onto the reference crop through the plane; -1 where it has nothing (off its
    image, or the plane behind a camera)."""
    import cv2

    H, a = plane_homography(pp.ref.K, pp.ref.c2w, pp.src.K, pp.src.c2w, plane[0], plane[1])
    h, w = pp.u.shape
    x0, y0 = pp.u[0, 0], pp.v[0, 0]  # the crop's first pixel centre
    corners = np.array([[x0, y0, 1], [x0 + w, y0, 1], [x0, y0 + h, 1], [x0 + w, y0 + h, 1]], np.float64)
    ray = corners @ (pp.ref.c2w[:3, :3] @ np.linalg.inv(pp.ref.K)).T @ np.asarray(plane[0], np.float64)
    z = corners @ H[2]
    if not (np.all(np.sign(ray) == np.sign(a)) and np.all(np.sign(z) == np.sign(a))):
        # part of the crop sees the plane behind a camera: per pixel (both signs are linear in the
        # pixel, so the corners decide when they agree)
        mx, my, front = _carried(pp.ref, pp.src, plane, pp.u, pp.v)
        out = cv2.remap(pp.src.gray, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
        return np.where(front, out, -1.0).astype(np.float32)
    # crop index (x, y) -> pixel centre (x0 + x, y0 + y) -> source pixel -> cv2's integer centres
    T_ref = np.array([[1.0, 0, x0], [0, 1.0, y0], [0, 0, 1]])
    T_src = np.array([[1.0, 0, -0.5], [0, 1.0, -0.5], [0, 0, 1]])
    return cv2.warpPerspective(pp.src.gray, T_src @ H @ T_ref, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)


def score_hypotheses(prepared: list[PairPixels], hypotheses: list, win: int, min_std: float) -> np.ndarray:
    """Mean NCC of each (normal, offset) hypothesis: per pair the mean over its fixed pixels of the NCC
    of the reference's window with the source carried onto it through the plane, then the mean over the
    pairs. (N,) scores; zeros without pairs."""
    import cv2

    total = np.zeros(len(hypotheses))
    kernel = np.ones((win, win), np.uint8)
    for pp in prepared:
        scores = []
        for plane in hypotheses:
            warped = _warped(pp, plane)
            inside = warped >= 0
            ncc, _ = masked_window_ncc(pp.gray, np.where(inside, warped, 0.0), pp.mask, win, min_std)
            # a window the source cannot show (off its image, behind it) does not agree
            whole = cv2.erode(inside.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
            scores.append(np.where(whole, ncc, 0.0)[pp.fixed].mean())
        total += np.array(scores)
    return total / max(len(prepared), 1)


def _peak(values: np.ndarray, scores: np.ndarray):
    """Arg-max of sampled scores with a parabola through the best three (an interior maximum), or
    None at the ends of the sweep (the optimum lies outside it)."""
    i = int(np.argmax(scores))
    if i == 0 or i == len(scores) - 1:
        return None
    a, b, c = scores[i - 1], scores[i], scores[i + 1]
    den = a - 2 * b + c
    frac = 0.5 * (a - c) / den if den < 0 else 0.0
    return float(values[i] + np.clip(frac, -0.5, 0.5) * (values[i + 1] - values[i]))


def refine_plane(views, labels, region: int, normal, offset: float, centre, span: float, upright: bool,
                 fixed: bool, max_tilt_deg: float, win: int = 5, min_std: float = 0.02, min_pixels: int = 60,
                 max_refs: int = 12, sources: int = 3, coarse_steps: int = 21, max_pixels: int = 60000,
                 min_ncc: float = 0.5, square=None, square_ncc_drop: float = 0.0):
    """One region's plane placed by the photos: its offset swept over +-``span``; then its tilt about
    ``centre`` over +-``max_tilt_deg`` (an ``upright`` plane only about the vertical, a ``fixed`` one not
    at all, any other about two axes); then the offset once more, finer, over three coarse steps. A
    region whose best coarse score stays under ``min_ncc`` is left (on robovision's dim, shiny objects
    the best planes score 0.1-0.4, against 0.85-0.98 on the sample's textured faces).
    ``square``: a function of the placed plane's normal giving the square one nearest it (or None); that
    plane, its offset swept as the last, is taken instead when on the same pixels its score is at most
    ``square_ncc_drop`` under the placed plane's: where the photos cannot tell the two apart (a dark
    wall), the square one is the better guess.
    Returns (normal, offset, info), or (None, None, {"skipped": why}) when too few views see it or an
    optimum lies at the end of a sweep (outside it)."""
    n0 = n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    c = np.asarray(centre, np.float64)
    pairs = view_pairs(views, labels, region, c, min_pixels, max_refs, sources)

    def skipped(why, **more):
        return None, None, {"skipped": why, **more}

    if not pairs:
        return skipped(f"no two views see {min_pixels} pixels of it", unseen=True)

    masks: dict = {}
    prepared = pair_pixels(views, labels, pairs, region, [(n, float(offset))], win, min_std, min_pixels, max_pixels,
                           masks=masks)
    if not prepared:
        return skipped(f"no view pair shares {min_pixels} textured pixels of it", unseen=True)
    used = [prepared]

    def sweep(hyps, every=False):
        """Scores of the hypotheses; ``every``: on the pixels all of them carry onto the region (a
        narrow sweep), else on those the start plane does (a wide one, which would leave few)."""
        if every:
            fixed = pair_pixels(views, labels, pairs, region, hyps, win, min_std, min_pixels, max_pixels, masks=masks)
            if fixed:
                used[0] = fixed
                return score_hypotheses(fixed, hyps, win, min_std)
        return score_hypotheses(prepared, hyps, win, min_std)

    def sweep_offset(n, d, half, steps, every=False):
        shifts = np.linspace(-half, half, steps)
        scores = sweep([(n, d + s) for s in shifts], every)
        best = _peak(shifts, scores)
        return (None if best is None else d + best), scores

    d0 = float(offset)
    start = sweep([(n, d0)])
    d, coarse = sweep_offset(n, d0, span, coarse_steps)
    if coarse.max() < min_ncc:
        # weak texture or a surface that is not this plane: the photos cannot place it
        return skipped(f"the photos agree too little on it (NCC {coarse.max():.2f} at best, under {min_ncc})")
    if d is None:
        end = float(np.sign(np.argmax(coarse) - (coarse_steps - 1) / 2)) * span
        return skipped("the photos agree best at the end of the offsets tried", best_shift_beyond=end)
    step = 2 * span / (coarse_steps - 1)
    axes = []
    if upright and not fixed:
        axes = [np.cross([0.0, 0.0, 1.0], n)]
    elif not fixed:
        t1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        axes = [t1, np.cross(n, t1)]
    for axis in axes:
        axis = axis / np.linalg.norm(axis)
        turn = 0.0
        # whole degrees first, then quarters about the best
        for half, steps, every in ((max_tilt_deg, 2 * int(np.ceil(max_tilt_deg)) + 1, False), (1.0, 9, True)):
            tilts = turn + np.radians(np.linspace(-half, half, steps))
            cands = [n * np.cos(a) + axis * np.sin(a) for a in tilts]
            # turned about the region's centre: the plane keeps its place there
            at_centre = d - n @ c
            scores = sweep([(m, float(m @ c) + at_centre) for m in cands], every)
            best = _peak(tilts, scores)
            if best is None:
                return skipped("the photos agree best at the end of the turns tried")
            turn = best
        m = n * np.cos(turn) + axis * np.sin(turn)
        m /= np.linalg.norm(m)
        d = float(m @ c) + (d - n @ c)
        n = m  # the second axis (normal x first) stays orthogonal to the turned normal
    # the turn can move the best offset by more than a coarse step away from the centre
    d_fine, _ = sweep_offset(n, d, 3 * step, 25, every=True)
    if d_fine is None:
        return skipped("the photos agree best at the end of the fine offsets tried")
    squared = {}
    m = square(n) if square is not None else None
    if m is not None and not np.array_equal(m, n):
        d_m, _ = sweep_offset(m, float(m @ c) + (d_fine - n @ c), 3 * step, 25, every=True)
        if d_m is not None:
            placed_ncc, square_ncc = sweep([(n, d_fine), (m, d_m)], every=True)
            squared = {"square_deg": float(np.degrees(np.arccos(np.clip(m @ n, -1, 1)))),
                       "ncc_placed": float(placed_ncc), "ncc_square": float(square_ncc),
                       "taken": bool(square_ncc >= placed_ncc - square_ncc_drop)}
            if squared["taken"]:
                n, d_fine = m, d_m
    end = sweep([(n, d_fine)])
    pixels = sum(int(pp.fixed.sum()) for pp in used[0])
    turned = float(np.degrees(np.arccos(np.clip(n @ n0, -1, 1))))
    # how far the plane moved along its normal at the region's centre
    shift = float((n0 @ c - d0) - (n @ c - d_fine))
    info = {"pairs": len(used[0]), "pixels": pixels, "shift": shift, "turned_deg": turned,
            "ncc_before": float(start[0]), "ncc_after": float(end[0])}
    if squared:
        info["square_by_photos"] = squared
    return n, d_fine, info


def placed(info) -> bool:
    """Whether refine_planes moved the plane (its info is not a skip)."""
    return bool(info) and "skipped" not in info


def refine_planes(planes: list[dict], vertices, triangles, views: list[View], span: float, max_tilt_deg: float,
                  levelled: bool, tol: float, square_deg: float = 0.0, square_ncc_drop: float = 0.0) -> list[dict]:
    """refine_plane for each region (find_planes's dicts, updated in place: normal, offset). In a
    ``levelled`` frame a plane already exactly upright or level (square_planes) stays so, and a level one
    or one square to the sides is only moved, not turned. Returns per
    plane its info ({"skipped": why} where it was left as it was). ``tol``: how near its plane a surface
    point belongs to a region (region_labels). With ``square_deg`` (levelled only) a plane the photos
    placed within that angle of square (square.nearest_square: level, or upright and onto the sides) is
    squared when the photos score the square plane at most ``square_ncc_drop`` under it (refine_plane)."""

    labels = region_labels(views, vertices, triangles, planes, tol)
    square = None
    if levelled and square_deg > 0:
        # the sides square_planes turned the walls onto, else their direction as this wider limit sees it
        onto = [p["normal"] for p in planes if p.get("square_to_sides")]
        sides = float(np.arctan2(onto[0][1], onto[0][0])) if onto else sides_azimuth(planes, square_deg)

        def square(n):
            sq = nearest_square(n, sides, square_deg)
            return None if sq is None else sq[0]
    out: list[dict] = []
    for i, p in enumerate(planes):
        n = np.asarray(p["normal"], np.float64)
        upright = levelled and abs(n[2]) < 1e-9
        # a level plane, or an upright one square to the sides (square_planes), keeps its orientation
        fixed = levelled and (abs(abs(n[2]) - 1.0) < 1e-9 or bool(p.get("square_to_sides")))
        normal, offset, info = refine_plane(views, labels, i, n, float(p["offset"]), p["centre"], span, upright,
                                            fixed, max_tilt_deg, square=None if fixed else square,
                                            square_ncc_drop=square_ncc_drop)
        if normal is not None:
            p["normal"], p["offset"] = normal, offset
        out.append(info)
    return out


def _depth_warp(ref: View, src: View, t: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The source image carried onto the reference pixels (u, v) (centres at +0.5) at ray depths ``t``
    (the ray parameter of the reference's direction K^-1 (u, v, 1), turned into the frame): -1 where
    the depth is not finite, the point is behind the source or off its image."""
    import cv2

    d = _ray_directions(ref.K, ref.c2w, u, v)
    ok = np.isfinite(t) & (t > 0)
    X = ref.c2w[:3, 3] + np.where(ok, t, 0.0)[..., None] * d
    w2c = np.linalg.inv(src.c2w)
    p = (X @ w2c[:3, :3].T + w2c[:3, 3]) @ src.K.T
    ok &= p[..., 2] > 1e-9
    z = np.where(ok, p[..., 2], 1.0)
    mx = np.where(ok, p[..., 0] / z - 0.5, -10.0).astype(np.float32)
    my = np.where(ok, p[..., 1] / z - 0.5, -10.0).astype(np.float32)
    return cv2.remap(src.gray, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)


def relief_seen(views: list[View], vertices, triangles, plane: dict, relief: np.ndarray, win: int = 5,
                min_std: float = 0.02, min_pixels: int = 10, min_total: int = 50, max_refs: int = 6, sources: int = 2,
                min_angle_deg: float = 3.0, max_angle_deg: float = 45.0, scene=None) -> dict:
    """Whether the photos see a relief on a region (planes.enclosed_relief: ``relief``, vertex indices)
    or only the plane under it. The mesh is ray cast about the relief in every view; the references are
    the views where most pixels land on its faces, each with the ``sources`` views nearest in direction
    to it. Each source is carried onto the reference twice: at the mesh's depth (the relief) and at the
    plane's (n . x = offset), and compared in windows (masked_window_ncc) on the relief's textured pixels.
    A view takes part where ``min_pixels`` land on the relief (the sample's 4 mm lump is 3 pixels wide
    in its photos); the windows about them reach onto the plane round it, which both hypotheses carry
    alike. Returns {"pairs", "pixels", "ncc_surface", "ncc_plane"} (pixel-weighted means), or
    {"skipped": why} with fewer than ``min_total`` pixels in all. ``scene``: the mesh's open3d
    RaycastingScene, when the caller tests several reliefs on it."""
    import open3d as o3d

    v, f = np.asarray(vertices, np.float64), np.asarray(triangles, np.int64)
    on = np.isin(f, relief).any(1)
    n, off = np.asarray(plane["normal"], np.float64), float(plane["offset"])
    centre = v[relief].mean(0)
    scene = ray_scene(v, f) if scene is None else scene
    seen = []  # per view: (crop box, u, v, mesh depth, relief pixels) or None
    for view in views:
        H, W = view.gray.shape
        w2c = np.linalg.inv(view.c2w)
        p = (v[relief] @ w2c[:3, :3].T + w2c[:3, 3]) @ view.K.T
        if (p[:, 2] <= 0).any():
            seen.append(None)
            continue
        px = p[:, :2] / p[:, 2:]
        x0, y0 = np.maximum(np.floor(px.min(0)).astype(int) - 2 * win, 0)
        x1, y1 = np.minimum(np.ceil(px.max(0)).astype(int) + 2 * win, [W, H])
        if x1 - x0 < win or y1 - y0 < win:
            seen.append(None)
            continue
        u, w = np.meshgrid(np.arange(x0, x1) + 0.5, np.arange(y0, y1) + 0.5)
        d = _ray_directions(view.K, view.c2w, u, w).reshape(-1, 3)
        rays = np.concatenate([np.broadcast_to(view.c2w[:3, 3], d.shape), d], 1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy().astype(np.float64).reshape(u.shape)
        prim = hit["primitive_ids"].numpy().reshape(u.shape)
        mine = np.isfinite(t) & on[np.where(np.isfinite(t), prim, 0).astype(np.int64)]
        seen.append((x0, y0, x1, y1, u, w, t, mine) if mine.sum() >= min_pixels else None)
    counts = np.array([0 if s is None else int(s[7].sum()) for s in seen])
    refs = [int(i) for i in np.argsort(-counts, kind="stable")[:max_refs] if counts[i] >= min_pixels]
    seeing = [i for i in range(len(views)) if counts[i] >= min_pixels]
    if not refs:
        return {"skipped": f"no view sees {min_pixels} pixels of it"}

    pairs, pixels, surface, flat = 0, 0, 0.0, 0.0
    for r in refs:
        x0, y0, x1, y1, u, w, t, mine = seen[r]
        ref = views[r]
        t_plane = _plane_depth(ref.c2w[:3, 3], _ray_directions(ref.K, ref.c2w, u, w), n, off)
        to_r = _direction_to(ref, centre)
        near = sorted((float(np.degrees(np.arccos(np.clip(_direction_to(views[s], centre) @ to_r, -1, 1)))), s)
                      for s in seeing if s != r)
        for _, s in [a for a in near if min_angle_deg <= a[0] <= max_angle_deg][:sources]:
            at_mesh = _depth_warp(ref, views[s], t, u, w)
            at_plane = _depth_warp(ref, views[s], t_plane, u, w)
            mask = (at_mesh >= 0) & (at_plane >= 0)
            gray = ref.gray[y0:y1, x0:x1]
            _, fixed = masked_window_ncc(gray, gray, mask, win, min_std)
            fixed &= mine
            if fixed.sum() < min_pixels:
                continue
            k = int(fixed.sum())
            surface += k * float(masked_window_ncc(gray, at_mesh, mask, win, min_std)[0][fixed].mean())
            flat += k * float(masked_window_ncc(gray, at_plane, mask, win, min_std)[0][fixed].mean())
            pairs, pixels = pairs + 1, pixels + k
    if pixels < min_total:
        return {"skipped": f"the view pairs share {pixels} textured pixels of it, under {min_total}"}
    return {"pairs": pairs, "pixels": pixels, "ncc_surface": surface / pixels, "ncc_plane": flat / pixels}
