"""hloc-style visual localization with learned correspondence pruning."""
import logging
import os
import zlib  # noqa: F401  (before pycolmap: its bundled zlib otherwise aborts the first compression)

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
"""Idle OpenMP threads sleep instead of spinning, so that the match stage's reader and writer threads and the
extract stage's image threads get the cores (docs/benchmarks.md: 0.75x hloc's wall time end to end on 2 cores
against 1.36x with spinning threads). Set before torch and pycolmap load OpenMP; a value the user set wins."""

import pycolmap

logger = logging.getLogger("loc_pipeline")

pycolmap.logging.minloglevel = 2

__version__ = "0.1.0"
