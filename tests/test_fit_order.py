"""LeCoT's fitted PROSAC order: its features, the weights file that carries it, the fit and the tool end to end."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import matchers
from loc_pipeline import dump as tdump
from matchers.base import ConfigError
from matchers.lecot import ORDER_FEATURES, order_features
from matchers.nets import LeCoTNet
from matchers.nets._checkpoint import read_meta
from matchers.training import data as tdata
from matchers.training import evaluate as tev
from matchers.training import fit_order

SIDE = ["ratio", "mutual"]


@pytest.fixture(scope="module")
def tiny_dump(tmp_path_factory):
    path = tmp_path_factory.mktemp("dump") / "tiny.h5"
    tdata.write_pairs(path, tdump.geometric_pairs(6, np.random.default_rng(5), n_corr=256))
    return path


def weights_file(path, order_weights=None):
    torch.manual_seed(0)
    meta = {"side": SIDE, **({"order_weights": order_weights} if order_weights else {})}
    torch.save({"state_dict": LeCoTNet(side_channels=2).state_dict(), "meta": meta}, path)
    return path


def test_order_features_are_the_log_residual_ratio_logit_and_side_quantities():
    logits = torch.tensor([[-1.0, 0.5, 2.0]])
    residuals = torch.tensor([[1e-4, 1e-6, 0.0]])
    quantities = {"ratio": torch.tensor([[0.9, 0.5, 0.7]]), "mutual": torch.tensor([[0.0, 1.0, 1.0]])}
    f = order_features({"logits": [logits, logits], "residuals": residuals}, quantities, 1e-4, 0.5)
    torch.testing.assert_close(f["log_residual"], torch.tensor([[0.0, math.log(100.0), 20.0]]))
    torch.testing.assert_close(f["logit"], logits - 0.5)
    torch.testing.assert_close(f["ratio"], quantities["ratio"])
    torch.testing.assert_close(f["mutual"], quantities["mutual"])
    assert set(f) == set(ORDER_FEATURES)


def test_fitted_order_is_the_recorded_linear_score_and_keeps_the_decision(tmp_path):
    """``prosac_order: fitted`` ranks by the weights file's ``meta.order_weights``; what LeCoT keeps and the
    confidence it writes are the default order's."""
    w = {"log_residual": 0.5, "logit": 1.5, "ratio": -2.0, "mutual": 0.25}
    path = weights_file(tmp_path / "fitted.pth", w)
    logits = torch.tensor([[-3.0, -0.2, 0.4, 0.9, 1.1, 2.5]])
    residuals = torch.tensor([[1e-6, 5e-5, 2e-4, 1e-3, 1e-5, 3e-4]])
    quantities = {"ratio": torch.rand(1, 6), "mutual": (torch.rand(1, 6) > 0.5).float()}
    out = {"logits": [logits, logits], "residuals": residuals}
    fitted = matchers.get("lecot")({"weights": str(path), "prosac_order": "fitted"})
    default = matchers.get("lecot")({"weights": str(path), "prosac_order": "decision"})
    keep, confidence = fitted.decide(out)
    assert all((a == b).all() for a, b in zip((keep, confidence), default.decide(out)))
    f = order_features(out, quantities, 1e-4)
    expected = sum(w[k] * f[k] for k in ORDER_FEATURES)
    torch.testing.assert_close(fitted.order(out, confidence, quantities), expected)


def test_fitted_order_without_recorded_weights_names_the_file_and_the_tool(tmp_path):
    path = weights_file(tmp_path / "plain.pth")
    with pytest.raises(ConfigError, match="fit_order") as err:
        matchers.get("lecot")({"weights": str(path), "prosac_order": "fitted"})
    assert str(path) in str(err.value) and "order_weights" in str(err.value)
    with pytest.raises(ConfigError, match="fitted.*random"):
        matchers.get("lecot")({"weights": "random", "prosac_order": "fitted"})


