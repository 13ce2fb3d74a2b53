"""The adaptation pool: a map's rows are the evaluator's rows of the weights its adapt.json names."""
from __future__ import annotations

import json
import shutil

import numpy as np

from loc_pipeline import dump as tdump
from matchers.training import data as tdata
from matchers.training import evaluate as tev
from matchers.training.intervals import pose_scores

from experiments import adapt_pool


def write_map(root, seed, kept, control=False):
    root.mkdir()
    tdata.write_pairs(root / "map-val.h5", tdump.geometric_pairs(6, np.random.default_rng(seed), n_corr=256))
    original = tev.pruner("oanet-paper").weights_path
    shutil.copy(original, root / "oanet_adapted.pth")
    report = {"preset": "oanet-paper", "original_weights": str(original), "map_dir": str(root), "kept": kept,
              "matcher": {"name": "oanet", "weights": str(root / "oanet_adapted.pth")}}
    if control:
        shutil.copy(original, root / "oanet_control.pth")
        report["control"] = {"kept": "adapted"}
    (root / "adapt.json").write_text(json.dumps(report))
    return root


def test_maps_are_scored_with_their_weights_and_pooled(tmp_path, capsys):
    one, two = write_map(tmp_path / "one", 1, "adapted", control=True), write_map(tmp_path / "two", 2, "original")
    assert adapt_pool.map_weights(two / "adapt.json", json.loads((two / "adapt.json").read_text()))["adapted"] \
        == adapt_pool.map_weights(two / "adapt.json", json.loads((two / "adapt.json").read_text()))["original"]
    scores = adapt_pool.score_map(one / "adapt.json", "prosac", 2)
    rows = tev.evaluate_model(tev.pruner("oanet-paper", weights=one / "oanet_adapted.pth"), "oanet",
                              tdata.read_pairs(one / "map-val.h5"), estimator="prosac", draws=2)
    np.testing.assert_array_equal(scores["adapted"], pose_scores(rows))
    assert set(scores) == {"original", "adapted", "control", adapt_pool.NN_RATIO} and len(scores["original"]) == 6
    assert adapt_pool.main([str(tmp_path), "--draws", "2", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert f"| {one} | 6 |" in out and "12 items, reference NN-ratio(0.8, mutual)" in out and "2 maps" in out
    assert "maps with a control (1)" in out and "6 items, reference control" in out
