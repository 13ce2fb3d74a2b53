"""Crash injection for the crash-safety tests: ``LOC_PIPELINE_KILL_AT=stage:count`` SIGKILLs the process;
``LOC_PIPELINE_PAUSE_AT=stage:count`` prints ``paused at stage:count`` to stderr and sleeps until killed.

The stages call :func:`checkpoint` after each unit of durable work, so a test can kill (or hold) a run at an
exact point instead of racing a timer. With ``LOC_PIPELINE_KILL_MARKER=FILE`` the kill happens once: the first
process to reach the point creates FILE and dies, later ones (a retried Ray task) go on. Unset (the normal
case), it does nothing.
"""
from __future__ import annotations

import os
import signal
import sys
import time


def checkpoint(stage: str, count: int) -> None:
    """SIGKILL (``LOC_PIPELINE_KILL_AT``) or hold (``LOC_PIPELINE_PAUSE_AT``) this process at ``stage:count``."""
    if _reached("LOC_PIPELINE_KILL_AT", stage, count) and _first_kill():
        os.kill(os.getpid(), signal.SIGKILL)
    if _reached("LOC_PIPELINE_PAUSE_AT", stage, count):
        print(f"paused at {stage}:{count}", file=sys.stderr, flush=True)
        while True:
            time.sleep(3600)


def _reached(variable: str, stage: str, count: int) -> bool:
    name, _, number = os.environ.get(variable, "").partition(":")
    return bool(name) and name == stage and count >= int(number or 0)


def _first_kill() -> bool:
    marker = os.environ.get("LOC_PIPELINE_KILL_MARKER")
    if not marker:
        return True
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True
