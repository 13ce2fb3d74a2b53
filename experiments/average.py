"""Average the weights of checkpoints fine-tuned from one start (a uniform "model soup") into one weight file.

``python -m experiments.average --model lecot --ckpts a.pth b.pth c.pth --out soup.pth``.
Every input is what a matcher's ``weights`` reads (a training checkpoint, an exported file, a state_dict), read
as the matchers read it (``matchers.nets._checkpoint``); they must hold the same tensors and the same side cues.
Floating tensors (BatchNorm's running statistics included) are averaged in float64; integer buffers such as
``num_batches_tracked`` are taken from the first file. The output has ``export``'s layout, float16 unless
``--fp32``, so the matchers and ``train --init`` read it as they read an exported checkpoint.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

import torch

from matchers.nets._checkpoint import read_checkpoint, read_meta


class AverageError(ValueError):
    """The checkpoints cannot be averaged: the message names the file and the key."""


def _load(path: Path) -> tuple[dict, tuple[str, ...]]:
    """(state_dict, side cues) of a checkpoint or weight file, as the matchers read them."""
    try:
        state, _ = read_checkpoint(path)
    except (OSError, RuntimeError, TypeError, EOFError) as e:
        raise AverageError(f"{path}: cannot be read as a checkpoint ({e})") from e
    return state, tuple(read_meta(path).get("side") or ())


def average_state_dicts(states: Sequence[dict], names: Sequence[str]) -> dict:
    """The element-wise mean of state dicts with the same keys and shapes; integer tensors from the first."""
    first, first_name = states[0], names[0]
    for state, name in zip(states[1:], names[1:]):
        missing, extra = sorted(set(first) - set(state)), sorted(set(state) - set(first))
        if missing or extra:
            key = (missing or extra)[0]
            raise AverageError(f"{name}: its tensors differ from {first_name}'s (first: {key!r}, "
                               f"{'missing' if missing else 'extra'})")
        for key, value in first.items():
            if state[key].shape != value.shape:
                raise AverageError(f"{name}: {key!r} has shape {tuple(state[key].shape)}, "
                                   f"{first_name} {tuple(value.shape)}")
    out = {}
    for key, value in first.items():
        if value.is_floating_point():
            out[key] = (sum(s[key].double() for s in states) / len(states)).float()
        else:
            out[key] = value.clone()
    return out


def average(paths: Sequence[str | Path], out: str | Path, meta: dict | None = None, fp32: bool = False) -> dict:
    """Write the uniform average of ``paths`` in ``export``'s layout; returns its meta."""
    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise AverageError("--ckpts: at least two checkpoints are needed to average")
    states, sides = zip(*(_load(p) for p in paths))
    for path, side in zip(paths[1:], sides[1:]):
        if side != sides[0]:
            raise AverageError(f"{path}: side cues {list(side)} differ from {paths[0]}'s {list(sides[0])}")
    state = average_state_dicts(states, [str(p) for p in paths])
    dtype = torch.float32 if fp32 else torch.float16
    state = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in state.items()}
    info = {"dtype": str(dtype).removeprefix("torch."), "average_of": [str(p) for p in paths]}
    if sides[0]:
        info["side"] = list(sides[0])
    info.update(meta or {})
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    torch.save({"state_dict": state, "meta": info}, tmp)
    tmp.replace(out)
    return info


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, choices=["lecot", "oanet", "cne"])
    p.add_argument("--ckpts", type=Path, nargs="+", required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--meta", type=str, default="{}", help="extra JSON merged into meta")
    p.add_argument("--fp32", action="store_true", help="keep float32")
    a = p.parse_args(argv)
    try:
        info = average(a.ckpts, a.out, {"model": a.model, **json.loads(a.meta)}, fp32=a.fp32)
    except AverageError as e:
        p.exit(2, f"average: {e}\n")
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
