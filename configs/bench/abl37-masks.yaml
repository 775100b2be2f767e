# bench method overrides (issue 37's ablation): automatic object masks (the masked path: the field on
# the masked photos, its own depths inside the masks).
rays:
  mask_source: auto
