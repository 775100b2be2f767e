# For tests: small photos, small everything; runs end to end in seconds.
sfm:
  max_image_side: 640
  max_num_features: 4096
  num_threads: 2
rays:
  downscale: 1
  visual_hull_resolution: 32
nerf:
  time_budget_s: 1500  # step-capped: the same result on any machine speed, even a loaded one
  max_steps: 400
  coarse_to_fine_levels: 2
  upsample_at: [0.3]
  sh_check_at: [0.5]
  eval_every: 50
  early_stop_after: 0.8
  checkpoint_every_s: 10
