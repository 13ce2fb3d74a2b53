"""One meaning per matcher name: the preset table, the registry's default_conf, config files and the weights each
preset loads.

``RESOLVED`` is every preset's whole matcher section and the weights it runs (file, a digest of its tensors, the side
cues and fitted order it records), written out by hand: a changed default, renamed file or retrained network shows
here first, and with these equal a preset's matches are the same as when they were measured.
"""
from __future__ import annotations

import hashlib

import pytest
import torch

import matchers
from loc_pipeline import config
from matchers.base import ConfigError
from matchers.nets._checkpoint import read_meta
from matchers.presets import PRESETS, hloc_name
from matchers.pruner import BUNDLED, WEIGHTS_DIR, resolve_weights

_PRUNER = {"weights": "bundled", "small_input": "nn", "ransac_threshold": 0.001, "min_matches": 0, "amp": False,
           "side": None, "cascade_inliers": None, "max_candidates": None}
_WIDE = {**_PRUNER, "ratio_threshold": 0.95, "do_mutual_check": False, "ransac": "prosac"}
_RATIO = {**_PRUNER, "ratio_threshold": 0.8, "do_mutual_check": True, "ransac": None}
_PAPER = {**_PRUNER, "ratio_threshold": None, "do_mutual_check": False, "small_input": "none", "ransac": None}
_LECOT = {"inlier_threshold": 0.0001, "logit_threshold": 0.0, "decision": "residual_or_logit"}
_SIDE = ["ratio", "mutual", "scale", "orientation"]
_ORDER = {"log_residual": 0.32600966694858086, "logit": 0.26303621848409225, "ratio": -1.3249154718205378,
          "mutual": 0.38059670216712155}

RESOLVED = {
    "NN-ratio": ({"name": "nearest_neighbor", "ratio_threshold": 0.8, "distance_threshold": None,
                  "do_mutual_check": True}, None),
    "NN-mutual": ({"name": "nearest_neighbor", "ratio_threshold": None, "distance_threshold": None,
                   "do_mutual_check": True}, None),
    "AdaLAM": ({"name": "adalam", "area_ratio": 100, "search_expansion": 4, "ransac_iters": 128, "min_inliers": 6,
                "min_confidence": 200, "orientation_difference_threshold": 30, "scale_rate_threshold": 1.5,
                "detected_scale_rate_threshold": 5, "refit": True, "force_seed_mnn": True, "no_seed_fallback": False},
               None),
    "lecot": ({"name": "lecot", **_WIDE, **_LECOT, "prosac_order": "fitted"},
              ("lecot.pth", "1d790953d1cdef66", _SIDE, _ORDER)),
    "oanet": ({"name": "oanet", **_WIDE, "inlier_threshold": 0.0}, ("oanet.pth", "83d4eb94529b1cb5", _SIDE, None)),
    "cne": ({"name": "cne", **_WIDE, "inlier_threshold": None}, ("cne.pth", "6008ef30d6a2772c", _SIDE, None)),
    "lecot-ratio": ({"name": "lecot", **_RATIO, **_LECOT, "prosac_order": "decision"},
                    ("lecot_ratio.pth", "2b90d9c3fe54b7a5", None, None)),
    "oanet-ratio": ({"name": "oanet", **_RATIO, "inlier_threshold": 0.0},
                    ("oanet_ratio.pth", "a02e1ac6ceb6d5ec", None, None)),
    "cne-ratio": ({"name": "cne", **_RATIO, "inlier_threshold": None},
                  ("cne_ratio.pth", "9613e63d5e106421", None, None)),
    "lecot-paper": ({"name": "lecot", **_PAPER, **_LECOT, "decision": "residual", "prosac_order": "decision"},
                    ("lecot_ratio.pth", "2b90d9c3fe54b7a5", None, None)),
    "oanet-paper": ({"name": "oanet", **_PAPER, "inlier_threshold": 0.0},
                    ("oanet_1nn.pth", "1f40ccdfaad37b33", None, None)),
    "cne-paper": ({"name": "cne", **_PAPER, "inlier_threshold": None}, ("cne_1nn.pth", "780600dffe8b81e3", None, None)),
}


def tensors_digest(path) -> str:
    """sha256 (16 hex digits) of a weights file's tensors, names and bytes in name order: the same network whatever
    the file's metadata."""
    state = torch.load(path, map_location="cpu", weights_only=True)["state_dict"]
    digest = hashlib.sha256()
    for key in sorted(state):
        digest.update(key.encode())
        digest.update(state[key].numpy().tobytes())
    return digest.hexdigest()[:16]


def test_the_table_lists_every_preset_once():
    assert list(PRESETS) == list(RESOLVED)


@pytest.mark.parametrize("preset", list(RESOLVED))
def test_a_preset_resolves_to_its_section_and_weights(preset):
    section, weights = RESOLVED[preset]
    resolved = config.load(matcher=preset)["matcher"]
    assert resolved == section
    assert config.preset_name(resolved) == preset
    if weights is None:
        assert section["name"] not in BUNDLED
        return
    file, digest, side, order = weights
    path = resolve_weights(section["name"], section)
    assert path == WEIGHTS_DIR / file
    assert tensors_digest(path) == digest
    meta = read_meta(path)
    assert meta.get("side") == side and meta.get("order_weights") == order


