"""Crash injection for the crash-safety tests: ``LOC_PIPELINE_KILL_AT=stage:count`` SIGKILLs the process.

The stages call :func:`checkpoint` after each unit of durable work, so a test can kill a run at an exact
point instead of racing a timer. Unset (the normal case), it does nothing.
"""
from __future__ import annotations

import os
import signal


def checkpoint(stage: str, count: int) -> None:
    """SIGKILL this process if ``LOC_PIPELINE_KILL_AT`` names ``stage`` and ``count`` has reached its number."""
    spec = os.environ.get("LOC_PIPELINE_KILL_AT")
    if not spec:
        return
    name, _, number = spec.partition(":")
    if name == stage and count >= int(number or 0):
        os.kill(os.getpid(), signal.SIGKILL)
