"""Errors against ground truth, computed from stage artifacts (no stage state is changed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .cameras import Frame, frames_from_reconstruction, load_transforms_json
from .geometry import pose_errors


def compare_frames(estimated: list[Frame], truth: list[Frame]) -> dict:
    """Pose error of estimated frames against the truth, matched by image file name."""
    by_name = {Path(f.name).name: f for f in truth}
    pairs = [(e, by_name[Path(e.name).name]) for e in estimated if Path(e.name).name in by_name]
    if len(pairs) < 3:
        return {"error": f"only {len(pairs)} registered images have a ground-truth pose (need 3)"}
    est = np.stack([p[0].c2w for p in pairs])
    gt = np.stack([p[1].c2w for p in pairs])
    out = pose_errors(est, gt)
    out["images_in_truth"] = len(truth)
    return out


def sfm_pose_error(sfm_dir: Path, truth: Path) -> dict:
    import pycolmap

    rec = pycolmap.Reconstruction(str(Path(sfm_dir) / "sparse" / "0"))
    return compare_frames(frames_from_reconstruction(rec), load_transforms_json(Path(truth)))
