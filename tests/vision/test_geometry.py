"""Camera conventions and Sim(3) alignment against hand-computed and closed-form cases."""
import numpy as np
import pytest

from vision.geometry import (c2w_cv_to_gl, c2w_gl_to_cv, look_at, pixel_centers, pixels_to_rays, pose_errors,
                               project, rotation_angle_deg, umeyama_sim3)


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_pixel_centre_convention_hand_case():
    # 2x2 image, f = 2, principal point at the image centre (1, 1): the top-left pixel centre is
    # (0.5, 0.5), half a pixel left of and above the centre, so its ray is (-0.25, -0.25, 1).
    uv = pixel_centers(2, 2)
    assert np.allclose(uv, [[0.5, 0.5], [1.5, 0.5], [0.5, 1.5], [1.5, 1.5]])
    K = np.array([[2.0, 0, 1.0], [0, 2.0, 1.0], [0, 0, 1]])
    o, d = pixels_to_rays(uv, K, np.eye(4))
    expected = np.array([-0.25, -0.25, 1.0]) / np.linalg.norm([-0.25, -0.25, 1.0])
    assert np.allclose(d[0], expected, atol=1e-15)
    assert np.allclose(o, 0)


def test_opengl_opencv_hand_case():
    # A Blender camera at (0, -4, 0) looking along +y (world), with +z up: in OpenGL axes its
    # backward axis (+z_cam) points to -y and up (+y_cam) to +z.
    c2w_gl = np.array([[1.0, 0, 0, 0], [0, 0, -1, -4], [0, 1, 0, 0], [0, 0, 0, 1]])
    c2w_cv = c2w_gl_to_cv(c2w_gl)
    assert np.allclose(c2w_cv[:3, 2], [0, 1, 0])    # OpenCV forward = world +y
    assert np.allclose(c2w_cv[:3, 1], [0, 0, -1])   # OpenCV down = world -z
    assert np.allclose(c2w_cv[:3, 0], [1, 0, 0])
    assert np.allclose(c2w_cv_to_gl(c2w_cv), c2w_gl)
    # the same camera from look_at
    assert np.allclose(look_at([0, -4, 0], [0, 0, 0]), c2w_cv)


@pytest.mark.parametrize("offset", [0.0, 1e5])
def test_pixel_ray_projection_round_trip(offset):
    rng = np.random.default_rng(1)
    K = np.array([[523.7, 0.3, 311.2], [0, 519.1, 243.9], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, :3] = random_rotation(rng)
    c2w[:3, 3] = rng.normal(size=3) + offset
    uv = pixel_centers(48, 64)
    o, d = pixels_to_rays(uv, K, c2w)
    depth = rng.uniform(0.5, 20, size=len(uv))
    pts = o + d * depth[:, None]
    uv2, z = project(pts, K, c2w)
    tol = 1e-6 if offset == 0 else 1e-4  # 1e5 m offsets leave ~1e-11 relative float64 error
    assert np.abs(uv2 - uv).max() < tol
    assert np.all(z > 0)


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(20, 3))
    R = random_rotation(rng)
    s, t = 3.7, np.array([1e5, -2e5, 30.0])
    dst = s * src @ R.T + t
    s2, R2, t2 = umeyama_sim3(src, dst)
    assert abs(s2 - s) < 1e-9 * s
    assert rotation_angle_deg(R2.T @ R) < 1e-7
    assert np.abs(t2 - t).max() < 1e-6


def test_pose_errors_zero_after_random_sim3_and_known_rotation_error():
    rng = np.random.default_rng(3)
    n = 10
    true = np.stack([look_at(rng.normal(size=3) * 3, [0, 0, 0]) for _ in range(n)])
    R = random_rotation(rng)
    s, t = 0.25, rng.normal(size=3) * 10
    est = true.copy()
    est[:, :3, :3] = R.T @ true[:, :3, :3]
    est[:, :3, 3] = (true[:, :3, 3] - t) @ R / s
    e = pose_errors(est, true)
    assert e["rotation_error_deg_median"] < 1e-6
    assert e["center_error_rel_max"] < 1e-9
    # rotate every estimated camera by 1 degree about its own optical axis: 1 degree error
    a = np.radians(1.0)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    est2 = est.copy()
    est2[:, :3, :3] = est[:, :3, :3] @ Rz
    assert abs(pose_errors(est2, true)["rotation_error_deg_median"] - 1.0) < 1e-6


def test_epipolar_geometry_of_known_poses():
    """Projections of one point satisfy x2^T E x1 = 0; a match moved off its epipolar line by d (in
    normalised units) has a Sampson distance of about d."""
    from vision.geometry import essential_from_poses, look_at, sampson_distance

    rng = np.random.default_rng(0)
    c1 = look_at(np.array([1.0, 0.2, 0.3]), np.zeros(3))
    c2 = look_at(np.array([0.3, 1.0, 0.1]), np.zeros(3))
    X = rng.uniform(-0.3, 0.3, (50, 3))

    def normalised(c2w):
        p = (X - c2w[:3, 3]) @ c2w[:3, :3]
        return p[:, :2] / p[:, 2:]

    x1, x2 = normalised(c1), normalised(c2)
    E = essential_from_poses(c1, c2)
    assert np.max(sampson_distance(x1, x2, E)) < 1e-9
    # off the epipolar line: the line through x2 has normal E x1 (first two components)
    line = np.c_[x1, np.ones(len(x1))] @ E.T
    n = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    d = sampson_distance(x1, x2 + 0.01 * n, E)
    assert np.all((d > 0.005) & (d < 0.0101))  # the error shared by both views: between d/2 and d
