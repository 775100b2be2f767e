"""Stage `nerf` (in progress): the rendering math is in ``render``; the field and training loop
land with their issue. Until this package has a ``run``, the runner stops after `rays`."""
