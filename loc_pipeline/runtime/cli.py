"""The process setup of the commands, kept out of ``import loc_pipeline`` and ``import matchers``: importing the
packages changes no environment variable and no global log level.

Whoever owns a process sets it up, first thing: each command module (``python -m loc_pipeline.<module>``) calls
:func:`configure_process` at its top when run as ``__main__``, before it imports torch or pycolmap, and the test
session does in ``tests/conftest.py``. A notebook or script that wants the same calls it before its own imports.
"""
from __future__ import annotations

import os
import sys

PYCOLMAP_MIN_LOG_LEVEL = 2
"""pycolmap's glog level: errors only (no INFO lines on stderr, and no INFO log files in the temp folder)."""


def openmp_loaded() -> bool:
    """Whether torch or pycolmap, which load OpenMP, is imported: OpenMP reads ``OMP_WAIT_POLICY`` once, then."""
    return "torch" in sys.modules or "pycolmap" in sys.modules


def configure_process() -> None:
    """Idle OpenMP threads sleep instead of spinning, so the match stage's reader and writer threads and the extract
    stage's image threads get the cores (docs/benchmarks.md): ``OMP_WAIT_POLICY=PASSIVE``, unless the user set a
    value, and only while OpenMP is not loaded yet, so that what the manifests record of it
    (``match.thread_settings``) is the policy in force. pycolmap logs errors only."""
    if not openmp_loaded():
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import pycolmap  # after zlib, which loc_pipeline/__init__.py imports first
    pycolmap.logging.minloglevel = PYCOLMAP_MIN_LOG_LEVEL
