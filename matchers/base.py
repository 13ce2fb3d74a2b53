"""hloc's matcher contract (``default_conf``, ``required_inputs``, ``_init``, ``_forward``) with a strict conf.

Unlike hloc's shallow merge, an unknown key raises :class:`ConfigError` listing the valid keys, so a typo in a
config file fails loudly instead of being ignored. ``name`` is accepted and ignored because hloc passes
``conf["model"]`` (which holds it) straight to the constructor.
"""
from __future__ import annotations

import copy
from abc import ABCMeta, abstractmethod
from typing import Any, Mapping

import torch
from torch import nn


class ConfigError(ValueError):
    """A configuration key that does not exist, has the wrong type or an out-of-range value."""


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


class BaseModel(nn.Module, metaclass=ABCMeta):
    """Base class of every matcher: one subclass per module in ``matchers/`` (hloc's dynamic_load rule)."""

    default_conf: dict = {}
    required_inputs: list = []

    def __init__(self, conf: Mapping[str, Any] | None = None):
        super().__init__()
        conf = dict(conf or {})
        conf.pop("name", None)
        self.conf = merge_strict(self.default_conf, conf, type(self).__module__.split(".")[-1])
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
