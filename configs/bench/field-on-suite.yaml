# bench method overrides (bench/registry.py): the product's defaults on the robovision suite (a field on
# every capture: seeded and supervised by the mvs depths, the outside grid behind the box, the mvs depths
# fused), at the field rows' 320x256 and 128 voxels, on a 500-step schedule.
nerf:
  max_resolution: 128
  max_steps: 500
  early_stop_after: 1.0
rays:
  downscale: 4
