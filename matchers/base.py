"""hloc's matcher contract (``default_conf``, ``required_inputs``, ``_init``, ``_forward``) with a strict conf.

Unlike hloc's shallow merge, an unknown key raises :class:`ConfigError` listing the valid keys, so a typo in a
config file fails loudly instead of being ignored. ``name`` is accepted and ignored because hloc passes
``conf["model"]`` (which holds it) straight to the constructor.
"""
from __future__ import annotations

import copy
import os
from abc import ABCMeta, abstractmethod
from typing import Any, Mapping

import torch
from torch import nn


USER_ERROR_EXIT = 2
"""The exit status of a CLI stopped by a :class:`UserError`."""


class UserError(Exception):
    """An error the user can cause or fix, not a bug; the base of every such error class of both packages.

    It is bad input (a config key, a file, an option), a missing resource (weights, a dataset) or a machine
    that cannot do the job (a full disk, a busy output folder, no GPU), and its message names the file, key or
    option and says what to do. The CLIs print it as one ``error:`` line and exit with ``USER_ERROR_EXIT``;
    any other exception is a bug and ends them with its traceback. A project error class subclasses
    ``UserError`` and the builtin class its callers catch: ``class ConfigError(UserError, ValueError)``.
    """


class ConfigError(UserError, ValueError):
    """A configuration key that does not exist, has the wrong type or an out-of-range value."""


class DeviceError(UserError, RuntimeError):
    """A device asked for that this machine does not have (``cuda`` without a usable GPU)."""


def check_device(device: str, option: str = "--device") -> torch.device:
    """The torch device ``device`` names; :class:`DeviceError` for ``cuda`` without a usable GPU. The message
    names the value as the caller's user sets it, through ``option``: ``--device`` (``--device cuda``), or a form
    ending in ``=`` such as ``--set device=`` (``--set device=cuda``)."""
    if device == "cuda" and not torch.cuda.is_available():
        sep = "" if option.endswith("=") else " "
        built = "with" if torch.version.cuda else "without"
        raise DeviceError(f"{option}{sep}cuda: no CUDA GPU is available (torch {torch.__version__} was built {built} "
                          f"CUDA, torch.cuda.is_available() is False); run with {option}{sep}cpu")
    return torch.device(device)


def merge_strict(defaults: Mapping[str, Any], overrides: Mapping[str, Any], where: str) -> dict:
    """Recursively merge ``overrides`` into ``defaults``; unknown keys raise ConfigError naming ``where``."""
    merged = copy.deepcopy(dict(defaults))
    for key, value in overrides.items():
        if key not in merged:
            valid = ", ".join(sorted(merged))
            raise ConfigError(f"unknown key '{where}.{key}'; valid keys: {valid}")
        if isinstance(merged[key], dict) and isinstance(value, Mapping):
            merged[key] = merge_strict(merged[key], value, f"{where}.{key}")
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def check_types(conf: Mapping[str, Any], defaults: Mapping[str, Any], where: str) -> None:
    """ConfigError naming ``where.key`` for a value of another kind than its default's: a number (int or float)
    where the default is a number, true/false where it is a boolean, text (or a path) where it is text. Null stays
    allowed (e.g. ``ratio_threshold: null``, no ratio test), and a key whose default is null takes any value."""
    for key, default in defaults.items():
        value = conf.get(key)
        if value is None or default is None:
            continue
        if isinstance(default, bool):
            ok, kind = isinstance(value, bool), "true or false"
        elif isinstance(default, (int, float)):
            ok, kind = isinstance(value, (int, float)) and not isinstance(value, bool), "a number"
        elif isinstance(default, str):
            ok, kind = isinstance(value, (str, os.PathLike)), "text"
        else:
            continue
        if not ok:
            raise ConfigError(f"'{where}.{key}' must be {kind}, got {value!r}")


class BaseModel(nn.Module, metaclass=ABCMeta):
    """Base class of every matcher: one subclass per module in ``matchers/`` (hloc's dynamic_load rule)."""

    default_conf: dict = {}
    required_inputs: list = []

    def __init__(self, conf: Mapping[str, Any] | None = None):
        super().__init__()
        conf = dict(conf or {})
        conf.pop("name", None)
        where = type(self).__module__.split(".")[-1]
        self.conf = merge_strict(self.default_conf, conf, where)
        check_types(self.conf, self.default_conf, where)
        self.required_inputs = list(self.required_inputs)
        self._init(self.conf)

    def forward(self, data: dict) -> dict:
        for key in self.required_inputs:
            if key not in data:
                raise KeyError(f"{type(self).__name__} needs input '{key}'; got {sorted(data)}")
        with torch.no_grad():
            return self._forward(data)

    @abstractmethod
    def _init(self, conf: dict) -> None:
        """Build the model from the merged conf."""

    @abstractmethod
    def _forward(self, data: dict) -> dict:
        """Return at least ``matches0`` (B, N0) int64 with -1 for unmatched and ``matching_scores0`` (B, N0)."""
