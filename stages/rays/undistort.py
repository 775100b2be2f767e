"""Undistortion: the photos (and their masks) resampled to pinhole images, with the pixels that came
from inside the photo."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.base import StageError
from vision.geometry import pixel_centers


def undistort_maps(cam, pinhole):
    """cv2.remap maps from the undistorted pinhole view into the distorted photo."""
    uv = pixel_centers(pinhole.height, pinhole.width)
    xy = pinhole.cam_from_img(uv)
    src = cam.img_from_cam(np.concatenate([xy, np.ones((len(xy), 1))], 1), check_cheirality=False)
    # COLMAP's continuous pixel frame has pixel centres at +0.5, cv2.remap at integers
    src = (src - 0.5).astype(np.float32).reshape(pinhole.height, pinhole.width, 2)
    return src[..., 0], src[..., 1]


def remap_valid(valid: np.ndarray, maps) -> np.ndarray:
    """(H,W) uint8 255/0 valid-pixel mask of a photo -> the same for its undistorted view: a pixel is
    real only when every source pixel its bilinear interpolation reads is real and inside the photo."""
    import cv2

    out = cv2.remap(valid, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return np.where(out == 255, 255, 0).astype(np.uint8)


def read_image(path: Path, flags):
    import cv2

    img = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), flags)
    if img is None:
        raise StageError(f"cannot read {path}; rerun with --force sfm")
    return img
