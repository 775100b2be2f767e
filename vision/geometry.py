"""Pure camera geometry on numpy arrays: conventions, projection, Sim(3) alignment, pose error.

Conventions used everywhere in the project:
- ``c2w`` is a 4x4 camera-to-world matrix in the OpenCV camera frame (+x right, +y down, +z forward).
  OpenGL / NeRF / Blender files use (+x right, +y up, +z backward): ``c2w_gl = c2w_cv @ diag(1,-1,-1,1)``.
- ``K`` is a 3x3 pinhole matrix in COLMAP's continuous pixel frame: the top-left pixel covers
  [0,1]x[0,1], so the centre of pixel (row i, column j) is at (j + 0.5, i + 0.5).
"""
from __future__ import annotations

import numpy as np

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def c2w_gl_to_cv(c2w_gl: np.ndarray) -> np.ndarray:
    """(...,4,4) OpenGL camera-to-world -> OpenCV camera-to-world (flip camera y and z axes)."""
    return np.asarray(c2w_gl, dtype=np.float64) @ GL_FROM_CV


def c2w_cv_to_gl(c2w_cv: np.ndarray) -> np.ndarray:
    return np.asarray(c2w_cv, dtype=np.float64) @ GL_FROM_CV


def pixel_centers(height: int, width: int) -> np.ndarray:
    """(H*W, 2) float64 (u, v) of pixel centres, row-major: pixel (i, j) -> (j + 0.5, i + 0.5)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([u.ravel() + 0.5, v.ravel() + 0.5], axis=-1)


def pixels_to_rays(uv: np.ndarray, K: np.ndarray, c2w: np.ndarray):
    """Rays through continuous pixel coordinates.

    uv: (N,2) pixel coordinates; K: (3,3); c2w: (4,4) OpenCV.
    Returns origins (N,3) and unit directions (N,3) in the world frame.
    """
    K = np.asarray(K, dtype=np.float64)
    x = (uv[:, 0] - K[0, 2] - K[0, 1] * (uv[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    d_cam = np.stack([x, y, np.ones_like(x)], axis=-1)
    d_world = d_cam @ c2w[:3, :3].T
    d_world /= np.linalg.norm(d_world, axis=-1, keepdims=True)
    origins = np.broadcast_to(c2w[:3, 3], d_world.shape).copy()
    return origins, d_world


def project(points: np.ndarray, K: np.ndarray, c2w: np.ndarray):
    """(N,3) world points -> (N,2) pixel coordinates and (N,) camera-z depths."""
    w2c = np.linalg.inv(c2w)
    p_cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = p_cam[:, 2]
    uv_h = p_cam @ np.asarray(K, dtype=np.float64).T
    return uv_h[:, :2] / uv_h[:, 2:3], z


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV c2w for a camera at ``eye`` looking at ``target`` with world ``up`` pointing image-up."""
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, forward, eye
    return c2w


