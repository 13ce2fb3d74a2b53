"""hloc-style visual localization with learned correspondence pruning.

Importing it changes no environment variable and no log level; the commands set up their process
(``loc_pipeline.runtime.cli.configure_process``).
"""
import logging
import zlib  # noqa: F401  (before pycolmap: its bundled zlib otherwise aborts the first compression)

logger = logging.getLogger("loc_pipeline")

__version__ = "0.1.0"
