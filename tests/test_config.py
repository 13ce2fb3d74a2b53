"""Strict configuration: unknown keys, wrong types, out-of-range values are refused by name; config files that
extend others; keys removed from the config. The presets themselves: tests/test_presets.py."""
from pathlib import Path

import pytest

import matchers
from loc_pipeline import config
from matchers.base import ConfigError
from test_presets import RESOLVED

AACHEN = Path(__file__).resolve().parents[1] / "configs" / "aachen"


def test_set_override_and_matcher_preset():
    conf = config.load(None, ["matcher.ratio_threshold=0.9", "extract.max_keypoints=1024"])
    assert conf["matcher"]["ratio_threshold"] == 0.9 and conf["extract"]["max_keypoints"] == 1024
    conf = config.load(None, ["matcher.ratio_threshold=0.7"], matcher="NN-mutual")
    assert conf["matcher"]["ratio_threshold"] == 0.7, "--set overrides a key of the preset"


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


def test_extends_merges_the_base_under_the_file(tmp_path):
    (tmp_path / "shared").mkdir()
    (tmp_path / "shared" / "base.yaml").write_text(
        "dataset: strecha\nextract:\n  max_keypoints: 1024\n  resize_max: 800\nmatcher:\n  name: lecot\n")
    (tmp_path / "mid.yaml").write_text("extends: shared/base.yaml\nextract:\n  resize_max: 640\n")
    (tmp_path / "top.yaml").write_text("extends: mid.yaml\nmatcher:\n  name: nearest_neighbor\n")
    mid = config.load(tmp_path / "mid.yaml")
    assert mid["dataset"] == "strecha" and mid["extract"]["max_keypoints"] == 1024
    assert mid["extract"]["resize_max"] == 640 and mid["matcher"]["name"] == "lecot"
    top = config.load(tmp_path / "top.yaml", ["extract.max_keypoints=512"])
    assert top["extract"]["resize_max"] == 640 and top["extract"]["max_keypoints"] == 512
    assert top["matcher"] == {"name": "nearest_neighbor", "ratio_threshold": None, "distance_threshold": None,
                              "do_mutual_check": True}, "a file's matcher section replaces the inherited one"


def test_extends_refuses_cycles_missing_bases_and_bad_keys(tmp_path):
    (tmp_path / "a.yaml").write_text("extends: b.yaml\n")
    (tmp_path / "b.yaml").write_text("extends: a.yaml\n")
    with pytest.raises(ConfigError, match="cycle.*a.yaml.*b.yaml.*a.yaml"):
        config.load(tmp_path / "a.yaml")
    (tmp_path / "self.yaml").write_text("extends: ./self.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        config.load(tmp_path / "self.yaml")
    (tmp_path / "orphan.yaml").write_text("extends: gone/base.yaml\n")
    with pytest.raises(ConfigError, match="orphan.yaml: extends 'gone/base.yaml'.*no such file"):
        config.load(tmp_path / "orphan.yaml")
    (tmp_path / "list.yaml").write_text("extends: [a.yaml]\n")
    with pytest.raises(ConfigError, match="list.yaml: 'extends' must be the path"):
        config.load(tmp_path / "list.yaml")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "typo.yaml").write_text("extends: ../typo_base.yaml\n")
    (tmp_path / "typo_base.yaml").write_text("pairs:\n  db:\n    num_matchd: 5\n")
    with pytest.raises(ConfigError, match="typo_base.yaml: pairs.db.num_matchd"):
        config.load(tmp_path / "sub" / "typo.yaml")


BASE = {"dataset": "aachen",
        "extract": {"max_keypoints": 4096, "resize_max": 1600, "rootsift": True, "descriptor_dtype": "float16"},
        "pairs": {"db": {"method": "covisibility", "num_matched": 20}, "loc": {"method": "auto", "num_matched": 50}},
        "triangulation": {"max_epipolar_error": 4.0},
        "localization": {"ransac_max_error": 12.0, "covisibility_clustering": False},
        "evaluation": {"thresholds": "aachen"}}
"""The sections every Aachen config held before they shared configs/aachen/base.yaml."""

