"""The order sweep: its cues, its fitted orders, and its decision row as the evaluator scores it."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import matchers
from loc_pipeline import dump as tdump
from matchers.lecot import ORDER_FEATURES
from matchers.nets import LeCoTNet
from matchers.nets._checkpoint import read_meta
from matchers.training import data as tdata
from matchers.training import evaluate as tev
from matchers.training import metrics

from experiments import order_sweep


@pytest.fixture(scope="module")
def tiny_dump(tmp_path_factory):
    path = tmp_path_factory.mktemp("dump") / "tiny.h5"
    tdata.write_pairs(path, tdump.geometric_pairs(4, np.random.default_rng(7), n_corr=256))
    return path


@pytest.fixture(scope="module")
def fitted_weights(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("weights") / "lecot_fitted.pth"
    meta = {"side": ["ratio", "mutual"], "order_weights": {"log_residual": 0.3, "logit": 0.2, "ratio": -1.0,
                                                           "mutual": 0.4}}
    torch.save({"state_dict": LeCoTNet(side_channels=2).state_dict(), "meta": meta}, path)
    return path


def test_parse_order_names_the_unknown_cue_and_the_population():
    assert order_sweep.parse_order("logit+ratio", "oanet") == (("logit", "ratio"), False)
    assert order_sweep.parse_order("log_residual+dori@all", "lecot") == (("log_residual", "dori"), True)
    with pytest.raises(ValueError, match="log_residual"):
        order_sweep.parse_order("logit+log_residual", "oanet")
    with pytest.raises(ValueError, match="@kept"):
        order_sweep.parse_order("logit@kept", "cne")


def test_consistency_cues_are_distances_to_the_kept_sets_median_scale_and_circular_mean_orientation():
    """Orientation differences of 358° and 2° average to 0° on the circle (not 180°): the kept pair is 2° from it."""
    oanet = matchers.get("oanet")({"weights": "random", "inlier_threshold": 0.5})
    quantities = {"ratio": torch.tensor([0.5, 0.6, 0.9, 0.7]), "mutual": torch.tensor([1.0, 1.0, 0.0, 1.0]),
                  "log_scale": torch.tensor([0.1, 0.3, 2.0, -1.0]),
                  "ori_diff": torch.tensor([358.0, 2.0, 90.0, 180.0])}
    kept = np.array([True, True, False, False])
    out = {"logits": [torch.tensor([[1.0, 2.0, -1.0, 0.0]])]}
    cues = order_sweep.pair_cues("oanet", oanet, out, quantities, kept)
    np.testing.assert_allclose(cues["logit"], [0.5, 1.5, -1.5, -0.5])
    np.testing.assert_allclose(cues["dscale"], [0.1, 0.1, 1.8, 1.2], atol=1e-6)
    np.testing.assert_allclose(cues["dori"], np.deg2rad([2.0, 2.0, 90.0, 180.0]), atol=1e-5)


def test_lecot_cues_mark_the_survivors_of_each_halving():
    lecot = matchers.get("lecot")({"weights": "random", "prosac_order": "decision"})
    n = 8
    logits = [torch.arange(n, dtype=torch.float32)[None] + k for k in range(2)]
    logits += [torch.tensor([[10.0, 11.0, 12.0, 13.0]]), torch.tensor([[20.0, 21.0, 22.0, 23.0]]),
               torch.tensor([[30.0, 31.0]])]
    out = {"logits": logits, "residuals": torch.full((1, n), 1e-4),
           "indices": [torch.tensor([[7, 5, 3, 1]]), torch.tensor([[5, 1]])]}
    quantities = {"ratio": torch.rand(n), "mutual": torch.ones(n)}
    cues = order_sweep.pair_cues("lecot", lecot, out, quantities, np.ones(n, bool))
    assert set(ORDER_FEATURES) <= set(cues) and "dscale" not in cues
    assert cues["w1b"][7] == 20.0 and cues["w1b"][1] == 23.0 and cues["w1b"][0] == order_sweep.DROPPED
    assert cues["w2"][5] == 30.0 and cues["w2"][1] == 31.0 and cues["w2"][7] == order_sweep.DROPPED
    np.testing.assert_array_equal(cues["in1"], [0, 1, 0, 1, 0, 1, 0, 1])
    np.testing.assert_array_equal(cues["in2"], [0, 1, 0, 0, 0, 1, 0, 0])
    np.testing.assert_allclose(cues["log_residual"], 0.0, atol=1e-5)


def test_the_decision_row_is_the_evaluators_and_fitted_orders_need_the_cues_a_dump_has(tiny_dump, fitted_weights):
    """Scored in the matcher's own order, the sweep's kept sets give the evaluator's PROSAC draws to the digit (one
    process, the same calls); a fit on cues the dump lacks (no scales: format-3 groups absent) is refused."""
    matcher = tev.pruner("lecot", fitted_weights, "wide", "residual_or_logit")
    records = order_sweep.run_dump("lecot", matcher, tiny_dump, progress=False)
    assert any("cues" in r for r in records)
    mine = order_sweep.score(records, lambda r: r["pruned"].order[0].numpy(), draws=3)
    rows = tev.evaluate_model(matcher, "lecot", tdata.read_pairs(tiny_dump), candidates="wide", estimator="prosac",
                              draws=3)
    assert mine["mAP5_ransac_draws"] == metrics.summarize(rows)["mAP5_ransac_draws"]
    coef = order_sweep.fit(records, ("logit", "ratio"), every=True)
    assert coef.shape == (2,) and np.all(np.isfinite(coef))
    with pytest.raises(ValueError, match="scales and orientations"):
        order_sweep.fit(records, ("dscale",), every=False)


def test_main_prints_each_order_and_the_recorded_weights(tiny_dump, fitted_weights, capsys):
    assert order_sweep.main(["--model", "lecot", "--weights", str(fitted_weights), "--fit", str(tiny_dump),
                             "--data", str(tiny_dump), "--orders", "decision", "recorded", "logit+ratio@all",
                             "--draws", "2", "--max-pairs", "3", "--threads", "1", "--no-progress"]) == 0
    out = capsys.readouterr().out
    fitted = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert [f["order"] for f in fitted] == ["recorded", "logit+ratio@all"]
    assert fitted[0]["weights"] == read_meta(fitted_weights)["order_weights"]
    assert all(math.isfinite(v) for v in fitted[1]["weights"].values())
    assert "| decision |" in out and "| recorded |" in out and "| logit+ratio@all |" in out
    with pytest.raises(SystemExit):
        order_sweep.main(["--model", "oanet", "--data", str(tiny_dump), "--orders", "logit"])


def test_consistency_cues_of_a_pair_that_keeps_nothing_are_zero():
    oanet = matchers.get("oanet")({"weights": "random"})
    quantities = {"ratio": torch.rand(3), "mutual": torch.ones(3), "log_scale": torch.rand(3),
                  "ori_diff": torch.tensor([10.0, 20.0, 30.0])}
    cues = order_sweep.pair_cues("oanet", oanet, {"logits": [torch.zeros(1, 3)]}, quantities, np.zeros(3, bool))
    np.testing.assert_array_equal(cues["dscale"], 0.0)
    np.testing.assert_array_equal(cues["dori"], 0.0)
