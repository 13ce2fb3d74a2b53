"""Matcher registry: every module ``matchers/<name>.py`` defines exactly one BaseModel subclass.

``get(name)`` follows hloc's ``dynamic_load`` rule, so hloc itself can load these modules, and
``register_with_hloc()`` makes them visible to ``hloc.match_features``.
"""
from __future__ import annotations

import importlib
import inspect
import pkgutil

from .base import BaseModel, ConfigError

_NOT_MATCHERS = {"base", "pruner", "nets", "training", "weights"}


def available() -> list[str]:
    """Names of all registered matchers."""
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if m.name not in _NOT_MATCHERS and not m.ispkg)


def get(name: str) -> type[BaseModel]:
    """The matcher class of module ``matchers.<name>`` (exactly one BaseModel subclass defined there)."""
    if name not in available():
        raise ConfigError(f"unknown matcher '{name}'; available: {', '.join(available())}")
    module = importlib.import_module(f"{__name__}.{name}")
    classes = [c for _, c in inspect.getmembers(module, inspect.isclass)
               if c.__module__ == module.__name__ and issubclass(c, BaseModel) and not inspect.isabstract(c)]
    assert len(classes) == 1, f"matchers.{name} must define exactly one BaseModel subclass, found {classes}"
    return classes[0]


def register_with_hloc() -> bool:
    """Expose our matchers to hloc's ``match_features.main`` (``model: {name: 'lecot'}``); False without hloc."""
    try:
        import hloc.matchers as hloc_matchers
    except ImportError:
        return False
    import sys
    for name in available():
        module = importlib.import_module(f"{__name__}.{name}")
        key = f"{hloc_matchers.__name__}.{name}"
        if key not in sys.modules or name not in {"nearest_neighbor"}:
            sys.modules.setdefault(key, module)
    return True


__all__ = ["available", "get", "register_with_hloc", "BaseModel", "ConfigError"]
