# bench method overrides (bench/registry.py): The regulariser ablation's total variation (the chair's best), added to nerf-on-suite.
nerf:
  tv_density: 0.0001
  tv_colour: 3.0e-05