@pytest.mark.parametrize("name", ["lecot", "oanet", "cne", "adalam"])
def test_a_matcher_name_is_its_recommended_preset(name):
    """The registry's default_conf, ``--matcher NAME``, a config file's ``name: NAME``, the matcher built from an
    empty conf and hloc's name are one configuration."""
    preset = {"adalam": "AdaLAM"}.get(name, name)
    default = {"name": name, **matchers.get(name).default_conf}
    assert default == RESOLVED[preset][0]
    assert config.load(matcher=name)["matcher"] == default == config.load(matcher=preset)["matcher"]
    assert config.validate({"matcher": {"name": name}})["matcher"] == default
    assert matchers.get(name)({}).conf == matchers.get(name).default_conf
    assert hloc_name(preset) == name


def test_nearest_neighbor_alone_is_hlocs_and_nn_ratio_is_the_default():
    assert config.load()["matcher"] == RESOLVED["NN-ratio"][0]
    assert config.load(matcher="nearest_neighbor")["matcher"] == RESOLVED["NN-mutual"][0]


def test_a_config_file_names_a_preset_and_overrides_its_keys(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("matcher:\n  name: lecot-ratio\n  logit_threshold: 1.0\n")
    conf = config.load(path)["matcher"]
    assert conf == {**RESOLVED["lecot-ratio"][0], "logit_threshold": 1.0}
    assert config.preset_name(conf) is None
    assert config.load(None, ["matcher.ratio_threshold=0.7"], matcher="NN-mutual")["matcher"]["ratio_threshold"] == 0.7


def test_presets_are_copies():
    config.matcher_conf("lecot-ratio")["decision"] = "logit"
    assert PRESETS["lecot-ratio"].get("decision") is None
    assert config.load(matcher="lecot")["matcher"]["decision"] == "residual_or_logit"


def test_an_unknown_name_is_refused_listing_presets_and_matchers():
    with pytest.raises(ConfigError, match="unknown matcher 'nn-ratio'") as err:
        config.load(None, [], matcher="nn-ratio")
    for name in [*PRESETS, *matchers.available()]:
        assert name in str(err.value)
    with pytest.raises(ConfigError, match="unknown matcher 'lecot-wide'"):
        config.validate({"matcher": {"name": "lecot-wide"}})


def test_every_registered_matcher_is_a_preset():
    assert {section["name"] for section in PRESETS.values()} == set(matchers.available())


def test_setting_only_the_matcher_name_gives_that_matchers_preset():
    """``--set matcher.name=lecot`` on the default config is the lecot preset, not NN-ratio's keys under LeCoT."""
    assert config.load(None, ["matcher.name=lecot"])["matcher"] == RESOLVED["lecot"][0]
    assert config.load(None, ["matcher.ratio_threshold=0.9"])["matcher"] == {**RESOLVED["NN-ratio"][0],
                                                                            "ratio_threshold": 0.9}


def test_a_run_of_a_variant_has_a_folder_of_its_own():
    """A preset's run is named by the preset; a section equal to no preset by its module and hash, never by a
    preset whose folder it would overwrite."""
    from loc_pipeline.localize import run_label
    assert run_label(config.load(matcher="lecot-ratio")["matcher"]) == "lecot-ratio"
    variant = config.load(None, ["matcher.logit_threshold=1"], matcher="lecot-ratio")["matcher"]
    label = run_label(variant)
    assert label.startswith("lecot-") and label not in PRESETS
    assert label != run_label(config.load(None, ["matcher.logit_threshold=2"], matcher="lecot-ratio")["matcher"])


@pytest.mark.parametrize("preset,candidates,side,decision", [
    ("lecot", "wide", ["ratio", "mutual", "scale", "orientation"], "residual_or_logit"),
    ("lecot-ratio", "ratio-mutual", [], "residual_or_logit"), ("lecot-paper", "nn", [], "residual"),
    ("oanet", "wide", ["ratio", "mutual", "scale", "orientation"], None), ("cne-paper", "nn", [], None)])
def test_training_a_preset_takes_its_candidates_cues_and_decision(preset, candidates, side, decision):
    from matchers.training.train import parse_args
    a = parse_args(["--model", preset, "--train", "x.h5", "--iters", "1"])
    assert (a.model, a.candidates, a.side, a.decision) == (PRESETS[preset]["name"], candidates, side, decision)
    a = parse_args(["--model", preset, "--train", "x.h5", "--iters", "1", "--candidates", "nn", "--side"])
    assert (a.candidates, a.side) == ("nn", [])


def test_bundled_weights_record_no_machine_paths():
    """A weights file's metadata names its training data by file name, never by a folder of the machine that made
    it."""
    import json
    for path in sorted(WEIGHTS_DIR.glob("*.pth")):
        text = json.dumps(read_meta(path))
        assert not any(mark in text for mark in ('"/', "/tmp", "/work", "/home", "runs/")), (path.name, text)
