"""Progress of the stages: a one-off time estimate (Aachen runs take hours), the peak-memory sampler, and
progress bars that are tqdm in a terminal and whole log lines elsewhere."""
from __future__ import annotations

import logging
import os
import sys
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


class LogProgress:
    """A tqdm-compatible progress report for logs: whole lines, no redraws.

    Prints a line when the stage starts, then at most one every ``min_fraction`` of the total *and* every
    ``min_interval`` seconds (whichever is rarer) with the rate and the time left, and a summary at the end.
    Accepts tqdm's arguments (``iterable``, ``total``, ``desc``, ``unit``, ``disable``, ``initial``, ``file``)
    and ignores its display options (``leave``, ``ncols``, ...).
    """

    min_fraction = 0.1
    min_interval = 30.0

    def __init__(self, iterable=None, desc: str | None = None, total: int | None = None, unit: str = "it",
                 disable: bool = False, initial: int = 0, file=None, clock=time.monotonic, **_display):
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.iterable, self.total, self.unit, self.disable = iterable, total, unit, disable
        self.desc = desc or "progress"
        self.file, self.clock = file, clock
        self.n = self.initial = initial
        self.start = self.last_time = clock()
        self.last_n = initial
        self.closed = False
        if not disable:
            size = f"{total} {unit}" if total is not None else f"? {unit}"
            self._print(f"{self.desc}: start, {size}" + (f" ({initial} done before)" if initial else ""))

    def _print(self, line: str) -> None:
        out = self.file if self.file is not None else sys.stderr
        print(line, file=out, flush=True)

    def _rate(self) -> float:
        return (self.n - self.initial) / max(self.clock() - self.start, 1e-9)

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.disable or self.closed:
            return
        now = self.clock()
        step = (self.n - self.last_n) / self.total if self.total else 1.0
        if now - self.last_time < self.min_interval or step < self.min_fraction:
            return
        if self.total is not None and self.n >= self.total:
            return
        self.last_time, self.last_n = now, self.n
        rate = self._rate()
        if self.total:
            left = (self.total - self.n) / rate if rate > 0 else float("inf")
            eta = format_duration(left) if left != float("inf") else "unknown"
            self._print(f"{self.desc}: {self.n}/{self.total} {self.unit} ({100 * self.n / self.total:.0f} %), "
                        f"{rate:.2f} {self.unit}/s, about {eta} left")
        else:
            self._print(f"{self.desc}: {self.n} {self.unit}, {rate:.2f} {self.unit}/s")

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.disable:
            return
        took = format_duration(self.clock() - self.start)
        done = self.n - self.initial
        if self.total is not None and self.n < self.total:
            self._print(f"{self.desc}: stopped at {self.n}/{self.total} {self.unit} after {took}")
        else:
            self._print(f"{self.desc}: done, {done} {self.unit} in {took} ({self._rate():.2f} {self.unit}/s)")

    def __iter__(self):
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __len__(self) -> int:
        return self.total or 0

    def __enter__(self) -> "LogProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def set_postfix(self, *args, **kwargs) -> None:
        """tqdm's live postfix has no place in a log line; accepted and dropped."""

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or self.desc

    def refresh(self) -> None:
        """Nothing to redraw."""


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def tqdm(iterable=None, *args, **kwargs):
    """A tqdm bar where the output is a terminal, else a ``LogProgress`` that writes whole lines.

    A drop-in for ``from tqdm import tqdm`` at the stages' call sites: logs, CI and ``| tee`` get a start line,
    a few progress lines and a summary instead of thousands of carriage-return redraws.
    """
    stream = kwargs.get("file")
    if _is_terminal(sys.stderr if stream is None else stream):
        from tqdm import tqdm as terminal_bar
        return terminal_bar(iterable, *args, **kwargs)
    return LogProgress(iterable, *args, **kwargs)
