# The default preset: full-resolution photos up to 1600 px.
sfm:
  max_image_side: 1600
rays:
  downscale: 1
