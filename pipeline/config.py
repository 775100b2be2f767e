"""Typed configuration: every default lives here, presets in configs/*.yaml override them.

A stage reads exactly one section (``cfg.sfm``, ``cfg.rays``, ...) and that section alone goes into
its cache key, so a changed plot setting elsewhere never reruns SfM.
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


class ConfigError(ValueError):
    """A configuration file or override names an unknown key or a value of the wrong type."""


@dataclass
class SfmConfig:
    max_image_side: int = 1600
    """Photos larger than this (pixels, longest side) are downscaled before feature extraction."""
    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model shared by the photos of one camera."""
    share_intrinsics: bool = True
    """Photos of one camera (same size and EXIF make/model, or no EXIF) share one intrinsics model."""
    max_num_features: int = 8192
    """SIFT features kept per image."""
    contrast_normalise: str = "auto"
    """always | never | auto: features are detected on a contrast-normalised grey copy of each photo
    (CLAHE) when the photos as they are give fewer than half of ``min_features_per_photo`` even at the
    lowest peak threshold. A dark walnut on a ring of cameras: 61 keypoints plain, 2287 so. Not always:
    CLAHE's tiles follow the image, not the surface, so the same patch is remapped differently in each
    view (a flat textured plane: 9 of 12 photos registered plain, 2 of 12 on CLAHE copies)."""
    contrast_clip_limit: float = 2.0
    """CLAHE's clip limit for the contrast-normalised copies."""
    min_features_per_photo: int = 2000
    """SIFT's peak threshold is halved while a few probe photos give fewer keypoints than this (median) ..."""
    max_threshold_halvings: int = 2
    """... at most this many times."""
    known_pose_epipolar_px: float = 4.0
    """With --poses: a match is kept when it lies within this many pixels (COLMAP's RANSAC default) of the epipolar line the known
    cameras give (instead of RANSAC's verdict); 0: RANSAC's."""
    pairing: str = "auto"
    """Which photo pairs are matched: 'exhaustive' (every pair), 'sequential' (each photo with the next
    ``sequential_overlap`` in name order: video frames, a walk-around shot in order), 'retrieval' (each
    photo with the ``retrieval_neighbours`` that look most alike, by a visual-word index built from the
    photos' own features: any order), or 'auto': exhaustive up to ``exhaustive_max_images``, retrieval
    above it (a folder's name order need not be the order the photos were taken in)."""
    exhaustive_max_images: int = 60
    """'auto' matches every pair up to this many images."""
    sequential_overlap: int = 10
    """Neighbours matched per image in sequential matching."""
    retrieval_neighbours: int = 30
    """Most alike photos matched per photo in retrieval matching."""
    mapper: str = "incremental"
    """'incremental' (COLMAP's default) or 'global' (COLMAP's global mapper, GLOMAP)."""
    refine_principal_point: str = "auto"
    """'auto': map with the principal point fixed, then refine it in a final bundle adjustment when
    the field of view is at least ``pp_refine_min_fov_deg`` (measured here: fountain-P11 0.47 -> 0.36 deg,
    Herz-Jesus 0.59 -> 0.21 deg; the narrow 24 deg temple gets worse, 0.76 -> 3.4 deg, as the principal
    point and the rotation trade off). 'always' or 'never' force it."""
    pp_refine_min_fov_deg: float = 40.0
    """Narrowest horizontal field of view at which 'auto' refines the principal point."""
    pp_max_shift: float = 0.02
    """'auto' keeps a refined principal point only if it moved less than this fraction of the image's
    longer side; farther, it is trading off against the poses and is put back. Measured: fountain-P11
    moves 1.1 %, Herz-Jesus 0.75 %; two 8-photo synthetic cameras with the truth at the centre move
    2.9-3.4 % (then 1.1 deg rotation error against 0.13 deg fixed), so 2 % leaves margin on both sides."""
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
    guided matching). More points, less accurate poses, so off. Measured without / with it: kermit 10 /
    11 of 11 photos registered (697 / 1295 points, reprojection error 0.41 / 0.60 px); the sample's
    rotation error 0.055 / 0.096 deg; fountain x4 0.28 / 0.37 deg; temple 0.78 / 0.80 deg (no more photos
    registered on those three)."""
    abs_pose_min_inliers: int = 15
    """Fewest 2D-3D inliers for the mapper to register a photo (COLMAP's default is 30). Kermit's
    seventh photo sees the toy from the far side and shares 87 matches with one neighbour only: with 30
    it was left out, with 15 it registers on 24 points at 0.48 px. The sample, fountain x4 and temple
    gave the same models to the digit with 15 as with 30."""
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
    """Match, map and bundle-adjust on one thread, so that the same photos give the same model to the bit.
    On several threads COLMAP's matches depended on the process's state (after a whole pipeline had run
    in the same process, one more run of the same photos matched differently) and Ceres sums residuals
    in whatever order its threads finish; a marginal photo registered on one run and not the next. The
    cost: the full-size fountain's matching 12.7 s instead of 7.5 s. Extraction stays parallel (its
    photo ids are renumbered by name)."""


@dataclass
class RaysConfig:
    downscale: int = 1
    """Integer factor by which undistorted images are shrunk before rays are made (1: full size)."""
    bounds_percentile: float = 2.0
    """Sparse points outside [p, 100-p] percentiles per axis are ignored for the object box."""
    min_track_length: int = 3
    """Sparse points seen by fewer images are ignored for bounds."""
    box_margin: float = 0.1
    """Object box grown by this fraction of its size on every side."""
    near_far_percentile: float = 1.0
    """Per-image near/far from the [p, 100-p] percentiles of the depths of the points the image sees."""
    near_far_margin: float = 0.25
    """near *= 1 - margin, far *= 1 + margin."""
    scene_radius: float = 1.0
    """The object box is scaled so that its largest half-extent equals this (normalised units)."""
    visual_hull_resolution: int = 64
    """Voxels per axis for the masks' visual hull (when masks exist)."""
    cone_min_view_fraction: float = 0.8
    """Without masks, the object is looked for where at least this fraction of the cameras have it in
    front of them and inside their image (where the view cones meet)."""
    box_photo_consistency: bool = True
    """Without masks, the box is the bounds of what the photos agree on inside the cones' meeting
    region: a plane sweep of every view at low resolution, kept where other views confirm the depth.
    Off: the sparse points' bounds (which a dark capture with no triangulated point does not have, and
    which stray background points stretch)."""
    box_sweep_max_side: int = 200
    """Longest image side of that sweep, in pixels."""
    box_sweep_max_views: int = 40
    """At most this many views (evenly spread) take part in it."""
    box_min_score: float = 0.6
    """A depth the sweep keeps has a normalised cross-correlation of at least this with its sources."""
    box_min_points: int = 200
    """Fewer photo-consistent points than this: fall back to the sparse points."""
    box_density_fraction: float = 0.1
    """The box is the densest connected cluster of photo-consistent points: cells of a 40^3 grid over the
    cones' region holding at least this fraction of the 99th-percentile cell count (stray matches on the
    background scatter thinly; percentile bounds stretched to them)."""
    texture_noise_factor: float = 2.5
    """A patch is textureless when its standard deviation is below this many times the image's noise
    (estimated per photo), so dark and flat-lit photos are judged against their own noise."""
    chunk_rays: int = 262144
    """Rays per chunk when writing the ray bundle."""


