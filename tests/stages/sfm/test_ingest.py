"""Photo ingest: one orientation convention (EXIF applied by us, upright pixels to COLMAP), odd formats."""
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.config import load_config
from pipeline.runner import RunInputs, reconstruct
from stages.sfm import ingest_photo

# PIL transpose that produces the stored pixels for an EXIF orientation, from the upright image
STORE = {1: None, 3: Image.Transpose.ROTATE_180, 6: Image.Transpose.ROTATE_90, 8: Image.Transpose.ROTATE_270}


def _save_with_orientation(upright: Image.Image, path, orientation: int):
    stored = upright if STORE[orientation] is None else upright.transpose(STORE[orientation])
    exif = Image.Exif()
    exif[0x0112] = orientation
    stored.save(path, quality=97, exif=exif.tobytes())


@pytest.mark.parametrize("orientation", [1, 3, 6, 8])
def test_exif_orientation_gives_upright_pixels(turntable, tmp_path, orientation):
    upright = Image.open(turntable / "images" / "0000.jpg").convert("RGB")
    path = tmp_path / f"o{orientation}.jpg"
    _save_with_orientation(upright, path, orientation)
    d = ingest_photo(path, max_side=4000)
    ref = np.asarray(upright, dtype=np.float64)
    assert d["rgb"].shape == ref.shape
    assert np.abs(d["rgb"].astype(np.float64) - ref).mean() < 4.0  # JPEG re-encoding only
    assert d["exif"]["orientation"] == orientation


def test_mixed_orientations_register_with_true_poses(turntable, tmp_path):
    """Orientations 1/3/6/8 mixed in one folder: SfM sees upright photos and recovers the true poses."""
    photos = tmp_path / "photos"
    photos.mkdir()
    for k, src in enumerate(sorted((turntable / "images").glob("*.jpg"))):
        _save_with_orientation(Image.open(src).convert("RGB"), photos / src.name, [1, 3, 6, 8][k % 4])
    report = reconstruct(RunInputs(image_dir=photos, truth=turntable / "transforms.json"), tmp_path / "ws",
                         load_config("tiny"), until="sfm", log=lambda s: None)
    assert report["sfm"]["images_registered"] == 16
    assert len(report["sfm"]["cameras"]) == 1  # all upright 320x240: one shared camera
    assert report["sfm"]["pose_error"]["rotation_error_deg_median"] < 0.5


def test_formats_grey_16bit_rgba_cmyk_and_downscale(tmp_path):
    rng = np.random.default_rng(0)
    rgb = (rng.random((90, 120, 3)) * 255).astype(np.uint8)
    Image.fromarray(rgb[..., 0]).save(tmp_path / "grey.png")
    Image.fromarray((rgb[..., 0].astype(np.uint16) * 257)).save(tmp_path / "deep.png")
    rgba = np.concatenate([rgb, np.full((90, 120, 1), 128, np.uint8)], -1)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "alpha.png")
    Image.fromarray(rgb).convert("CMYK").save(tmp_path / "cmyk.jpg", quality=98)
    g = ingest_photo(tmp_path / "grey.png", 1000)
    assert g["rgb"].shape == (90, 120, 3) and np.array_equal(g["rgb"][..., 1], rgb[..., 0])
    d = ingest_photo(tmp_path / "deep.png", 1000)
    assert np.abs(d["rgb"][..., 0].astype(int) - rgb[..., 0]).max() <= 1
    a = ingest_photo(tmp_path / "alpha.png", 1000)
    assert np.array_equal(a["rgb"], rgb) and (a["alpha"] == 128).all()
    c = ingest_photo(tmp_path / "cmyk.jpg", 1000)
    assert c["rgb"].shape == (90, 120, 3) and np.abs(c["rgb"].astype(int) - rgb).mean() < 12
    s = ingest_photo(tmp_path / "alpha.png", 60)
    assert s["rgb"].shape == (45, 60, 3) and s["scale"] == 0.5


def test_unreadable_files_are_rejected_with_reason(tmp_path):
    (tmp_path / "empty.jpg").write_bytes(b"")
    (tmp_path / "text.jpg").write_text("not a photo")
    with pytest.raises(ValueError, match="0 bytes"):
        ingest_photo(tmp_path / "empty.jpg", 1000)
    with pytest.raises(ValueError, match="not a readable image"):
        ingest_photo(tmp_path / "text.jpg", 1000)


