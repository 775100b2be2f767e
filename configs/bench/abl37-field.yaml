# bench method overrides (issue 37's ablation, on top of field-on-suite): the field alone: no seed from the
# mvs depths, no depth prior, the field's own depths fused (the outside grid behind the box stays).
nerf:
  seed_from_depths: false
  depth_weight: 0.0
depth:
  merge_mvs: "off"
  unjudged_depths: keep
mesh:
  texture:
    enabled: false