@dataclass
class NerfConfig:
    model: str = "auto"
    """'grid' (dense density + spherical-harmonics colour grids, sized by the scene), 'vanilla'
    (the seed's positional-encoding MLP, the benchmark baseline), 'none' (train nothing: the depth
    stage's plane sweep alone), or 'auto': 'grid' when the photos come with object masks, 'none'
    without. Measured: with masks the field earns its time (the sample: F 0.946 against 0.872 for the
    sweep alone); without them it explains the background with density in the box and its geometry
    loses to the sweep by far (robovision suite, BENCHMARKS.md), so by default none is trained."""
    seed: int = 0
    """Random seed for ray batches and initialisation."""
    max_steps: int = 2000
    """Length of the schedule: learning-rate decay, coarse-to-fine and the colour checks run on
    step / max_steps, and training ends here unless the held-out PSNR converged first."""
    time_budget_s: float = 600.0
    """A cap, not a schedule: training that reaches it stops, warns, and reports ``stopped_by: time
    budget`` (the one outcome that depends on the machine's speed). Evaluation is not counted."""
    schedule: str = "steps"
    """'steps': the schedule runs on step / max_steps, so the same photos and config give the same field
    on a quiet or a busy machine. 'time': on max(step / max_steps, seconds / time_budget_s), every phase
    fitted into the budget: for benchmarks of quality at a given training time, not repeatable."""
    batch_rays: int = 4096
    """Rays per training step (grid model)."""
    pixel_samples: int = 1
    """Rays a pixel, averaged into its colour (a square: s x s cells over the pixel, a stratified random
    point in each while training, the cells' centres when evaluating). A photo's pixel is the mean of
    the light over its area; one ray through its centre sees a point, which aliases along silhouettes
    and fine structure. Training then draws batch_rays / pixel_samples pixels a step. The depth stage
    still reads one ray through each pixel's centre."""
    train_downscale: int = 0
    """The field trains on the photos averaged over f x f pixel blocks (a coarser mip level, rays through
    the blocks' centres); held-out views are still scored at the working size and the depth stage still
    renders it. 0: f from ``train_pixels_per_voxel``; 1: every pixel as it is."""
    train_pixels_per_voxel: float = 4.0
    """With train_downscale 0: when the grid's finest voxel spans more pixels than this (the voxel was
    capped above the pixel footprint by nerf.max_resolution or the memory budget), f is the largest power
    of two that still leaves this many pixels across a voxel. A ray through one of many pixels that share
    a voxel is a target the grid cannot fit; their mean is one it can. Fountain at 1600 px, 96 voxels
    (17.5 pixels a voxel): bench/NOTES.md. 0: never downscale."""
    holdout_every: int = 8
    """Views 0, n, 2n, ... are held out for evaluation (0: none); --holdout FILE overrides."""
    eval_every: int = 100
    """Steps between held-out checks (on ``eval_rays`` fixed held-out rays)."""
    eval_rays: int = 8192
    early_stop_min_delta_db: float = 0.05
    """A held-out check must beat the best by this much to count as improvement."""
    early_stop_patience: int = 5
    """Stop after this many held-out checks without improvement ..."""
    early_stop_after: float = 0.6
    """... once this fraction of the schedule has passed (the coarse phases are never cut short)."""
    voxels_per_pixel: float = 1.0
    """Grid voxel = pixel footprint at the object's distance / this (1: as fine as the photos resolve)."""
    voxel_size: float = 0.0
    """Fixed voxel size in normalised units (0: from the pixel footprint)."""
    max_resolution: int = 256
    """Most grid vertices along any axis."""
    memory_budget_mb: float = 2048.0
    """Grid parameters + gradients + optimiser state may not exceed this."""
    coarse_to_fine_levels: int = 3
    """Resolution levels, each twice the previous, ending at the chosen resolution."""
    upsample_at: list[float] = field(default_factory=lambda: [0.15, 0.35])
    """Progress fractions at which the next level starts (one per level after the first)."""
    shrink_box: bool = True
    """At each level the box shrinks to the occupied cells."""
    sh_degree_max: int = 2
    """Highest spherical-harmonics degree for view-dependent colour."""
    sh_check_at: list[float] = field(default_factory=lambda: [0.4, 0.6])
    """Progress fractions at which the residual is tested for view dependence."""
    sh_min_share: float = 0.1
    """Raise the SH degree when view direction explains at least this share of the residual."""
    sh_probe_rays: int = 32768
    alpha_init: float = 0.01
    """Opacity of one marching step in a fresh grid."""
    step_voxels: float = 0.5
    """Marching step in voxels."""
    occupancy_alpha: float = 0.001
    """A cell whose largest one-step opacity is below this is skipped."""
    occupancy_every: int = 16
    """Steps between occupancy-grid updates."""
    lr_density: float = 0.1
    lr_colour: float = 0.1
    lr_decay: float = 0.1
    """Learning rates fall by this factor over the schedule."""
    tv_density: float = 0.0
    """Total-variation weight on the density grid: each step, the grid rows its render read are pulled
    towards their six neighbours (grid.tv_gradient_rows, the compiled tv_add_rows), so it costs what the
    step touched. Off by default: on the chair (2000 steps) 1e-4 with tv_colour 3e-5 gives 32.71 dB
    held-out against 32.41 dB without, in 86 s against 62 s; 3e-4 gives 32.27, 1e-3 31.50, 1e-2 28.37
    (bench/NOTES.md)."""
    tv_colour: float = 0.0
    """The same on the colour (SH) grid: 1e-4 alone 32.17 dB, 1e-3 29.39 dB on the chair."""
    tv_until: float = 1.0
    """Total variation acts until this fraction of the schedule, then the grid fits the photos alone."""
    exposure_normalise: bool = True
    """Train on the photos scaled so that their brightest object pixels (99th percentile of the
    brightest channel) reach ``exposure_target`` (the gain at most ``exposure_max_gain``, never below
    1). With masks the targets are the photo over a white background: a dark object's texture then
    weighs 1/g^2 of what it would beside its silhouette, and the field's depth follows the silhouette.
    The depth stage takes the field's colours back to the photos' exposure."""
    exposure_target: float = 0.9
    exposure_max_gain: float = 8.0
    background: str = "constant"
    """What is behind the box: 'constant' (one learnt colour) or 'envmap' (a colour per ray direction,
    ``env_resolution``; without masks only). Not the envmap by default: on a ring of cameras looking in,
    every training pixel has a direction of its own, so the map learns the photos and the field stays
    empty (a walnut, 10 training views at 320x256: held-out 7.9 dB with the map, 9.1 dB with an 8x16
    map, 23.5 dB with a constant background, whose training views are at 24.2 dB). 'grid': a coarse
    density and colour grid over the box's contracted surroundings (field.OutsideGrid; without masks
    only). 'auto' is 'constant'."""
    env_resolution: list[int] = field(default_factory=lambda: [64, 128])
    """Latitude x longitude texels of the environment map (64 x 128: 2.8 degrees a texel)."""
    env_lr: float = 0.05
    outside_resolution: int = 64
    """background 'grid': vertices along each axis of the grid over the contracted surroundings (the box
    itself is its middle half, so the box gets resolution / 2 of them)."""
    outside_samples: int = 64
    """background 'grid': samples a ray from where it leaves the box out to infinity (the fountain at
    max_resolution 128, 120 s: 19.66 dB held-out with 32, 20.07 dB with 64)."""
    outside_lr: float = 0.05
    depth_weight: float = 0.0
    """Weight of the depth supervision (0: none): rays through pixels whose depth the photos agree on
    (the rays stage's photo-consistent points and the sparse SfM points, training views only) have their
    weight pulled into one opaque layer at that depth (DS-NeRF). Few views leave a field free to explain
    the photos with the wrong geometry; this ties it to the geometry the photos show."""
    depth_sigma_voxels: float = 2.0
    """Spread allowed around a supervised depth, in grid voxels."""
    depth_rays: int = 1024
    """Supervised rays per training step (beside the ``batch_rays``)."""
    distortion_weight: float = 0.0
    """Weight of the distortion loss (weight spread along a ray, in normalised units: the box spans
    about 2), which pulls each ray's weight into one thin surface: fewer floaters, sharper depth."""
    opacity_weight: float = 0.1
    """With masks: weight of the opacity-vs-mask loss (the background is not modelled)."""
    max_nonfinite_steps: int = 20
    """Give up after this many skipped non-finite steps."""
    checkpoint_every_s: float = 30.0
    """Seconds between checkpoints (an interrupted run resumes from the last)."""
    train_probe_views: int = 3
    """Training views also rendered at the end, to show over-fitting beside the held-out figure."""
    train_probe_max_pixels: int = 262144
    """... each on at most this many pixels (every s-th row and column of a larger view; 0: all): the
    figure shows a trend, and three 1600x1067 views rendered whole took longer than the training."""
    eval_max_views: int = 0
    """Full-image evaluation on at most this many held-out views, evenly spread (0: all of them);
    the vanilla model renders a 200x200 view in about two minutes on 2 CPU cores."""
    render_chunk: int = 8192
    """Rays per chunk when rendering full views."""
    vanilla_batch_rays: int = 1024
    vanilla_coarse_samples: int = 64
    vanilla_fine_samples: int = 128
    vanilla_width: int = 256
    vanilla_lr: float = 5e-4


