"""Adaptation minutes: one fine-tune continued budget to budget, each budget's kept weights in the stage's layout."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from loc_pipeline import adapt as stage, config
from loc_pipeline import dump as tdump
from matchers.training import data as tdata
from matchers.training import evaluate as tev

from experiments import adapt_minutes, adapt_pool

QUICK = {"batch": 2, "num_corr": 256, "val_every": 1, "val_draws": 1, "max_val_pairs": 4}


def test_budgets_continue_one_fine_tune_and_write_poolable_reports(tmp_path):
    rng = np.random.default_rng(0)
    train, val = tmp_path / "train.h5", tmp_path / "val.h5"
    tdata.write_pairs(train, tdump.geometric_pairs(8, rng, n_corr=256))
    tdata.write_pairs(val, tdump.geometric_pairs(4, rng, n_corr=256))
    conf = {**config.ADAPT_CONF, **QUICK}
    original = Path(tev.pruner("oanet-paper").weights_path)
    a = stage.train_args("oanet-paper", "nn", [], original, train, val, tmp_path / "run", conf, 0.005)
    meta = stage.weights_meta(original, "oanet", "nn", [], {"from": original.name}, conf)
    records = adapt_minutes.run_budgets(a, [0.005, 0.01], -1.0, meta, tmp_path)  # every checkpoint beats -1
    assert [r["minutes"] for r in records] == [0.005, 0.01]
    assert 1 <= records[0]["iterations"] <= records[1]["iterations"]
    assert 0 < records[0]["train_s"] <= records[1]["train_s"]
    with open(tmp_path / "run" / "log.csv") as f:
        iterations = [int(row["iteration"]) for row in csv.DictReader(f)]
    assert iterations == sorted(iterations) and iterations[-1] == records[1]["iterations"]  # continued, not restarted
    base = {"preset": "oanet-paper", "original_weights": str(original), "map_dir": str(tmp_path),
            "matcher": {"name": "oanet"}, "scores": {"original": -1.0}}
    for r in records:
        assert r["kept"] == "adapted" and Path(r["weights"]).parent == Path(r["folder"])
        (Path(r["folder"]) / "adapt.json").write_text(json.dumps(adapt_minutes.budget_report(r, base)))
        assert adapt_minutes.written_record(Path(r["folder"])) == {k: r[k] for k in (
            "minutes", "train_s", "iterations", "kept", "score", "weights", "folder")}  # what --rescore reads back
    (tmp_path / "map-val.h5").write_bytes(val.read_bytes())
    pooled = adapt_pool.score_map(tmp_path / "budget-0.01" / "adapt.json", "prosac", 1)
    fixed, scored = adapt_minutes.score_budgets(records, "oanet-paper", "oanet", original, val, 1)
    np.testing.assert_array_equal(scored[0.01], pooled["adapted"])
    np.testing.assert_array_equal(fixed["original"], pooled["original"])
    table = adapt_minutes.budget_table(records, fixed, scored)
    assert "on 4 held-out pairs" in table and "| 0.005 |" in table and "| 0.01 |" in table


def test_budgets_must_ascend():
    with pytest.raises(SystemExit):
        adapt_minutes.parse_args(["--reference", "m", "--images", "i", "--features", "f", "--matcher", "lecot",
                                  "--budgets", "3", "1", "--workdir", "w"])


def test_pairs_are_thinned_evenly():
    assert adapt_pool.spread(list(range(10)), 4) == [0, 3, 6, 9] and adapt_pool.spread([1, 2], None) == [1, 2]
    with pytest.raises(SystemExit, match="--rescore: no"):
        adapt_minutes.written_record(Path("/nonexistent/budget-5"))


def test_a_stop_off_the_validation_grid_does_not_count_its_validation(tmp_path):
    log = tmp_path / "log.csv"
    log.write_text("iteration,elapsed_s\n10,20.0\n20,41.0\n25,60.5\n")
    assert adapt_minutes.training_seconds(log, 75.0, 20) == 60.5  # validated at 25 only because it stopped there
    log.write_text("iteration,elapsed_s\n10,20.0\n20,41.0\n")
    assert adapt_minutes.training_seconds(log, 62.0, 20) == 62.0  # the validation at 20 a continuous run does too
