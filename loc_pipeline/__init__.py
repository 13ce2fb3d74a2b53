"""hloc-style visual localization with learned correspondence pruning."""
import logging
import os
import zlib  # noqa: F401  (before pycolmap: its bundled zlib otherwise aborts the first compression)

# Idle OpenMP threads sleep instead of spinning, so the match stage's reader/writer threads and the extract
# stage's image threads get the cores (docs/benchmarks.md); set before torch and pycolmap load OpenMP, and a
# value the user set wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pycolmap

logger = logging.getLogger("loc_pipeline")

pycolmap.logging.minloglevel = 2

__version__ = "0.1.0"
