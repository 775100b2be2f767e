"""Keypoint refinement after mapping (stages/sfm/refine.py): the patch alignment against a known warp,
and the whole refinement on a real pycolmap model against the true cameras."""
import shutil

import cv2
import numpy as np
import pycolmap

from vision.cameras import frames_from_reconstruction, load_transforms_json
from pipeline.config import load_config
from pipeline.evaluate import compare_frames
from stages.sfm.refine import align_patches, bilinear, drop_outliers, patch_offsets, refine_model


def _texture(h=200, w=240, seed=0):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.random((h, w)), (0, 0), 2.0)


def _warped(image, M):
    """image warped so that a point p of ``image`` lands at M[:, :2] p + M[:, 2] (array coordinates)."""
    return cv2.warpAffine(image, M, image.shape[::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def test_bilinear_is_exact_on_a_linear_ramp():
    y, x = np.mgrid[0:20, 0:30].astype(np.float64)
    ramp = 0.3 * x - 0.7 * y + 2.0
    px, py = np.array([3.25, 17.9, 0.0]), np.array([4.5, 11.1, 19.0])
    assert np.allclose(bilinear(ramp, px, py), 0.3 * px - 0.7 * py + 2.0, atol=1e-12)


def test_alignment_recovers_a_known_affine_warp_and_exposure():
    src = _texture()
    A_true = np.array([[1.08, 0.12], [-0.06, 0.93]])
    M = np.c_[A_true, [4.3, -2.7]]
    dst = 0.7 * _warped(src, M) + 0.1  # another exposure
    offsets, window = patch_offsets(7)
    rng = np.random.default_rng(1)
    pts = rng.uniform(40, 160, (50, 2))
    template = bilinear(src, (pts[:, None, 0] + offsets[None, :, 0]), (pts[:, None, 1] + offsets[None, :, 1]))
    truth = pts @ A_true.T + M[:, 2]
    start = truth + rng.normal(0, 0.4, truth.shape)  # SIFT-like keypoint noise
    affine = np.repeat(np.eye(2)[None], len(pts), 0)  # the warp unknown: started from the identity
    gx, gy = np.gradient(dst, axis=1), np.gradient(dst, axis=0)
    shift, A, ncc = align_patches(template, dst, gx, gy, start, affine, offsets, window)
    err = np.linalg.norm(start + shift - truth, axis=1)
    assert np.median(np.linalg.norm(start - truth, axis=1)) > 0.3
    assert np.median(err) < 0.02 and err.max() < 0.1
    assert np.abs(A - A_true).max() < 0.02
    assert ncc.min() > 0.99
    # a patch of other content does not correlate
    other = bilinear(_texture(seed=5), (pts[:, None, 0] + offsets[None, :, 0]), (pts[:, None, 1] + offsets[None, :, 1]))
    assert np.median(align_patches(other, dst, gx, gy, start, affine, offsets, window)[2]) < 0.8


def test_a_corrupted_observation_is_dropped(turntable_run, tmp_path):
    rec = pycolmap.Reconstruction(str(turntable_run[0] / "sfm" / "sparse" / "0"))
    pid, p = max(rec.points3D.items(), key=lambda kv: kv[1].track.length())
    n = p.track.length()
    e = p.track.elements[0]
    rec.images[e.image_id].point2D(e.point2D_idx).xy = rec.images[e.image_id].point2D(e.point2D_idx).xy + [3.0, 0.0]
    total = rec.compute_num_observations()
    dropped, threshold = drop_outliers(rec, 4.0)
    assert 0 < threshold < 1.0
    assert rec.point3D(pid).track.length() == n - 1
    assert dropped < 0.1 * total


def test_refinement_brings_a_real_model_closer_to_the_true_cameras(turntable, turntable_run, tmp_path):
    """COLMAP's own model of the turntable (mapped afresh from the run's database), then refined."""
    db = tmp_path / "database.db"
    shutil.copy(turntable_run[0] / "sfm" / "database.db", db)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = 1
    opts.random_seed = 0
    models = pycolmap.incremental_mapping(str(db), str(turntable_run[0] / "sfm" / "images"), str(tmp_path / "sp"), opts)
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    truth = load_transforms_json(turntable / "transforms.json")
    before = compare_frames(frames_from_reconstruction(rec), truth)
    cfg = load_config("tiny").sfm
    info = refine_model(rec, turntable_run[0] / "sfm" / "images", cfg, threads=1)
    after = compare_frames(frames_from_reconstruction(rec), truth)
    assert info["keypoints"]["refined"] > 0.6 * (info["keypoints"]["observations"] - info["keypoints"]["references"])
    assert info["reprojection_error_px_after"] < 0.5 * info["reprojection_error_px_before"]
    # measured on this scene: rotation 0.086 -> 0.017 deg, centres 3.9e-4 -> 0.8e-4 of the extent
    # (reprojection error 0.27 -> 0.047 px)
    assert after["rotation_error_deg_median"] < 0.5 * before["rotation_error_deg_median"]
    assert after["center_error_rel_median"] < 0.5 * before["center_error_rel_median"]


def test_the_torch_sampler_matches_bilinear():
    from stages.sfm.refine import _sampler

    image = np.stack([_texture(seed=s) for s in range(3)], -1)
    rng = np.random.default_rng(2)
    x, y = rng.uniform(-2, 245, (40, 9)), rng.uniform(-2, 205, (40, 9))  # some past the border: clamped
    want = bilinear(image, x, y)
    got = _sampler(image)(x, y)
    assert got.shape == want.shape == (40, 9, 3)
    assert np.abs(got - want).max() < 1e-5
