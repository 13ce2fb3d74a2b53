"""A stage's time estimate, printed once from the rate measured on its first items (Aachen runs take hours)."""
from __future__ import annotations

import logging
import os
import threading
import time

logger = logging.getLogger("loc_pipeline")


class RateEstimate:
    """Call ``tick(n)`` after each batch of ``n`` items; logs one estimate after ``warmup`` items or seconds."""

    def __init__(self, stage: str, total: int, unit: str, warmup_items: int = 16, warmup_seconds: float = 5.0):
        self.stage, self.total, self.unit = stage, total, unit
        self.warmup_items, self.warmup_seconds = warmup_items, warmup_seconds
        self.start = time.perf_counter()
        self.done = 0
        self.reported = total <= warmup_items

    def tick(self, n: int = 1) -> None:
        self.done += n
        if self.reported:
            return
        elapsed = time.perf_counter() - self.start
        if self.done >= self.warmup_items or elapsed >= self.warmup_seconds:
            self.reported = True
            rate = self.done / max(elapsed, 1e-9)
            logger.info("%s: %.1f %s/s on the first %d -> about %s for all %d", self.stage, rate, self.unit,
                        self.done, format_duration(self.total / rate), self.total)


def format_duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class PeakMemory:
    """Peak resident memory of this process (MiB) during a ``with`` block, sampled every ``interval`` seconds.

    Reads /proc/self/statm (Linux); ``peak_mib`` stays None where it does not exist. Memory of other
    processes (Ray workers) is not included.
    """

    def __init__(self, interval: float = 0.05):
        self.interval = interval
        self.peak_mib: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @staticmethod
    def rss_mib() -> float | None:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
        except (OSError, ValueError, IndexError):
            return None

    def _sample(self) -> None:
        while True:
            rss = self.rss_mib()
            if rss is not None:
                self.peak_mib = max(self.peak_mib or 0.0, rss)
            if self._stop.wait(self.interval):
                return

    def __enter__(self) -> "PeakMemory":
        if self.rss_mib() is not None:
            self._thread = threading.Thread(target=self._sample, name="peak-memory", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            rss = self.rss_mib()
            if rss is not None:
                self.peak_mib = max(self.peak_mib or 0.0, rss)
