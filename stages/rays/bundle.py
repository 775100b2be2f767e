"""The rays stage's bundle as the photos at a working size: what the stages that match photos (mvs,
depth) read, each view's pixels, real-pixel map and mask resampled to one size, with its camera."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vision.geometry import pixel_footprint


def gray_image(rgb_u8: np.ndarray) -> np.ndarray:
    """(H,W,3) uint8 -> (H,W) float32 luminance in 0..1 (Rec. 601 weights)."""
    return (np.asarray(rgb_u8, np.float32) / 255.0) @ np.array([0.299, 0.587, 0.114], np.float32)


def working_scale(cam: dict, aabb: np.ndarray, max_pixels_across: int) -> float:
    """Factor (<= 1) for a view's depth map: no finer than the box's longest side / ``max_pixels_across``
    at the box centre (fusion cannot use more, and every pixel costs rendering and matching time)."""
    if max_pixels_across <= 0:
        return 1.0
    K, c2w = np.asarray(cam["K"], np.float64), np.asarray(cam["c2w"], np.float64)
    footprint = pixel_footprint(np.linalg.norm(c2w[:3, 3] - aabb.mean(0)), K)
    needed = float(np.max(aabb[1] - aabb[0])) / max_pixels_across
    return min(1.0, footprint / needed) if needed > 0 else 1.0


def scaled_camera(cam: dict, scale: float) -> dict:
    """The camera of a view resampled by ``scale``: size rounded, K scaled per axis (exact in the +0.5 frame)."""
    if scale >= 1.0:
        return dict(cam)
    W, H = max(8, round(cam["width"] * scale)), max(8, round(cam["height"] * scale))
    K = np.diag([W / cam["width"], H / cam["height"], 1.0]) @ np.asarray(cam["K"], np.float64)
    return dict(cam, width=W, height=H, K=K.tolist())


def resize(img: np.ndarray, size: tuple[int, int], all_of_block: bool = False) -> np.ndarray:
    """Area-average resize to (W, H); with ``all_of_block`` a boolean map stays True only where its whole
    block was (a padding pixel anywhere under a depth pixel makes it padding)."""
    import cv2

    if img.shape[1] == size[0] and img.shape[0] == size[1]:
        return img
    if img.dtype == bool:
        out = cv2.resize(img.astype(np.float32), size, interpolation=cv2.INTER_AREA)
        return out >= (1.0 - 1e-6 if all_of_block else 0.5)
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


class WorkingPhotos:
    """Views ``names`` of a rays folder at one working scale: ``scale`` is the smallest any of them needs
    (no finer than the box's longest side / ``max_pixels_across_box`` at the box centre), or the one
    given. ``photos[i]`` is (rgb uint8, grey float32, real bool or None, mask bool or None) and ``work[i]``
    the camera at that size; with ``pixels`` False only the cameras are made (``photos`` and ``grays`` empty)."""

    def __init__(self, rays_dir, names: list[str], max_pixels_across_box: int, scale: float | None = None,
                 pixels: bool = True):
        import cv2

        self.rays_dir = Path(rays_dir)
        cams = json.loads((self.rays_dir / "cameras.json").read_text())
        scene = json.loads((self.rays_dir / "scene.json").read_text())
        self.aabb = np.asarray(scene["aabb_norm"], np.float64)
        self.centre = self.aabb.mean(0)
        self.names = list(names)
        self.by_name = {c["name"]: c for c in cams}
        if scale is None:
            scale = min(working_scale(self.by_name[n], self.aabb, max_pixels_across_box) for n in self.names)
        self.scale = scale
        self.work = [scaled_camera(self.by_name[n], self.scale) for n in self.names]
        rgb_all = np.load(self.rays_dir / "rgb.npy", mmap_mode="r")
        valid_path = self.rays_dir / "valid.npy"
        real_all = np.load(valid_path, mmap_mode="r") if valid_path.exists() else None

        def photo(i):
            c, wc = self.by_name[self.names[i]], self.work[i]
            size = (wc["width"], wc["height"])
            px = np.asarray(rgb_all[c["offset"]:c["offset"] + c["height"] * c["width"]]).reshape(c["height"], c["width"], 3)
            rgb = resize(px, size)
            real = None
            if real_all is not None:
                r = np.asarray(real_all[c["offset"]:c["offset"] + c["height"] * c["width"]]).reshape(c["height"], c["width"]) > 0
                real = None if r.all() else resize(r, size, all_of_block=True)
            mask = None
            if c.get("has_mask"):
                m = cv2.imread(str(self.rays_dir / "masks" / (self.names[i] + ".png")), cv2.IMREAD_GRAYSCALE)
                mask = None if m is None else resize(m, size) > 127
            return rgb, gray_image(rgb), real, mask

        self.photos = [photo(i) for i in range(len(self.names))] if pixels else []
        self.grays = [p[1] for p in self.photos]
