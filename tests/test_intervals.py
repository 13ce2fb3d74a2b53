"""Paired differences with bootstrap intervals (matchers.training.intervals), and the evaluator's rows with the
cascade and the cap, which it scores as the matcher decides."""
from __future__ import annotations

import numpy as np
import pytest

from loc_pipeline import dump as tdump
from matchers.training import data as tdata
from matchers.training import evaluate as tev
from matchers.training.intervals import interval_table, paired_interval, pose_scores


def test_a_paired_interval_is_of_the_mean_difference():
    rng = np.random.default_rng(0)
    a = rng.random(400)
    same = paired_interval(a, a)
    assert same == {"mean": 0.0, "lo": 0.0, "hi": 0.0, "items": 400, "excludes_zero": False}
    better = paired_interval(a + 0.05 + 0.01 * rng.standard_normal(400), a)
    assert better["excludes_zero"] and better["lo"] < 0.05 < better["hi"]
    noisy = paired_interval(a + 0.3 * rng.standard_normal(400), a)
    assert not noisy["excludes_zero"] and noisy["lo"] < 0 < noisy["hi"]
    with pytest.raises(ValueError, match="one length"):
        paired_interval(a, a[:-1])
    assert "| b | 100.00 | +50.00 |" in interval_table([("a", np.array([1.0, 0.0])), ("b", np.ones(2))], "a")


def test_pose_scores_average_a_pairs_draws():
    deg = np.deg2rad
    rows = [{"err_q_ransac": deg(1), "err_t_ransac": deg(2), "ransac_draws": [(deg(1), deg(9)), (deg(3), deg(4))]},
            {"err_q_ransac": deg(6), "err_t_ransac": deg(1)}]
    np.testing.assert_allclose(pose_scores(rows), [2 / 3, 0.0])
    np.testing.assert_allclose(pose_scores(rows, degrees=10), [1.0, 1.0])


@pytest.fixture(scope="module")
def dump(tmp_path_factory):
    path = tmp_path_factory.mktemp("intervals") / "pairs.h5"
    tdata.write_pairs(path, tdump.geometric_pairs(10, np.random.default_rng(3), n_corr=256))
    return path


def test_settled_pairs_are_scored_as_nn_ratio_and_the_cap_keeps_the_lowest_ratios(dump):
    pairs = tdata.read_pairs(dump)
    baseline = tev.evaluate_baseline(pairs, ratio=0.8, mutual=True)
    settled = tev.evaluate_model(tev.pruner("oanet-paper", sets={"cascade_inliers": 5}), "oanet", pairs)
    assert any(not r["network"] for r in settled)
    for row, ref in zip(settled, baseline):
        if not row["network"]:
            assert (row["err_q_ransac"], row["err_t_ransac"]) == (ref["err_q_ransac"], ref["err_t_ransac"])
    none = tev.evaluate_model(tev.pruner("oanet-paper", sets={"cascade_inliers": 10 ** 6}), "oanet", pairs)
    assert all(r["network"] for r in none)
    capped = tev.pruner("oanet-paper", sets={"max_candidates": 64})
    seen = []
    prune = capped.prune
    capped.prune = lambda xs, quantities=None: seen.append(xs.shape[2]) or prune(xs, quantities)
    tev.evaluate_model(capped, "oanet", pairs)
    assert seen == [64] * len(pairs)


def test_the_evaluator_compares_every_row_with_one(dump, capsys):
    args = ["--model", "oanet-paper", "--data", str(dump), "--threads", "1", "--set", "cascade_inliers=5"]
    assert tev.main([*args, "--compare", "NN-ratio(0.8, mutual)"]) == 0
    out = capsys.readouterr().out
    assert "| oanet-paper [cascade_inliers=5] (network on" in out and "95 % interval" in out
    assert tev.main([*args, "--compare", "no such row"]) == 2
    assert "--compare no such row: no such row" in capsys.readouterr().err
