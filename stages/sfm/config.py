"""The sfm stage's configuration: the ``sfm`` section of a config file, one field a key."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class SfmConfig:
    max_image_side: int = 1600
    """Photos larger than this (pixels, longest side) are downscaled before feature extraction."""
    camera_model: Literal["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"] = "SIMPLE_RADIAL"
    """COLMAP camera model shared by the photos of one camera."""
    share_intrinsics: bool = True
    """Photos of one camera (same size and EXIF make/model, or no EXIF) share one intrinsics model."""
    max_num_features: int = 8192
    """SIFT features kept per image."""
    contrast_normalise: Literal["auto", "always", "never"] = "auto"
    """always | never | auto: features are detected on a contrast-normalised grey copy of each photo
    (CLAHE) when the photos as they are give fewer than half of ``min_features_per_photo`` even at the
    lowest peak threshold. Not always: CLAHE's tiles follow the image, not the surface, so the same
    patch is remapped differently in each view (docs/decisions.md: sfm.contrast_normalise)."""
    contrast_clip_limit: float = 2.0
    """CLAHE's clip limit for the contrast-normalised copies."""
    min_features_per_photo: int = 2000
    """SIFT's peak threshold is halved while a few probe photos give fewer keypoints than this (median) ..."""
    max_threshold_halvings: int = 2
    """... at most this many times."""
    known_pose_epipolar_px: float = 4.0
    """With --poses: a match is kept when it lies within this many pixels (COLMAP's RANSAC default) of the epipolar line the known
    cameras give (instead of RANSAC's verdict); 0: RANSAC's."""
    pairing: Literal["auto", "exhaustive", "sequential", "retrieval"] = "auto"
    """Which photo pairs are matched: 'exhaustive' (every pair), 'sequential' (each photo with the next
    ``sequential_overlap`` in name order: video frames, a walk-around shot in order), 'retrieval' (each
    photo with the ``retrieval_neighbours`` that look most alike, by a visual-word index built from the
    photos' own features: any order), or 'auto': exhaustive up to ``exhaustive_max_images``, retrieval
    above it (a folder's name order need not be the order the photos were taken in)."""
    exhaustive_max_images: int = 60
    """'auto' matches every pair up to this many images."""
    sequential_overlap: int = 10
    """Neighbours matched per image in sequential matching."""
    video_frames: int = 0
    """Frames taken from each video among the photos (0: one each time the view travels 8 % of the
    frame's width, from the clip's own motion), the sharp ones, evenly spread over the camera's travel."""
    video_max_frames: int = 150
    """At most this many frames from one video."""
    retrieval_neighbours: int = 30
    """Most alike photos matched per photo in retrieval matching."""
    mapper: Literal["incremental", "global"] = "incremental"
    """'incremental' (COLMAP's default) or 'global' (COLMAP's global mapper, GLOMAP)."""
    refine_principal_point: Literal["auto", "always", "never"] = "auto"
    """'auto': map with the principal point fixed, then refine it in a final bundle adjustment when
    the field of view is at least ``pp_refine_min_fov_deg`` (in a narrow view the principal point and
    the rotation trade off). 'always' or 'never' force it (docs/decisions.md: sfm.refine_principal_point)."""
    pp_refine_min_fov_deg: float = 40.0
    """Narrowest horizontal field of view at which 'auto' refines the principal point."""
    pp_max_shift: float = 0.02
    """'auto' keeps a refined principal point only if it moved less than this fraction of the image's
    longer side; farther, it is trading off against the poses and is put back (docs/decisions.md:
    sfm.pp_max_shift)."""
    refine_keypoints: bool = True
    """After mapping, align each track's observations to one reference patch (an affine warp from the
    local plane, photometric gain and bias) and bundle-adjust again (stages/sfm/refine.py)."""
    keypoint_patch_radius: int = 7
    """Half-size of the aligned patch, in pixels of the photos SfM saw (7: 15 x 15)."""
    keypoint_min_ncc: float = 0.8
    """An aligned observation is kept only where its patch correlates at least this well with the
    reference's; elsewhere the SIFT keypoint stays."""
    outlier_sigma: float = 4.0
    """After mapping, observations further than this many robust standard deviations (1.4826 x the
    median reprojection error) from their reprojection are dropped, then the model is bundle-adjusted
    again (COLMAP keeps everything within 4 px)."""
    outlier_rounds: int = 2
    """How many times to drop and re-adjust (0: keep COLMAP's model as it is)."""
    min_num_matches: int = 15
    """Fewest verified matches for an image pair to count."""
    guided_matching: bool = False
    """Match each verified pair once more along the epipolar geometry its RANSAC found (COLMAP's
    guided matching): more points, less accurate poses, so off (docs/decisions.md: sfm.guided_matching)."""
    abs_pose_min_inliers: int = 15
    """Fewest 2D-3D inliers for the mapper to register a photo (COLMAP's default is 30); lower registers
    photos that share few points with the rest (docs/decisions.md: sfm.abs_pose_min_inliers)."""
    min_registered_fraction: float = 0.5
    """Fail the stage if fewer than this fraction of photos register."""
    min_baseline_ratio: float = 0.03
    """Fail the stage when the camera centres span less than this fraction of the median distance to
    the sparse points (pure rotation, tiny baseline: depth is not recoverable, any mesh would be wrong)."""
    planar_thickness_ratio: float = 0.01
    """Warn when the sparse points' thinnest principal spread is below this fraction of their widest
    (everything on one plane: intrinsics and scale are weakly constrained)."""
    seed: int = 0
    """Random seed for COLMAP's RANSAC and mapper (deterministic results on the CPU)."""
    num_threads: int = -1
    """Threads for extraction, matching and mapping (-1: all cores)."""
    deterministic: bool = True
    """Match, map and bundle-adjust on one thread, so that the same photos give the same model to the bit
    (on several threads COLMAP's matches and Ceres' sums depend on the threads' order). Extraction stays
    parallel (its photo ids are renumbered by name). Costs matching time (docs/decisions.md:
    sfm.deterministic)."""
