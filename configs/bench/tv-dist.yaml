# bench method overrides (bench/registry.py): tv over 5000 steps with the distortion loss and voxels 1/1.3 of the pixel footprint.
nerf:
  tv_density: 0.0001
  tv_colour: 3.0e-05
  tv_until: 0.5
  max_steps: 5000
  distortion_weight: 0.01
  voxels_per_pixel: 1.3
