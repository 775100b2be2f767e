"""Photos from a video (PHOTOS=clip.mp4, or videos inside the photo folder, a Live Photo's .mov
included): frames decoded with PyAV (FFmpeg), turned upright by the stream's rotation, timed by their
own timestamps (phones record at a variable frame rate), and chosen on small grey copies:

- sharp: a frame's variance of the Laplacian against the clip's own (its neighbours' median within a
  second), never a fixed threshold, so a soft clip still gives its sharpest frames;
- new: a frame that repeats the one before (grey copies alike) is never a pick;
- apart: the camera's travel, the accumulated median optical flow between consecutive frames, split
  into equal steps, one frame (the sharpest candidate) per step. Repeated frames add no travel and are
  never two picks.

Two passes over the file, each holding one frame at a time: memory does not grow with the clip.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.base import StageError

VIDEO_EXTENSIONS = {".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mts", ".m2ts", ".3gp"}
PROBE_SIDE = 160
"""Long side, in pixels, of the grey copies that sharpness and travel are measured on."""
SHARP_WINDOW_S = 1.0
"""A frame is sharp against the median of its neighbours within this many seconds."""
SHARP_FRACTION = 0.7
"""... when its Laplacian variance is at least this fraction of that median."""
STEP_FRACTION = 0.08
"""Without sfm.video_frames: a frame each time the view travels this fraction of the frame's width."""
REPEAT_GREY_DIFF = 1.5
REPEAT_FLOW_PX = 0.05
"""A frame whose grey copy moved less than REPEAT_FLOW_PX (median optical flow, probe pixels) and differs
by less than REPEAT_GREY_DIFF (mean, of 255) from the previous frame's repeats it (a phone's frame
duplicated to fill a variable frame rate, a paused camera)."""
MIN_FRAMES = 8
"""Fewer chosen frames than this: the camera barely moved."""


def _upright(img: np.ndarray, rotation: int) -> np.ndarray:
    """The frame as it is meant to be shown: ``rotation`` is the stream's display rotation in degrees
    counter-clockwise (PyAV's VideoFrame.rotation)."""
    k = (int(round(rotation / 90.0)) % 4)
    return np.ascontiguousarray(np.rot90(img, k)) if k else img