def test_fit_logistic_recovers_a_known_direction():
    """Labels drawn from a logistic model: the fitted coefficients on the raw features point the same way."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40000, 3)) * np.array([1.0, 5.0, 0.2])
    true = np.array([1.0, -0.3, 4.0])
    y = rng.uniform(size=len(x)) < 1 / (1 + np.exp(-(x @ true - 0.5)))
    coef, loss = fit_order.fit_logistic(x, y, np.ones(len(x)))
    np.testing.assert_allclose(coef, true, rtol=0.1)
    assert 0 < loss < math.log(2)


def test_fit_order_writes_weights_the_matcher_and_the_evaluator_use(tiny_dump, tmp_path, capsys):
    """The tool end to end on a dump: a copy of the weights file with ``order_weights`` and what it was fitted on,
    the same state dict, and ``evaluate --set prosac_order=fitted`` ranking by it."""
    src = weights_file(tmp_path / "src.pth")
    out = tmp_path / "fitted.pth"
    assert fit_order.main(["--weights", str(src), "--data", str(tiny_dump), "--out", str(out), "--no-progress"]) == 0
    printed = json.loads(capsys.readouterr().out)
    meta = read_meta(out)
    assert sorted(meta["order_weights"]) == sorted(ORDER_FEATURES)
    assert meta["order_weights"] == printed["order_weights"] and meta["side"] == SIDE
    assert meta["order_fit"]["data"] == [tiny_dump.name] and meta["order_fit"]["pairs"] == 6
    a, b = torch.load(src, weights_only=True)["state_dict"], torch.load(out, weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    matcher = tev.pruner("lecot", out, "wide", "residual_or_logit", sets={"prosac_order": "fitted"})
    assert matcher.order_weights == meta["order_weights"]
    assert tev.main(["--model", "lecot:residual_or_logit", "--weights", str(out), "--data", str(tiny_dump),
                     "--candidates", "nn", "--no-baselines", "--estimator", "prosac", "--set", "prosac_order=fitted",
                     "--max-pairs", "2", "--threads", "1"]) == 0
    assert "[prosac_order=fitted]" in capsys.readouterr().out


def test_fitted_order_gets_the_ratio_and_mutual_flag_without_side_channels(tmp_path):
    """A network without side channels still ranks by the candidates' real ratio and mutual flag, and the features
    refuse to stand in zeros for them."""
    from matchers.candidates import nearest_neighbors
    path = tmp_path / "plain_side.pth"
    torch.save({"state_dict": LeCoTNet(side_channels=0).state_dict(),
                "meta": {"order_weights": dict.fromkeys(ORDER_FEATURES, 1.0)}}, path)
    model = matchers.get("lecot")({"weights": str(path), "prosac_order": "fitted"})
    assert model.side == ()
    d0, d1 = torch.randn(1, 128, 40), torch.randn(1, 128, 50)
    cands = nearest_neighbors(torch.nn.functional.normalize(d0, dim=1), torch.nn.functional.normalize(d1, dim=1))
    quantities = model.quantities({}, cands)
    torch.testing.assert_close(quantities["ratio"], cands.ratio0.float())
    torch.testing.assert_close(quantities["mutual"], cands.mutual.float())
    out = {"logits": [torch.zeros(1, 3), torch.zeros(1, 3)], "residuals": torch.ones(1, 3)}
    with pytest.raises(ValueError, match="ratio and mutual"):
        order_features(out, {}, 1e-4)


def test_the_lecot_preset_ranks_by_the_order_its_bundled_file_records():
    from loc_pipeline import config
    conf = config.load(None, [], matcher="lecot")["matcher"]
    model = matchers.get("lecot")(conf)
    recorded = read_meta(model.weights_path)["order_weights"]
    assert conf["prosac_order"] == "fitted" and model.order_weights == recorded
    assert recorded["ratio"] < 0, "a distinctive match (low ratio) comes first"
