# Best result: larger photos, more features.
sfm:
  max_image_side: 2400
  max_num_features: 16384
rays:
  downscale: 1
