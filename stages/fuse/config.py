"""The fuse stage's configuration: the ``fuse`` section of a config file, one field a key."""
from __future__ import annotations

from dataclasses import dataclass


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
