"""Integration: the real stages on Middlebury templeSparseRing (scene-scaled thresholds).

The localization of the 16 images in 3 folds takes seconds to tens of seconds (``slow``: make test-full); the folds
and the thresholds they are scored at are checked in make test."""
import json

import pytest

from conftest import shared_path

from loc_pipeline import config, evaluate, localize
from loc_pipeline.datasets import middlebury


def test_middlebury_folds_are_scored_at_scene_scaled_thresholds(tmp_path):
    data = shared_path("data", "middlebury", "templeSparseRing")
    splits = middlebury.prepare(data, tmp_path)
    assert [s.name for s in splits] == [f"templeSparseRing/fold{i}" for i in range(3)]
    assert sum(len(s.queries) for s in splits) == 16
    for split in splits:
        assert not {q for q, _ in split.queries} & set(split.db_names) and split.gt is not None
        assert (split.reference_model / "images.bin").exists() or (split.reference_model / "images.txt").exists()
        thresholds = evaluate.resolve_thresholds(config.load()["evaluation"]["thresholds"], split.thresholds)
        assert [list(t) for t in thresholds][0] == [0.01, 2.0]


@pytest.mark.slow
def test_middlebury_three_folds(tmp_path):
    data = shared_path("data", "middlebury", "templeSparseRing")
    assert localize.main(["--dataset", "middlebury", "--data-dir", str(data), "--outputs", str(tmp_path), "--no-report"]) == 0
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["evaluation"]["thresholds"][0] == [0.01, 2.0]
    pooled = manifest["evaluation"]["summary"]["pooled"]["day"]
    assert pooled["num_queries"] == 16
    assert pooled["recall"][0] >= 60.0, pooled
