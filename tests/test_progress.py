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


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


class Captured(list):
    """A non-terminal stream that keeps what is written to it."""

    def write(self, text):
        self.append(text)

    def flush(self):
        pass

    def lines(self):
        return "".join(self).splitlines()


def test_log_progress_prints_start_every_tenth_and_summary_without_redraws():
    from loc_pipeline.runtime.progress import LogProgress
    out, clock = Captured(), FakeClock()
    for _ in LogProgress(range(100), desc="match", unit="pair", file=out, clock=clock):
        clock.now += 1.0
    lines = out.lines()
    assert "\r" not in "".join(out)
    assert lines[0] == "match: start, 100 pair"
    assert lines[-1].startswith("match: done, 100 pair in ")
    middle = lines[1:-1]
    assert 2 <= len(middle) <= 3, lines
    assert all("pair/s" in line and "left" in line and "%" in line for line in middle)
    assert "30/100 pair (30 %), 1.00 pair/s, about 70 s left" in middle[0]


def test_log_progress_waits_for_the_rarer_of_ten_percent_and_thirty_seconds():
    from loc_pipeline.runtime.progress import LogProgress
    out, clock = Captured(), FakeClock()
    with LogProgress(total=1000, desc="extract", unit="img", file=out, clock=clock) as bar:
        for _ in range(1000):
            clock.now += 0.001
            bar.update(1)
    assert len(out.lines()) == 2, out.lines()
    out, clock = Captured(), FakeClock()
    with LogProgress(total=10, desc="localize", unit="query", file=out, clock=clock) as bar:
        for _ in range(9):
            clock.now += 100.0
            bar.update(1)
    lines = out.lines()
    assert len(lines) == 1 + 9 + 1 and lines[-1].startswith("localize: stopped at 9/10 query"), lines


def test_log_progress_disabled_prints_nothing():
    from loc_pipeline.runtime.progress import LogProgress
    out = Captured()
    for _ in LogProgress([1, 2, 3], disable=True, file=out):
        pass
    assert out == []


def test_progress_is_tqdm_in_a_terminal_and_lines_elsewhere():
    import tqdm as tqdm_mod
    from loc_pipeline.runtime.progress import LogProgress, tqdm

    class Terminal(Captured):
        def isatty(self):
            return True

    bar = tqdm(range(3), desc="t", file=Terminal())
    assert isinstance(bar, tqdm_mod.tqdm)
    bar.close()
    assert isinstance(tqdm(range(3), desc="t", file=Captured()), LogProgress)


def test_stage_logs_read_well_when_piped(tmp_path, capsys):
    """A real stage (extract) run with a non-terminal stderr writes a handful of whole lines."""
    import cv2
    from loc_pipeline import config as config_mod, extract
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"im{i}.png"), (rng.random((64, 80)) * 255).astype(np.uint8))
    conf = dict(config_mod.load(None, [], None)["extract"])
    conf.pop("backend")
    extract.main(conf, tmp_path, tmp_path / "f.h5", [f"im{i}.png" for i in range(3)])
    err = capsys.readouterr().err
    assert "\r" not in err
    assert any(line.startswith("extract") and "start, 3 img" in line for line in err.splitlines()), err
    assert any("done, 3 img" in line for line in err.splitlines()), err
