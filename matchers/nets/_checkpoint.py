"""Reading the official ``train.py`` checkpoints into these modules with a strict key check."""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..base import UserError


def _safe_numpy_globals() -> list[Any]:
    """Numpy types that old checkpoints pickle for scalars such as ``best_acc``."""
    names = [
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
    ]
    found: list[Any] = []
    for module, attr in names:
        try:
            mod = __import__(module, fromlist=[attr])
            found.append(getattr(mod, attr))
        except (ImportError, AttributeError):
            continue
    found.append(np.dtype)
    found.extend(type(np.dtype(c)) for c in "fdilbq?")
    return found


class CheckpointMismatchError(UserError, ValueError):
    """A checkpoint's keys or shapes do not match the module."""


def read_checkpoint(
    path_or_state: str | os.PathLike | Mapping[str, Any],
    map_location: str | torch.device = "cpu",
    trusted: bool = False,
) -> tuple[dict[str, torch.Tensor], str]:
    """Return ``(state_dict without 'module.' prefix, source description)``.

    Accepts a file path, a ``{'state_dict': ...}`` dict as written by the official
    ``train.py``, or a bare state_dict. Files are read with ``weights_only=True``
    unless ``trusted`` is set.
    """
    if isinstance(path_or_state, (str, os.PathLike)):
        source = str(Path(path_or_state))
        try:
            with torch.serialization.safe_globals(_safe_numpy_globals()):
                obj = torch.load(source, map_location=map_location, weights_only=not trusted)
        except pickle.UnpicklingError as exc:
            raise RuntimeError(
                f"{source}: cannot be read with weights_only=True ({exc}). "
                "If you trust this file, pass trusted=True."
            ) from exc
    elif isinstance(path_or_state, Mapping):
        source = "<in-memory checkpoint>"
        obj = path_or_state
    else:
        raise TypeError(f"expected a path or a dict, got {type(path_or_state).__name__}")

    if not isinstance(obj, Mapping):
        raise TypeError(f"{source}: expected a dict, got {type(obj).__name__}")
    state = obj["state_dict"] if "state_dict" in obj else obj
    if not isinstance(state, Mapping):
        raise TypeError(f"{source}: 'state_dict' is a {type(state).__name__}, not a dict")

    keys = list(state.keys())
    if keys and all(k.startswith("module.") for k in keys):
        state = {k[len("module."):]: v for k, v in state.items()}
    return dict(state), source


def read_meta(path: str | os.PathLike) -> dict:
    """The ``meta`` dict a weights file records (an exported file's, or a training checkpoint's ``side`` and
    ``candidates``, at its top level or in its ``args``); empty for a file that records none."""
    try:
        with torch.serialization.safe_globals(_safe_numpy_globals()):
            obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError):
        return {}
    if not isinstance(obj, Mapping):
        return {}
    meta = dict(obj.get("meta") or {})
    args = obj.get("args") if isinstance(obj.get("args"), Mapping) else {}
    for key in ("side", "candidates"):
        if key not in meta and obj.get(key, args.get(key)) is not None:
            meta[key] = obj.get(key, args.get(key))
    return meta


def load_strict(model: nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """``load_state_dict(strict=True)`` with an error naming missing/unexpected/mis-shaped keys."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and tuple(torch.as_tensor(state[k]).shape) != tuple(v.shape)
    ]
    if missing or unexpected or shapes:
        def fmt(items: list[str]) -> str:
            head = ", ".join(items[:10])
            return head + (f", ... ({len(items)} in all)" if len(items) > 10 else "")

        parts = []
        if missing:
            parts.append(f"missing keys: {fmt(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {fmt(unexpected)}")
        if shapes:
            parts.append(f"shape mismatches: {fmt(shapes)}")
        raise CheckpointMismatchError(
            f"{source} does not fit {type(model).__name__}: " + "; ".join(parts)
        )
    model.load_state_dict(state, strict=True)
