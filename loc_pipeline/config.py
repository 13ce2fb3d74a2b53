"""Pipeline configuration: defaults, named matcher presets, YAML files, ``--set dotted.key=value`` overrides,
strict validation.

A key that does not exist, a value of the wrong type or out of range raises ConfigError naming the key.
The ``matcher`` section names a preset of :data:`matchers.presets.PRESETS` or a matcher module (whose
``default_conf`` is its recommended configuration, the preset of the same name) and may override any of its keys;
it is validated against the matcher's ``default_conf``. ``--matcher NAME`` replaces the section with that name.
A YAML file may start from another one with ``extends: PATH`` (relative to its own folder): the base is applied
first, then the file's own sections are merged into it key by key, except ``matcher``, which replaces the
inherited matcher section as a whole (its keys depend on the matcher).
"""
from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import Any

import yaml

import matchers
from matchers.base import ConfigError, check_types, merge_strict
from matchers.presets import PRESETS

from . import extract, localization, retrieval, triangulate
from .runtime import executor

logger = logging.getLogger("loc_pipeline")

MATCHER_HELP = ("a matcher preset (" + ", ".join(PRESETS) + ") or a matcher module's name (its recommended "
                "configuration: 'lecot' is the preset lecot; 'nearest_neighbor' alone is hloc's mutual check, "
                "NN-mutual); it replaces the config's matcher section (matchers/presets.py)")

ADAPT_CONF = {
    "minutes": 0.0,
    "max_iterations": None,
    "holdout": 0.25,
    "night_fraction": 0.5,
    "lr": 5e-5,
    "batch": 4,
    "num_corr": 1024,
    "val_every": 20,
    "val_draws": 3,
    "max_val_pairs": 60,
    "min_covisible": 50,
    "min_train_pairs": 16,
    "min_val_pairs": 8,
    "control": None,
    "seed": 0,
}
"""The ``adapt`` section (``loc_pipeline.adapt``). ``minutes``: the fine-tune's wall-time budget, 0 for no
adaptation. ``max_iterations``: also stop there (null: the minutes alone decide; a number makes a run repeatable). ``holdout``: the share of database images whose pairs only
score checkpoints. ``night_fraction``: the share of pairs whose second image is night-like. ``lr``, ``batch``,
``num_corr`` (correspondences a training pair is subsampled to), ``val_every`` (iterations between scores),
``val_draws`` (PROSAC draws a held-out pair), ``max_val_pairs``: the fine-tune's. ``min_covisible``: 3D points two
database images must share to make a pair. ``min_train_pairs``, ``min_val_pairs``: a smaller map is not adapted.
``control``: a generic dump for the equal-compute control, or null. ``seed``: the held-out draw, the night-like
copies' and the batches'."""


