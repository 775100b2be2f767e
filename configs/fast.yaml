# Quick look: smaller photos, fewer features.
sfm:
  max_image_side: 1000
  max_num_features: 4096
rays:
  downscale: 2
depth:
  # halved photos: a 5x5 patch spans too much of a slanted wall (synthetic at 100x100: F 0.507 with
  # 5x5, 0.662 with 3x3, 0.625 without the refinement)
  refine_patch_radius: 1
mvs:
  patch_radius: 1
