"""Matcher registry: every module ``matchers/<name>.py`` defines exactly one BaseModel subclass, whose
``default_conf`` is its recommended configuration; :mod:`matchers.presets` names it and its variants.

``get(name)`` follows hloc's ``dynamic_load`` rule, so hloc itself can load these modules, and
``register_with_hloc()`` makes them and every preset visible to ``hloc.match_features``.
"""
from __future__ import annotations

import importlib
import inspect
import pkgutil
import sys
import types

from .base import BaseModel, ConfigError

_NOT_MATCHERS = {"base", "candidates", "cascade", "estimators", "nets", "presets", "protocol", "pruner", "side",
                 "training", "weights", "weights_download"}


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


def section(name: str) -> dict:
    """The matcher section ``name`` stands for: a preset's (:data:`matchers.presets.PRESETS`) or, for a matcher
    module, ``{'name': name}`` (its ``default_conf``); ConfigError listing both for any other name."""
    from .presets import PRESETS, preset
    if name in PRESETS:
        return preset(name)
    if name in available():
        return {"name": name}
    raise ConfigError(f"unknown matcher '{name}'; presets: {', '.join(PRESETS)}; matchers: {', '.join(available())}")


def resolved(name: str) -> dict:
    """Every key of the matcher section ``name`` stands for: ``{'name': module, **default_conf, **the preset's}``."""
    keys = section(name)
    module = keys.pop("name")
    return {"name": module, **get(module).default_conf, **keys}


def build(name: str, **keys) -> BaseModel:
    """The matcher of preset (or module) ``name`` with ``keys`` over the preset's, in eval mode."""
    conf = {**section(name), **keys}
    return get(conf.pop("name"))(conf).eval()


def register_with_hloc() -> bool:
    """Make our matchers and presets loadable by hloc: ``match_features.main({'model': {'name': 'lecot'}, ...})``
    runs what ``--matcher lecot`` runs, ``{'name': 'lecot_ratio'}`` the preset lecot-ratio (a preset's name in lower
    case with '_' for '-', :func:`matchers.presets.hloc_name`).

    hloc's ``dynamic_load`` wants a module ``hloc.matchers.<name>`` defining one subclass of *its* BaseModel, so
    each gets a thin adapter there that wraps our class, with the preset's keys as its ``default_conf``. hloc's own
    ``nearest_neighbor`` is left alone (its confs are hloc's NN presets). Returns False without hloc.
    """
    try:
        import hloc.matchers as hloc_matchers
        from hloc.utils.base_model import BaseModel as HlocBaseModel
    except ImportError:
        return False
    from .presets import PRESETS, hloc_name
    sections = {name: {"name": name} for name in available()}
    sections.update({hloc_name(p): section for p, section in PRESETS.items()})
    for name, section in sections.items():
        module_name = f"{hloc_matchers.__name__}.{name}"
        if section["name"] == "nearest_neighbor" or module_name in sys.modules:
            continue
        cls = get(section["name"])
        keys = {k: v for k, v in section.items() if k != "name"}
        module = types.ModuleType(module_name, cls.__doc__)

        def _init(self, conf, _cls=cls):
            self.model = _cls(conf)

        def _forward(self, data):
            return self.model(data)

        adapter = type(cls.__name__, (HlocBaseModel,), {
            "__module__": module_name, "__doc__": cls.__doc__, "default_conf": {**cls.default_conf, **keys},
            "required_inputs": list(cls.required_inputs), "_init": _init, "_forward": _forward})
        setattr(module, cls.__name__, adapter)
        sys.modules[module_name] = module
        setattr(hloc_matchers, name, module)
    return True


__all__ = ["available", "build", "get", "register_with_hloc", "resolved", "section", "BaseModel", "ConfigError"]
