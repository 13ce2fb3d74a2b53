"""The cut sweep: one network pass decided under several cuts gives the evaluator's rows, cut for cut."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from loc_pipeline import dump as tdump
from matchers.training import data as tdata
from matchers.training import evaluate as tev

from experiments import cut_sweep


@pytest.fixture(scope="module")
def tiny_dump(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("dump") / "tiny.h5"
    tdata.write_pairs(path, tdump.geometric_pairs(8, np.random.default_rng(3), n_corr=256))
    return path


def test_cut_sweep_rows_are_the_evaluators_at_each_cut(tiny_dump, capsys):
    """One network pass decided under several cuts gives, cut for cut, the rows ``evaluate --model lecot:logit@CUT``
    prints after a pass of its own."""
    args = ["--data", str(tiny_dump), "--max-pairs", "3", "--threads", "1"]
    assert tev.main(["--model", "lecot-paper:logit@-0.5", "lecot-paper:logit@0.5", "--no-baselines", *args]) == 0
    rows = [r.split("|") for r in capsys.readouterr().out.splitlines() if r.startswith("| lecot")]
    assert cut_sweep.main(["--model", "lecot-paper:logit", "--cuts", "-0.5", "0.5", "--draws", "1", *args]) == 0
    swept = [r.split("|") for r in capsys.readouterr().out.splitlines() if r.startswith("| -0.5") or
             r.startswith("| 0.5")]
    assert len(rows) == len(swept) == 2
    for ev_row, sw_row in zip(rows, swept):
        assert [ev_row[2], ev_row[3], ev_row[5]] == [sw_row[2], sw_row[3], sw_row[8]]  # precision, recall, mAP5°
    assert float(swept[0][4]) >= float(swept[1][4])  # a lower cut keeps at least as many
    with pytest.raises(SystemExit):
        cut_sweep.main(["--model", "lecot-paper", "--cuts", "0", *args])
    assert "residual rule" in capsys.readouterr().err
    assert tev.main(["--model", *args]) == 0
    baseline = next(r.split("|") for r in capsys.readouterr().out.splitlines() if r.startswith("| NN-ratio(0.8) +"))
    assert cut_sweep.main(["--model", "NN-ratio", "--no-mutual", "--cuts", "0.8", "--draws", "1", *args]) == 0
    out = capsys.readouterr().out
    assert "| NN-ratio, ratio threshold |" in out
    row = next(r.split("|") for r in out.splitlines() if r.startswith("| 0.8 |"))
    assert [baseline[2], baseline[3], baseline[5]] == [row[2], row[3], row[8]]
    assert tev.main(["--model", "lecot-paper:logit@0.5", "--no-baselines", "--estimator", "prosac", *args]) == 0
    prosac = next(r.split("|") for r in capsys.readouterr().out.splitlines() if r.startswith("| lecot"))
    assert cut_sweep.main(["--model", "lecot-paper:logit", "--cuts", "0.5", "--draws", "1", "--estimator", "prosac",
                           *args]) == 0
    out = capsys.readouterr().out
    assert "mAP5° PROSAC, mean ± sd" in out
    assert prosac[5] == next(r.split("|") for r in out.splitlines() if r.startswith("| 0.5 |"))[8]


def test_cut_sweep_sets_a_conf_value_as_evaluate_does(tiny_dump, capsys):
    """``--set prosac_order=…`` reaches the matcher as in the evaluator (their PROSAC rows agree) and names the row."""
    args = ["--data", str(tiny_dump), "--max-pairs", "3", "--threads", "1"]
    for order in ("decision", "mean"):
        assert tev.main(["--model", "lecot-paper:residual_or_logit", "--no-baselines", "--estimator", "prosac",
                         "--set", f"prosac_order={order}", *args]) == 0
        row = next(r.split("|") for r in capsys.readouterr().out.splitlines() if r.startswith("| lecot"))
        assert cut_sweep.main(["--model", "lecot-paper:residual_or_logit", "--cuts", "0", "--draws", "1",
                               "--estimator", "prosac", "--set", f"prosac_order={order}", *args]) == 0
        out = capsys.readouterr().out
        assert f"| lecot-paper:residual_or_logit [prosac_order={order}], cut |" in out
        swept = next(r.split("|") for r in out.splitlines() if r.startswith("| 0 |"))
        assert [row[2], row[3], row[5]] == [swept[2], swept[3], swept[8]]
