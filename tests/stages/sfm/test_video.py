"""Photos from a video (stages/sfm/video.py): a clip made here from known frames, some blurred, some
repeated. Blurred and repeated frames are never chosen, the kept frames are in order, their count follows
sfm.video_frames, a clip that barely moves stops with what to do, and PHOTOS=clip.mp4 registers."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.runner import RunInputs, reconstruct
from stages.base import StageError
from stages.sfm import video


def write_clip(path, frames, fps: int = 10, rotate: int = 0):
    import av

    with av.open(str(path), "w") as out:
        s = out.add_stream("libx264", rate=fps)
        h, w = frames[0].shape[:2]
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.options = {"crf": "12", "preset": "ultrafast"}
        if rotate:
            s.set_display_rotation(rotate)  # a phone held upright: the display matrix, as phones write it
        for f in frames:
            for packet in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                out.mux(packet)
        for packet in s.encode():
            out.mux(packet)


@pytest.fixture(scope="module")
def clip(turntable, tmp_path_factory):
    """Each of the turntable's 16 views as a sharp frame, its repeat and a blurred copy, in that order."""
    import cv2
    from PIL import Image

    views = [np.asarray(Image.open(p).convert("RGB")) for p in sorted((turntable / "images").glob("*.jpg"))]
    frames, kind = [], []
    for k, v in enumerate(views):
        frames += [v, v.copy(), cv2.GaussianBlur(v, (0, 0), 3.0)]
        kind += [("sharp", k), ("repeat", k), ("blurred", k)]
    path = tmp_path_factory.mktemp("clip") / "turn.mp4"
    write_clip(path, frames)
    return path, kind


def test_blurred_and_repeated_frames_are_never_chosen(clip, tmp_path):
    path, kind = clip
    paths, info = video.extract(path, tmp_path / "frames", 8, 150, log=lambda s: None)
    idx = info["kept_frames"]
    assert len(idx) == len(paths) == 8  # sfm.video_frames
    assert idx == sorted(idx) and [p.name for p in paths] == sorted(p.name for p in paths)
    chosen = [kind[i] for i in idx]
    assert all(k == "sharp" for k, _ in chosen), chosen  # never a blurred frame, never the second of a pair
    assert len({v for _, v in chosen}) == len(chosen)  # never one view twice
    assert info["sharp_frames"] <= 2 * 16 + 2


def test_without_a_count_the_clip_s_travel_sets_it(turntable, tmp_path):
    """A pan across a photo, 4 px a frame over 60 frames of 160 px wide: 1.5 frame widths of travel, so
    a frame each 8 % of the width gives about 19; video_max_frames caps it."""
    import cv2
    from PIL import Image

    big = np.asarray(Image.open(sorted((turntable / "images").glob("*.jpg"))[0]).convert("RGB"))
    big = cv2.resize(big, (big.shape[1] * 2, big.shape[0] * 2))
    frames = [big[100:220, 40 + 4 * k:200 + 4 * k] for k in range(60)]
    write_clip(tmp_path / "pan.mp4", frames)
    _, info = video.extract(tmp_path / "pan.mp4", tmp_path / "frames", 0, 150, log=lambda s: None)
    assert info["requested"] == 0 and 1.3 < info["travel_widths"] < 1.7, info["travel_widths"]
    assert abs(info["kept"] - (info["travel_widths"] / video.STEP_FRACTION + 1)) <= 2
    _, capped = video.extract(tmp_path / "pan.mp4", tmp_path / "capped", 0, 9, log=lambda s: None)
    assert capped["kept"] <= 9


def test_a_clip_that_barely_moves_says_to_walk_around(turntable, tmp_path):
    from PIL import Image

    v = np.asarray(Image.open(sorted((turntable / "images").glob("*.jpg"))[0]).convert("RGB"))
    write_clip(tmp_path / "still.mp4", [v] * 40)
    with pytest.raises(StageError, match="walk around the object"):
        video.extract(tmp_path / "still.mp4", tmp_path / "f", 0, 150, log=lambda s: None)


def test_a_file_without_video_is_named(tmp_path):
    (tmp_path / "x.mp4").write_bytes(b"not a video at all")
    with pytest.raises(ValueError, match="not a video"):
        video.measure(tmp_path / "x.mp4")


def test_rotation_metadata_turns_the_frames_upright(turntable, tmp_path):
    from PIL import Image

    v = np.asarray(Image.open(sorted((turntable / "images").glob("*.jpg"))[0]).convert("RGB"))
    write_clip(tmp_path / "r.mp4", [v] * 3, rotate=90)
    (_, _, first), *_ = list(video._frames(tmp_path / "r.mp4", "test"))
    assert first.shape[:2] == (v.shape[1], v.shape[0])  # shown turned a quarter
    # counter-clockwise, as the display matrix says (FFmpeg's convention, what players show)
    ccw, cw = np.rot90(v, 1).astype(float), np.rot90(v, 3).astype(float)
    assert np.abs(first - ccw).mean() < 0.5 * np.abs(first - cw).mean()


def test_photos_as_a_clip_register(clip, tmp_path):
    path, _ = clip
    report = reconstruct(RunInputs(image_dir=path), tmp_path / "ws",
                         load_config("tiny", overrides=["sfm.video_frames=12"]), until="sfm", log=lambda s: None)
    import json

    (info,) = json.loads((tmp_path / "ws" / "sfm" / "video.json").read_text())["videos"]
    assert 8 <= info["kept"] <= 12
    assert report["sfm"]["images_registered"] == info["kept"]
    assert report["sfm"]["matcher"] == "sequential"
    from pipeline.report_html import write_report_html

    page = write_report_html(tmp_path / "ws").read_text()
    assert f"Video turn.mp4: {info['kept']} of 48 frames kept" in page
