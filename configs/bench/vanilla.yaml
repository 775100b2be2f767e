# bench method overrides (bench/registry.py): the seed's positional-encoding MLP NeRF, one held-out view
# evaluated and no training-view probe (its renders are slow; the stage's depth is not rendered, see
# VANILLA_NOTE in bench/run.py).
nerf:
  model: vanilla
  eval_max_views: 1
  train_probe_views: 0
