"""Keypoint refinement after mapping: each track's observations aligned to one reference patch, then the
observations that disagree with the model dropped and the model bundle-adjusted again.

Why: SIFT places a keypoint at a difference-of-Gaussians extremum, found independently in each photo, so
one track's observations disagree by a few tenths of a pixel. Aligning every observation to the same
reference patch makes them agree (the reference's own error only moves the 3D point), as pixel-perfect
SfM's keypoint adjustment does with learned features; here the photos' own grey levels are aligned,
with an affine warp started from the local surface plane. COLMAP's last bundle adjustment keeps every
observation within 4 px on a squared loss, which for errors of 0.05-0.3 px lets the few mismatches pull
the cameras; the observations further than ``outlier_sigma`` robust standard deviations are dropped.

align_patches() is the pure part (arrays in, arrays out); refine_model() reads the photos and edits the
pycolmap reconstruction in place.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from vision.photoconsistency import weighted_patch_ncc

N_PARAMS = 8  # shift (2), affine (4), photometric gain and bias (2)


def bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Image (H, W) or (H, W, C) sampled at array coordinates (pixel (0, 0)'s centre at 0, 0); clamped
    at the border. Returns x's shape, with C appended for a multi-channel image."""
    h, w = image.shape[:2]
    x = np.clip(x, 0.0, w - 1.0)
    y = np.clip(y, 0.0, h - 1.0)
    x0 = np.minimum(x.astype(np.int64), w - 2)
    y0 = np.minimum(y.astype(np.int64), h - 2)
    fx, fy = (x - x0).astype(image.dtype), (y - y0).astype(image.dtype)
    if image.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
    flat = image.reshape(h * w, *image.shape[2:])
    i = y0 * w + x0
    top = flat[i] * (1 - fx) + flat[i + 1] * fx
    bottom = flat[i + w] * (1 - fx) + flat[i + w + 1] * fx
    return top * (1 - fy) + bottom * fy


