"""Strict configuration: unknown keys, wrong types, out-of-range values are refused by name."""
import pytest

from loc_pipeline import config
from matchers.base import ConfigError


def test_set_override_and_matcher_reset():
    conf = config.load(None, ["matcher.ratio_threshold=0.9", "extract.max_keypoints=1024"])
    assert conf["matcher"]["ratio_threshold"] == 0.9 and conf["extract"]["max_keypoints"] == 1024
    conf = config.load(None, [], matcher="nearest_neighbor")
    assert conf["matcher"]["ratio_threshold"] is None


@pytest.mark.parametrize("override,message", [
    ("extract.max_kp=3", "extract.max_kp"), ("extract.max_keypoints=abc", "extract.max_keypoints"),
    ("extract.max_keypoints=-5", "must be > 0"), ("matcher.foo=1", "matcher.*foo"),
    ("pairs.db.method=magic", "pairs.db.method"), ("evaluation.thresholds=[1, 2]", "evaluation.thresholds"),
    ("novel=1", "novel")])
def test_bad_values_name_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        config.load(None, [override])


def test_yaml_file_unknown_key(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("extract:\n  max_keypoint: 10\n")
    with pytest.raises(ConfigError, match="max_keypoint"):
        config.load(path)


def test_shipped_configs_are_valid():
    from pathlib import Path
    root = Path(__file__).resolve().parents[1] / "configs"
    paths = sorted(root.rglob("*.yaml"))
    assert {p.name for p in paths} >= {"sift_nn-ratio.yaml", "sift_nn-mutual.yaml", "sift_lecot.yaml",
                                       "sift_oanet.yaml", "sift_cne.yaml", "sift_lecot_paper.yaml"}
    for path in paths:
        conf = config.load(path)
        assert conf["dataset"] == "aachen" and conf["extract"]["max_keypoints"] == 4096
