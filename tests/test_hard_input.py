"""Bad input gets an error that names the folder or file and says what to do; junk among good photos is
skipped and listed. (Also: test_ingest.py for grey / 16-bit / RGBA / CMYK, EXIF orientations 1/3/6/8
mixed in one folder, a 12000x9000 photo and unreadable files; test_cameras.py for malformed, NaN and
non-rigid poses; test_cli* in test_cache.py for the exit codes.)"""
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


def test_photos_of_different_sizes_and_cameras_in_one_folder(tmp_path, turntable):
    """Half the photos from a second camera with a smaller sensor (other size, other EXIF model): each
    camera gets its own intrinsics and every photo registers at the right pose; a second run gives the
    same model to the bit (COLMAP's threads once numbered the photos in the order they finished, and
    matched differently after a whole pipeline had run in the process: one photo in 16 registered on
    some runs only)."""
    import cv2
    from PIL import Image

    photos = tmp_path / "two cameras"
    photos.mkdir()
    for i, f in enumerate(sorted((turntable / "images").iterdir())):
        if i % 2:
            img = cv2.imread(str(f))
            small = cv2.resize(img, (240, 180), interpolation=cv2.INTER_AREA)
            exif = Image.Exif()
            exif[0x010F], exif[0x0110] = "OtherMaker", "Pocket 2"
            Image.fromarray(small[..., ::-1]).save(photos / f.name, quality=95, exif=exif)
        else:
            shutil.copy(f, photos / f.name)
    report = _run(photos, tmp_path / "ws", truth=turntable / "transforms.json")
    s = report["sfm"]
    assert s["images_registered"] == 16
    assert sorted((c["width"], c["height"]) for c in s["cameras"]) == [(240, 180), (320, 240)]
    pe = s["pose_error"]
    # measured 0.13 deg; 1.4 deg when the principal points were left free to trade off against the poses
    assert pe["rotation_error_deg_median"] < 0.5 and pe["center_error_rel_median"] < 0.01

    import sqlite3

    again = _run(photos, tmp_path / "ws2", truth=turntable / "transforms.json")
    assert again["sfm"]["pose_error"] == pe
    for name in ("images.bin", "cameras.bin", "points3D.bin"):
        assert (tmp_path / "ws/sfm/sparse/0" / name).read_bytes() == (tmp_path / "ws2/sfm/sparse/0" / name).read_bytes()
    db = sqlite3.connect(tmp_path / "ws/sfm/database.db")
    rows = db.execute("SELECT image_id, camera_id, name FROM images ORDER BY image_id").fetchall()
    frames = dict(db.execute("SELECT data_id, frame_id FROM frame_data").fetchall())
    db.close()
    assert [r[0] for r in rows] == list(range(1, 17)) and rows == sorted(rows, key=lambda r: (r[1], r[2]))
    assert all(frames[r[0]] == r[0] for r in rows)
