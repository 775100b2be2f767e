"""The rays stage's configuration: the ``rays`` section of a config file, one field a key."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class RaysConfig:
    holdout_every: int = 8
    """Views 0, n, 2n, ... are held out to judge the field (0: none); --holdout FILE overrides. No stage
    after this one lets a held-out photo reach the field's training."""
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
    mask_source: Literal["auto", "user", "none"] = "user"
    """Where the object masks come from. 'user': the photos' own masks when the user gave them, else
    none. 'auto': the user's masks when given (they always win), else masks made here without learned
    weights (stages/rays/masks.py: GrabCut seeded by the object box and the photos' confirmed depths, cut
    to the masks' visual hull). 'none': no masks even when given."""
    mask_max_side: int = 400
    """Longest image side at which the automatic masks are made (then resized to the views)."""
    mask_seed_sharpness: float = 1.0
    """A confirmed depth seeds the object only where the photo is at least this fraction as sharp as at
    the median seed (0: every confirmed depth in the box seeds it)."""
    mask_support_plane: bool = True
    """Look for a plane the object stands on among the photo-consistent points (holding a fifth of
    them, the cameras and the rest on one side of it) and make it background."""
    mask_plane_tolerance: float = 0.01
    """A point within this fraction of the box's diagonal of that plane lies on it."""
    mask_grabcut_iterations: int = 5
    """GrabCut's rounds of colour model and cut per photo."""
    mask_hull_tolerance: float = 0.0
    """The masks' visual hull keeps a voxel while at most this share of the photos that see it have it
    outside their masks (0: the strict hull. 0.1 and 0.2 keep more of the table around DTU scan65 than they
    win back of its crown: median IoU 0.78 -> 0.74 -> 0.70)."""
    mask_min_hull_iou: float = 0.5
    """An automatic mask overlapping the other photos' visual hull outline by less than this IoU is
    dropped (the hull's outline is used for that photo instead)."""
    texture_noise_factor: float = 2.5
    """A patch is textureless when its standard deviation is below this many times the image's noise
    (estimated per photo), so dark and flat-lit photos are judged against their own noise."""