@dataclass
class DepthConfig:
    source: str = "auto"
    """Where each view's depth comes from: 'nerf' (the radiance field's rendered depth, refined along
    each ray by the photos), 'sweep' (a plane sweep of the photos over the object box, no radiance
    field: classical multi-view stereo, the benchmark's `mvs` row), or 'auto': 'nerf' when the nerf
    stage trained a field, 'sweep' when it did not."""
    fused_depth: str = "median"
    """Which rendered depth the `fuse` stage integrates: 'median' (where the accumulated weight
    crosses 0.5; sharp on bounded objects) or 'expected' (the weight-averaged distance)."""
    min_opacity: float = 0.5
    """Pixels whose accumulated opacity (the confidence) is below this get no depth."""
    include_holdout: bool = False
    """Also render depth for the views held out from NeRF training."""
    normals: bool = True
    """Also render normals (the density gradient where each ray meets the surface; +10 % rendering time
    on fountain)."""
    chunk_rays: int = 8192
    """Rays rendered at once: bounds memory at any image size."""
    ray_workers: int = 0
    """Render (and refine) the views on this many Ray actors, each on one core with its own copy of the
    field and the photos: a local Ray instance, or the cluster named by RAY_ADDRESS or already joined
    (0: in this process, on all its threads)."""
    photometric_refine: bool = True
    """Move each rendered depth to where the photos agree best along its ray (normalised cross-correlation
    of a patch with nearby views, a plane sweep). Fixes the soft density layer's bias (a voxel behind
    walls on the sample) and false floors in regions few rays see (the inside of a hole)."""
    refine_search_px: list[float] = field(default_factory=lambda: [-4.0, 16.0])
    """Sweep range along the ray, from the rendered depth, in pixel footprints at the view's depth
    (negative: towards the camera). Longer behind: a false floor sits in front of the true surface."""
    refine_step_px: float = 1.0
    """Sweep step, in pixel footprints; the winner is refined on a grid 4x finer."""
    refine_patch_radius: int = 2
    """Patch of (2r+1)^2 pixels compared between views (r=2: 5x5; 9x9 gave F 0.87 against 0.93 on the
    sample, as slanted walls stop looking fronto-parallel)."""
    refine_sources: int = 4
    """Views compared with each view: the nearest in direction, 3 to 60 degrees away."""
    refine_top_k: int = 2
    """A depth's score is the mean of its best k sources (the others may not see the point)."""
    refine_min_score: float = 0.5
    """Keep the rendered depth where the best score is below this."""
    sweep_step_px: float = 1.0
    """depth.source=sweep: planes one pixel footprint times this apart along each ray."""
    sweep_coarse_factor: int = 1
    """depth.source=sweep: the sweep runs on images this many times smaller, then each depth is searched
    again at full size along its ray (1: one full-size sweep, about 8 times the time)."""
    sweep_aggregate_radius: int = 2
    """depth.source=sweep: each plane's score is averaged over this radius before the winner is taken."""
    sweep_min_score: float = 0.5
    """depth.source=sweep: a depth is kept where its best NCC (mean of the best ``refine_top_k`` of
    ``refine_sources`` views, ``refine_patch_radius`` patch) reaches this."""
    texture_noise_factor: float = 2.5
    """A patch is textureless (no view can judge it) when its standard deviation is below this many
    times its photo's noise, estimated per photo: a dark capture is judged against its own noise."""
    view_selection: bool = False
    """Make depth maps only for the views that add coverage (pipeline/view_selection.py: every part of
    the object box's surface from up to ``views_per_point`` directions ``view_min_angle_deg`` apart; a
    view that alone sees a part is always kept); every photo still serves as a neighbour for the
    photometric checks. For folders of many photos: depth and fusion then grow with the object, not the
    photo count."""
    views_per_point: int = 3
    view_min_angle_deg: float = 10.0
    max_pixels_across_box: int = 320
    """Depth maps are made no finer than the object box's longest side / this at the box centre (the
    fusion voxel's default cap): a 1280x1024 photo of a small object is worked at the size fusion uses."""
    consistency_min_views: int = -1
    """A depth is fused only when this many other views confirm it (its point lands on a pixel of theirs
    whose own point comes back within ``consistency_reprojection_px`` and ``consistency_depth_px``): the
    check that removes stray matches and floaters; 0 turns it off. -1: 1 for the plane sweep's depths,
    0 for a field's, which one field already makes consistent (on the sample the check cost the field's
    depths completeness: Chamfer 0.50 -> 0.93 % of the diagonal)."""
    consistency_reprojection_px: float = 1.0
    consistency_depth_px: float = 2.0
    """Depth agreement, in pixel footprints (depth / focal length) of the view."""


