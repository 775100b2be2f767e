# bench method overrides (bench/registry.py): the mvs stage's depths alone (no field) at the field rows'
# 320x256, beside field-on-suite.
nerf:
  model: none
rays:
  downscale: 4
