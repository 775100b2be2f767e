"""The nerf stage's configuration: the ``nerf`` section of a config file, one field a key."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from stages.base import not_in_key


@dataclass
class NerfConfig:
    model: Literal["auto", "grid", "vanilla", "none"] = "auto"
    """'grid' (dense density + spherical-harmonics colour grids, sized by the scene), 'vanilla'
    (the seed's positional-encoding MLP, the benchmark baseline), 'none' (train nothing: the mvs
    stage's depths alone), or 'auto': 'grid' on every capture; without masks the field starts from the
    mvs depths, is supervised by them and has the outside grid behind it, and the depth stage keeps,
    per pixel, the depth the photos judge better (docs/decisions.md: nerf.model)."""
    seed: int = 0
    """Random seed for ray batches and initialisation."""
    max_steps: int = 2000
    """Length of the schedule: learning-rate decay, coarse-to-fine and the colour checks run on
    step / max_steps, and training ends here unless the held-out PSNR converged first."""
    time_budget_s: float = 600.0
    """A cap, not a schedule: training that reaches it stops, warns, and reports ``stopped_by: time
    budget`` (the one outcome that depends on the machine's speed). Evaluation is not counted."""
    schedule: Literal["steps", "time"] = "steps"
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
    still reads one ray through each pixel's centre (docs/decisions.md: nerf.pixel_samples)."""
    train_downscale: int = 0
    """The field trains on the photos averaged over f x f pixel blocks (a coarser mip level, rays through
    the blocks' centres); held-out views are still scored at the working size and the depth stage still
    renders it. 0: f from ``train_pixels_per_voxel``; 1: every pixel as it is."""
    train_pixels_per_voxel: float = 4.0
    """With train_downscale 0: when the grid's finest voxel spans more pixels than this (the voxel was
    capped above the pixel footprint by nerf.max_resolution or the memory budget), f is the largest power
    of two that still leaves this many pixels across a voxel. A ray through one of many pixels that share
    a voxel is a target the grid cannot fit; their mean is one it can. Fountain at 1600 px, 96 voxels
    (17.5 pixels a voxel): docs/notes. 0: never downscale."""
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
    geometry: Literal["density", "sdf"] = "density"
    """What the grid's first channel is: 'density' (raw density, sigma = softplus(raw + shift) / voxel) or
    'sdf' (a signed distance in voxels, sigma from VolSDF's Laplace CDF of scale ``sdf_beta_voxels``, learnt;
    renders through the torch path, not the compiled kernel). Measured against each other on the robovision
    suite (docs/decisions.md: nerf.geometry)."""
    sdf_beta_voxels: float = 1.0
    """VolSDF's beta at the start, in voxels: how far the density spreads about the zero level set; learnt
    from there, never below half a voxel (the marching step)."""
    sdf_eikonal_weight: float = 1e-3
    """Weight of the eikonal term, (|grad sdf| - 1)^2 at the vertices a step read: keeps the grid a
    distance, so that beta means a width."""
    tv_density: float = 0.0
    """Total-variation weight on the density grid: each step, the grid rows its render read are pulled
    towards their six neighbours (grid.tv_gradient_rows, the compiled tv_add_rows), so it costs what the
    step touched. 0: off; large values blur the density (docs/decisions.md: nerf.tv_density)."""
    tv_colour: float = 0.0
    """The same on the colour (SH) grid (docs/decisions.md: nerf.tv_colour)."""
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
    background: Literal["auto", "constant", "envmap", "grid"] = "auto"
    """What is behind the box: 'constant' (one learnt colour) or 'envmap' (a colour per ray direction,
    ``env_resolution``; without masks only), 'grid': a coarse density and colour grid over the box's
    contracted surroundings (field.OutsideGrid; without masks only). 'auto': 'grid' without masks,
    where the photos show more than the object, 'constant' with them (docs/decisions.md: nerf.background)."""
    env_resolution: list[int] = field(default_factory=lambda: [64, 128])
    """Latitude x longitude texels of the environment map."""
    env_lr: float = 0.05
    outside_resolution: int = 64
    """background 'grid': vertices along each axis of the grid over the contracted surroundings (the box
    itself is its middle half, so the box gets resolution / 2 of them)."""
    outside_samples: int = 64
    """background 'grid': samples a ray from where it leaves the box out to infinity
    (docs/decisions.md: nerf.outside_samples)."""
    outside_lr: float = 0.05
    depth_weight: float = 0.01
    """Weight of the depth supervision (0: none): rays through pixels whose depth the photos agree on
    (``depth_prior_sources``, training views only) have their weight pulled into one opaque layer at that
    depth (DS-NeRF). Few views leave a field free to explain the photos with the wrong geometry; this ties
    it to the geometry the photos show (docs/decisions.md: nerf.depth_weight)."""
    depth_prior_sources: Literal["auto", "none", "all", "sfm", "photo-consistent", "mvs", "mvs+sfm"] = "auto"
    """Which depths supervise (and seed, ``seed_from_depths``): of the rays stage's, the SfM points
    ('sfm', each from every photo of its track), the box's low-resolution photo-consistent points
    ('photo-consistent', each from the view it was swept in), or both ('all'); the mvs stage's confirmed
    depth maps of the training views ('mvs', each ray weighted by its score), or those and the SfM points
    ('mvs+sfm'); 'none'. 'auto': 'mvs' without object masks, 'none' with them, where the masks already
    say where the object is (docs/decisions.md: nerf.depth_prior_sources)."""
    depth_sigma_voxels: float = 2.0
    """Spread allowed around a supervised depth, in grid voxels."""
    depth_rays: int = 1024
    """Supervised rays per training step (beside the ``batch_rays``)."""
    seed_from_depths: bool = True
    """Before the first step, make the grid opaque where the prior depths (``depth_prior_sources``, when
    there are any) put a surface and clear in front of it along their rays (space carving), instead of a
    uniform fog: training then refines a surface the photos already agree on (grid model only)."""
    distortion_weight: float = 0.0
    """Weight of the distortion loss (weight spread along a ray, in normalised units: the box spans
    about 2), which pulls each ray's weight into one thin surface: fewer floaters, sharper depth."""
    opacity_weight: float = 0.1
    """With masks: weight of the opacity-vs-mask loss (the background is not modelled)."""
    max_nonfinite_steps: int = 20
    """Give up after this many skipped non-finite steps."""
    checkpoint_every_s: float = not_in_key(30.0)
    """Seconds between checkpoints (an interrupted run resumes from the last)."""
    train_probe_views: int = 3
    """Training views also rendered at the end, to show over-fitting beside the held-out figure."""
    train_probe_max_pixels: int = 262144
    """... each on at most this many pixels (every s-th row and column of a larger view; 0: all): the
    figure shows a trend, and three 1600x1067 views rendered whole took longer than the training."""
    eval_max_views: int = 0
    """Full-image evaluation on at most this many held-out views, evenly spread (0: all of them);
    the vanilla model renders a 200x200 view in about two minutes on 2 CPU cores."""
    render_chunk: int = not_in_key(8192)
    """Rays per chunk when rendering full views."""
    vanilla_batch_rays: int = 1024
    vanilla_coarse_samples: int = 64
    vanilla_fine_samples: int = 128
    vanilla_width: int = 256
    vanilla_lr: float = 5e-4
