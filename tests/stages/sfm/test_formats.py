"""The photos people have: HEIC from a phone (pillow-heif) and camera RAW (rawpy / LibRaw), read upright
with their focal length, one exposure for a RAW capture, a RAW and a JPEG of one shot counted once."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from pipeline.config import load_config
from pipeline.runner import RunInputs, reconstruct
from scenes.dng import write_dng
from stages.sfm import ingest_photo
from stages.sfm.features import prior_params
from stages.sfm.ingest import capture_raw_brightness, decode_raw

ROTATE_FOR_6 = Image.Transpose.ROTATE_90  # the stored pixels of EXIF orientation 6, from the upright image


def _exif(orientation: int, focal_35mm: int):
    exif = Image.Exif()
    exif[0x0112] = orientation
    exif[0x010F] = "Apple"
    exif[0x0110] = "iPhone 15"
    exif.get_ifd(0x8769)[0xA405] = focal_35mm
    return exif.tobytes()


def test_heic_reads_upright_with_the_jpegs_focal_prior(turntable, tmp_path):
    import pillow_heif

    pillow_heif.register_heif_opener()
    upright = Image.open(turntable / "images" / "0000.jpg").convert("RGB")
    stored = upright.transpose(ROTATE_FOR_6)
    stored.save(tmp_path / "a.heic", quality=90, exif=_exif(6, 26))
    stored.save(tmp_path / "a.jpg", quality=95, exif=_exif(6, 26))
    h, j = ingest_photo(tmp_path / "a.heic", 4000), ingest_photo(tmp_path / "a.jpg", 4000)
    ref = np.asarray(upright, np.float64)
    assert h["rgb"].shape == j["rgb"].shape == ref.shape  # upright, as the JPEG
    assert np.abs(h["rgb"].astype(np.float64) - ref).mean() < 6.0  # lossy at quality 90
    assert h["exif"]["focal_35mm"] == j["exif"]["focal_35mm"] == 26.0
    assert h["exif"]["make"] == "Apple"
    first = lambda d: {"exif": d["exif"], "width": d["rgb"].shape[1], "height": d["rgb"].shape[0]}  # noqa: E731
    assert prior_params("SIMPLE_RADIAL", first(h)) == prior_params("SIMPLE_RADIAL", first(j)) != ""


def test_a_heic_burst_gives_its_primary_image_and_says_how_many(tmp_path):
    import pillow_heif

    a = (np.random.default_rng(1).uniform(0, 255, (64, 96, 3))).astype(np.uint8)
    b = 255 - a
    heif = pillow_heif.from_pillow(Image.fromarray(a))
    heif.add_from_pillow(Image.fromarray(b))
    heif.save(tmp_path / "burst.heic", quality=95)
    d = ingest_photo(tmp_path / "burst.heic", 4000)
    assert d["exif"]["images_in_file"] == 2
    assert np.abs(d["rgb"].astype(float) - a).mean() < np.abs(d["rgb"].astype(float) - b).mean()


def test_a_truncated_heic_is_named_with_its_reason(tmp_path):
    import pillow_heif

    pillow_heif.register_heif_opener()
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(tmp_path / "x.heic")
    data = (tmp_path / "x.heic").read_bytes()
    (tmp_path / "cut.heic").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a readable image"):
        ingest_photo(tmp_path / "cut.heic", 4000)


def test_a_dng_decodes_to_its_scene_with_its_focal_length(turntable, tmp_path):
    rgb = np.asarray(Image.open(turntable / "images" / "0000.jpg").convert("RGB"))
    write_dng(tmp_path / "a.dng", rgb, focal_35mm=50)
    d = ingest_photo(tmp_path / "a.dng", 4000, capture_raw_brightness([tmp_path / "a.dng"]))
    assert d["rgb"].shape == rgb.shape
    # demosaiced: the grey image follows the scene's (a wrong pattern or a missed flip would not)
    g, ref = d["rgb"].astype(float).mean(-1), rgb.astype(float).mean(-1)
    assert np.corrcoef(g.ravel(), ref.ravel())[0, 1] > 0.95
    # and its colours: the camera's white balance and colour matrix bring back the scene's sRGB
    for c in range(3):
        assert np.corrcoef(d["rgb"][..., c].ravel().astype(float), rgb[..., c].ravel().astype(float))[0, 1] > 0.9
    assert d["exif"]["focal_35mm"] == 50.0 and d["exif"]["focal_mm"] == 24.0 and d["exif"]["make"] == "TestMake"


def test_one_exposure_for_the_whole_raw_capture(turntable, tmp_path):
    """Two shots of one scene, the second at half the light: decoded at the capture's one exposure the second
    stays darker (LibRaw's per-photo auto-brightening would have made them alike)."""
    import rawpy

    rgb = np.asarray(Image.open(turntable / "images" / "0000.jpg").convert("RGB"))
    write_dng(tmp_path / "bright.dng", rgb, gain=0.8)
    write_dng(tmp_path / "dark.dng", rgb, gain=0.4)
    k = capture_raw_brightness([tmp_path / "bright.dng", tmp_path / "dark.dng"])
    bright, _ = decode_raw(tmp_path / "bright.dng", k)
    dark, _ = decode_raw(tmp_path / "dark.dng", k)
    def lin(x):  # the sRGB curve undone
        v = x.astype(float) / 255.0
        return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)

    ratio = np.median(lin(dark)) / np.median(lin(bright))
    assert 0.45 < ratio < 0.55, ratio  # half the light
    with rawpy.imread(str(tmp_path / "bright.dng")) as r1, rawpy.imread(str(tmp_path / "dark.dng")) as r2:
        auto = np.median(lin(r2.postprocess())) / np.median(lin(r1.postprocess()))
    assert auto > 0.6  # LibRaw's own photo-by-photo brightening


