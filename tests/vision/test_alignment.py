"""Sim(3) alignment, triangulation far from the origin and the levelling frame, against exact answers."""
from __future__ import annotations


import numpy as np

from vision.geometry import fit_plane, frame_from_axes, look_at, apply_transform, triangulate, umeyama_sim3


def test_sim3_alignment_of_poses_recovers_a_random_similarity():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(20, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    s, R, t = umeyama_sim3(pts, 2.5 * pts @ q.T + [1e5, 3, -2])
    assert abs(s - 2.5) < 1e-9 and np.allclose(R, q) and np.allclose(t, [1e5, 3, -2])


def test_triangulation_is_exact_far_from_the_origin():
    K = np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
    X = np.array([1e5 + 0.3, -2e5 + 0.1, 50.2])
    c2ws = [look_at(X + [3 * np.cos(a), 3 * np.sin(a), 1.0], X) for a in (0.0, 0.7, 1.9)]
    uv = []
    for c in c2ws:
        pc = (X - c[:3, 3]) @ c[:3, :3]
        uv.append(K[:2, :2] @ (pc[:2] / pc[2]) + K[:2, 2])
    np.testing.assert_allclose(triangulate(np.array(uv), np.stack([K] * 3), np.stack(c2ws)), X, atol=1e-6)


def test_levelling_frame_puts_the_plane_at_z_zero():
    rng = np.random.default_rng(1)
    n = np.array([0.2, -0.3, 0.9])
    n /= np.linalg.norm(n)
    u = np.cross(n, [1, 0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    pts = 5 + rng.normal(size=(50, 1)) * u + rng.normal(size=(50, 1)) * w
    c, normal, rms = fit_plane(pts)
    T = frame_from_axes(c, normal, u)
    assert rms < 1e-9 and np.abs(apply_transform(T, pts)[:, 2]).max() < 1e-9
    assert np.allclose(np.linalg.det(T[:3, :3]), 1.0)
