"""Matching, incremental or global mapping, the final principal-point adjustment, and the checks on the
scene's geometry (baseline, planarity)."""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from stages.base import StageError


def build_visual_index(db_path: Path, index_path: Path, seed: int = 0, max_descriptors: int = 100_000,
                       descriptors_per_word: int = 64) -> dict:
    """A visual-word index (COLMAP's VisualIndex) trained on the photos' own SIFT descriptors: no
    pre-trained vocabulary to download, and words that fit this scene. Every photo contributes
    descriptors in proportion to what it has, taken at a fixed stride (the same index on every run)."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        ids = sorted(im.image_id for im in db.read_all_images())
        counts = {i: db.num_descriptors_for_image(i) for i in ids}
        stride = max(1, -(-sum(counts.values()) // max_descriptors))
        chunks = [db.read_descriptors(i).to_float().data[::stride] for i in ids if counts[i]]
    finally:
        db.close()
    train = np.ascontiguousarray(np.concatenate(chunks), np.float32) if chunks else np.zeros((0, 128), np.float32)
    if len(train) < 40 * 16:
        raise StageError(f"only {len(train)} SIFT descriptors in {len(ids)} photos: too few to tell which photos "
                         "overlap. The surfaces look textureless; try a textured background or --poses.")
    opts = pycolmap.VisualIndex.BuildOptions()
    opts.num_visual_words = int(min(65536, max(16, len(train) // descriptors_per_word)))
    opts.num_threads = 1  # k-means sums over threads in finishing order: one thread, one index
    # COLMAP's defaults (100 iterations, 3 rounds) took 147 s for 80 photos; 10 iterations of one round
    # take ~5 s and every photo of a shuffled 80-photo folder still found its neighbours
    opts.num_iterations, opts.num_rounds = 10, 1
    pycolmap.set_random_seed(int(seed))  # k-means draws from COLMAP's process-wide generator
    index = pycolmap.VisualIndex.create(int(train.shape[1]), 64)
    index.build(opts, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, train))
    index.write(str(index_path))
    return {"visual_words": int(opts.num_visual_words), "training_descriptors": int(len(train))}


def run_matching(db_path: Path, n_images: int, cfg, from_video: bool = False) -> tuple[str, dict]:
    """Match the chosen pairs and verify them; returns the pairing used and what it needed. With
    ``from_video`` (frames in time order) 'auto' matches sequentially, with loop detection by the
    photos' own visual index once the clip is longer than the overlap."""
    import pycolmap

    mopts = pycolmap.FeatureMatchingOptions()
    mopts.num_threads = deterministic_threads(cfg)
    mopts.guided_matching = bool(cfg.guided_matching)
    # COLMAP's verification RANSAC is unseeded by default: on several threads the pairs' random streams
    # depend on which thread takes which pair, so a marginal photo registered on one run and not the next
    vopts = pycolmap.TwoViewGeometryOptions()
    vopts.ransac.random_seed = cfg.seed
    pairing = cfg.pairing
    if pairing == "auto":
        pairing = ("sequential" if from_video else
                   "exhaustive" if n_images <= cfg.exhaustive_max_images else "retrieval")
    info: dict = {}
    if pairing == "exhaustive":
        pycolmap.match_exhaustive(str(db_path), matching_options=mopts, verification_options=vopts,
                                  device=pycolmap.Device.cpu)
    elif pairing == "sequential":
        popts = pycolmap.SequentialPairingOptions()
        popts.overlap = cfg.sequential_overlap
        if from_video and n_images > 2 * cfg.sequential_overlap:  # coming back to where the clip began
            t = time.perf_counter()
            index_path = db_path.parent / "visual_index.bin"
            info = build_visual_index(db_path, index_path, cfg.seed)
            info["index_seconds"] = round(time.perf_counter() - t, 3)
            popts.loop_detection = True
            popts.vocab_tree_path = str(index_path)
            popts.loop_detection_period = max(1, cfg.sequential_overlap // 2)
            popts.num_threads = cfg.num_threads
        pycolmap.match_sequential(str(db_path), matching_options=mopts, pairing_options=popts,
                                  verification_options=vopts, device=pycolmap.Device.cpu)
    elif pairing == "retrieval":
        t = time.perf_counter()
        index_path = db_path.parent / "visual_index.bin"
        info = build_visual_index(db_path, index_path, cfg.seed)
        info["index_seconds"] = round(time.perf_counter() - t, 3)
        popts = pycolmap.VocabTreePairingOptions()
        popts.vocab_tree_path = str(index_path)
        popts.num_images = int(cfg.retrieval_neighbours)
        popts.num_threads = cfg.num_threads
        pycolmap.match_vocabtree(str(db_path), matching_options=mopts, pairing_options=popts,
                                 verification_options=vopts, device=pycolmap.Device.cpu)
        info["neighbours"] = int(cfg.retrieval_neighbours)
    else:
        raise StageError(f"sfm.pairing is '{cfg.pairing}'; use 'auto', 'exhaustive', 'sequential' or 'retrieval'")
    return pairing, info


def deterministic_threads(cfg) -> int:
    """Threads for matching, mapping and bundle adjustment: one where sfm.deterministic asks for it."""
    return 1 if cfg.deterministic else cfg.num_threads


def run_mapping(db_path: Path, image_dir: Path, sparse_dir: Path, cfg) -> dict:
    import pycolmap

    if cfg.mapper == "incremental":
        opts = pycolmap.IncrementalPipelineOptions()
        opts.min_num_matches = cfg.min_num_matches
        opts.ba_refine_principal_point = cfg.refine_principal_point == "always"
        opts.random_seed = cfg.seed
        opts.num_threads = deterministic_threads(cfg)
        opts.multiple_models = True
        opts.min_model_size = 3
        opts.mapper.abs_pose_min_num_inliers = int(cfg.abs_pose_min_inliers)
        return pycolmap.incremental_mapping(str(db_path), str(image_dir), str(sparse_dir), opts)
    if cfg.mapper == "global":
        opts = pycolmap.GlobalPipelineOptions()
        opts.min_num_matches = cfg.min_num_matches
        opts.random_seed = cfg.seed
        opts.num_threads = deterministic_threads(cfg)
        return pycolmap.global_mapping(str(db_path), str(image_dir), str(sparse_dir), opts)
    raise StageError(f"sfm.mapper is '{cfg.mapper}'; use 'incremental' or 'global'")


def refine_principal_point_last(rec, cfg, notes: list) -> float:
    """Final bundle adjustment with the principal point free, where the view is wide enough."""
    import pycolmap

    if cfg.refine_principal_point != "auto":
        return 0.0
    fovs = [math.degrees(2 * math.atan(c.width / (2 * c.focal_length_x))) for c in rec.cameras.values()]
    if min(fovs) < cfg.pp_refine_min_fov_deg:
        notes.append(f"principal point kept fixed: field of view {min(fovs):.0f} deg is below "
                     f"{cfg.pp_refine_min_fov_deg:.0f} deg, where it is poorly constrained")
        return 0.0
    t = time.perf_counter()
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_principal_point = True
    opts.print_summary = False
    opts.ceres.solver_options.num_threads = deterministic_threads(cfg)
    before = {cid: (float(c.principal_point_x), float(c.principal_point_y)) for cid, c in rec.cameras.items()}
    pycolmap.bundle_adjustment(rec, opts)
    shifts = {cid: math.hypot(c.principal_point_x - before[cid][0], c.principal_point_y - before[cid][1])
              / max(c.width, c.height) for cid, c in rec.cameras.items()}
    worst = max(shifts.values())
    if worst > cfg.pp_max_shift:
        # real lenses sit within ~1-2 % of the centre; a larger move is the principal point trading off
        # against the poses (measured: two 8-photo cameras, 0.13 -> 1.4 deg): put it back, re-adjust
        for cid, c in rec.cameras.items():
            c.principal_point_x, c.principal_point_y = before[cid]
        opts.refine_principal_point = False
        pycolmap.bundle_adjustment(rec, opts)
        notes.append(f"principal point kept fixed: refining it moved it by {100 * worst:.1f} % of the image "
                     f"(more than {100 * cfg.pp_max_shift:.0f} %), a sign it was trading off against the poses")
    else:
        notes.append(f"principal point refined in a final bundle adjustment (field of view {min(fovs):.0f} deg, "
                     f"moved by up to {100 * worst:.2f} % of the image)")
    return time.perf_counter() - t


def scene_geometry(centres: np.ndarray, points: np.ndarray) -> dict:
    """How well the cameras and points constrain depth: the span of the camera centres over the median
    camera-to-point distance (0 for pure rotation), and the sparse points' thinnest principal spread
    over their widest (0 when all lie on one plane). Robust to a few stray points (5-95 % trim)."""
    out = {"baseline_ratio": None, "planar_ratio": None}
    centres, points = np.asarray(centres, np.float64), np.asarray(points, np.float64)
    if len(centres) >= 2 and len(points) >= 10:
        span = float(np.max(np.linalg.norm(centres[:, None] - centres[None], axis=-1)))
        sub = points[:: max(1, len(points) // 2000)]
        dist = float(np.median(np.linalg.norm(sub[None] - centres[:, None], axis=-1)))
        out["baseline_ratio"] = span / dist if dist > 0 else None
    if len(points) >= 10:
        lo, hi = np.percentile(points, [5, 95], axis=0)
        core = points[np.all((points >= lo) & (points <= hi), axis=1)]
        if len(core) >= 10:
            sv = np.linalg.svd(core - core.mean(0), compute_uv=False)
            out["planar_ratio"] = float(sv[2] / sv[0]) if sv[0] > 0 else None
    return out
