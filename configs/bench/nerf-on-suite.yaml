# bench method overrides (bench/registry.py): The field forced on the robovision suite, its depths fused like the plane sweep's, at 320x256
# (at full size a step takes ~2 s on 2 cores).
nerf:
  model: grid
  max_resolution: 128
depth:
  source: nerf
rays:
  downscale: 4
