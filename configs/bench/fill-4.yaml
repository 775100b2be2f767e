# bench method overrides (bench/registry.py): added to field-on-suite, the field fills the holes of the
# mvs depth maps that a 4-pixel disk closes (the default is 0: the mvs depths alone).
depth:
  fill_radius_px: 4
