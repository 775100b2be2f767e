"""Orchestration, cache and CLI of the photogrammetry pipeline."""
import os

# OpenMP threads that finish a parallel region sleep instead of spinning for the next one. With a busy
# process beside a 2-thread run, a spinning thread takes the core its partner needs (bench/engine.py:
# 2.2 steps/s spinning against 3.3 sleeping, 5.0 and 4.6 on a quiet machine). Read when torch loads,
# so it is set here, before any stage imports torch; a user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
