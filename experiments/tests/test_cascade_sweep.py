"""The cascade sweep: its row at a threshold is the evaluator's row of the cascaded preset, pair for pair."""
from __future__ import annotations

import numpy as np

from loc_pipeline import dump as tdump
from matchers.training import data as tdata
from matchers.training import evaluate as tev
from matchers.training.intervals import pose_scores

from experiments import cascade_sweep


def test_a_threshold_row_is_the_evaluators_cascaded_row(tmp_path, capsys):
    path = tmp_path / "pairs.h5"
    tdata.write_pairs(path, tdump.geometric_pairs(8, np.random.default_rng(3), n_corr=256))
    pairs = tdata.read_pairs(path)
    rows = {r["method"]: r for r in cascade_sweep.sweep("oanet-paper", pairs, [5, 10 ** 6], "prosac", 2, {})}
    cascaded = tev.evaluate_model(tev.pruner("oanet-paper", sets={"cascade_inliers": 5}), "oanet", pairs,
                                  estimator="prosac", draws=2)
    np.testing.assert_array_equal(rows["oanet-paper, cascade_inliers=5"]["scores"], pose_scores(cascaded))
    assert rows["oanet-paper, cascade_inliers=5"]["network"] == np.mean([r["network"] for r in cascaded])
    never = rows[f"oanet-paper, cascade_inliers={10 ** 6}"]
    np.testing.assert_array_equal(never["scores"], rows["oanet-paper"]["scores"])
    assert never["network"] == 1.0 and never["vs_own"]["mean"] == 0.0
    assert cascade_sweep.main(["--model", "oanet-paper", "--data", str(path), "--thresholds", "5", "--draws", "1",
                               "--threads", "1"]) == 0
    assert "| oanet-paper, cascade_inliers=5 |" in capsys.readouterr().out
