"""SfM accuracy against known truth: synthetic scenes and the real shared sets."""
import subprocess
import sys

import numpy as np
import pycolmap
import pytest

from vision.cameras import frames_from_reconstruction, load_transforms_json
from pipeline.config import load_config
from scenes.datasets import load_middlebury, load_strecha
from pipeline.evaluate import compare_frames
from pipeline.runner import RunInputs, StageError, reconstruct

from conftest import ROOT, shared_set


def test_turntable_all_registered_and_accurate(turntable_run):
    ws, report = turntable_run
    sfm = report["sfm"]
    assert sfm["images_registered"] == sfm["images_total"] == 16
    assert sfm["unregistered"] == []
    assert 0 < sfm["reprojection_error_px"] < 1.0
    pe = sfm["pose_error"]
    assert pe["images_compared"] == 16
    assert pe["rotation_error_deg_median"] < 0.5
    assert pe["center_error_rel_median"] < 0.01 and pe["center_error_rel_max"] < 0.01
    # the model opens as a COLMAP model beside its images, as the GUI expects
    rec = pycolmap.Reconstruction(str(ws / "sfm" / "sparse" / "0"))
    assert rec.num_reg_images() == 16
    assert all((ws / "sfm" / "images" / rec.image(i).name).exists() for i in rec.reg_image_ids())
    assert len(rec.cameras) == 1  # one camera for one photo size, no EXIF


def test_textureless_fails_with_clear_error(textureless, tmp_path):
    with pytest.raises(StageError) as e:
        reconstruct(RunInputs(image_dir=textureless / "images"), tmp_path / "ws", load_config("tiny"),
                    until="sfm", log=lambda s: None)
    msg = str(e.value)
    assert "textureless" in msg and "Try:" in msg and "--poses" in msg
    assert not (tmp_path / "ws" / "sfm").exists()


