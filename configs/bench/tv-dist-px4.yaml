# bench method overrides (bench/registry.py): tv-dist with each training pixel the mean of four rays over its area, as many pixels a step as
# before (4x the rays), 8000 steps with no convergence stop.
nerf:
  tv_density: 0.0001
  tv_colour: 3.0e-05
  tv_until: 0.5
  distortion_weight: 0.01
  voxels_per_pixel: 1.3
  pixel_samples: 4
  batch_rays: 16384
  max_steps: 8000
  early_stop_after: 1.0
