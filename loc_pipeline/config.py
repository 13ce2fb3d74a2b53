"""Pipeline configuration: defaults, YAML files, ``--set dotted.key=value`` overrides, strict validation.

A key that does not exist, a value of the wrong type or out of range raises ConfigError naming the key.
The ``matcher`` section is validated against the chosen matcher's own ``default_conf``.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import yaml

import matchers
from matchers.base import ConfigError, merge_strict

from . import extract, localization, retrieval, triangulate
from .runtime import executor

DEFAULTS: dict[str, Any] = {
    "extract": {**extract.DEFAULT_CONF, "backend": "opencv"},
    "pairs": {
        "db": {"method": "auto", "num_matched": 20, "file": None},
        "loc": {"method": "auto", "num_matched": 50, "file": None},
    },
    "matcher": {"name": "nearest_neighbor", "ratio_threshold": 0.8, "do_mutual_check": True},
    "match": {"batch_size": 1},
    "executor": dict(executor.DEFAULT_CONF),
    "retrieval": dict(retrieval.DEFAULT_CONF),
    "triangulation": dict(triangulate.DEFAULT_CONF),
    "localization": dict(localization.DEFAULT_CONF),
    "evaluation": {"thresholds": None},
    "device": "cpu",
    "dataset": None,
}

CHOICES = {
    "pairs.db.method": ("auto", "exhaustive", "poses", "covisibility", "vlad", "file"),
    "pairs.loc.method": ("auto", "exhaustive", "vlad", "file"),
    "extract.descriptor_dtype": ("float32", "float16"),
    "extract.backend": ("opencv", "kornia"),
    "device": ("cpu", "cuda"),
    "executor.name": ("local", "ray"),
}
POSITIVE = {"extract.max_keypoints", "extract.resize_max", "extract.contrast_threshold", "extract.edge_threshold",
            "extract.n_octave_layers", "pairs.db.num_matched", "pairs.loc.num_matched",
            "triangulation.max_epipolar_error", "triangulation.min_inliers", "localization.ransac_max_error",
            "localization.max_num_trials", "match.batch_size",
            "executor.chunk_images", "executor.chunk_pairs", "executor.num_cpus"}


def parse_value(text: str) -> Any:
    """A ``--set`` value parsed as YAML (numbers, booleans, null, lists), else kept as a string."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def apply_override(config: dict, assignment: str) -> None:
    """Apply ``dotted.key=value`` to ``config`` in place."""
    if "=" not in assignment:
        raise ConfigError(f"--set expects dotted.key=value, got {assignment!r}")
    key, value = assignment.split("=", 1)
    parts = key.strip().split(".")
    node = config
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"--set {key}: '{part}' is not a section")
    node[parts[-1]] = parse_value(value)


def _check_types(config: dict, defaults: dict, where: str = "") -> None:
    for key, default in defaults.items():
        value = config[key]
        path = f"{where}{key}"
        if isinstance(default, dict):
            _check_types(value, default, path + ".")
            continue
        if default is None or value is None and path not in POSITIVE:
            continue
        ok = (isinstance(value, bool) if isinstance(default, bool)
              else isinstance(value, (int, float)) and not isinstance(value, bool) if isinstance(default, float)
              else isinstance(value, int) and not isinstance(value, bool) if isinstance(default, int)
              else isinstance(value, type(default)))
        if not ok:
            raise ConfigError(f"config key '{path}' must be {type(default).__name__}, got {value!r}")
        if path in CHOICES and value not in CHOICES[path]:
            raise ConfigError(f"config key '{path}' must be one of {', '.join(CHOICES[path])}, got {value!r}")
        if path in POSITIVE and not value > 0:
            raise ConfigError(f"config key '{path}' must be > 0, got {value!r}")


def validate(config: dict) -> dict:
    """Fill defaults, refuse unknown keys, wrong types and out-of-range values; returns the resolved config."""
    matcher = dict(config.get("matcher") or {})
    rest = {k: v for k, v in config.items() if k != "matcher"}
    resolved = merge_strict({k: v for k, v in DEFAULTS.items() if k != "matcher"}, rest, "config")
    _check_types(resolved, {k: v for k, v in DEFAULTS.items() if k != "matcher"})
    thresholds = resolved["evaluation"]["thresholds"]
    if thresholds not in (None, "aachen", "paper"):
        listed = thresholds if isinstance(thresholds, list) and thresholds else [thresholds]
    else:
        listed = []
    for t in listed:
        if not (isinstance(t, (list, tuple)) and len(t) == 2 and all(isinstance(x, (int, float)) and x > 0 for x in t)):
            raise ConfigError("config key 'evaluation.thresholds' must be null, 'aachen', 'paper' or a list of "
                              f"[metres, degrees], got {t!r}")
    name = matcher.pop("name", DEFAULTS["matcher"]["name"])
    cls = matchers.get(name)
    resolved["matcher"] = {"name": name, **merge_strict(cls.default_conf, matcher, f"matcher ({name})")}
    return resolved


def load(path: Path | None = None, overrides: list[str] = (), matcher: str | None = None) -> dict:
    """Defaults ← YAML file ← ``--matcher`` (resets the matcher section) ← ``--set`` overrides, validated."""
    config: dict = copy.deepcopy({k: v for k, v in DEFAULTS.items()})
    if path is not None:
        path = Path(path)
        if not path.exists():
            raise ConfigError(f"config file not found: {path}")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as err:
            raise ConfigError(f"{path}: invalid YAML: {err}") from err
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: a config file must be a mapping of sections")
        for key, value in data.items():
            if key == "matcher":
                config["matcher"] = dict(value or {})
            elif isinstance(value, dict) and isinstance(config.get(key), dict):
                config[key] = merge_strict(config[key], value, f"{path.name}: {key}") if key in DEFAULTS else value
            else:
                config[key] = value
    if matcher is not None:
        config["matcher"] = {"name": matcher}
    for assignment in overrides:
        apply_override(config, assignment)
    return validate(config)
