# bench method overrides (bench/registry.py): Without masks: the field forced, a small object grid with the outside grid behind it.
nerf:
  model: grid
  background: grid
  max_resolution: 96
