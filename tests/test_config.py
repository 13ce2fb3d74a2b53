"""Strict configuration: unknown keys, wrong types, out-of-range values are refused by name; matcher presets;
config files that extend others; keys removed from the config."""
from pathlib import Path

import pytest

import matchers
from loc_pipeline import config
from matchers.base import ConfigError
from matchers.pruner import PAPER_PROTOCOL

AACHEN = Path(__file__).resolve().parents[1] / "configs" / "aachen"


def test_set_override_and_matcher_preset():
    conf = config.load(None, ["matcher.ratio_threshold=0.9", "extract.max_keypoints=1024"])
    assert conf["matcher"]["ratio_threshold"] == 0.9 and conf["extract"]["max_keypoints"] == 1024
    conf = config.load(None, ["matcher.ratio_threshold=0.7"], matcher="NN-mutual")
    assert conf["matcher"]["ratio_threshold"] == 0.7, "--set overrides a key of the preset"


def test_matcher_nearest_neighbor_is_the_default_nn_ratio():
    default = config.load()["matcher"]
    assert default == {"name": "nearest_neighbor", "ratio_threshold": 0.8, "distance_threshold": None,
                       "do_mutual_check": True}
    assert config.load(None, [], matcher="nearest_neighbor")["matcher"] == default
    assert config.load(None, [], matcher="NN-ratio")["matcher"] == default
    mutual = config.load(None, [], matcher="NN-mutual")["matcher"]
    assert mutual == {**default, "ratio_threshold": None}


@pytest.mark.parametrize("name", ["lecot", "oanet", "cne"])
def test_pruner_presets_are_wide_ratio_and_paper_protocols(name):
    """As hloc's presets differ from its models' default_conf, ``--matcher lecot`` is the wide candidates with the
    post-step (for LeCoT in its fitted order), while ``{name: lecot}`` alone (the registry's default_conf) and
    ``lecot-ratio`` prune the NN-ratio matches."""
    default = {"name": name, **matchers.get(name).default_conf}
    assert default["ratio_threshold"] == 0.8 and default["do_mutual_check"] and default["small_input"] == "nn"
    assert config.load(None, [], matcher=f"{name}-ratio")["matcher"] == default
    wide = {**default, "ratio_threshold": 0.95, "do_mutual_check": False, "ransac": "prosac", "min_matches": 0,
            **({"prosac_order": "fitted"} if name == "lecot" else {})}
    assert config.load(None, [], matcher=name)["matcher"] == wide
    assert config.load(None, [], matcher=f"{name}-wide")["matcher"] == wide
    paper = config.load(None, [], matcher=f"{name}-paper")["matcher"]
    expected = {**default, **PAPER_PROTOCOL, **({"decision": "residual"} if name == "lecot" else {})}
    assert paper == expected
    assert paper["ratio_threshold"] is None and paper["do_mutual_check"] is False and paper["small_input"] == "none"


def test_every_registered_matcher_has_a_preset_and_presets_are_copies():
    not_matchers = {"candidates", "protocol"}
    names = set(config.MATCHER_CONFS) | set(config.MATCHER_ALIASES)
    assert set(matchers.available()) - not_matchers <= names
    for preset in config.MATCHER_CONFS:
        assert config.validate({"matcher": config.matcher_conf(preset)})["matcher"]["name"] in matchers.available()
    config.matcher_conf("lecot")["decision"] = "logit"
    assert config.MATCHER_CONFS["lecot"]["decision"] == "residual_or_logit"


def test_unknown_preset_is_refused_listing_the_presets():
    with pytest.raises(ConfigError, match="unknown matcher preset 'nn-ratio'") as err:
        config.load(None, [], matcher="nn-ratio")
    for preset in config.MATCHER_CONFS:
        assert preset in str(err.value)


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

PRUNER = {"weights": "bundled", "ratio_threshold": 0.8, "do_mutual_check": True, "small_input": "nn", "ransac": None}
PAPER = {"weights": "bundled", "ratio_threshold": None, "do_mutual_check": False, "small_input": "none",
         "ransac": None}
WIDE = {**PRUNER, "ratio_threshold": 0.95, "do_mutual_check": False, "ransac": "prosac", "min_matches": 0}
MATCHER = {
    "sift_nn-ratio.yaml": ("NN-ratio", {"name": "nearest_neighbor", "ratio_threshold": 0.8, "do_mutual_check": True}),
    "sift_nn-mutual.yaml": ("NN-mutual", {"name": "nearest_neighbor", "ratio_threshold": None,
                                          "do_mutual_check": True}),
    "sift_lecot.yaml": ("lecot", {"name": "lecot", **WIDE, "decision": "residual_or_logit", "inlier_threshold": 1e-4,
                                  "prosac_order": "fitted"}),
    "sift_lecot_wide.yaml": ("lecot-wide", {"name": "lecot", **WIDE, "decision": "residual_or_logit",
                                            "inlier_threshold": 1e-4, "prosac_order": "fitted"}),
    "sift_lecot_ratio.yaml": ("lecot-ratio", {"name": "lecot", **PRUNER, "decision": "residual_or_logit",
                                              "inlier_threshold": 1e-4}),
    "sift_lecot_paper.yaml": ("lecot-paper", {"name": "lecot", **PAPER, "decision": "residual",
                                              "inlier_threshold": 1e-4}),
    "sift_oanet.yaml": ("oanet", {"name": "oanet", **WIDE, "inlier_threshold": 0.0}),
    "sift_cne.yaml": ("cne", {"name": "cne", **WIDE, "inlier_threshold": None}),
}
"""Each Aachen config's matcher section as it was written before, and the preset it equals."""


@pytest.mark.parametrize("name", sorted(MATCHER))
def test_aachen_configs_resolve_as_before(name):
    preset, section = MATCHER[name]
    conf = config.load(AACHEN / name)
    assert conf == config.validate({**BASE, "matcher": section})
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
        matchers.get(preset)({key: "abc", "weights": "random"})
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
