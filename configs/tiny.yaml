# For tests: small photos, small everything; runs end to end in seconds.
sfm:
  max_image_side: 640
  max_num_features: 4096
  num_threads: 2
rays:
  downscale: 1
  visual_hull_resolution: 32