@dataclass
class FuseConfig:
    voxel_size: float = 0.0
    """TSDF voxel in normalised units (0: from the object size and the pixel footprint)."""
    voxels_per_pixel: float = 1.0
    """Auto voxel = pixel footprint at the object's distance / this ..."""
    max_voxels_per_axis: int = 320
    """... but no finer than the object's longest side / this."""
    truncation_voxels: float = 4.0
    """TSDF truncation distance, in voxels."""
    weight_threshold: float = 1.0
    """Voxels integrated by fewer views than this are left out of the mesh (open3d's default is 3,
    which drops surfaces seen by only one or two views)."""
    block_resolution: int = 16
    """Voxels per side of one hash block."""
    use_colour: bool = True
    """Integrate the photos' colours (the mesh gets vertex colours)."""


@dataclass
class MeshConfig:
    units: str = "mm"
    """Units of the exported mesh when a metric scale is known: 'm', 'cm' or 'mm'."""
    min_component_fraction: float = 0.02
    """Disconnected pieces with fewer faces than this fraction of the largest piece are removed."""
    max_hole_edges: int = 5000
    """Holes bounded by at most this many edges are closed (the default closes the unseen underside
    of an object on a table, so that the mesh is watertight; lower it for open scenes)."""
    close_to_ground: bool = True
    """When the marker plane (or the surface's own flat rim) gives the ground: close the open underside
    down onto it (each rim joined straight down to its footprint's outline, the ground triangulated
    between the outer rim and any through-hole the masks see through) instead of capping each boundary
    loop on its own."""
    closing: str = "auto"
    """How the fused surface is made closed: 'poisson' (a screened Poisson surface through it, smooth
    where no camera saw), 'holes' (each hole capped, up to ``max_hole_edges`` edges), or 'auto': onto
    the ground when markers give it, or when the fused surface's largest open rim is flat with every
    camera above it (the object stood on something: `levelled_by: rim plane`), Poisson when the cameras
    surround the object, holes otherwise (an open scene seen from one side)."""
    poisson_trim_voxels: float = 0.0
    """With Poisson closing: its faces farther than this many fusion voxels from every fused vertex are cut
    out and the holes capped instead (0: keep Poisson's smooth dome over what no camera saw)."""
    ground_rim_voxels: float = 5.0
    """A boundary loop that comes within this many TSDF voxels of the ground is the underside's rim."""
    smooth_steps: int = 0
    """Taubin smoothing iterations (0: none)."""
    max_faces: int = 200000
    """Decimate (quadric edge collapse) to at most this many faces (0: never)."""
    solid_remesh: bool = True
    """A closed mesh is re-extracted as the boundary of the volume it encloses (inside by ray parity,
    marching cubes): the ground closing's walls and Poisson's folds can cross the surface, and a CAD
    kernel refuses an STL with crossing faces (FreeCAD: "not a solid")."""
    solid_cell_voxels: float = 1.0
    """Grid cell of that re-extraction, in fusion voxels (coarser when ``max_faces`` needs it)."""
    despike_angle_deg: float = 180.0
    """A vertex whose faces' corner angles there sum to less than this (a needle tip or a pit, sharper than
    any corner a fused voxel surface resolves: a cube's corner sums 270) is moved to the centroid of its
    neighbours, after the rest of the cleanup (0: never). Robovision 12_12_50's one such tip, 0.22 mm on
    0.24 mm edges, was the CAD mesh's whole max deviation."""
    flatten_planes: bool = False
    """Find the mesh's planar regions and snap their vertices onto the fitted planes (where two or three
    meet, onto their edge or corner), before the solid re-extraction; per region the RMS distance from
    its plane before and after goes into mesh.json (``cleanup.planes``). ``--cad`` turns it on."""
    plane_tolerance_voxels: float = 1.5
    """A face belongs to a plane when its corners are within this many fusion voxels of it ..."""
    plane_max_angle_deg: float = 30.0
    """... and its normal within this angle of the plane's."""
    plane_min_area_fraction: float = 0.01
    """Planar regions smaller than this fraction of the mesh's area are left alone."""
    plane_square_deg: float = 1.0
    """With ``flatten_planes``, when the cleanup's frame is levelled by a ground (the marker plane or a
    flat open rim): a plane within this angle of upright is made exactly upright, of level exactly level,
    and an upright one within this angle of parallel or square to the sides (their area-weighted median
    azimuth) is turned onto them, after which the photos only move it (0: never). The sample's box sides
    and hole walls leaned 0.26-0.87 deg, each its own way; the photos turned its hole walls 0.7-1.1 deg
    about the vertical."""
    plane_square_photo_deg: float = 3.0
    """... and a plane the photos placed within this wider angle of square (level, or upright and
    parallel or square to the sides) is squared when they score the square plane no more than
    ``plane_square_photo_ncc`` under the placed one (0: never). A dark wall's lean is beyond what the
    photos can judge: with another field seed one of the sample's hole walls came out of the fusion
    leaning 1.26 deg, the photos turned it 0.2 deg, and the square plane scored 0.0006 over it."""
    plane_square_photo_ncc: float = 0.001
    """The NCC (mean over the view pairs, on the same pixels) that squaring a plane may lose. On the
    sample's well-seen sides a turn of 0.5 / 1 / 1.5 deg off square loses 0.0008 / 0.003 / 0.006-0.009
    (the top: 0.004 / 0.015 / 0.032); the true square plane scored within 0.0007 of the photos' own
    optimum. So a draft of 1.5 deg that the photos see as well as those sides keeps its lean."""
    plane_relief_voxels: float = 6.0
    """Relief up to this many fusion voxels high that the snap of a plane the photos placed left, and
    that the plane's region encloses (a lump fused onto a face), is tested by the photos: carried
    between the views at the mesh's depth and at the plane's (photo_planes.relief_seen), it is snapped
    onto the plane when the plane scores no more than ``plane_relief_photo_ncc`` under the relief (0:
    not tested)."""
    plane_relief_photo_ncc: float = 0.0
    """The NCC the plane may score under a relief's own surface, and the relief still be snapped."""
    planes_from_points: bool = True
    """With ``flatten_planes``: each region's plane is refitted to the SfM points on it (within
    ``ground_band_voxels`` of it and inside the region, then 3 robust sigmas about their median; 20 points
    at least), along the mesh's own normal: the fused surface of a flat face sits a fraction of a voxel
    inside the true one (the sample's box faces: 0.08-0.24 mm)."""
    plane_snap_passes: int = 3
    """With ``flatten_planes`` and ``solid_remesh``: how many times planes are found and snapped, each
    pass followed by the re-extraction (1: once, before it). The first pass finds the faces the fused
    surface shows; the later ones find the rest on a smoother surface (the sample's hole walls) and place
    them by the photos on cleaner regions: from 2 passes to 3 the sample's flatness went 0.130 -> 0.102 %
    of the diagonal (Chamfer 0.087 -> 0.071 %). A pass after one where the photos placed no plane is not
    run: it changes nothing (0.157 -> 0.155 %)."""
    planes_photometric: bool = True
    """With ``flatten_planes``: each region's plane is then moved and turned to where the photos agree on
    it best (every view pair that sees it carried through the plane and compared, stages/mesh/
    photo_planes.py); a region the photos cannot judge keeps its plane. It places faces the radiance
    field saw badly (the sample's hole walls, 0.1-0.2 % of the diagonal off and tilted by degrees)."""
    plane_photo_reach: float = 2.0
    """How far the snap of a plane the photos placed reaches: the vertices within this many times the
    plane tolerance of it, joined to its region. A rough face strays further than the tolerance its plane
    was found with (the sample's hole walls: patches 1-2 mm off); relief lower than this on such a face
    is flattened. On the sample 1 / 2 / 3: flatness 0.102 / 0.077 / 0.073 %, Chamfer 0.071 / 0.067 /
    0.059 %."""
    plane_photo_span_voxels: float = 3.0
    """The offsets that photometric placement tries: up to this many fusion voxels either side."""
    plane_photo_tilt_deg: float = 8.0
    """The turns it tries: up to this either side, in whole degrees and then quarters (about the vertical
    for a squared upright plane; a squared level one is not turned). The sample's x = -40 mm hole wall
    came out of the fusion turned 6 deg."""
    target_faces: int = 0
    """Beside the full mesh, a decimated one for CAD with about this many faces (mesh_cad.stl / .ply;
    quadric edge collapse keeping boundaries, normals and topology), and its deviation from the full mesh
    in mesh.json (0: none; ``--cad`` sets 20000 and ``flatten_planes``)."""
    step_plane_tolerance: float = 1e-4
    """mesh.step: the CAD mesh's planar regions (flat within this fraction of its diagonal, 0.016 mm on
    the sample) are written as one B-rep face each instead of their triangles (0: triangles only)."""
    level: bool = True
    """Level the mesh: the marker/ground plane (when found) becomes z = 0, else principal axes."""
    marker_dictionary: str = "DICT_4X4_50"
    """ArUco dictionary of the scale markers (cv2.aruco name)."""
    marker_size_mm: float = 0.0
    """Side of the printed ArUco markers in mm (0: do not use markers for scale)."""
    marker_min_views: int = 2
    """A marker must be detected in this many views to be triangulated."""
    ground_from_points: bool = True
    """The marker plane is refined by the SfM points on the ground around it (within
    ``ground_band_voxels`` fusion voxels, then 3 robust sigmas): a few corners at a grazing angle put the
    sample's ground 0.8 mm low, its 3790 ground points within 0.1 mm. Kept as the markers give it when
    fewer than 100 points lie there."""
    ground_band_voxels: float = 3.0
    """The first band, in fusion voxels, of that fit (and of ``planes_from_points``'s)."""
    known_distance_mm: float = 0.0
    """A known distance between the two markers named in ``known_distance_ids``, or between the two
    points given by ``known_distance_points`` (0: unused)."""
    known_distance_ids: list[int] = field(default_factory=list)
    known_distance_points: list = field(default_factory=list)
    """Two points, each seen in two or more photos: [[[photo, u, v], [photo, u, v]], [[...], [...]]], with
    u, v in the original photo's pixels as an image viewer shows them (origin at the top-left corner)."""
    evaluation_threshold: float = 0.0
    """F-score threshold in the reference's units (0: 1 % of the reference's bounding-box diagonal)."""
    evaluation_crop_margin: float = 0.05
    """Against a reference point cloud (the object alone), accuracy counts only the mesh inside the
    reference's box grown by this fraction of its diagonal (DTU / Tanks and Temples practice)."""


