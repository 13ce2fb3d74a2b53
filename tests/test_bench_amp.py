"""loc_pipeline.bench.amp: LeCoT's paper-rule decisions in bf16 autocast against fp32, on a tiny dump."""
import re

import numpy as np
import pytest

from loc_pipeline import dump as tdump
from loc_pipeline.bench import amp as bench_amp
from matchers.training import data as tdata
from matchers.training.evaluate import load_model
from matchers.training.train import cpu_has_bf16


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("amp") / "tiny.h5"
    tdata.write_pairs(path, tdump.geometric_pairs(2, np.random.default_rng(0), n_corr=128))
    return path


def test_agreement_counts_every_candidate(tiny):
    """fp32 against fp32 agrees on all 2 × 128 candidates: the measure counts each candidate once."""
    pairs = tdata.read_pairs(tiny)
    assert bench_amp.agreement(load_model("lecot-paper").eval(), pairs, amp=(False, False)) == (256, 256, 0.0)


def test_without_bf16_units_the_bench_says_so(tiny, monkeypatch, capsys):
    monkeypatch.setattr(bench_amp, "cpu_has_bf16", lambda: False)
    assert bench_amp.main(["--data", str(tiny)]) == 0
    assert "no bf16 units" in capsys.readouterr().out


@pytest.mark.skipif(not cpu_has_bf16(), reason="no bf16 units on this CPU")
def test_bf16_decisions_mostly_agree_with_fp32(tiny, capsys):
    """bf16 moves a residual across the threshold for a minority of candidates (KITTI-2: 8 %, docs/benchmarks.md;
    this dump under emulated bf16: 11 %); 75 % agreement is the floor."""
    assert bench_amp.main(["--data", str(tiny), "--n", "128", "--every", "1", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"fp32 \d+ ms, bf16 autocast \d+ ms", out), out
    m = re.search(r"decisions agree on ([\d.]+) % of (\d+) candidates over (\d+) pairs of tiny\.h5; "
                  r"in the worst pair ([\d.]+) % differ", out)
    assert m, out
    share, total, pairs, worst = float(m[1]), int(m[2]), int(m[3]), float(m[4])
    assert (total, pairs) == (256, 2)
    assert share >= 100 - worst - 0.1, out
    assert share >= 75.0, out
