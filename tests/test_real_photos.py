"""Captures that are hard the way real ones are: dark and noisy photos, known cameras with almost no
features to match, a dark real walnut on a ring of cameras, and a set nothing can be made of."""
from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.runner import RunInputs, reconstruct
from scenes.synth import render_scene

from conftest import ROOT, shared_set, small_options


def test_contrast_normalisation_finds_features_on_a_dark_photo(tmp_path):
    """The extractor sees a CLAHE copy: a dark, noisy render gives as many keypoints as a normal one,
    where the plain grey image gives a fraction; the threshold probe lowers SIFT's threshold only when
    even that is not enough."""
    from pipeline.config import SfmConfig
    from stages.sfm.features import choose_peak_threshold, write_feature_images

    render_scene("turntable", tmp_path / "dark", small_options(views=3, exposure=0.15, noise_sigma=1.0),
                 progress=False)
    render_scene("turntable", tmp_path / "normal", small_options(views=3), progress=False)
    names = sorted(p.name for p in (tmp_path / "dark" / "images").iterdir())
    counts = {}
    for label, folder, clip in (("plain", "dark", 0.0), ("clahe", "dark", 2.0), ("normal", "normal", 0.0)):
        out = tmp_path / f"feat_{label}"
        write_feature_images(tmp_path / folder / "images", names, out, clip)
        cfg = SfmConfig(max_threshold_halvings=0)
        counts[label] = max(choose_peak_threshold(out, names, cfg)[1]["probe_median_keypoints"].values())
    assert counts["plain"] < 0.5 * counts["normal"], counts
    assert counts["clahe"] > 0.8 * counts["normal"], counts
    # the photos themselves are untouched: the feature copies are grey, the photos are not changed
    assert cv2.imread(str(tmp_path / "feat_clahe" / names[0]), cv2.IMREAD_UNCHANGED).ndim == 2
    threshold, info = choose_peak_threshold(tmp_path / "feat_plain", names, SfmConfig(min_features_per_photo=10 ** 6))
    assert len(info["probe_median_keypoints"]) == 3 and threshold < 0.0067 / 3.5
    # contrast_normalise=auto takes CLAHE copies for the dark set only: the plain grey image is kept where
    # it has features enough (CLAHE remaps the same surface differently in each view)
    from stages.sfm.features import choose_feature_images

    for folder, want in (("dark", True), ("normal", False)):
        _, _, info = choose_feature_images(tmp_path / folder / "images", names, tmp_path / f"auto_{folder}",
                                           SfmConfig(min_features_per_photo=2 * counts["plain"] + 2, max_threshold_halvings=0))
        assert info["contrast_normalised"] is want, (folder, info)


def _chamfer(report):
    return report["mesh"]["error"]["chamfer_rel_diagonal"]


@pytest.mark.slow  # two whole pipelines from SfM on: ~5 minutes on 2 cores
def test_a_dark_noisy_capture_registers_and_meshes_like_a_normal_one(tmp_path):
    """Exposure x 0.15 with sensor noise (sigma 1 grey level): every photo registers, at least 500 points,
    and the mesh is within 1.5 x the Chamfer of the normal exposure. Measured: 16/16 registered, 753 points
    (1099 at normal exposure), Chamfer 0.58 % of the diagonal against 0.66 % (x 0.88). Before the field
    trained at the photos' gain (nerf.exposure_normalise, here ~6x): 1.07 % (x 1.64)."""
    cfg = load_config("tiny", overrides=["mesh.marker_size_mm=50"])
    reports = {}
    for label, extra in (("normal", {}), ("dark", {"exposure": 0.15, "noise_sigma": 1.0})):
        scene = render_scene("turntable", tmp_path / label, small_options(**extra), progress=False)
        reports[label] = reconstruct(RunInputs(image_dir=scene / "images", mask_dir=scene / "masks",
                                               truth=scene / "transforms.json", truth_mesh=scene / "ground_truth.ply"),
                                     tmp_path / f"ws_{label}", cfg, log=lambda s: None)
    dark, normal = reports["dark"], reports["normal"]
    print(json.dumps({k: {"points": r["sfm"]["points"], "features": r["sfm"]["features_per_photo"]["median"],
                          "chamfer": _chamfer(r)} for k, r in reports.items()}))
    assert dark["sfm"]["images_registered"] == dark["sfm"]["images_total"] == 16
    assert dark["sfm"]["points"] >= 500
    assert dark["sfm"]["features_per_photo"]["min"] > 0
    assert dark["nerf"]["exposure_gain"] > 3.0
    assert _chamfer(dark) <= 1.5 * _chamfer(normal), (_chamfer(dark), _chamfer(normal))