def _frames(path: Path, desc: str, small: bool = False, wanted: set | None = None):
    """(index, time_s, upright RGB uint8) of the frames, one at a time, with a progress bar. ``small``: a
    grey copy PROBE_SIDE pixels on its long side instead, scaled by FFmpeg (no full-size RGB is made);
    ``wanted``: only those frames are converted (the others are decoded and dropped), and decoding stops
    after the last of them."""
    import av
    from tqdm import tqdm

    try:
        container = av.open(str(path))
    except Exception as e:  # noqa: BLE001 - FFmpeg's own error types
        raise ValueError(f"not a video FFmpeg can read ({type(e).__name__}: {e})") from None
    with container:
        if not container.streams.video:
            raise ValueError("has no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        total = stream.frames or None
        last = max(wanted) if wanted else None
        i = 0
        try:
            for i, frame in enumerate(tqdm(container.decode(stream), total=total, unit="frame", leave=False, desc=desc)):
                if last is not None and i > last:
                    break
                if wanted is not None and i not in wanted:
                    continue
                t = float(frame.time) if frame.time is not None else i / float(stream.average_rate or 30)
                rotation = int(getattr(frame, "rotation", 0) or 0)
                if small:
                    s = PROBE_SIDE / max(frame.width, frame.height)
                    img = frame.reformat(width=max(2, round(frame.width * s)), height=max(2, round(frame.height * s)),
                                         format="gray").to_ndarray()
                else:
                    img = frame.to_ndarray(format="rgb24")
                yield i, t, _upright(img, rotation)
        except av.error.FFmpegError as e:
            raise ValueError(f"stops decoding at frame {i} ({e})") from None


def measure(path: Path) -> dict:
    """Pass 1: per frame its time, sharpness (Laplacian variance of the grey copy) and the camera's travel
    since the first frame (accumulated median optical flow, in fractions of the copy's width)."""
    import cv2

    times, sharp, travel, repeat, size = [], [], [], [], None
    prev, moved = None, 0.0
    for _, t, grey in _frames(path, f"[sfm] reading {path.name}", small=True):
        size = grey.shape[::-1]
        sharp.append(float(cv2.Laplacian(grey, cv2.CV_32F).var()))
        step = 0.0
        if prev is not None:
            flow = cv2.calcOpticalFlowFarneback(prev, grey, None, 0.5, 3, 15, 3, 5, 1.2, 0)
            step = float(np.median(np.linalg.norm(flow, axis=2)))
        # a repeat neither moves nor changes: a slow pan moves, a flicker changes
        repeat.append(prev is not None and step < REPEAT_FLOW_PX and float(cv2.absdiff(prev, grey).mean()) < REPEAT_GREY_DIFF)
        if not repeat[-1]:
            moved += step / grey.shape[1]
        travel.append(moved)
        times.append(t)
        prev = grey
    if not times:
        raise ValueError("holds no frames")
    return {"time_s": np.array(times), "sharpness": np.array(sharp), "travel": np.array(travel),
            "repeat": np.array(repeat, bool), "size": size}


def sharp_frames(times: np.ndarray, sharpness: np.ndarray) -> np.ndarray:
    """(N,) bool: each frame's sharpness against its neighbours' median within SHARP_WINDOW_S."""
    lo = np.searchsorted(times, times - SHARP_WINDOW_S, side="left")
    hi = np.searchsorted(times, times + SHARP_WINDOW_S, side="right")
    med = np.array([np.median(sharpness[a:b]) for a, b in zip(lo, hi)])
    return sharpness >= SHARP_FRACTION * med


def choose(times: np.ndarray, sharpness: np.ndarray, travel: np.ndarray, count: int,
           repeat: np.ndarray | None = None) -> tuple[list[int], dict]:
    """The frames to keep, in order: the travel split into ``count`` equal steps (0: one step per
    STEP_FRACTION of travel), in each the sharpest frame among the sharp ones that repeat no earlier
    frame. Returns the indices and the figures."""
    sharp = sharp_frames(times, sharpness)
    if repeat is not None:
        sharp &= ~repeat
    total = float(travel[-1])
    wanted = int(count) if count > 0 else int(total / STEP_FRACTION) + 1
    info = {"frames": int(len(times)), "sharp_frames": int(sharp.sum()), "travel_widths": round(total, 3),
            "requested": int(count), "wanted": wanted}
    if wanted < 1 or total <= 0:
        return [], info
    edges = np.linspace(0.0, total, wanted + 1)
    kept: list[int] = []
    for a, b in zip(edges[:-1], edges[1:]):
        inside = np.nonzero(sharp & (travel >= a) & ((travel < b) | (b == total)))[0]
        # a frame that adds no travel over the last pick is a repeat of it
        if kept:
            inside = inside[travel[inside] > travel[kept[-1]]]
        if len(inside):
            kept.append(int(inside[np.argmax(sharpness[inside])]))
    info["kept"] = len(kept)
    return kept, info


def extract(path: Path, out_dir: Path, count: int, max_frames: int, log=print) -> tuple[list[Path], dict]:
    """Choose and write a clip's frames as JPEGs (``<stem>_<frame>.jpg``, name order = time order) into
    ``out_dir``; returns their paths and the figures (per frame time, sharpness, travel, kept) for the
    report. Raises StageError when the camera barely moves, ValueError when the file cannot be read."""
    import cv2

    m = measure(path)
    idx, info = choose(m["time_s"], m["sharpness"], m["travel"], min(count, max_frames) if count > 0 else 0, m["repeat"])
    if count <= 0 and len(idx) > max_frames:
        idx, info = choose(m["time_s"], m["sharpness"], m["travel"], max_frames, m["repeat"])
    info["repeated_frames"] = int(m["repeat"].sum())
    if len(idx) < MIN_FRAMES:
        raise StageError(f"{path.name}: the camera barely moves ({100 * info['travel_widths']:.0f} % of the frame's "
                         f"width in {m['time_s'][-1] - m['time_s'][0]:.1f} s, {len(idx)} frames far enough apart): "
                         "walk around the object while filming, or take photos from around it")
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, _, rgb in _frames(path, f"[sfm] writing frames of {path.name}", wanted=set(idx)):
        p = out_dir / f"{path.stem}_{i:06d}.jpg"
        cv2.imwrite(str(p), rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        paths.append(p)
    info.update({"file": path.name, "probe_size": list(m["size"]), "duration_s": round(float(m["time_s"][-1] - m["time_s"][0]), 3),
                 "kept_frames": idx, "time_s": np.round(m["time_s"], 4).tolist(),
                 "sharpness": np.round(m["sharpness"], 3).tolist(), "travel": np.round(m["travel"], 4).tolist()})
    log(f"[sfm] {path.name}: {len(idx)} of {info['frames']} frames kept ({info['sharp_frames']} sharp, travel "
        f"{info['travel_widths']:.2f} frame widths)")
    return paths, info
