# bench method overrides (bench/registry.py): The regulariser ablation's distortion loss, added to nerf-on-suite.
nerf:
  distortion_weight: 0.1