def test_the_sample_as_dngs_registers_every_view_and_a_jpeg_twin_counts_once(turntable, tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    srcs = sorted((turntable / "images").glob("*.jpg"))
    for src in srcs:
        write_dng(photos / (src.stem + ".dng"), np.asarray(Image.open(src).convert("RGB")))
    Image.open(srcs[0]).save(photos / (srcs[0].stem + ".jpg"))  # the camera's JPEG beside its RAW
    report = reconstruct(RunInputs(image_dir=photos), tmp_path / "ws", load_config("tiny"), until="sfm",
                         log=lambda s: None)
    assert report["sfm"]["images_registered"] == len(srcs)
    (twin,) = report["sfm"]["skipped"]
    assert twin["name"] == srcs[0].stem + ".jpg" and srcs[0].stem + ".dng" in twin["reason"]
    assert report["sfm"]["reprojection_error_px"] < 1.0


def test_a_folder_with_nothing_readable_says_what_it_found_and_what_is_read(tmp_path):
    from pipeline.runner import PipelineError

    photos = tmp_path / "photos"
    photos.mkdir()
    for n in ("a.mov", "b.xyz", "c.xyz"):
        (photos / n).write_bytes(b"\0" * 10)
    with pytest.raises(PipelineError) as e:
        reconstruct(RunInputs(image_dir=photos), tmp_path / "ws", load_config("tiny"), until="sfm", log=lambda s: None)
    msg = str(e.value)
    assert "2 .xyz" in msg and "1 .mov" in msg and ".heic" in msg and ".dng" in msg


def _audio_only(path):
    import av

    with av.open(str(path), "w") as out:
        s = out.add_stream("aac", rate=16000)
        frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
        frame.sample_rate = 16000
        for packet in s.encode(frame):
            out.mux(packet)
        for packet in s.encode():
            out.mux(packet)


def test_what_cannot_be_read_is_named_in_the_log_and_the_report_and_the_rest_registers(turntable, tmp_path):
    import pillow_heif

    from pipeline.report_html import write_report_html

    pillow_heif.register_heif_opener()
    photos = tmp_path / "photos"
    photos.mkdir()
    srcs = sorted((turntable / "images").glob("*.jpg"))
    for src in srcs:
        (photos / src.name).write_bytes(src.read_bytes())
    Image.open(srcs[0]).save(tmp_path / "x.heic")
    data = (tmp_path / "x.heic").read_bytes()
    (photos / "cut.heic").write_bytes(data[: len(data) // 2])
    _audio_only(photos / "voice.mp4")
    (photos / "odd.nef").write_bytes(b"II*\0" + b"\0" * 200)
    said = []
    report = reconstruct(RunInputs(image_dir=photos), tmp_path / "ws", load_config("tiny"), until="sfm", log=said.append)
    assert report["sfm"]["images_registered"] == len(srcs)
    reasons = {s["name"]: s["reason"] for s in report["sfm"]["skipped"]}
    assert "not a readable image" in reasons["cut.heic"]
    assert "no video stream" in reasons["voice.mp4"]
    assert "LibRaw" in reasons["odd.nef"]
    page = write_report_html(tmp_path / "ws").read_text()
    for name in reasons:
        assert any(name in line for line in said) and name in page
