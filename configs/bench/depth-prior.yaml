# bench method overrides (bench/registry.py): depth supervision from the sparse and photo-consistent
# points, added to nerf-on-suite (the nerf-ds row). 0.001, not the 0.1 of before: at 0.1 the depth term
# outweighs the photos and the prior's outliers are learnt (docs/notes/2026-12-24-why-nerf-ds-lost.md).
nerf:
  depth_weight: 0.001
