# bench method overrides (bench/registry.py): Depth supervision from the sparse and photo-consistent points (added to nerf-on-suite: the nerf-ds row).
nerf:
  depth_weight: 0.1
