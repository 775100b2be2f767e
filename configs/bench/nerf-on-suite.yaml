# bench method overrides (bench/registry.py): The field forced on the robovision suite, its depths fused like the plane sweep's, at 320x256
# (at full size a step takes ~2 s on 2 cores). The field as it was before the mvs stage fed it (the rows
# nerf, nerf-ds, fixed and the regulariser ablation): no seed, no prior unless a row adds one, a constant
# background, the field's depths alone.
nerf:
  model: grid
  max_resolution: 128
  background: constant
  depth_weight: 0.0
  depth_prior_sources: all
  seed_from_depths: false
depth:
  source: nerf
  merge_mvs: "off"
  unjudged_depths: keep
rays:
  downscale: 4
