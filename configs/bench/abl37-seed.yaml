# bench method overrides (issue 37's ablation): the field's grid starts from the mvs depths.
nerf:
  seed_from_depths: true
