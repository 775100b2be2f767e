"""Camera groups and SIFT feature extraction."""
from __future__ import annotations


def _camera_groups(kept: list[dict], share: bool) -> dict[str, list[dict]]:
    groups: dict[str, list[dict]] = {}
    for k in kept:
        groups.setdefault(k["camera_group"] if share else k["name"], []).append(k)
    return groups


def _prior_params(model: str, first: dict) -> str:
    """COLMAP camera params string from an EXIF 35 mm focal length, '' when there is none."""
    f35 = first["exif"].get("focal_35mm")
    if not f35:
        return ""
    w, h = first["width"], first["height"]
    f = f35 / 36.0 * max(w, h)
    cx, cy = w / 2.0, h / 2.0
    if model == "SIMPLE_RADIAL":
        return f"{f},{cx},{cy},0"
    if model == "SIMPLE_PINHOLE":
        return f"{f},{cx},{cy}"
    if model == "PINHOLE":
        return f"{f},{f},{cx},{cy}"
    if model == "RADIAL":
        return f"{f},{cx},{cy},0,0"
    if model == "OPENCV":
        return f"{f},{f},{cx},{cy},0,0,0,0"
    return ""


def _extraction_options(cfg):
    import pycolmap

    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = cfg.num_threads
    opts.max_image_size = -1  # already downscaled during ingest
    opts.sift.max_num_features = cfg.max_num_features
    return opts