MATCHER = {"sift_nn-ratio.yaml": "NN-ratio", "sift_nn-mutual.yaml": "NN-mutual", "sift_lecot.yaml": "lecot",
           "sift_lecot_ratio.yaml": "lecot-ratio", "sift_lecot_paper.yaml": "lecot-paper", "sift_oanet.yaml": "oanet",
           "sift_cne.yaml": "cne", "sift_adalam.yaml": "AdaLAM"}
"""Each Aachen config and the preset its matcher section is."""


@pytest.mark.parametrize("name", sorted(MATCHER))
def test_aachen_configs_resolve_to_their_preset(name):
    preset = MATCHER[name]
    conf = config.load(AACHEN / name)
    assert conf == config.validate({**BASE, "matcher": RESOLVED[preset][0]})
    assert conf == config.load(AACHEN / "base.yaml", [], matcher=preset)
    assert conf["extract"]["descriptor_dtype"] == "float16" and conf["pairs"]["db"]["method"] == "covisibility"
    assert conf["localization"]["ransac_max_error"] == 12.0 and conf["evaluation"]["thresholds"] == "aachen"


def test_shipped_configs_are_valid():
    root = AACHEN.parent
    paths = sorted(root.rglob("*.yaml"))
    assert {p.name for p in paths} >= {"base.yaml", *MATCHER}
    for path in paths:
        conf = config.load(path)
        assert conf["dataset"] == "aachen" and conf["extract"]["max_keypoints"] == 4096
    assert config.load(AACHEN / "base.yaml") == config.load(AACHEN / "sift_nn-ratio.yaml")


def test_removed_keys_at_their_former_default_load_others_are_refused(tmp_path):
    old = config.load()
    for dotted, (default, _) in config.REMOVED.items():
        section, key = dotted.split(".")
        old[section][key] = default
    assert "dense" in old["retrieval"] and "pca_whitening" in old["retrieval"]
    assert config.validate(old) == config.load(), "an older manifest's resolved config still loads"
    assert config.load(None, ["retrieval.pca_dim=256", "retrieval.dense=false"]) == config.load()
    with pytest.raises(ConfigError, match="'retrieval.dense' was removed.*docs/results.md"):
        config.load(None, ["retrieval.dense=true"])
    path = tmp_path / "old.yaml"
    path.write_text("retrieval:\n  vocabulary_size: 32\n  pca_whitening: true\n")
    with pytest.raises(ConfigError, match="old.yaml: config key 'retrieval.pca_whitening' was removed"):
        config.load(path)
    path.write_text("retrieval:\n  vocabulary_size: 32\n  pca_whitening: false\n")
    assert config.load(path)["retrieval"]["vocabulary_size"] == 32


@pytest.mark.parametrize("preset,key", [("lecot", "logit_threshold"), ("oanet", "inlier_threshold"),
                                        ("cne", "ransac_threshold")])
def test_a_matcher_number_given_as_text_is_refused_by_name(preset, key):
    with pytest.raises(ConfigError, match=f"'matcher.{key}' must be a number, got 'abc'"):
        config.load(None, [f"matcher.{key}=abc"], matcher=preset)
    with pytest.raises(ConfigError, match=f"'{preset}.{key}' must be a number"):
        matchers.get(preset)({key: "abc", "weights": "random", "ransac": None})
    assert config.load(None, ["matcher.ratio_threshold=null"], matcher=preset)["matcher"]["ratio_threshold"] is None


@pytest.mark.parametrize("preset,key,bad,kind", [("lecot", "amp", "sometimes", "true or false"),
                                                 ("NN-ratio", "do_mutual_check", 1, "true or false"),
                                                 ("oanet", "small_input", 3, "text"),
                                                 ("lecot", "min_matches", "many", "a number"),
                                                 ("AdaLAM", "refit", "never", "true or false")])
def test_a_matcher_value_of_another_kind_than_its_default_is_refused_by_name(preset, key, bad, kind):
    """Booleans, numbers and text are checked against the default's kind where the config is read, so a string
    given for a switch does not silently turn it on."""
    with pytest.raises(ConfigError, match=f"'matcher.{key}' must be {kind}, got {bad!r}"):
        config.load(None, [f"matcher.{key}={bad}"], matcher=preset)
