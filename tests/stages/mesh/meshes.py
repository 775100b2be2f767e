"""Meshes with known answers that the mesh tests share (not a test module)."""
from __future__ import annotations


import numpy as np
import open3d as o3d



def sphere(radius=1.0, resolution=30, centre=(0, 0, 0)):
    m = o3d.geometry.TriangleMesh.create_sphere(radius, resolution)
    return np.asarray(m.vertices) + centre, np.asarray(m.triangles)


def plane(size=10.0, n=40, z=0.0):
    m = o3d.geometry.TriangleMesh.create_box(size, size, 1e-9)
    xs = np.linspace(-size / 2, size / 2, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    del m
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def frame_seen_from_above():
    """The sample's frame with a through-hole (metres) as a TSDF gives it: no underside, and the
    inside of the hole only down to 15-25 mm, with a ragged rim; plus a small hole in an outer wall
    near the ground."""
    from scenes.synth import frame_with_hole

    v, f = frame_with_hole()
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    m = m.subdivide_midpoint(6).remove_duplicated_vertices()
    v, f = np.asarray(m.vertices), np.asarray(m.triangles)
    c = v[f].mean(1)
    in_hole = (np.abs(c[:, 0] - 0.015) < 0.0251) & (np.abs(c[:, 1]) < 0.0176)
    ragged = 0.02 + 0.005 * np.sin(c[:, 0] * 400 + c[:, 1] * 300)
    wall_hole = (np.abs(c[:, 1] + 0.045) < 1e-6) & (np.abs(c[:, 0]) < 0.003) & (c[:, 2] > 0.0015) & (c[:, 2] < 0.004)
    keep = (c[:, 2] > 1e-6) & ~(in_hole & (c[:, 2] < ragged)) & ~wall_hole
    return v, f[keep], 0.12 * 0.09 * 0.045 - 0.05 * 0.035 * 0.045


def frame_truth():
    from scenes.synth import frame_with_hole

    return frame_with_hole()


def cleanup_cfg():
    from stages.mesh.config import MeshConfig

    return MeshConfig(max_faces=0)


def box_with_hole(cell=1.0):
    """A 60 x 40 x 20 box with a 20 x 16 through-hole, as marching cubes gives it from the exact signed
    distance (its faces exactly planar, its edges bevelled within a cell), and that distance."""
    from skimage.measure import marching_cubes

    def box(p, lo, hi):
        q = np.abs(p - (lo + hi) / 2) - (hi - lo) / 2
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)

    def sdf(p):
        return np.maximum(box(p, np.array([0.0, 0, 0]), np.array([60.0, 40, 20])),
                          -box(p, np.array([20.0, 12, -10]), np.array([40.0, 28, 30])))

    axes = [np.arange(-5, n, cell) for n in (66, 46, 26)]
    v, f, _, _ = marching_cubes(sdf(np.stack(np.meshgrid(*axes, indexing="ij"), -1)), 0.0, spacing=(cell,) * 3)
    return v - 5.0, f.astype(np.int64), sdf
