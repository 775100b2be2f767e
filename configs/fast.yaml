# Quick look: smaller photos, fewer features.
sfm:
  max_image_side: 1000
  max_num_features: 4096
rays:
  downscale: 2
