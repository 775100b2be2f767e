"""Automatic object masks (rays.mask_source) on a rendered capture whose ground has the object's own
colours, so that a colour model alone cannot find the object: the box, the confirmed depths and the
support plane have to."""
import json
import shutil

import cv2
import numpy as np
import open3d as o3d
import pytest

from conftest import small_options
from pipeline.config import load_config
from pipeline.runner import RunInputs, reconstruct
from scenes.synth import render_scene
from vision.segmentation import iou


@pytest.fixture(scope="module")
def same_colours(tmp_path_factory):
    return render_scene("turntable", tmp_path_factory.mktemp("same_colours"), small_options(ground_palette="object"),
                        progress=False)


def _rays(scene, ws, overrides, image_dir=None, mask_dir=None):
    lines = []
    reconstruct(RunInputs(image_dir=image_dir or scene / "images", mask_dir=mask_dir, poses=scene / "transforms.json"),
                ws, load_config("tiny", overrides=overrides), until="rays", log=lines.append)
    return ws / "rays", "\n".join(lines)


def _masks(rays_dir, truth_dir):
    cams = json.loads((rays_dir / "cameras.json").read_text())
    out = []
    for c in cams:
        made = cv2.imread(str(rays_dir / "masks" / (c["name"] + ".png")), cv2.IMREAD_GRAYSCALE)
        truth = cv2.imread(str(truth_dir / (c["name"].rsplit(".", 1)[0] + ".png")), cv2.IMREAD_GRAYSCALE)
        out.append((c["name"], made, truth))
    return out


def test_auto_masks_find_the_object_on_a_ground_of_its_own_colours(same_colours, tmp_path):
    rays_dir, log = _rays(same_colours, tmp_path / "ws", ["rays.mask_source=auto"])
    record = json.loads((rays_dir / "rays.json").read_text())["masks"]
    assert record["source"] == "auto" and record["dropped"] == 0
    assert abs(record["support_plane"]["normal"][2]) > 0.99  # the ground, found and made background
    scores = [iou(made > 127, truth > 127) for _, made, truth in _masks(rays_dir, same_colours / "masks")]
    assert min(scores) >= 0.9, scores
    scene = json.loads((rays_dir / "scene.json").read_text())
    assert scene["has_masks"] and scene["mask_source"] == "auto"
    # the box is the masks' hull: the object, not the whole ground the photos agree on
    assert scene["box_source"] == "visual hull of the automatic masks"
    v = np.asarray(o3d.io.read_triangle_mesh(str(same_colours / "ground_truth.ply")).vertices)
    lo, hi = np.array(scene["aabb_world"])
    assert np.all(lo[:2] <= v.min(0)[:2] + 2e-3) and np.all(hi >= v.max(0) - 2e-3)
    assert np.all((hi - lo)[:2] < 1.5 * (v.max(0) - v.min(0))[:2])
    assert "automatic masks: 16 of 16 photos segmented" in log
    # the report shows them over the photos
    page = (tmp_path / "ws" / "report.html").read_text()
    assert "made automatically" in page and page.count('alt="mask of') == 12


def test_the_users_masks_win_and_none_ignores_them(turntable, tmp_path):
    rays_dir, _ = _rays(turntable, tmp_path / "auto", ["rays.mask_source=auto"], mask_dir=turntable / "masks")
    assert json.loads((rays_dir / "rays.json").read_text())["masks"]["source"] == "user"
    for name, made, truth in _masks(rays_dir, turntable / "masks"):
        assert np.array_equal(made, truth), name  # pinhole cameras at full size: used unchanged
    rays_dir, _ = _rays(turntable, tmp_path / "none", ["rays.mask_source=none"], mask_dir=turntable / "masks")
    scene = json.loads((rays_dir / "scene.json").read_text())
    assert not scene["has_masks"] and not (rays_dir / "masks").exists()
    assert "ignored" in json.loads((rays_dir / "rays.json").read_text())["masks"]["reason"]


def test_a_photo_whose_mask_fails_is_dropped_with_its_reason(same_colours, tmp_path):
    images = tmp_path / "images"
    shutil.copytree(same_colours / "images", images)
    name = sorted(p.name for p in images.iterdir())[3]
    photo = cv2.imread(str(images / name))
    cv2.imwrite(str(images / name), np.full_like(photo, 128))  # the object gone from this photo
    rays_dir, log = _rays(same_colours, tmp_path / "ws", ["rays.mask_source=auto"], image_dir=images)
    record = json.loads((rays_dir / "rays.json").read_text())["masks"]
    row = next(v for v in record["views"] if v["name"] == name)
    assert "dropped" in row and row["dropped"]
    assert f"automatic mask of {name} dropped" in log
    # it takes the others' visual hull, which still outlines the object there
    made = next(m for n, m, t in _masks(rays_dir, same_colours / "masks") if n == name)
    truth = cv2.imread(str(same_colours / "masks" / (name.rsplit(".", 1)[0] + ".png")), cv2.IMREAD_GRAYSCALE)
    assert iou(made > 127, truth > 127) > 0.6
    assert all("dropped" not in v for v in record["views"] if v["name"] != name)
