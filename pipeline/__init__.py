"""Orchestration, cache and CLI of the photogrammetry pipeline."""
import os

# OpenMP threads that finish a parallel region sleep instead of spinning for the next one. With a busy
# process beside a 2-thread run, a spinning thread takes the core its partner needs (bench/engine.json,
# fused kernels: 2.92 steps/s spinning, 2.17 with libgomp's default, 5.21 sleeping; quiet 8.35 / 6.82 /
# 6.60). Read when torch loads, so it is set here, before any stage imports torch; a user's setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
