"""How many CPU threads the stages use, set in one place: ``OMP_NUM_THREADS`` when given, else every core."""
from __future__ import annotations

import os


def cpu_threads() -> int:
    """Threads a stage may keep busy: ``OMP_NUM_THREADS`` (the count torch and OpenCV are told too), else the
    cores this process may run on."""
    value = os.environ.get("OMP_NUM_THREADS", "")
    if value.strip().isdigit() and int(value) > 0:
        return int(value)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1