@pytest.mark.slow  # the whole pipeline without masks, a field included (~3 min); `make test-all` runs it
def test_known_poses_with_almost_no_features_still_give_a_box_and_a_mesh(tmp_path, turntable):
    """The photos blurred until SIFT finds next to nothing, no masks: the box comes from what the photos
    agree on (not from points) and holds the object, and the field (seeded and supervised by the mvs
    depths, which the depth stage keeps where the photos judge them better) still makes a closed mesh whose
    surface covers the object. Without masks the textured turntable it stands on is part of what the
    photos agree on, so it is in the mesh too (the accuracy against the object alone is not asserted).
    Measured: 150 points, completeness median 0.98 mm (0.6 % of the object's diagonal)."""
    photos = tmp_path / "photos"
    photos.mkdir()
    for p in sorted((turntable / "images").iterdir()):
        img = cv2.imread(str(p))
        cv2.imwrite(str(photos / p.name), cv2.GaussianBlur(img, (0, 0), 2.5), [cv2.IMWRITE_JPEG_QUALITY, 95])
    cfg = load_config("tiny", overrides=["mesh.marker_size_mm=50", "sfm.max_threshold_halvings=0",
                                         "sfm.contrast_normalise=never"])
    report = reconstruct(RunInputs(image_dir=photos, poses=turntable / "transforms.json",
                                   truth=turntable / "transforms.json", truth_mesh=turntable / "ground_truth.ply"),
                         tmp_path / "ws", cfg, log=lambda s: None)
    print(json.dumps({"points": report["sfm"]["points"], "box": report["rays"]["box_source"],
                      "chamfer": _chamfer(report), "fscore": report["mesh"]["error"]["fscore"]}))
    assert report["sfm"]["points"] < 300  # few matches: the sparse points could not make a box
    assert report["rays"]["box_source"] == "photo-consistency"
    assert report["nerf"]["model"] == "grid" and report["depth"]["source"] == "nerf" and report["depth"]["merge_mvs"] == "fill"
    assert report["mvs"]["dropped_unconfirmed"] > 0  # the mvs stage confirmed its depths across views
    assert report["mesh"]["watertight"]
    bounds = json.loads((turntable / "scene.json").read_text())["object_bounds_m"]
    lo, hi = np.asarray(report["rays"]["aabb_world"])
    assert np.all(lo <= np.asarray(bounds[0]) + 1e-3) and np.all(hi >= np.asarray(bounds[1]) - 1e-3)
    err = report["mesh"]["error"]
    assert err["completeness_median"] < 0.015 * err["reference_diagonal"], err


WALNUT = "robovision_mvs_2016_10_24__17_43_02"


@pytest.mark.slow  # a real capture at 1280x1024 through every stage
def test_a_dark_real_walnut_on_a_ring_of_cameras(tmp_path):
    """The capture that gave no mesh at all (70-160 keypoints a photo, 0 points, no surface): with its
    calibrated cameras at the tiny preset, a watertight metric mesh within the measured Chamfer bound."""
    from vision.cameras import write_transforms_json
    from scenes.datasets import load_robovision

    folder = shared_set(WALNUT)
    poses = tmp_path / "transforms.json"
    write_transforms_json(poses, load_robovision(folder), prefix="")
    cfg = load_config("tiny", overrides=["rays.downscale=4"])
    report = reconstruct(RunInputs(image_dir=folder / "undistorted_images", poses=poses, truth=poses,
                                   truth_mesh=folder / "reference.ply"), tmp_path / "ws", cfg, log=lambda s: None)
    m, err = report["mesh"], report["mesh"]["error"]
    print(json.dumps({"points": report["sfm"]["points"], "features": report["sfm"]["features_per_photo"]["median"],
                      "box": report["rays"]["box_source"], **{k: err[k] for k in ("chamfer_rel_diagonal", "fscore")}}))
    assert report["sfm"]["points"] >= 200 and report["sfm"]["features_per_photo"]["median"] > 1000
    assert report["rays"]["box_source"] == "photo-consistency"
    assert m["watertight"] and m["units"] == "mm" and m["scale_source"] == "poses"
    assert err["chamfer_rel_diagonal"] < WALNUT_CHAMFER
    assert err["fscore"] > WALNUT_F


WALNUT_CHAMFER = 0.0105  # measured 0.0076 (F 0.82), 2026-12-16
WALNUT_F = 0.7


@pytest.mark.slow  # 20-45 s alone: in make test-all, to keep make test inside CI's 15 minutes
def test_a_set_nothing_can_be_made_of_ends_with_a_clear_error(tmp_path, turntable):
    """Known cameras, photos of nothing (an even grey with sensor noise only): no view can judge any
    depth, so there is no surface; the run stops with a message that says so and what to check, never a
    traceback. (Eight of the sixteen views, through the CLI as a user runs it.)"""
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    transforms = json.loads((turntable / "transforms.json").read_text())
    transforms["frames"] = transforms["frames"][::2]
    for frame in transforms["frames"]:
        p = turntable / frame["file_path"]
        h, w = cv2.imread(str(p)).shape[:2]
        grey = np.clip(128 + rng.normal(0, 1.0, (h, w, 3)), 0, 255).astype(np.uint8)
        cv2.imwrite(str(photos / p.name), grey, [cv2.IMWRITE_JPEG_QUALITY, 95])
    (tmp_path / "transforms.json").write_text(json.dumps(transforms))
    out = subprocess.run([sys.executable, "-m", "pipeline", "reconstruct", str(photos), "--out",
                          str(tmp_path / "ws"), "--preset", "tiny", "--poses", str(tmp_path / "transforms.json")],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert "no surface" in out.stderr and "depth/preview" in out.stderr, out.stderr[-800:]
    assert out.returncode != 0 and "Traceback" not in out.stderr and "error:" in out.stderr, out.stderr[-800:]


def test_every_kermit_photo_registers(tmp_path):
    """Bundler's kermit (11 hand-held photos, no poses): all 11 register. kermit006 sees the toy from the
    far side and shares matches with one neighbour only; COLMAP's default of 30 pose inliers left it out
    (Bundler's own reference solve misses it too), sfm.abs_pose_min_inliers=15 takes it on 24 points
    whose reprojection error is that of the others."""
    folder = shared_set("bundler_kermit")
    report = reconstruct(RunInputs(image_dir=folder / "images"), tmp_path / "ws", load_config("balanced"),
                         until="sfm", log=lambda s: None)
    sfm = report["sfm"]
    assert sfm["images_registered"] == sfm["images_total"] == 11, sfm.get("unregistered")
    assert sfm["points"] >= 500
    assert sfm["reprojection_error_px"] < 0.6
