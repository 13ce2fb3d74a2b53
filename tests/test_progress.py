"""The one-off stage time estimate and the stage peak-memory sampler."""
import logging
import time

import numpy as np
import pytest

from loc_pipeline.runtime.progress import PeakMemory, RateEstimate, format_duration


def test_estimate_logged_once_after_warmup(caplog):
    caplog.set_level(logging.INFO, logger="loc_pipeline")
    est = RateEstimate("match", total=1000, unit="pairs", warmup_items=10, warmup_seconds=60)
    for _ in range(30):
        est.tick()
    lines = [r.getMessage() for r in caplog.records if "about" in r.getMessage()]
    assert len(lines) == 1 and "for all 1000" in lines[0] and lines[0].startswith("match:")


def test_format_duration():
    assert format_duration(30) == "30 s" and format_duration(600) == "10 min" and format_duration(7200) == "2.0 h"


def test_peak_memory_sees_a_temporary_allocation():
    if PeakMemory.rss_mib() is None:
        pytest.skip("no /proc/self/statm on this system: peak memory is not measured here")
    before = PeakMemory.rss_mib()
    with PeakMemory(interval=0.01) as peak:
        block = np.ones(200 * 2**20 // 8)
        time.sleep(0.1)
        del block
    assert peak.peak_mib - before > 150, (before, peak.peak_mib)
