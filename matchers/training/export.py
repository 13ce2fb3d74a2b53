"""Export a training checkpoint as a small weight file: {'state_dict': fp16 (or fp32) tensors, 'meta': {...}}.

``python -m matchers.training.export --model lecot --ckpt runs/lecot/model_best.pth --out outputs/weights/lecot.pth``.
Casting back to float32 and calling ``load_official`` (or ``load_state_dict`` for CNe) restores the net.
``--fp32`` keeps full precision: the weights-only file a long training run commits to resume from
(``train --init``) on another machine; no optimizer state.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch


def export(ckpt_path: str | Path, out: str | Path, meta: dict | None = None, fp32: bool = False) -> dict:
    """Write the fp16 (or fp32) state_dict of a checkpoint (integer buffers kept as they are); returns the meta.
    The checkpoint's side cues go into ``meta.side``, where a matcher with ``side: null`` reads them, and its kind of
    candidates into ``meta.candidates``, which a matcher conf must match."""
    ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    state = ck["state_dict"]
    dtype = torch.float32 if fp32 else torch.float16
    half = {k: (v.to(dtype) if v.is_floating_point() else v).clone() for k, v in state.items()}
    info = {"iteration": int(ck.get("iteration", ck.get("epoch", 0))), "best_acc": float(ck.get("best_acc", -1)),
            "dtype": str(dtype).removeprefix("torch."), "train_args": ck.get("args", {})}
    if ck.get("side"):
        info["side"] = list(ck["side"])
    candidates = ck.get("candidates") or ck.get("args", {}).get("candidates")
    if candidates:
        info["candidates"] = candidates
    info.update(meta or {})
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": half, "meta": info}, out)
    return info


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, choices=["lecot", "oanet", "cne"])
    p.add_argument("--ckpt", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--meta", type=str, default="{}", help="extra JSON merged into meta")
    p.add_argument("--fp32", action="store_true", help="keep float32 (weights to resume training from with --init)")
    a = p.parse_args(argv)
    info = export(a.ckpt, a.out, {"model": a.model, **json.loads(a.meta)}, fp32=a.fp32)
    print(json.dumps({k: v for k, v in info.items() if k != "train_args"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
