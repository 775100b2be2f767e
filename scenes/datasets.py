"""Loaders for the real photo sets in ../shared/data, converted to the project's convention.

Each returns a list of :class:`vision.cameras.Frame` (OpenCV c2w, K with pixel centres at +0.5).
The Strecha and Middlebury files put pixel centres at integer coordinates, so their principal
point moves by +0.5 here.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vision.cameras import Frame

SHARED_DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


def load_strecha(folder: Path) -> list[Frame]:
    """Strecha ``.camera`` files: K, distortion, R (camera-to-world), C, size."""
    frames = []
    for f in sorted((Path(folder) / "gt_dense_cameras").glob("*.camera")):
        v = np.array(f.read_text().split(), dtype=np.float64)
        K = v[0:9].reshape(3, 3).copy()
        R = v[12:21].reshape(3, 3)
        C = v[21:24]
        w, h = int(v[24]), int(v[25])
        K[0, 2] += 0.5
        K[1, 2] += 0.5
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R, C
        frames.append(Frame(name=f.name[: -len(".camera")], K=K, width=w, height=h, c2w=c2w))
    return frames


def load_middlebury(folder: Path) -> list[Frame]:
    """Middlebury ``*_par.txt``: name, K (9), R (9, world-to-camera), t (3); only images present."""
    folder = Path(folder)
    par = next(folder.glob("*_par.txt"))
    lines = par.read_text().split("\n")
    n = int(lines[0])
    frames = []
    for line in lines[1 : 1 + n]:
        t = line.split()
        if not t or not (folder / t[0]).exists():
            continue
        v = np.array(t[1:], dtype=np.float64)
        K = v[:9].reshape(3, 3).copy()
        K[0, 2] += 0.5
        K[1, 2] += 0.5
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = v[9:18].reshape(3, 3), v[18:21]
        from PIL import Image

        with Image.open(folder / t[0]) as im:
            w, h = im.size
        frames.append(Frame(name=t[0], K=K, width=w, height=h, c2w=np.linalg.inv(w2c)))
    return frames


def load_robovision(folder: Path) -> list[Frame]:
    """Robovision MVS rig: HALCON intrinsics (Focus, Sx, Sy, Cx, Cy; pixel centres at integers, so +0.5
    here) and extrinsics as one row-major 3x4 camera-to-world [R | C] line, metres."""
    import re

    folder = Path(folder) / "undistorted_images" if (Path(folder) / "undistorted_images").is_dir() else Path(folder)
    frames = []
    for img in sorted(folder.glob("image_camera*.png")):
        nn = img.stem[len("image_camera"):]
        text = (folder / f"intrinsics_camera{nn}.txt").read_text()

        def par(name):
            return float(re.search(rf"^{name}:\w+:\s*([-0-9.eE+]+);", text, re.M).group(1))

        K = np.array([[par("Focus") / par("Sx"), 0, par("Cx") + 0.5],
                      [0, par("Focus") / par("Sy"), par("Cy") + 0.5], [0, 0, 1.0]])
        m = np.array((folder / f"extrinsics_camera{nn}.txt").read_text().split(), dtype=np.float64).reshape(3, 4)
        c2w = np.eye(4)
        c2w[:3, :4] = m
        frames.append(Frame(name=img.name, K=K, width=int(par("ImageWidth")), height=int(par("ImageHeight")), c2w=c2w))
    return frames


def load_dtu_neus(folder: Path) -> list[Frame]:
    """DTU in the IDR / NeuS layout: ``cameras_sphere.npz`` with ``world_mat_i`` = K [R | t] (world to
    camera, OpenCV axes, millimetres, pixel centres at integers: +0.5 here) for ``image/NNNNNN.png``.
    The ``scale_mat_i`` that maps the object into the unit sphere is not applied: the cameras stay in
    the robot's millimetres."""
    import cv2
    from PIL import Image

    folder = Path(folder)
    cams = np.load(folder / "cameras_sphere.npz")
    frames = []
    for i, img in enumerate(sorted((folder / "image").glob("*.png"))):
        P = cams[f"world_mat_{i}"][:3].astype(np.float64)
        K, R, c_h = cv2.decomposeProjectionMatrix(P)[:3]
        K = K / K[2, 2]
        C = (c_h[:3] / c_h[3]).ravel()
        K[0, 2] += 0.5
        K[1, 2] += 0.5
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R.T, C
        with Image.open(img) as im:
            w, h = im.size
        frames.append(Frame(name=img.name, K=K, width=w, height=h, c2w=c2w))
    return frames
