"""The depth stage's configuration: the ``depth`` section of a config file, one field a key."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from stages.base import not_in_key


@dataclass
class DepthConfig:
    source: Literal["auto", "nerf", "sweep"] = "auto"
    """Where each view's depth comes from: 'nerf' (the radiance field's rendered depth, refined along
    each ray by the photos), 'sweep' (the mvs stage's plane sweep of the photos, as it is: classical
    multi-view stereo, the benchmark's `mvs` row), or 'auto': 'nerf' when the nerf stage trained a
    field, 'sweep' when it did not."""
    fused_depth: Literal["median", "expected"] = "median"
    """Which rendered depth the `fuse` stage integrates: 'median' (where the accumulated weight
    crosses 0.5; sharp on bounded objects) or 'expected' (the weight-averaged distance)."""
    min_opacity: float = 0.5
    """Pixels whose accumulated opacity (the confidence) is below this get no depth."""
    include_holdout: Literal["auto", "always", "never"] = "auto"
    """Also make depth maps for the views held out from the field's training, so that the mesh uses every
    photo: 'auto' does without masks, where the fused depths are the mvs stage's (which saw every photo),
    and does not with them (the field's renders of views it never saw). On robovision 17_44_51 the mvs
    depths of the training views alone give Chamfer 1.80 % against 0.67 % with all twelve
    (docs/decisions.md: depth.merge_mvs)."""
    normals: bool = True
    """Also render normals (the density gradient where each ray meets the surface); costs rendering
    time (docs/decisions.md: depth.normals)."""
    chunk_rays: int = not_in_key(8192)
    """Rays rendered at once: bounds memory at any image size."""
    ray_workers: int = not_in_key(0)
    """Render (and refine) the views on this many Ray actors, each on one core with its own copy of the
    field and the photos: a local Ray instance, or the cluster named by RAY_ADDRESS or already joined
    (0: in this process, on all its threads)."""
    photometric_refine: bool = True
    """Move each rendered depth to where the photos agree best along its ray (normalised cross-correlation
    of a patch with nearby views, a plane sweep): against the soft density layer's bias behind walls and
    false floors in regions few rays see (docs/decisions.md: depth.photometric_refine)."""
    unjudged_depths: Literal["auto", "keep", "drop"] = "auto"
    """A rendered depth that no photo can judge (a textureless patch, or seen by no source view): 'keep'
    (the field's fill where the photos say nothing), 'drop' (only depths the photos confirmed are
    fused), 'auto': keep within object masks, which bound the fill to the object, drop without them,
    where it is mostly background (docs/decisions.md: depth.unjudged_depths)."""
    merge_mvs: Literal["auto", "off", "fill", "score"] = "auto"
    """With a field, per pixel: 'fill' the mvs stage's confirmed depth wherever it has one and the
    field's where it has none, 'score' the one whose NCC is higher (the refinement's best NCC over a range
    runs higher than the sweep's aggregated one), 'off' the field's alone; 'auto': 'fill' without masks,
    'off' with them (the masked field alone is as good: the sample's F 0.981 off, 0.980 filled). The
    report gives the fraction taken from the mvs stage (docs/decisions.md: depth.merge_mvs)."""
    fill_radius_px: int = 0
    """merge_mvs 'fill', without masks: the field fills only the holes of the mvs depth map that a disk
    of this radius closes (pixels at the working size); 0: none, the mvs depths alone are fused (the
    field's depths lose to them on every real capture measured: docs/decisions.md: depth.merge_mvs); -1:
    every hole. With masks, which bound the field to the object, every hole."""
    refine_search_px: list[float] = field(default_factory=lambda: [-4.0, 16.0])
    """Sweep range along the ray, from the rendered depth, in pixel footprints (at the view's median depth
    for 'ray', at each pixel's own for 'surface'; negative: towards the camera). Longer behind: a false
    floor sits in front of the true surface."""
    refine_search: Literal["ray", "surface"] = "surface"
    """How the refinement compares views: 'surface', windows that follow the rendered surface (every pixel
    at its own depth), the whole surface moved along the rays one offset at a time, each offset's scores
    aggregated over ``refine_aggregate_radius`` before the winner is taken (the mvs stage's cost
    aggregation); 'ray', a fronto-parallel patch about each pixel moved alone along its ray. Surface:
    the masked fields' depths on the robovision suite 1.19 against 1.52 % median Chamfer, the sample's
    0.188 against 0.227 %, at a third of the time (docs/decisions.md: depth.refine_search)."""
    refine_aggregate_radius: int = 2
    """'surface' only: each offset's score averaged over this radius (0: none)."""
    refine_step_px: float = 1.0
    """Sweep step, in pixel footprints; the winner is refined on a grid 4x finer ('ray') or by a parabola
    through its neighbours ('surface')."""
    refine_patch_radius: int = 2
    """Patch of (2r+1)^2 pixels compared between views (r=2: 5x5). Larger patches see more texture, and
    slanted surfaces stop looking fronto-parallel (docs/decisions.md: depth.refine_patch_radius)."""
    refine_sources: int = 4
    """Views compared with each view in the refinement: the nearest in direction, 3 to 60 degrees away."""
    refine_top_k: int = 2
    """A depth's score is the mean of its best k sources (the others may not see the point)."""
    refine_min_score: float = 0.5
    """Keep the rendered depth where the best score is below this."""
    view_selection: bool = False
    """Make depth maps only for the views that add coverage (vision/view_selection.py: every part of
    the object box's surface from up to ``views_per_point`` directions ``view_min_angle_deg`` apart; a
    view that alone sees a part is always kept); every photo still serves as a neighbour for the
    photometric checks. For folders of many photos: depth and fusion then grow with the object, not the
    photo count."""
    views_per_point: int = 3
    view_min_angle_deg: float = 10.0
    consistency_min_views: int = 0
    """A depth is fused only when this many other views confirm it (its point lands on a pixel of theirs
    whose own point comes back within ``consistency_reprojection_px`` and ``consistency_depth_px``); 0
    turns it off: one field already makes its depths consistent, and the mvs stage confirms its own
    (mvs.consistency_min_views; docs/decisions.md: depth.consistency_min_views)."""
    consistency_reprojection_px: float = 1.0
    consistency_depth_px: float = 2.0
    """Depth agreement, in pixel footprints (depth / focal length) of the view."""
