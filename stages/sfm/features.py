"""Camera groups, and where and how SIFT finds features: the peak threshold, contrast-normalised copies."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.base import StageError


def camera_groups(kept: list[dict], share: bool) -> dict[str, list[dict]]:
    groups: dict[str, list[dict]] = {}
    for k in kept:
        groups.setdefault(k["camera_group"] if share else k["name"], []).append(k)
    return groups


def prior_params(model: str, first: dict) -> str:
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


def sift_extraction_options(cfg, peak_threshold: float | None = None):
    import pycolmap

    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = cfg.num_threads
    opts.max_image_size = -1  # already downscaled during ingest
    opts.sift.max_num_features = cfg.max_num_features
    if peak_threshold is not None:
        opts.sift.peak_threshold = float(peak_threshold)
    return opts


def renumber_images_by_name(db_path: Path) -> int:
    """Give the database's images ids in (camera, name) order, and each one's frame the same id.

    COLMAP's parallel extraction writes images in the order its threads finish, so the same photos got
    different ids from run to run; matching pairs and the mapper's choices follow the ids, and so did
    the poses (and whether a marginal photo registered). Run after extraction, before matching.
    Returns how many images moved."""
    import sqlite3

    db = sqlite3.connect(str(db_path))
    try:
        rows = db.execute("SELECT image_id, camera_id, name FROM images").fetchall()
        new_id = {old: i + 1 for i, (old, _, _) in enumerate(sorted(rows, key=lambda r: (r[1], r[2])))}
        frame_of = dict(db.execute("SELECT data_id, frame_id FROM frame_data WHERE sensor_type = 0").fetchall())
        moved = sum(old != new for old, new in new_id.items())
        if moved == 0 and all(frame_of.get(i) == i for i in new_id):
            return 0
        db.execute("PRAGMA foreign_keys = OFF")
        shift = 1 << 30  # two passes through ids no image has, so no unique index sees a clash
        with db:
            for old, new in new_id.items():
                for table in ("images", "keypoints", "descriptors"):
                    db.execute(f"UPDATE {table} SET image_id = ? WHERE image_id = ?", (new + shift, old))
                frame = frame_of.get(old)
                if frame is not None:
                    db.execute("UPDATE frames SET frame_id = ? WHERE frame_id = ?", (new + shift, frame))
                    db.execute("UPDATE frame_data SET frame_id = ?, data_id = ? WHERE data_id = ? AND sensor_type = 0",
                               (new + shift, new + shift, old))
            for table in ("images", "keypoints", "descriptors", "frames"):
                key = "frame_id" if table == "frames" else "image_id"
                db.execute(f"UPDATE {table} SET {key} = {key} - ? WHERE {key} > ?", (shift, shift))
            db.execute("UPDATE frame_data SET frame_id = frame_id - ?, data_id = data_id - ? WHERE data_id > ?",
                       (shift, shift, shift))
        return moved
    finally:
        db.close()


def contrast_normalised(grey: np.ndarray, clip_limit: float, tiles: int = 8) -> np.ndarray:
    """The grey image the feature detector sees: CLAHE (contrast-limited adaptive histogram equalisation)
    lifts a dark or flat-lit photo's local contrast to what SIFT's fixed peak threshold expects (a dark
    walnut: 61 -> 2287 keypoints); the photo itself is never changed."""
    import cv2

    return cv2.createCLAHE(clipLimit=float(clip_limit), tileGridSize=(tiles, tiles)).apply(grey)


def write_feature_images(image_dir: Path, names: list[str], out_dir: Path, clip_limit: float) -> None:
    """Contrast-normalised grey copies of the photos, under their own names, for extraction only."""
    import cv2

    out_dir.mkdir(parents=True, exist_ok=True)
    for n in names:
        grey = cv2.imread(str(image_dir / n), cv2.IMREAD_GRAYSCALE)
        if grey is None:
            raise StageError(f"cannot read {image_dir / n} for feature extraction; rerun with --force sfm")
        img = contrast_normalised(grey, clip_limit) if clip_limit > 0 else grey
        # JPEG at quality 100 where the name says JPEG: COLMAP reads the file by its name
        params = [cv2.IMWRITE_JPEG_QUALITY, 100] if n.lower().endswith((".jpg", ".jpeg")) else []
        ok, buf = cv2.imencode(Path(n).suffix, img, params)
        if not ok:
            raise StageError(f"could not encode {n} for feature extraction")
        (out_dir / n).write_bytes(buf.tobytes())


def choose_peak_threshold(image_dir: Path, names: list[str], cfg, probes: int = 3) -> tuple[float, dict]:
    """SIFT's peak threshold for this photo set: COLMAP's default, halved (at most ``max_threshold_halvings``
    times) while the median keypoint count of a few evenly spread photos stays below
    ``min_features_per_photo``."""
    import cv2
    import pycolmap

    threshold = float(pycolmap.SiftExtractionOptions().peak_threshold)
    pick = [names[i] for i in sorted(set(np.linspace(0, len(names) - 1, min(probes, len(names))).round().astype(int)))]
    images = [np.ascontiguousarray(cv2.imread(str(image_dir / n), cv2.IMREAD_GRAYSCALE)) for n in pick]
    tried = {}
    for _ in range(cfg.max_threshold_halvings + 1):
        extractor = pycolmap.FeatureExtractor.create(sift_extraction_options(cfg, threshold), pycolmap.Device.cpu)
        counts = [len(extractor.extract_from_uint8_array(img)[0]) for img in images]
        tried[f"{threshold:.5f}"] = int(np.median(counts))
        if np.median(counts) >= cfg.min_features_per_photo or len(tried) > cfg.max_threshold_halvings:
            break
        threshold /= 2.0
    return threshold, {"peak_threshold": threshold, "probe_median_keypoints": tried, "probe_photos": pick}


def choose_feature_images(image_dir: Path, names: list[str], copy_dir: Path, cfg) -> tuple[Path, float, dict]:
    """Grey copies of the photos for SIFT, written to ``copy_dir`` (contrast-normalised by
    ``contrast_normalise``), and the peak threshold to read them at."""
    plain = None
    if cfg.contrast_normalise != "always":
        # grey copies by our conversion even when plain: which grey image SIFT sees decides marginal sets
        # (the flat plane: 9 of 12 photos registered from these copies, 2 from COLMAP's own conversion)
        write_feature_images(image_dir, names, copy_dir, 0.0)
        threshold, info = choose_peak_threshold(copy_dir, names, cfg)
        plain = info["probe_median_keypoints"][f"{threshold:.5f}"]  # at the threshold it settled on
        if cfg.contrast_normalise == "never" or plain >= cfg.min_features_per_photo / 2:
            return copy_dir, threshold, {**info, "contrast_normalised": False}
    write_feature_images(image_dir, names, copy_dir, cfg.contrast_clip_limit)
    threshold, info = choose_peak_threshold(copy_dir, names, cfg)
    return copy_dir, threshold, {**info, "contrast_normalised": True, "contrast_clip_limit": cfg.contrast_clip_limit,
                                 "plain_median_keypoints": plain}