def check_adapt(conf: dict) -> None:
    """Refuse ``adapt`` values out of range, naming the key."""
    def bad(key: str, what: str) -> ConfigError:
        return ConfigError(f"config key 'adapt.{key}' must be {what}, got {conf[key]!r}")

    def whole(key: str, low: int, allow_none: bool = False) -> None:
        value = conf[key]
        if value is None and allow_none:
            return
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise bad(key, f"a whole number >= {low}" + (" or null" if allow_none else ""))

    def number(key: str) -> float:
        value = conf[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad(key, "a number")
        return float(value)

    if not number("minutes") >= 0:
        raise bad("minutes", ">= 0 (0: no adaptation)")
    if not 0 < number("holdout") < 1:
        raise bad("holdout", "a share strictly between 0 and 1")
    if not 0 <= number("night_fraction") <= 1:
        raise bad("night_fraction", "a share in [0, 1]")
    if not number("lr") > 0:
        raise bad("lr", "> 0")
    whole("max_iterations", 1, allow_none=True)
    for key in ("batch", "num_corr", "val_every", "val_draws", "max_val_pairs", "min_covisible", "min_train_pairs",
                "min_val_pairs"):
        whole(key, 1)
    whole("seed", 0)
    if conf["control"] is not None and not isinstance(conf["control"], str):
        raise bad("control", "the path of a training dump (loc_pipeline.dump) or null")


DEFAULTS: dict[str, Any] = {
    "extract": {**extract.DEFAULT_CONF, "backend": "opencv"},
    "pairs": {
        "db": {"method": "auto", "num_matched": 20, "file": None},
        "loc": {"method": "auto", "num_matched": 50, "file": None},
    },
    "matcher": {"name": "NN-ratio"},
    "match": {"batch_size": 1},
    "executor": dict(executor.DEFAULT_CONF),
    "retrieval": dict(retrieval.DEFAULT_CONF),
    "triangulation": dict(triangulate.DEFAULT_CONF),
    "localization": dict(localization.DEFAULT_CONF),
    "adapt": dict(ADAPT_CONF),
    "evaluation": {"thresholds": None},
    "device": "cpu",
    "dataset": None,
}

_PCA = "PCA whitening of the VLAD (measured with 300 descriptors per image, to 32 dimensions: Recall@10 0.85)"
_DENSE = "dense RootSIFT VLAD lost two night queries of the embedded scene in localization"
REMOVED: dict[str, tuple[Any, str]] = {
    "retrieval.pca_whitening": (False, _PCA), "retrieval.pca_dim": (256, _PCA),
    "retrieval.dense": (False, _DENSE), "retrieval.dense_max_side": (640, _DENSE), "retrieval.dense_step": (8, _DENSE),
    "retrieval.dense_sizes": ([8, 12, 16], _DENSE), "retrieval.dense_pca_dim": (64, _DENSE),
    "matcher.side_info": (False, "replaced by matcher.side, a list of cues: side_info true is side [ratio, mutual]"),
}
"""Keys that configs held until they were measured no better (docs/results.md) and removed, with the value that
was their default. A config that holds one at that value (an older manifest's, say) runs as it did; any other
value is refused by name, since it asks for what no longer exists."""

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


def without_removed(config: dict, where: str = "") -> dict:
    """``config`` without the ``REMOVED`` keys that hold their former default; any other value is refused."""
    out = dict(config)
    for dotted, (default, why) in REMOVED.items():
        section, key = dotted.split(".")
        if not isinstance(out.get(section), dict) or key not in out[section]:
            continue
        if out[section][key] != default:
            raise ConfigError(f"{where + ': ' if where else ''}config key '{dotted}' was removed ({why}; "
                              "docs/results.md); delete it from the config")
        logger.debug("ignoring the removed config key '%s' at its former default (%s)", dotted, where or "config")
        out[section] = {k: v for k, v in out[section].items() if k != key}
    return out


def validate(config: dict) -> dict:
    """Fill defaults, refuse unknown keys, wrong types and out-of-range values; returns the resolved config."""
    config = without_removed(config)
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
    check_adapt(resolved["adapt"])
    resolved["matcher"] = resolve_matcher(matcher)
    return resolved


def resolve_matcher(section: dict) -> dict:
    """The matcher section with every key: its ``name`` (a preset or a matcher module; NN-ratio when absent) expanded
    to the module's ``default_conf`` updated by the preset's keys, then by the section's own."""
    section = dict(section)
    name = section.pop("name", "NN-ratio")
    if not isinstance(name, str):
        raise ConfigError(f"config key 'matcher.name' must be a preset or a matcher name, got {name!r}")
    keys = matcher_conf(name)
    module = keys.pop("name")
    cls = matchers.get(module)
    conf = {"name": module, **merge_strict(merge_strict(cls.default_conf, keys, f"matcher ({name})"), section,
                                           f"matcher ({name})")}
    check_types(conf, cls.default_conf, "matcher")
    return conf


def preset_name(matcher: dict) -> str | None:
    """The preset whose resolved section equals the resolved ``matcher`` section, if any (a run's label)."""
    return next((name for name, keys in PRESETS.items()
                 if keys["name"] == matcher["name"] and resolve_matcher(keys) == matcher), None)


def matcher_conf(name: str) -> dict:
    """A copy of the matcher section ``name`` stands for: a preset's (:data:`matchers.presets.PRESETS`), or
    ``{'name': name}`` for a matcher module (its ``default_conf``) (:func:`matchers.section`)."""
    return matchers.section(name)


def read_file(path: Path) -> dict:
    """The mapping of sections of a YAML config file, as written (``extends`` not followed)."""
    if not path.exists():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: invalid YAML: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config file must be a mapping of sections")
    return data


def _base_of(path: Path, data: dict, chain: tuple[Path, ...]) -> Path | None:
    """The file that ``path`` extends (its ``extends`` key, relative to its folder), refusing a cycle or a
    missing file by name."""
    base = data.pop("extends", None)
    if base is None:
        return None
    if not isinstance(base, str) or not base.strip():
        raise ConfigError(f"{path}: 'extends' must be the path of a YAML file relative to {path.parent}, got {base!r}")
    base_path = path.parent / base
    if not base_path.is_file():
        raise ConfigError(f"{path}: extends '{base}', but there is no such file ({base_path})")
    if base_path.resolve() in (*chain, path.resolve()):
        cycle = " -> ".join(str(p) for p in (*chain, path.resolve(), base_path.resolve()))
        raise ConfigError(f"{path}: 'extends' makes a cycle: {cycle}")
    return base_path


def apply_file(config: dict, path: Path, chain: tuple[Path, ...] = ()) -> None:
    """Apply the config file ``path`` to ``config`` in place, after the file it extends."""
    data = read_file(path)
    base = _base_of(path, data, chain)
    if base is not None:
        apply_file(config, base, (*chain, path.resolve()))
    for key, value in without_removed(data, path.name).items():
        if key == "matcher":
            if value is not None and not isinstance(value, dict):
                raise ConfigError(f"{path}: the matcher section must be a mapping (name: ..., keys), got {value!r}")
            config["matcher"] = dict(value or {})
        elif isinstance(value, dict) and isinstance(config.get(key), dict):
            config[key] = merge_strict(config[key], value, f"{path.name}: {key}") if key in DEFAULTS else value
        else:
            config[key] = value


def load(path: Path | None = None, overrides: list[str] = (), matcher: str | None = None) -> dict:
    """Defaults ← YAML file (after the files it extends) ← ``--matcher`` preset (replaces the matcher section)
    ← ``--set`` overrides, validated."""
    config: dict = copy.deepcopy(DEFAULTS)
    if path is not None:
        apply_file(config, Path(path))
    if matcher is not None:
        config["matcher"] = matcher_conf(matcher)
    for assignment in overrides:
        apply_override(config, assignment)
    return validate(config)
