"""Crash injection for the crash-safety tests: ``LOC_PIPELINE_KILL_AT=stage:count`` SIGKILLs the process;
``LOC_PIPELINE_PAUSE_AT=stage:count`` prints ``paused at stage:count`` to stderr and sleeps until killed.

The stages call :func:`checkpoint` after each unit of durable work, so a test can kill (or hold) a run at an
exact point instead of racing a timer. Unset (the normal case), it does nothing.
"""
from __future__ import annotations

import os
import signal
import sys
import time


def checkpoint(stage: str, count: int) -> None:
    """SIGKILL (``LOC_PIPELINE_KILL_AT``) or hold (``LOC_PIPELINE_PAUSE_AT``) this process at ``stage:count``."""
    if _reached("LOC_PIPELINE_KILL_AT", stage, count):
        os.kill(os.getpid(), signal.SIGKILL)
    if _reached("LOC_PIPELINE_PAUSE_AT", stage, count):
        print(f"paused at {stage}:{count}", file=sys.stderr, flush=True)
        while True:
            time.sleep(3600)


def _reached(variable: str, stage: str, count: int) -> bool:
    name, _, number = os.environ.get(variable, "").partition(":")
    return bool(name) and name == stage and count >= int(number or 0)
