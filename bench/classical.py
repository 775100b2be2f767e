"""The classical baseline: depth from OpenCV stereo (StereoSGBM on rectified neighbouring pairs), fused
into the same TSDF and cleaned by the same mesh stage as the NeRF path, so the NeRF stage has to earn
its place.

Everything works on the `rays` stage's artifacts (undistorted pinhole views in the normalised frame),
and writes depth maps in the `depth` stage's format so that `stages.fuse` reads them unchanged.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def _cv_K(K) -> np.ndarray:
    """Our K puts pixel centres at +0.5; OpenCV's remap and rectification index pixels at integers."""
    K = np.array(K, np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def choose_partner(i: int, cams: list[dict], min_angle_deg: float = 4.0, max_angle_deg: float = 35.0,
                   best_angle_deg: float = 12.0) -> int | None:
    """The view that makes the best stereo pair with view ``i``: viewing directions a moderate angle
    apart (enough baseline for depth, little enough for matching), else None."""
    c2w_i = np.asarray(cams[i]["c2w"])
    best, best_score = None, math.inf
    for j, c in enumerate(cams):
        if j == i:
            continue
        c2w_j = np.asarray(c["c2w"])
        cos = float(np.clip(c2w_i[:3, 2] @ c2w_j[:3, 2], -1, 1))
        ang = math.degrees(math.acos(cos))
        if not (min_angle_deg <= ang <= max_angle_deg):
            continue
        score = abs(math.log(ang / best_angle_deg))
        if score < best_score:
            best, best_score = j, score
    return best


def stereo_z_depth(img_i: np.ndarray, img_j: np.ndarray, K_i, K_j, c2w_i, c2w_j, near_far,
                   block: int = 5) -> np.ndarray:
    """Camera-z depth of view i (H, W) from the rectified pair (i, j), 0 where stereo found none.

    The disparity is found along the rectified baseline (transposing for a vertical pair, mirroring
    when partner j lies on the other side), then each pixel of view i looks its disparity up through
    its own rectified ray, so no splatting and no holes from resampling."""
    import cv2

    H, W = img_i.shape[:2]
    Ki, Kj = _cv_K(K_i), _cv_K(K_j)
    w2c_j = np.linalg.inv(np.asarray(c2w_j, np.float64))
    rel = w2c_j @ np.asarray(c2w_i, np.float64)  # camera i -> camera j
    R, T = rel[:3, :3], rel[:3, 3]
    no_dist = np.zeros(5)
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(Ki, no_dist, Kj, no_dist, (W, H), R.copy(), T.reshape(3, 1).copy(),
                                                flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1)
    # the rectified images keep the size; the maps place the pair on common rows (or columns)
    m1 = cv2.initUndistortRectifyMap(Ki, no_dist, R1, P1, (W, H), cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(Kj, no_dist, R2, P2, (W, H), cv2.CV_32FC1)
    gi = cv2.cvtColor(img_i, cv2.COLOR_RGB2GRAY) if img_i.ndim == 3 else img_i
    gj = cv2.cvtColor(img_j, cv2.COLOR_RGB2GRAY) if img_j.ndim == 3 else img_j
    ri = cv2.remap(gi, m1[0], m1[1], cv2.INTER_LINEAR)
    rj = cv2.remap(gj, m2[0], m2[1], cv2.INTER_LINEAR)
    vertical = abs(P2[1, 3]) > abs(P2[0, 3])
    f = P1[1, 1] if vertical else P1[0, 0]
    tx = P2[1, 3] if vertical else P2[0, 3]
    baseline = abs(tx) / f
    if vertical:
        ri, rj = ri.T.copy(), rj.T.copy()
    mirrored = tx > 0  # partner on the "left": mirror both so view i is the left image
    if mirrored:
        ri, rj = ri[:, ::-1].copy(), rj[:, ::-1].copy()
    near, far = float(near_far[0]), float(near_far[1])
    d_max = f * baseline / max(near, 1e-9)
    d_min = f * baseline / far
    min_disp = int(math.floor(d_min))
    num_disp = int(16 * math.ceil(max(d_max - min_disp, 16) / 16))
    num_disp = min(num_disp, 16 * 24)
    width = ri.shape[1]
    if min_disp + num_disp > width - 2 * block:
        # a close, wide-baseline pair: the search range must still fit in the rectified image
        num_disp = 16 * ((width - 2 * block - min_disp) // 16)
        if num_disp < 16:
            return np.zeros((H, W), np.float32)
    sgbm = cv2.StereoSGBM_create(minDisparity=min_disp, numDisparities=num_disp, blockSize=block,
                                 P1=8 * block * block, P2=32 * block * block, disp12MaxDiff=1,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disp = sgbm.compute(ri, rj).astype(np.float32) / 16.0
    disp[disp <= min_disp - 0.5] = np.nan
    if mirrored:
        disp = disp[:, ::-1]
    if vertical:
        disp = disp.T
    # each pixel of view i: its ray in the rectified frame, where it lands there, the disparity there
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(Ki).T
    rays_rect = rays @ R1.T
    pix = rays_rect @ P1[:3, :3].T
    pu = (pix[..., 0] / pix[..., 2]).astype(np.float32)
    pv = (pix[..., 1] / pix[..., 2]).astype(np.float32)
    d_at = cv2.remap(np.nan_to_num(disp, nan=-1.0), pu, pv, cv2.INTER_NEAREST, borderValue=-1.0)
    ok = d_at > 0
    z_rect = np.where(ok, f * baseline / np.where(ok, d_at, 1.0), 0.0)
    # point on the ray at rectified depth z_rect, back in camera i: its camera-z
    point_rect = rays_rect * (z_rect / np.where(ok, rays_rect[..., 2], 1.0))[..., None]
    z = (point_rect @ R1)[..., 2]  # R1^T p, third component
    z = np.where(ok & (z > near * 0.5) & (z < far), z, 0.0)
    return z.astype(np.float32)


def stereo_depth_maps(rays_dir: Path, out_dir: Path, names: list[str] | None = None, log=print) -> dict:
    """Write ``<name>.npz`` (z_depth, rgb) and views.json for every view in ``names`` (default all)."""
    import cv2

    rays_dir, out_dir = Path(rays_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cams = json.loads((rays_dir / "cameras.json").read_text())
    wanted = set(names) if names is not None else {c["name"] for c in cams}
    images = {c["name"]: cv2.imread(str(rays_dir / "images" / (c["name"] + ".png")))[..., ::-1].copy()
              for c in cams}
    rows = []
    for i, c in enumerate(cams):
        if c["name"] not in wanted:
            continue
        j = choose_partner(i, cams)
        H, W = c["height"], c["width"]
        if j is None:
            z = np.zeros((H, W), np.float32)
        else:
            o = cams[j]
            z = stereo_z_depth(images[c["name"]], images[o["name"]], c["K"], o["K"], c["c2w"], o["c2w"],
                               c["near_far"])
            if c.get("has_mask"):
                m = cv2.imread(str(rays_dir / "masks" / (c["name"] + ".png")), cv2.IMREAD_GRAYSCALE)
                if m is not None:
                    z[m <= 127] = 0.0
        np.savez_compressed(out_dir / f"{c['name']}.npz", z_depth=z, rgb=images[c["name"]])
        rows.append({"name": c["name"], "partner": None if j is None else cams[j]["name"],
                     "valid_fraction": round(float((z > 0).mean()), 4)})
    (out_dir / "views.json").write_text(json.dumps({"fused_depth": "stereo_sgbm", "views": rows}, indent=1))
    return {"views": len(rows), "valid_fraction": float(np.mean([r["valid_fraction"] for r in rows]))}
