# bench method overrides (issue 37's ablation): the grid holds a signed distance (VolSDF density, eikonal term).
nerf:
  geometry: sdf
