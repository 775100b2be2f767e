# bench method overrides (issue 37's ablation): the mvs depths supervise the field (the default weight).
nerf:
  depth_weight: 0.01
  depth_prior_sources: mvs