@dataclass
class Config:
    seed: int = 0
    """Global random seed."""
    device: str = "auto"
    """'auto' (CUDA when available, else CPU), 'cpu' or 'cuda'."""
    sfm: SfmConfig = field(default_factory=SfmConfig)
    rays: RaysConfig = field(default_factory=RaysConfig)
    nerf: NerfConfig = field(default_factory=NerfConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    fuse: FuseConfig = field(default_factory=FuseConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)


def _check_type(value, tp, where: str):
    origin = typing.get_origin(tp)
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if tp is float and isinstance(value, str):
        try:  # YAML 1.1 reads "1e-4" (no dot) as a string
            return float(value)
        except ValueError:
            pass
    if tp in (int, float, str, bool):
        if not isinstance(value, tp) or (tp is int and isinstance(value, bool)):
            raise ConfigError(f"{where}: expected {tp.__name__}, got {value!r}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (inner, *_) = typing.get_args(tp) or (object,)
        return [(_check_type(v, inner, where) if inner is not object else v) for v in value]
    return value


def merge(obj, data: dict, where: str = ""):
    """Return a copy of dataclass ``obj`` with ``data`` merged in; unknown keys are an error."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in data.items():
        path = f"{where}.{key}" if where else key
        if key not in names:
            raise ConfigError(f"unknown config key '{path}' (known: {', '.join(sorted(names))})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            changes[key] = merge(current, value or {}, path)
        else:
            changes[key] = _check_type(value, hints[key], path)
    return dataclasses.replace(obj, **changes)


def parse_override(text: str) -> dict:
    """'rays.downscale=2' -> {'rays': {'downscale': 2}} (value parsed as YAML)."""
    if "=" not in text:
        raise ConfigError(f"override '{text}' is not of the form section.key=value")
    key, value = text.split("=", 1)
    out: dict = {}
    node = out
    parts = key.strip().split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = yaml.safe_load(value)
    return out


def _read_yaml(path: Path) -> dict:
    """A config file as plain data: yaml.safe_load builds no Python objects, whatever the file says."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not a plain YAML config ({str(e).splitlines()[0]}); fix or remove it") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot be read ({e.strerror})") from None
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{path}: a config must be a mapping of sections, not {type(data).__name__}")
    return data or {}


def load_config(preset: str | None = "balanced", files: typing.Sequence[Path] = (),
                overrides: typing.Sequence[str] = ()) -> Config:
    """Defaults, then the preset (a name in configs/ or a path), then extra files, then overrides."""
    cfg = Config()
    sources: list[tuple[str, dict]] = []
    if preset:
        path = Path(preset)
        if not path.suffix:
            path = CONFIG_DIR / f"{preset}.yaml"
        if not path.exists():
            known = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.yaml")))
            raise ConfigError(f"preset '{preset}' not found (known presets: {known})")
        sources.append((str(path), _read_yaml(path)))
    for f in files:
        sources.append((str(f), _read_yaml(Path(f))))
    for o in overrides:
        sources.append((f"--set {o}", parse_override(o)))
    for name, data in sources:
        try:
            cfg = merge(cfg, data)
        except ConfigError as e:
            raise ConfigError(f"{name}: {e}") from None
    return cfg


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def save_config(cfg: Config, path: Path) -> None:
    path.write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