def _sampler(image: np.ndarray):
    """bilinear() on an (H, W, C) image through torch's grid_sample (on the GPU where there is one):
    the sampling is most of the alignment's time, and grid_sample took a fifth of numpy's on 2 cores.
    Coordinates are normalised in float64 before the cast, so they keep ~1e-4 px at 2000 px."""
    import torch

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    h, w, c = image.shape
    tensor = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.float32))[None].to(device)

    def sample(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        grid = np.stack([2.0 * x / (w - 1) - 1.0, 2.0 * y / (h - 1) - 1.0], -1).reshape(1, -1, 1, 2)
        grid = torch.from_numpy(grid.astype(np.float32)).to(device)
        out = torch.nn.functional.grid_sample(tensor, grid, mode="bilinear", padding_mode="border",
                                              align_corners=True)
        return out[0, :, :, 0].T.cpu().numpy().reshape(*x.shape, c)

    return sample


def patch_offsets(radius: int) -> tuple[np.ndarray, np.ndarray]:
    """The patch's pixel offsets (P, 2) and a Gaussian window over them (P,) that favours the centre,
    where the local-plane warp holds best."""
    from vision.photoconsistency import patch_offsets as square_patch

    offsets = square_patch(radius, 1)
    window = np.exp(-(offsets ** 2).sum(1) / (2 * (radius / 1.5) ** 2))
    return offsets, window


def align_patches(template: np.ndarray, image: np.ndarray, grad_x: np.ndarray, grad_y: np.ndarray,
                  centre: np.ndarray, affine: np.ndarray, offsets: np.ndarray, window: np.ndarray,
                  iterations: int = 10, tolerance_px: float = 1e-4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton alignment of N template patches (N, P) into one image: the patch point at offset g
    lies at centre + shift + A g, with I(x) = gain * template + bias. centre (N, 2) and affine (N, 2, 2)
    start it, in array coordinates. A patch stops after ``iterations``, or once its shift moves by less
    than ``tolerance_px``. Returns the shift (N, 2), the final affine (N, 2, 2) and the windowed normalised
    cross-correlation (N,) of the template with the warped patch."""
    n = len(template)
    sample = _sampler(np.stack([image, grad_x, grad_y], -1))
    shift = np.zeros((n, 2))
    A = np.array(affine, dtype=np.float64, copy=True)
    gain, bias = np.ones(n), np.zeros(n)
    gx, gy = offsets[:, 0].astype(np.float32), offsets[:, 1].astype(np.float32)
    template32, window32 = template.astype(np.float32), window.astype(np.float32)
    eye = 1e-9 * np.eye(N_PARAMS)

    def warp(k=slice(None)):
        return centre[k, None, :] + shift[k, None, :] + np.matmul(offsets[None], A[k].transpose(0, 2, 1))

    active = np.arange(n)  # a patch whose shift moved less than tolerance_px is done
    for _ in range(iterations):
        if not len(active):
            break
        k = active
        warped = warp(k)
        sampled = sample(warped[..., 0], warped[..., 1])
        I, Ix, Iy = sampled[..., 0], sampled[..., 1], sampled[..., 2]
        T = template32[k]
        residual = I - (gain[k, None] * T + bias[k, None]).astype(np.float32)
        # float32 normal equations: their terms are sums of 225 products of intensities and gradients
        J = np.empty((len(k), N_PARAMS, len(offsets)), np.float32)
        J[:, 0], J[:, 1], J[:, 6], J[:, 7] = Ix, Iy, -T, -1.0
        J[:, 2], J[:, 3], J[:, 4], J[:, 5] = Ix * gx, Ix * gy, Iy * gx, Iy * gy
        Jw = J * window32
        H = np.matmul(Jw, J.transpose(0, 2, 1)).astype(np.float64) + eye
        b = np.matmul(Jw, residual[..., None]).astype(np.float64)
        step = -np.linalg.solve(H, b)[..., 0]
        step[~np.isfinite(step).all(1)] = 0.0
        shift[k] += step[:, :2]
        A[k] += step[:, 2:6].reshape(len(k), 2, 2)
        gain[k] += step[:, 6]
        bias[k] += step[:, 7]
        active = k[np.abs(step[:, :2]).max(1) >= tolerance_px]
    warped = warp()
    ncc = weighted_patch_ncc(bilinear(image, warped[..., 0], warped[..., 1]), template, window)
    return shift, A, ncc


def _grey(path: Path, blur_px: float):
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FileNotFoundError(f"{path} could not be read for keypoint refinement")
    image = image.astype(np.float64) / 255.0
    if blur_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), blur_px)
    return image


def _observations(rec):
    """Every observation of a track of two or more: point index, image id, point2D index, keypoint."""
    pids = np.array(list(rec.points3D.keys()), dtype=np.int64)
    xyz = np.stack([rec.points3D[p].xyz for p in pids]) if len(pids) else np.zeros((0, 3))
    point, image, idx, xy = [], [], [], []
    for k, p in enumerate(pids):
        els = rec.points3D[int(p)].track.elements
        if len(els) < 2:
            continue
        for e in els:
            point.append(k)
            image.append(e.image_id)
            idx.append(e.point2D_idx)
    image = np.array(image, dtype=np.int64)
    idx = np.array(idx, dtype=np.int64)
    xy = np.array([rec.images[int(i)].point2D(int(j)).xy for i, j in zip(image, idx)]).reshape(-1, 2)
    return pids, xyz, np.array(point, dtype=np.int64), image, idx, xy


def _world_from_pixels(rec, image_id: int, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    im = rec.images[int(image_id)]
    cam = rec.cameras[im.camera_id]
    rays = np.c_[cam.cam_from_img(pixels), np.ones(len(pixels))]
    R = im.cam_from_world().rotation.matrix()
    return im.projection_center(), rays @ R  # world directions R^T d


def _project(rec, image_id: int, points: np.ndarray) -> np.ndarray:
    im = rec.images[int(image_id)]
    cam = rec.cameras[im.camera_id]
    M = im.cam_from_world().matrix()
    pc = points @ M[:, :3].T + M[:, 3]
    out = np.full((len(points), 2), np.nan)
    front = pc[:, 2] > 1e-12
    if front.any():
        out[front] = cam.img_from_cam(pc[front])
    return out


def refine_keypoints(rec, image_dir: Path, radius: int = 7, min_ncc: float = 0.8, max_shift_px: float = 1.5,
                     blur_px: float = 0.8, chunk: int = 4096, progress=None) -> dict:
    """Move every non-reference observation of every track onto the reference's patch (in place)."""
    import open3d as o3d

    t0 = time.perf_counter()
    pids, xyz, point, image, idx, xy = _observations(rec)
    if len(point) == 0:
        return {"observations": 0, "refined": 0, "seconds": 0.0}
    centres = {i: rec.images[i].projection_center() for i in rec.images.keys()}
    view = np.stack([centres[int(i)] for i in image]) - xyz[point]
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    # reference: the observation whose viewing direction is closest to the track's mean direction, the
    # one the others see least foreshortened from
    mean_dir = np.zeros((len(pids), 3))
    np.add.at(mean_dir, point, view)
    score = np.einsum("ij,ij->i", view, mean_dir[point])
    order = np.lexsort((-score, point))
    first = np.r_[True, point[order][1:] != point[order][:-1]]
    ref_of_point = np.full(len(pids), -1)
    ref_of_point[point[order][first]] = order[first]
    is_ref = np.zeros(len(point), bool)
    is_ref[ref_of_point[ref_of_point >= 0]] = True
    # the local plane: the sparse cloud's normal where it is one, else square to the reference's view
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
    normals = np.asarray(cloud.normals)
    has_ref = ref_of_point >= 0
    n_ref = view[ref_of_point[has_ref]]
    nn = normals[has_ref] * np.sign(np.einsum("ij,ij->i", normals[has_ref], n_ref))[:, None]
    plane_n = np.where((np.einsum("ij,ij->i", nn, n_ref) > 0.3)[:, None], nn, n_ref)
    normal = np.zeros((len(pids), 3))
    normal[has_ref] = plane_n
    # the reference pixel and its two unit neighbours, carried onto that plane
    corners = np.zeros((len(pids), 3, 3))
    ref_obs = ref_of_point[has_ref]
    ref_points = np.nonzero(has_ref)[0]
    for iid in np.unique(image[ref_obs]):
        sel = image[ref_obs] == iid
        k = ref_points[sel]
        px = xy[ref_obs[sel]]
        pix = np.concatenate([px, px + [1.0, 0.0], px + [0.0, 1.0]])
        C, d = _world_from_pixels(rec, iid, pix)
        d = d.reshape(3, len(k), 3).transpose(1, 0, 2)
        t = np.einsum("ij,ij->i", xyz[k] - C, normal[k])[:, None] / np.einsum("ikj,ij->ik", d, normal[k])
        corners[k] = C + t[..., None] * d
    targets = np.nonzero(~is_ref)[0]
    affine = np.full((len(point), 2, 2), np.nan)
    for iid in np.unique(image[targets]):
        sel = targets[image[targets] == iid]
        uv = _project(rec, iid, corners[point[sel]].reshape(-1, 3)).reshape(len(sel), 3, 2)
        affine[sel] = np.stack([uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]], -1)  # columns: d(uv)/du, d(uv)/dv
    def grey(iid):
        return _grey(Path(image_dir) / rec.images[int(iid)].name, blur_px)

    offsets, window = patch_offsets(radius)
    new_xy = xy.copy()
    refined = np.zeros(len(point), bool)
    shifts = np.full(len(point), np.nan)
    ok_affine = np.isfinite(affine).all((1, 2))
    todo = targets[ok_affine[targets]]
    ref_obs_of = ref_of_point[point]
    # every track's template first, one reference photo at a time, then the alignment one target photo at
    # a time: one photo in memory (13 MB at 1600 x 1067) however many there are, and the templates
    # (1.8 kB a track)
    refs = np.unique(ref_obs_of[todo])
    row = np.full(len(point), -1)
    row[refs] = np.arange(len(refs))
    templates = np.empty((len(refs), len(offsets)))
    ref_inside = np.zeros(len(refs), bool)
    for rid in np.unique(image[refs]):
        m = refs[image[refs] == rid]
        rimg = grey(rid)
        c = xy[m] - 0.5
        pts = c[:, None, :] + offsets[None]
        templates[row[m]] = bilinear(rimg, pts[..., 0], pts[..., 1])
        rh, rw = rimg.shape
        ref_inside[row[m]] = (c.min(1) >= radius) & (c[:, 0] + radius <= rw - 1) & (c[:, 1] + radius <= rh - 1)
    for iid in (progress(np.unique(image[todo])) if progress else np.unique(image[todo])):
        sel_all = todo[image[todo] == iid]
        img = grey(iid)
        gx, gy = np.gradient(img, axis=1), np.gradient(img, axis=0)
        h, w = img.shape
        for s in range(0, len(sel_all), chunk):
            sel = sel_all[s:s + chunk]
            template = templates[row[ref_obs_of[sel]]]
            inside = ref_inside[row[ref_obs_of[sel]]].copy()
            centre = xy[sel] - 0.5
            reach = np.abs(affine[sel]).sum(2) * radius + max_shift_px  # (N, 2): the patch's half-extent
            inside &= ((centre - reach).min(1) >= 0) & (centre[:, 0] + reach[:, 0] <= w - 1) \
                & (centre[:, 1] + reach[:, 1] <= h - 1)
            shift, A, ncc = align_patches(template, img, gx, gy, centre, affine[sel], offsets, window)
            det0 = np.linalg.det(affine[sel])
            ratio = np.linalg.det(A) / np.where(np.abs(det0) > 1e-12, det0, np.nan)
            norm = np.linalg.norm(shift, axis=1)
            good = inside & (ncc > min_ncc) & (norm < max_shift_px) & (ratio > 0.5) & (ratio < 2.0)
            new_xy[sel[good]] = xy[sel[good]] + shift[good]
            refined[sel[good]] = True
            shifts[sel[good]] = norm[good]
    for k in np.nonzero(refined)[0]:
        rec.images[int(image[k])].point2D(int(idx[k])).xy = new_xy[k]
    return {"observations": int(len(point)), "references": int(is_ref.sum()), "refined": int(refined.sum()),
            "median_shift_px": float(np.nanmedian(shifts)) if refined.any() else 0.0,
            "seconds": round(time.perf_counter() - t0, 3)}


def reprojection_errors(rec):
    """Every observation's reprojection error (px) with its image id, point2D index and point id."""
    rows = []
    for pid, p in rec.points3D.items():
        for e in p.track.elements:
            im = rec.images[e.image_id]
            uv = im.project_point(p.xyz)
            err = np.inf if uv is None else float(np.linalg.norm(uv - im.point2D(e.point2D_idx).xy))
            rows.append((err, e.image_id, e.point2D_idx, pid))
    return rows


def drop_outliers(rec, sigmas: float) -> tuple[int, float]:
    """Drop the observations further than ``sigmas`` robust standard deviations (1.4826 x the median
    error) from their reprojection; a point left with one observation goes. Returns how many and the
    threshold in pixels."""
    rows = reprojection_errors(rec)
    if not rows:
        return 0, 0.0
    threshold = sigmas * 1.4826 * float(np.median([r[0] for r in rows]))
    dropped = 0
    for err, iid, idx, pid in rows:
        if err > threshold and rec.exists_point3D(pid):
            if rec.point3D(pid).track.length() <= 2:
                rec.delete_point3D(pid)
            else:
                rec.delete_observation(iid, idx)
            dropped += 1
    return dropped, threshold


def bundle_adjust(rec, refine_principal_point: bool, threads: int) -> None:
    import pycolmap

    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_principal_point = refine_principal_point
    opts.print_summary = False
    opts.ceres.solver_options.num_threads = threads
    pycolmap.bundle_adjustment(rec, opts)


def refine_model(rec, image_dir: Path, cfg, threads: int, progress=None) -> dict:
    """Keypoints aligned, then ``outlier_rounds`` of dropping outliers and bundle adjustment."""
    t0 = time.perf_counter()
    before = float(rec.compute_mean_reprojection_error())
    out = {"reprojection_error_px_before": before}
    pp = cfg.refine_principal_point == "always"
    if cfg.refine_keypoints:
        out["keypoints"] = refine_keypoints(rec, image_dir, radius=cfg.keypoint_patch_radius,
                                            min_ncc=cfg.keypoint_min_ncc, progress=progress)
        bundle_adjust(rec, pp, threads)
    rounds = []
    for _ in range(cfg.outlier_rounds):
        dropped, threshold = drop_outliers(rec, cfg.outlier_sigma)
        rounds.append({"dropped": dropped, "threshold_px": round(threshold, 4)})
        bundle_adjust(rec, pp, threads)
    out["outlier_rounds"] = rounds
    out["reprojection_error_px_after"] = float(rec.compute_mean_reprojection_error())
    out["seconds"] = round(time.perf_counter() - t0, 3)
    return out
