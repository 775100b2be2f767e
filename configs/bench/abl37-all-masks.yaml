# bench method overrides (issue 37's ablation, on top of field-on-suite): everything with automatic masks:
# the sweep runs although there are masks, seeds and supervises the field, and its depths are fused
# inside the masks.
rays:
  mask_source: auto
mvs:
  sweep: always
nerf:
  seed_from_depths: true
  depth_prior_sources: mvs
depth:
  merge_mvs: fill
  include_holdout: always
  unjudged_depths: drop
mesh:
  texture:
    enabled: false
