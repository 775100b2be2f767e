"""Camera files in and out: transforms.json (nerfstudio / instant-ngp / Blender) and COLMAP models.

Everything is converted to one in-memory form, :class:`Frame`, with an OpenCV ``c2w`` and a pinhole
``K`` in COLMAP's pixel frame (pixel centres at +0.5). See ``vision.geometry`` for the conventions.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .geometry import c2w_cv_to_gl, c2w_gl_to_cv


class PosesError(ValueError):
    """A poses file is malformed or does not match the photos."""


@dataclass
class Frame:
    name: str
    """Image file name, relative to the photo folder (posix separators)."""
    K: np.ndarray
    width: int
    height: int
    c2w: np.ndarray
    """4x4 OpenCV camera-to-world."""
    distortion: dict = field(default_factory=dict)
    """Optional k1, k2, p1, p2 (OpenCV radial-tangential), as in nerfstudio files."""


def _float(d: dict, key: str, where: str):
    v = d[key]
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise PosesError(f"{where}: '{key}' is not a number ({v!r})") from None
    if not math.isfinite(v):
        raise PosesError(f"{where}: '{key}' is not finite ({v!r})")
    return v


def check_rigid(c2w: np.ndarray, where: str, tol: float = 1e-3) -> np.ndarray:
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape == (3, 4):
        c2w = np.vstack([c2w, [0, 0, 0, 1]])
    if c2w.shape != (4, 4):
        raise PosesError(f"{where}: transform_matrix must be 4x4 (or 3x4), got shape {c2w.shape}")
    if not np.all(np.isfinite(c2w)):
        raise PosesError(f"{where}: transform_matrix has NaN or infinite entries")
    R = c2w[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > tol or abs(np.linalg.det(R) - 1) > tol
            or np.abs(c2w[3] - [0, 0, 0, 1]).max() > tol):
        raise PosesError(f"{where}: transform_matrix is not a rigid transform (rotation not "
                         "orthonormal with det +1, or last row not 0 0 0 1)")
    return c2w


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def resolve_frame_path(file_path: str, json_dir: Path, photo_dir: Path | None) -> str:
    """A frame's file_path as a name relative to the photo folder (``photo_dir``, else the JSON's).

    Leading folders that the photo folder lacks are dropped ("images/0001.jpg" matches "0001.jpg"),
    a missing extension is looked up (Blender's "./train/r_0"). A path may not lead outside the
    photo folder, by "..", an absolute path or a symbolic link: nothing outside it is ever read.
    """
    p = Path(file_path)
    base = Path(photo_dir if photo_dir is not None else json_dir)
    outside = PosesError(f"frame '{file_path}' points outside the photo folder {base}; "
                         "poses may only name photos inside it")
    if p.is_absolute() or ".." in p.parts:
        raise outside
    parts = p.parts
    for k in range(len(parts)):
        rel = Path(*parts[k:]).as_posix()
        for suffix in ("", ".png", ".jpg", ".jpeg", ".PNG", ".JPG"):
            f = base / (rel + suffix)
            if f.is_file():
                if not f.resolve().is_relative_to(base.resolve()):
                    raise outside
                return rel + suffix
    return p.name  # not on disk: matched by file name


def load_transforms_json(path: Path, photo_dir: Path | None = None) -> list[Frame]:
    """Read a nerfstudio / instant-ngp / Blender transforms.json (OpenGL camera axes)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PosesError(f"{path}: cannot be read as JSON ({e}); expected a transforms.json") from None
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list) or not data["frames"]:
        raise PosesError(f"{path}: no 'frames' list; expected a nerfstudio/instant-ngp transforms.json")
    frames = []
    for i, fr in enumerate(data["frames"]):
        where = f"{path}: frame {i}"
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise PosesError(f"{where}: needs 'file_path' and 'transform_matrix'")
        name = resolve_frame_path(str(fr["file_path"]), path.parent, photo_dir)
        merged = {**data, **fr}
        w = merged.get("w")
        h = merged.get("h")
        if w is None or h is None:
            img = (photo_dir or path.parent) / name
            if not img.exists():
                raise PosesError(f"{where}: no 'w'/'h' given and image {img} not found to read its size")
            w, h = _image_size(img)
        w, h = int(w), int(h)
        if "fl_x" in merged:
            fx = _float(merged, "fl_x", where)
            fy = _float(merged, "fl_y", where) if "fl_y" in merged else fx
        elif "camera_angle_x" in merged:
            fx = 0.5 * w / math.tan(0.5 * _float(merged, "camera_angle_x", where))
            fy = (0.5 * h / math.tan(0.5 * _float(merged, "camera_angle_y", where))
                  if "camera_angle_y" in merged else fx)
        else:
            raise PosesError(f"{where}: no focal length ('fl_x' or 'camera_angle_x')")
        cx = _float(merged, "cx", where) if "cx" in merged else w / 2.0
        cy = _float(merged, "cy", where) if "cy" in merged else h / 2.0
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        c2w = c2w_gl_to_cv(check_rigid(np.array(fr["transform_matrix"], dtype=np.float64), where))
        dist = {k: float(merged[k]) for k in ("k1", "k2", "p1", "p2") if k in merged}
        frames.append(Frame(name=name, K=K, width=w, height=h, c2w=c2w, distortion=dist))
    return frames


