# bench method overrides (bench/registry.py): The field tuned for held-out PSNR, not the product's default: total variation for the first half of
# a 3000-step schedule (docs/decisions.md#tv-off-by-default).
nerf:
  tv_density: 0.0001
  tv_colour: 3.0e-05
  tv_until: 0.5
  max_steps: 3000
