"""hloc-style visual localization with learned correspondence pruning."""
import logging
import zlib  # noqa: F401  (before pycolmap: its bundled zlib otherwise aborts the first compression)

import pycolmap

logger = logging.getLogger("loc_pipeline")

pycolmap.logging.minloglevel = 2

__version__ = "0.1.0"
