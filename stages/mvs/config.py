"""The mvs stage's configuration: the ``mvs`` section of a config file, one field a key."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class MvsConfig:
    sweep: Literal["auto", "always"] = "auto"
    """'always': sweep every view. 'auto': sweep when the capture has no object masks, where the field is
    seeded and supervised by these depths and the depth stage fills from them; with masks the masked
    field uses none of them (docs/decisions.md: nerf.depth_prior_sources), so the stage records only the
    working size and the photos' texture thresholds, and costs a second instead of the sweep."""
    max_pixels_across_box: int = 320
    """Depth maps are made no finer than the object box's longest side / this at the box centre (the
    fusion voxel's default cap): a 1280x1024 photo of a small object is worked at the size fusion uses.
    The depth stage works at the same size, so that its maps and these align pixel for pixel."""
    sources: int = 4
    """Views compared with each view: the nearest in direction, 3 to 60 degrees away."""
    top_k: int = 2
    """A depth's score is the mean of its best k sources (the others may not see the point)."""
    patch_radius: int = 2
    """Patch of (2r+1)^2 pixels compared between views (r=2: 5x5)."""
    step_px: float = 1.0
    """Planes one pixel footprint times this apart along each ray."""
    coarse_factor: int = 1
    """The sweep runs on images this many times smaller, then each depth is searched again at full
    size along its ray (1: one full-size sweep, about 8 times the time)."""
    aggregate_radius: int = 2
    """Each plane's score is averaged over this radius before the winner is taken."""
    min_score: float = 0.5
    """A depth is kept where its best NCC (mean of the best ``top_k`` of ``sources`` views) reaches this."""
    texture_noise_factor: float = 2.5
    """A patch is textureless (no view can judge it) when its standard deviation is below this many
    times its photo's noise, estimated per photo: a dark capture is judged against its own noise."""
    consistency_min_views: int = 1
    """A depth is kept only when this many other views confirm it (its point lands on a pixel of theirs
    whose own point comes back within ``consistency_reprojection_px`` and ``consistency_depth_px``): the
    check that removes stray matches (COLMAP fusion's forward-backward check); 0 turns it off."""
    consistency_reprojection_px: float = 1.0
    consistency_depth_px: float = 2.0
    """Depth agreement, in pixel footprints (depth / focal length) of the view."""
    holdout_photos: bool = True
    """Let the held-out photos serve as neighbours of the training views too, as they already serve SfM
    (the poses and sparse points come from every photo, as in every NeRF benchmark): the field's held-out
    score is then of its colours and views given geometry from all the photos. Off: a training view is
    matched and confirmed against training views only, so nothing of a held-out photo reaches the field
    (the held-out views' own depths still use every photo); on a 12-camera ring that loses the mesh
    much of its coverage (docs/decisions.md: mvs.holdout_photos)."""
