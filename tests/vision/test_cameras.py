"""transforms.json in and out, and the shared sets' loaders."""
import json
import math

import numpy as np
import pytest

from vision.cameras import Frame, PosesError, load_transforms_json, write_transforms_json
from scenes.datasets import load_dtu_neus, load_middlebury, load_strecha
from vision.geometry import look_at, project

from conftest import shared_set


def test_round_trip_and_blender_camera_angle(tmp_path):
    K = np.array([[300.0, 0, 161.0], [0, 301.0, 119.5], [0, 0, 1]])
    frames = [Frame(f"{i}.png", K, 320, 240, look_at([math.cos(i), math.sin(i), 0.5], [0, 0, 0])) for i in range(3)]
    write_transforms_json(tmp_path / "t.json", frames)
    back = load_transforms_json(tmp_path / "t.json")
    for a, b in zip(frames, back):
        assert np.allclose(a.c2w, b.c2w) and np.allclose(a.K, b.K) and b.name == a.name  # not on disk: matched by file name
    # Blender style: shared camera_angle_x, no w/h (read from the image), OpenGL axes, no extension
    from PIL import Image

    (tmp_path / "train").mkdir()
    Image.new("RGB", (200, 100)).save(tmp_path / "train" / "r_0.png")
    c2w_gl = np.array([[1.0, 0, 0, 0], [0, 0, -1, -4], [0, 1, 0, 0], [0, 0, 0, 1]])
    (tmp_path / "b.json").write_text(json.dumps({"camera_angle_x": 2 * math.atan(0.5),
                                                 "frames": [{"file_path": "./train/r_0",
                                                             "transform_matrix": c2w_gl.tolist()}]}))
    (f,) = load_transforms_json(tmp_path / "b.json")
    assert f.width == 200 and f.height == 100 and f.name == "train/r_0.png"
    assert f.K[0, 0] == pytest.approx(200.0) and f.K[0, 2] == 100.0
    assert np.allclose(f.c2w[:3, 2], [0, 1, 0])  # looks along world +y


@pytest.mark.parametrize("matrix,message", [
    ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], None),
    ([[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "not a rigid transform"),
    ([[float("nan"), 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "NaN"),
    ([[1, 0, 0], [0, 1, 0]], "must be 4x4"),
])
def test_bad_matrices_are_named(tmp_path, matrix, message):
    (tmp_path / "t.json").write_text(json.dumps({"fl_x": 100, "w": 10, "h": 10,
                                                 "frames": [{"file_path": "a.png", "transform_matrix": matrix}]}))
    if message is None:
        load_transforms_json(tmp_path / "t.json")
    else:
        with pytest.raises(PosesError, match=f"frame 0: .*{message}"):
            load_transforms_json(tmp_path / "t.json")


def test_malformed_json_names_the_file(tmp_path):
    (tmp_path / "t.json").write_text("{frames: oops")
    with pytest.raises(PosesError, match="t.json: cannot be read as JSON"):
        load_transforms_json(tmp_path / "t.json")


@pytest.mark.parametrize("name,loader", [("strecha_fountain-P11_x4", load_strecha),
                                         ("middlebury_templeRing_subset", load_middlebury)])
def test_shared_loaders_put_the_scene_in_front_of_every_camera(name, loader):
    """All optical axes meet in front of every camera and that point projects inside every image."""
    frames = loader(shared_set(name))
    A, b = np.zeros((3, 3)), np.zeros(3)
    for f in frames:
        d = f.c2w[:3, 2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ f.c2w[:3, 3]
    x = np.linalg.solve(A, b)
    for f in frames:
        uv, z = project(x[None], f.K, f.c2w)
        assert z[0] > 0
        assert 0 < uv[0, 0] < f.width and 0 < uv[0, 1] < f.height


def test_dtu_loader_reproduces_the_files_projection_matrices():
    """Each camera projects points exactly as its world_mat does (our pixel centres at +0.5), with a
    proper rotation, and the object's centre (the scale_mat's) lands inside every photo."""
    folder = shared_set("dtu_scan65_neus_x4")
    frames = load_dtu_neus(folder)
    cams = np.load(folder / "cameras_sphere.npz")
    assert len(frames) == 49
    rng = np.random.default_rng(0)
    centre = cams["scale_mat_0"][:3, 3].astype(np.float64)
    pts = centre + rng.uniform(-100, 100, (50, 3))
    for i, f in enumerate(frames):
        R = f.c2w[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        P = cams[f"world_mat_{i}"][:3].astype(np.float64)
        h = np.c_[pts, np.ones(len(pts))] @ P.T
        uv_file = h[:, :2] / h[:, 2:]
        uv, z = project(pts, f.K, f.c2w)
        assert np.all(z > 0)
        assert np.abs(uv - (uv_file + 0.5)).max() < 1e-6
        c_uv, _ = project(centre[None], f.K, f.c2w)
        assert 0 < c_uv[0, 0] < f.width and 0 < c_uv[0, 1] < f.height