def test_textureless_cli_exit_code_and_message(textureless, tmp_path):
    out = subprocess.run([sys.executable, "-m", "pipeline", "reconstruct", str(textureless), "--out",
                          str(tmp_path / "ws"), "--preset", "tiny"], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 2
    assert "error: SfM" in out.stderr and "Traceback" not in out.stderr


def test_known_poses_are_kept_and_points_triangulated(turntable, turntable_posed_run):
    ws, report = turntable_posed_run
    assert report["sfm"]["pose_source"] == "given" and report["sfm"]["points"] > 500
    rec = pycolmap.Reconstruction(str(ws / "sfm" / "sparse" / "0"))
    est = {f.name: f for f in frames_from_reconstruction(rec)}
    for f in load_transforms_json(turntable / "transforms.json"):
        e = est[f.name.split("/")[-1]]
        assert np.abs(e.c2w - f.c2w).max() < 1e-9  # poses untouched, metric frame kept
        assert np.allclose(e.K, f.K)
    # triangulated points sit on the object or the ground: within the scene's 0.6 m square
    pts = np.array([p.xyz for p in rec.points3D.values()])
    assert np.percentile(np.abs(pts[:, :2]), 99) < 0.31 and np.percentile(pts[:, 2], [1, 99]).tolist()[0] > -0.01


REAL_SETS = [
    # name, loader, image folder, median rotation error bound (deg) -- measured 0.046 / 0.12 / 0.74 with
    # the keypoints refined (stages/sfm/refine.py), 0.28 / 0.19 / 0.78 without
    ("strecha_fountain-P11_x4", load_strecha, "images", 0.15),
    ("strecha_Herz-Jesus-P8_x4", load_strecha, "images", 0.16),
    ("middlebury_templeRing_subset", load_middlebury, ".", 1.0),
]


@pytest.mark.parametrize("name,loader,images,max_rot", REAL_SETS, ids=[r[0] for r in REAL_SETS])
def test_real_sets_register_all_and_match_truth(name, loader, images, max_rot, tmp_path):
    folder = shared_set(name)
    truth = loader(folder)
    report = reconstruct(RunInputs(image_dir=folder / images), tmp_path / "ws", load_config("balanced"),
                         until="sfm", log=lambda s: None)
    assert report["sfm"]["images_registered"] == len(truth)
    rec = pycolmap.Reconstruction(str(tmp_path / "ws" / "sfm" / "sparse" / "0"))
    e = compare_frames(frames_from_reconstruction(rec), truth)
    assert e["images_compared"] == len(truth)
    assert e["rotation_error_deg_median"] < max_rot
    assert e["center_error_rel_median"] < 0.003


def test_global_mapper_option(turntable, tmp_path):
    cfg = load_config("tiny", overrides=["sfm.mapper=global"])
    report = reconstruct(RunInputs(image_dir=turntable / "images", truth=turntable / "transforms.json"),
                         tmp_path / "ws", cfg, until="sfm", log=lambda s: None)
    assert report["sfm"]["mapper"] == "global" and report["sfm"]["images_registered"] == 16
    assert report["sfm"]["pose_error"]["rotation_error_deg_median"] < 0.5


def test_colmap_model_folder_as_poses(turntable, turntable_run, tmp_path):
    model = turntable_run[0] / "sfm" / "sparse" / "0"
    report = reconstruct(RunInputs(image_dir=turntable / "images", poses=model), tmp_path / "ws",
                         load_config("tiny"), until="sfm", log=lambda s: None)
    assert report["sfm"]["pose_source"] == "given" and report["sfm"]["images_registered"] == 16
    given = {f.name: f for f in frames_from_reconstruction(pycolmap.Reconstruction(str(model)))}
    kept = frames_from_reconstruction(pycolmap.Reconstruction(str(tmp_path / "ws" / "sfm" / "sparse" / "0")))
    for f in kept:
        assert np.abs(f.c2w - given[f.name].c2w).max() < 1e-9
        assert np.allclose(f.K, given[f.name].K)
        assert set(f.distortion) == set(given[f.name].distortion) == {"k1"}  # SIMPLE_RADIAL's k survives
        assert f.distortion["k1"] == pytest.approx(given[f.name].distortion["k1"], abs=1e-12)


@pytest.mark.slow  # 80 photos rendered and registered: ~50 s, which `make test` on CI cannot spare
def test_a_shuffled_80_photo_folder_registers_fully_by_retrieval(tmp_path):
    """80 photos whose names say nothing about their order: beyond the exhaustive limit, pairs come from
    a visual-word index trained on the photos' own features. Every photo registers at the right pose, the
    retrieved pairs are near neighbours (not the random pairs a name order would give), and the index is
    the same on a second build. Measured: 80/80, 932 words, 2.3 s to build the index, 40 s in all."""
    import json
    import random
    import shutil

    from conftest import small_options
    from scenes.synth import render_scene
    from stages.sfm.mapping import build_visual_index

    scene = render_scene("turntable", tmp_path / "scene", small_options(views=80, supersample=1), progress=False)
    truth = json.loads((scene / "transforms.json").read_text())
    order = list(range(80))
    random.Random(7).shuffle(order)
    photos = tmp_path / "shuffled"
    photos.mkdir()
    frames = []
    for new, old in enumerate(order):
        shutil.copy(scene / "images" / f"{old:04d}.jpg", photos / f"IMG_{new:04d}.jpg")
        frames.append(dict(truth["frames"][old], file_path=f"images/IMG_{new:04d}.jpg"))
    (tmp_path / "truth.json").write_text(json.dumps(dict(truth, frames=frames)))
    cfg = load_config("tiny")
    assert cfg.sfm.pairing == "auto" and cfg.sfm.exhaustive_max_images < 80
    report = reconstruct(RunInputs(image_dir=photos, truth=tmp_path / "truth.json"), tmp_path / "ws", cfg,
                         until="sfm", log=lambda s: None)
    s = report["sfm"]
    assert s["matcher"] == "retrieval" and s["images_registered"] == 80 and s["unregistered"] == []
    assert s["pose_error"]["rotation_error_deg_median"] < 0.5
    # retrieval found each photo's ring neighbours: its two nearest cameras are among the pairs it was
    # matched with (30 of 79 drawn at random would hold both for ~14 % of the photos)
    db_path = tmp_path / "ws" / "sfm" / "database.db"
    db = pycolmap.Database.open(str(db_path))
    name = {im.image_id: im.name for im in db.read_all_images()}
    pair_ids, _ = db.read_all_matches()
    db.close()
    partners = {n: set() for n in name.values()}
    for a, b in (pycolmap.pair_id_to_image_pair(p) for p in pair_ids):
        partners[name[a]].add(name[b])
        partners[name[b]].add(name[a])
    centre = {f["file_path"].split("/")[-1]: np.asarray(f["transform_matrix"])[:3, 3] for f in frames}
    found = []
    for n, c in centre.items():
        nearest = sorted((m for m in centre if m != n), key=lambda m: np.linalg.norm(centre[m] - c))[:2]
        found.append(set(nearest) <= partners[n])
    assert np.mean(found) > 0.9, np.mean(found)
    shutil.copy(db_path, tmp_path / "copy.db")
    assert build_visual_index(tmp_path / "copy.db", tmp_path / "again.bin") == {
        k: v for k, v in s["retrieval"].items() if k in ("visual_words", "training_descriptors")}
    assert (tmp_path / "again.bin").read_bytes() == (db_path.parent / "visual_index.bin").read_bytes()