def test_huge_jpeg_is_decoded_reduced(tmp_path):
    """A 12000x9000 photo is decoded at reduced size in the DCT domain, never at full size."""
    big = Image.linear_gradient("L").resize((12000, 9000)).convert("RGB")
    big.save(tmp_path / "huge.jpg", quality=80)
    del big
    d = ingest_photo(tmp_path / "huge.jpg", max_side=1600)
    assert d["orig_size"] == [12000, 9000]
    assert max(d["decoded_size"]) <= 3200  # the JPEG draft shrank it by at least 4x at decode time
    assert d["rgb"].shape == (1200, 1600, 3)
    assert d["scale"] == pytest.approx(1600 / 12000)


@pytest.mark.slow  # 20-45 s alone: in make test-all, to keep make test inside CI's 15 minutes
def test_alpha_that_marks_valid_pixels_is_not_an_object_mask(turntable, tmp_path):
    """RGBA photos whose alpha is the object (NeRF-style) give masks; the same photos with an alpha that
    is opaque except in the corners (what undistortion writes, e.g. the robovision set) do not: that
    alpha taken as an object mask makes the whole frame solid object."""
    from pipeline.config import load_config
    from pipeline.runner import RunInputs, reconstruct
    from stages.sfm import alpha_is_valid_region

    H, W = 240, 320
    yy, xx = np.mgrid[:H, :W]
    corners = ((xx - W / 2) ** 2 / (W / 2) ** 2 + (yy - H / 2) ** 2 / (H / 2) ** 2 < 1.6).astype(np.uint8) * 255
    assert corners.mean() / 255 > 0.9 and alpha_is_valid_region(corners)
    runs = {}
    for kind in ("object", "valid_region"):
        d = tmp_path / kind
        (d / "photos").mkdir(parents=True)
        for p in sorted((turntable / "images").glob("*.jpg")):
            rgb = np.asarray(Image.open(p).convert("RGB"))
            obj = np.asarray(Image.open(turntable / "masks" / (p.stem + ".png")).convert("L"))
            assert not alpha_is_valid_region(obj)
            alpha = obj if kind == "object" else corners
            Image.fromarray(np.dstack([rgb, alpha]), "RGBA").save(d / "photos" / (p.stem + ".png"))
        poses = json.loads((turntable / "transforms.json").read_text())
        for f in poses["frames"]:
            f["file_path"] = "photos/" + Path(f["file_path"]).stem + ".png"
        (d / "transforms.json").write_text(json.dumps(poses))
        runs[kind] = reconstruct(RunInputs(image_dir=d / "photos", poses=d / "transforms.json"), tmp_path / f"ws_{kind}",
                                 load_config("tiny"), until="rays", log=lambda s: None)
    assert runs["object"]["rays"]["has_masks"] and (tmp_path / "ws_object" / "sfm" / "masks").is_dir()
    assert not runs["valid_region"]["rays"]["has_masks"]
    assert not (tmp_path / "ws_valid_region" / "sfm" / "masks").exists()
    assert any("region of valid pixels" in n for n in runs["valid_region"]["sfm"]["notes"])
    assert not any("region of valid pixels" in n for n in runs["object"]["sfm"]["notes"])
    # the padding travels as a per-ray flag that training and fusion skip (true poses: no resampling)
    cams = json.loads((tmp_path / "ws_valid_region" / "rays" / "cameras.json").read_text())
    valid = np.load(tmp_path / "ws_valid_region" / "rays" / "valid.npy")
    for c in cams:
        flags = valid[c["offset"]:c["offset"] + c["width"] * c["height"]].reshape(c["height"], c["width"])
        assert ((flags > 0) == (corners > 127)).all(), c["name"]
    assert runs["valid_region"]["rays"]["invalid_pixels"] == len(cams) * int((corners == 0).sum())
    assert runs["object"]["rays"]["invalid_pixels"] == 0
    assert (np.load(tmp_path / "ws_object" / "rays" / "valid.npy") == 255).all()


def test_robovision_alpha_is_the_valid_region():
    from tests.conftest import shared_set

    from stages.sfm import alpha_is_valid_region

    folder = shared_set("robovision_mvs_2016_10_25__12_12_50")
    for p in sorted((folder / "undistorted_images").glob("*.png"))[:3]:
        alpha = np.asarray(Image.open(p))[..., -1]
        assert alpha_is_valid_region(alpha), p.name
