"""Bad photo folders get an error that names the folder or file and says what to do."""
import shutil

import pytest

from pipeline.config import load_config
from pipeline.runner import RunInputs, StageError, reconstruct


def _run(image_dir, ws, **kw):
    return reconstruct(RunInputs(image_dir=image_dir, **kw), ws, load_config("tiny"), until="sfm",
                       log=lambda s: None)


def test_missing_empty_and_too_few(tmp_path, turntable):
    with pytest.raises(StageError, match=r"photo folder .*nope does not exist"):
        _run(tmp_path / "nope", tmp_path / "ws")
    (tmp_path / "empty").mkdir()
    with pytest.raises(StageError, match=r"empty\b.*is empty"):
        _run(tmp_path / "empty", tmp_path / "ws")
    few = tmp_path / "few"
    few.mkdir()
    for name in ("0000.jpg", "0001.jpg"):
        shutil.copy(turntable / "images" / name, few / name)
    (few / "notes.txt").write_text("hello")
    with pytest.raises(StageError, match=r"only 2 usable photos .*1 skipped.*at least 3"):
        _run(few, tmp_path / "ws")


def test_junk_among_good_photos_is_skipped_and_listed(tmp_path, turntable):
    photos = tmp_path / "photos with späces"
    shutil.copytree(turntable / "images", photos)
    (photos / "zero.jpg").write_bytes(b"")
    (photos / "readme.txt").write_text("x")
    (photos / "truncated.jpg").write_bytes((turntable / "images" / "0003.jpg").read_bytes()[:300])
    shutil.copy(turntable / "images" / "0005.jpg", photos / "copy of 0005.jpg")
    shutil.move(photos / "0007.jpg", photos / "vue_été 0007.jpg")
    report = _run(photos, tmp_path / "ws")
    skipped = {s["name"]: s["reason"] for s in report["sfm"]["skipped"]}
    assert "0 bytes" in skipped["zero.jpg"] and "not an image" in skipped["readme.txt"]
    assert "not a readable image" in skipped["truncated.jpg"]
    assert skipped["copy of 0005.jpg"] == "duplicate of 0005.jpg"
    assert report["sfm"]["images_registered"] == 16 and report["sfm"]["images_total"] == 20
    assert report["sfm"]["unregistered"] == []


def test_poses_naming_missing_photos(tmp_path, turntable):
    photos = tmp_path / "photos"
    shutil.copytree(turntable / "images", photos)
    (photos / "0004.jpg").unlink()
    with pytest.raises(StageError, match=r"names 1 photos that are not in .*0004.jpg"):
        _run(photos, tmp_path / "ws", poses=turntable / "transforms.json")


def test_mask_of_wrong_size_names_the_file(tmp_path, turntable):
    import cv2
    import numpy as np

    masks = tmp_path / "masks"
    shutil.copytree(turntable / "masks", masks)
    cv2.imwrite(str(masks / "0002.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(StageError, match=r"mask .*0002.png is 10x10 but photo 0002.jpg is 320x240"):
        _run(turntable / "images", tmp_path / "ws", mask_dir=masks)
