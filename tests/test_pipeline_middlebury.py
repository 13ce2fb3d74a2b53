"""Integration: the real stages on Middlebury templeSparseRing (scene-scaled thresholds)."""
import json

from conftest import shared_path

from loc_pipeline import localize


def test_middlebury_three_folds(tmp_path):
    data = shared_path("data", "middlebury", "templeSparseRing")
    assert localize.main(["--dataset", "middlebury", "--data-dir", str(data), "--outputs", str(tmp_path), "--no-report"]) == 0
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["evaluation"]["thresholds"][0] == [0.01, 2.0]
    pooled = manifest["evaluation"]["summary"]["pooled"]["day"]
    assert pooled["num_queries"] == 16
    assert pooled["recall"][0] >= 60.0, pooled
