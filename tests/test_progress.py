"""The one-off stage time estimate."""
import logging

from loc_pipeline.progress import RateEstimate, format_duration


def test_estimate_logged_once_after_warmup(caplog):
    caplog.set_level(logging.INFO, logger="loc_pipeline")
    est = RateEstimate("match", total=1000, unit="pairs", warmup_items=10, warmup_seconds=60)
    for _ in range(30):
        est.tick()
    lines = [r.getMessage() for r in caplog.records if "about" in r.getMessage()]
    assert len(lines) == 1 and "for all 1000" in lines[0] and lines[0].startswith("match:")


def test_format_duration():
    assert format_duration(30) == "30 s" and format_duration(600) == "10 min" and format_duration(7200) == "2.0 h"