def write_transforms_json(path: Path, frames: list[Frame], extra: dict | None = None,
                          prefix: str = "images/") -> None:
    """Write frames as a nerfstudio transforms.json (per-frame intrinsics, OpenGL axes)."""
    out = {"camera_model": "OPENCV", "frames": []}
    for f in frames:
        out["frames"].append({
            "file_path": prefix + f.name,
            "fl_x": float(f.K[0, 0]), "fl_y": float(f.K[1, 1]),
            "cx": float(f.K[0, 2]), "cy": float(f.K[1, 2]),
            "w": int(f.width), "h": int(f.height),
            **{k: float(v) for k, v in f.distortion.items()},
            "transform_matrix": c2w_cv_to_gl(f.c2w).tolist(),
        })
    if extra:
        out.update(extra)
    Path(path).write_text(json.dumps(out, indent=2))


# COLMAP radial models as OpenCV coefficients (SIMPLE_RADIAL's k is OpenCV's k1 with k2 = p1 = p2 = 0)
_DISTORTION_PARAMS = {"SIMPLE_RADIAL": ("k1",), "RADIAL": ("k1", "k2"), "OPENCV": ("k1", "k2", "p1", "p2")}


def _distortion(cam) -> dict:
    names = _DISTORTION_PARAMS.get(cam.model_name)
    if names is None:
        return {}
    extra = [float(cam.params[i]) for i in cam.extra_params_idxs()]
    return {n: v for n, v in zip(names, extra) if v != 0.0}


def frames_from_reconstruction(rec) -> list[Frame]:
    """Registered images of a pycolmap.Reconstruction as Frames (radial models as OpenCV k1, k2, p1, p2)."""
    frames = []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.image(image_id)
        cam = rec.camera(image.camera_id)
        w2c = np.eye(4)
        w2c[:3, :4] = image.cam_from_world().matrix()
        K = cam.calibration_matrix()
        frames.append(Frame(name=image.name, K=np.asarray(K, dtype=np.float64), width=int(cam.width),
                            height=int(cam.height), c2w=np.linalg.inv(w2c), distortion=_distortion(cam)))
    return frames


def load_poses(path: Path, photo_dir: Path | None = None) -> list[Frame]:
    """A transforms.json file, or a COLMAP model folder (cameras/images/points3D .bin or .txt)."""
    path = Path(path)
    if not path.exists():
        raise PosesError(f"poses file {path} does not exist")
    if path.is_dir():
        import pycolmap

        if not any((path / f"images.{e}").exists() for e in ("bin", "txt")):
            raise PosesError(f"{path}: a folder given as poses must be a COLMAP model "
                             "(cameras/images/points3D .bin or .txt)")
        rec = pycolmap.Reconstruction(str(path))
        return frames_from_reconstruction(rec)
    return load_transforms_json(path, photo_dir)
