"""bench_amp runs end to end on a tiny dump (or says the CPU has no bf16 units)."""
import numpy as np

from loc_pipeline.bench import amp as bench_amp
from matchers.training import data as tdata
from loc_pipeline import dump as tdump


def test_bench_amp_prints_timings_and_agreement(tmp_path, capsys):
    path = tmp_path / "tiny.h5"
    tdata.write_pairs(path, tdump.geometric_pairs(2, np.random.default_rng(0), n_corr=128))
    assert bench_amp.main(["--data", str(path), "--n", "128", "--every", "1", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert "no bf16 units" in out or ("bf16 autocast" in out and "decisions agree on" in out), out
