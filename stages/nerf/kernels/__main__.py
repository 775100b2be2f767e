"""`python -m stages.nerf.kernels [-v]`: build (or find) the compiled grid kernels and say which path runs."""
import sys

from . import main

sys.exit(main())