def umeyama_sim3(src: np.ndarray, dst: np.ndarray):
    """Least-squares similarity with dst ≈ s * R @ src + t (Umeyama 1991).

    src, dst: (N,3) with N >= 3 non-collinear points. Returns (s, R (3,3), t (3,)).
    Computed about the centroids so that far-from-origin inputs keep their precision.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s)
    t = mu_d - s * R @ mu_s
    return s, R, t


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """(...,3,3) rotation -> (...) angle in degrees, stable near 0 and 180."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    cos = np.clip((tr - 1.0) / 2.0, -1.0, 1.0)
    # arccos loses precision near 0: use atan2 of |skew part| and cos
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                     R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    sin = np.linalg.norm(skew, axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def pose_errors(c2w_est: np.ndarray, c2w_true: np.ndarray) -> dict:
    """Align estimated cameras to the truth with Sim(3) on their centres, then compare.

    c2w_est, c2w_true: (N,4,4) OpenCV camera-to-world for the same N images, N >= 3.
    Returns rotation errors (deg) and centre errors both absolute (truth units) and relative to the
    truth's scene extent (the diagonal of the camera centres' bounding box).
    """
    c2w_est = np.asarray(c2w_est, dtype=np.float64)
    c2w_true = np.asarray(c2w_true, dtype=np.float64)
    s, R, t = umeyama_sim3(c2w_est[:, :3, 3], c2w_true[:, :3, 3])
    centres = s * c2w_est[:, :3, 3] @ R.T + t
    rot_aligned = R @ c2w_est[:, :3, :3]
    rot_err = rotation_angle_deg(np.swapaxes(c2w_true[:, :3, :3], -1, -2) @ rot_aligned)
    centre_err = np.linalg.norm(centres - c2w_true[:, :3, 3], axis=-1)
    true_c = c2w_true[:, :3, 3]
    extent = float(np.linalg.norm(true_c.max(0) - true_c.min(0)))
    return {
        "rotation_error_deg_median": float(np.median(rot_err)),
        "rotation_error_deg_max": float(rot_err.max()),
        "center_error_median": float(np.median(centre_err)),
        "center_error_max": float(centre_err.max()),
        "center_error_rel_median": float(np.median(centre_err) / extent) if extent > 0 else float("nan"),
        "center_error_rel_max": float(centre_err.max() / extent) if extent > 0 else float("nan"),
        "scene_extent": extent,
        "sim3_scale": s,
        "images_compared": int(len(c2w_est)),
    }


def robust_bounds(points: np.ndarray, percentile: float):
    """Per-axis [p, 100-p] percentile box of (N,3) points -> (lo (3,), hi (3,))."""
    lo = np.percentile(points, percentile, axis=0)
    hi = np.percentile(points, 100.0 - percentile, axis=0)
    return lo, hi


def triangulate(uv: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of one point seen at pixels ``uv`` (N,2) by N >= 2 cameras.

    K (N,3,3) with pixel centres at +0.5, c2w (N,4,4) OpenCV. Solved in normalised image coordinates
    and about the cameras' mean centre, so the system stays well conditioned at any scale or offset.
    """
    uv = np.asarray(uv, np.float64)
    K = np.asarray(K, np.float64)
    c2w = np.asarray(c2w, np.float64)
    origin = c2w[:, :3, 3].mean(0)
    rows = []
    for (u, v), k, m in zip(uv, K, c2w):
        x = np.linalg.solve(k, [u, v, 1.0])
        R = m[:3, :3].T
        t = -R @ (m[:3, 3] - origin)
        P = np.concatenate([R, t[:, None]], 1)
        rows.append(x[0] * P[2] - P[0])
        rows.append(x[1] * P[2] - P[1])
    _, _, Vt = np.linalg.svd(np.stack(rows))
    X = Vt[-1]
    return X[:3] / X[3] + origin


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares plane of (N,3) points -> (centroid, unit normal, RMS distance)."""
    p = np.asarray(points, np.float64)
    c = p.mean(0)
    _, S, Vt = np.linalg.svd(p - c, full_matrices=False)
    return c, Vt[-1], float(S[-1] / np.sqrt(len(p)))


def frame_from_axes(origin: np.ndarray, z_axis: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """4x4 rigid transform into a frame with the given origin, z axis and x axis (x_hint made
    orthogonal to z); maps world points to that frame."""
    z = np.asarray(z_axis, np.float64)
    z = z / np.linalg.norm(z)
    x = np.asarray(x_hint, np.float64) - z * np.dot(x_hint, z)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0, 0] if abs(z[0]) < 0.9 else [0, 1.0, 0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(origin, np.float64)
    return T


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    T = np.asarray(T, np.float64)
    return np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]


def skew(v: np.ndarray) -> np.ndarray:
    """3x3 cross-product matrix: skew(a) @ b == cross(a, b)."""
    x, y, z = np.asarray(v, np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def essential_from_poses(c2w_1: np.ndarray, c2w_2: np.ndarray) -> np.ndarray:
    """E with x2^T E x1 = 0 for normalised camera coordinates (x = (X/Z, Y/Z, 1)) of one point."""
    w2c_1, w2c_2 = np.linalg.inv(np.asarray(c2w_1, np.float64)), np.linalg.inv(np.asarray(c2w_2, np.float64))
    R = w2c_2[:3, :3] @ w2c_1[:3, :3].T
    t = w2c_2[:3, 3] - R @ w2c_1[:3, 3]
    return skew(t) @ R


def sampson_distance(x1: np.ndarray, x2: np.ndarray, E: np.ndarray) -> np.ndarray:
    """First-order geometric distance of correspondences (N,2) x1 <-> x2 (normalised coordinates) to
    the epipolar constraint of E, in the same normalised units (multiply by the focal length for pixels)."""
    h1 = np.c_[np.asarray(x1, np.float64), np.ones(len(x1))]
    h2 = np.c_[np.asarray(x2, np.float64), np.ones(len(x2))]
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = np.einsum("ij,ij->i", h2, Ex1)
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


# Pixel footprints: the size of one pixel at a distance, in the units of that distance. Two means of
# fx and fy are in use and stay apart until a study settles one (they differ only for non-square
# pixels, and moving either would move the grid's or the depth maps' resolution in the last bits).

def pixel_footprint(distance: float, K: np.ndarray) -> float:
    """One pixel's side at ``distance`` along the axis: distance / sqrt(fx fy) (the side of a square of
    the pixel's area). The depth stage's sweep step and its working resolution."""
    return float(distance) / float(np.sqrt(K[0, 0] * K[1, 1]))


def pixel_footprint_arithmetic(distance: float, K: np.ndarray) -> float:
    """distance / ((fx + fy) / 2): the variant the field's capacity and the fusion voxel are sized by."""
    return distance / (0.5 * (K[0, 0] + K[1, 1]))


def median_pixel_footprint(cams: list, aabb: np.ndarray) -> float:
    """Median over the views (dicts with ``K`` and ``c2w``) of one pixel's size at the distance of the
    box centre (``pixel_footprint_arithmetic``), in the box's units."""
    centre = aabb.mean(0)
    return float(np.median([pixel_footprint_arithmetic(np.linalg.norm(np.asarray(c["c2w"])[:3, 3] - centre),
                                                       np.asarray(c["K"])) for c in cams]))
