# bench method overrides (bench/registry.py): The field with its capacity not chosen from the scene: a 192^3 grid over the whole normalised box
# (what a fixed-size Plenoxels/DVGO-style grid would use), no box shrinking.
nerf:
  voxel_size: 0.0001
  shrink_box: false
  max_resolution: 192
  memory_budget_mb: 8192
