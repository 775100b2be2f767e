"""Synthetic scenes: deterministic, masks agree with the truth, the far scene keeps its precision."""
import hashlib
import json

import numpy as np
import open3d as o3d

from vision.cameras import load_transforms_json
from vision.geometry import project
from scenes.synth import frame_with_hole, render_scene

from conftest import small_options


def _digest(folder):
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()


def test_deterministic_by_seed(tmp_path):
    a = render_scene("turntable", tmp_path / "a", small_options(views=3, width=96, height=72), progress=False)
    b = render_scene("turntable", tmp_path / "b", small_options(views=3, width=96, height=72), progress=False)
    c = render_scene("turntable", tmp_path / "c", small_options(views=3, width=96, height=72, seed=1),
                     progress=False)
    assert _digest(a) == _digest(b) != _digest(c)


def test_plate_with_hole_is_watertight_with_known_volume():
    v, t = frame_with_hole()
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(t))
    assert m.is_watertight() and m.is_orientable()
    assert abs(m.get_volume() - (0.12 * 0.09 - 0.05 * 0.035) * 0.045) < 1e-12


def test_masks_match_projected_truth(turntable):
    import cv2

    frames = load_transforms_json(turntable / "transforms.json")
    v = np.asarray(o3d.io.read_triangle_mesh(str(turntable / "ground_truth.ply")).vertices)
    for f in frames[:4]:
        mask = cv2.imread(str(turntable / "masks" / f.name.split("/")[-1].replace(".jpg", ".png")), 0)
        uv, z = project(v, f.K, f.c2w)
        # every corner of the plate lands on (or right next to) the mask
        for u, vv in uv:
            i, j = int(vv), int(u)
            assert mask[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2].max() > 100


def test_far_scene_offsets_cameras_and_mesh_in_float64(tmp_path):
    d = render_scene("far", tmp_path / "far", small_options(views=2, width=64, height=48), progress=False)
    info = json.loads((d / "scene.json").read_text())
    lo, hi = np.array(info["object_bounds_m"])
    assert lo[0] > 9.9e4 and np.allclose(hi - lo, [0.12, 0.09, 0.045], atol=1e-9)
    mesh = o3d.io.read_triangle_mesh(str(d / "ground_truth.ply"))
    assert np.allclose(np.asarray(mesh.vertices).max(0) - np.asarray(mesh.vertices).min(0), [0.12, 0.09, 0.045],
                       atol=1e-9)
    f = load_transforms_json(d / "transforms.json")[0]
    assert np.linalg.norm(f.c2w[:3, 3] - (lo + hi) / 2) < 1.0
