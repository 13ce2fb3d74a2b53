"""``python -m loc_pipeline.bench --gpu-check [--device cuda|cpu] [--small] [--out DIR]``: everything a CUDA
machine should show, in one run and one report (``gpu_check.json`` and ``gpu_check.md`` in ``--out``).

1. **Equivalence**: each bundled network (``lecot``, ``oanet``, ``cne`` and their ``-paper`` files) on the device
   against the same network on the CPU in float64, on the same inputs: the largest differences of the logits and of
   ê (up to sign), and the share of inlier decisions that agree.
2. **Forward**: each preset's network at 2,000 and 4,096 candidates (``--small``: 256 and 512), one pair per call and
   batched, milliseconds a pair and peak memory.
3. **Training**: a short ``matchers.training.train`` run of ``lecot-paper`` on geometric pairs made here, on the
   device: iterations a second, and whether the loss fell.
4. **Localization**: ``python -m loc_pipeline.localize --matcher lecot --set device=...`` on the embedded scene
   (``--small``: a town of 12 database images and 6 queries at 1024 keypoints), its table and stage times.

``--device cpu --small`` runs the same code in seconds: the test suite checks the script that way.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import shlex
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

import matchers
from matchers.base import UserError, check_device

from .kernels import Instrumented, timed
from .machine import machine, synchronize
from .tables import markdown_table

NETWORKS = ("lecot", "oanet", "cne", "lecot-paper", "oanet-paper", "cne-paper")
"""The presets whose networks are compared and timed."""
SIZES = {False: (2000, 4096), True: (256, 512)}
BATCH = 4


def network_inputs(net: torch.nn.Module, n: int, batch: int, seed: int = 0) -> dict:
    """Random calibrated correspondences (B, 1, N, 4) and, for a network with side channels, side cues (B, N, S)."""
    g = torch.Generator().manual_seed(seed)
    inputs = {"xs": torch.rand(batch, 1, n, 4, generator=g) * 2 - 1}
    if net.side_channels:
        inputs["sides"] = torch.rand(batch, n, net.side_channels, generator=g)
    return inputs


def _on(inputs: dict, device: torch.device, dtype: torch.dtype) -> dict:
    return {k: v.to(device=device, dtype=dtype) for k, v in inputs.items()}


def equivalence(preset: str, device: torch.device, n: int) -> dict:
    """The network of ``preset`` on ``device`` (float32) against the CPU in float64: max |Δ| of its last logits and of
    ê up to sign, and the share of equal ``logit > 0`` decisions."""
    matcher = matchers.build(preset)
    inputs = network_inputs(matcher.net, n, 2)
    with torch.no_grad():
        ref = matcher.net.double()(**_on(inputs, torch.device("cpu"), torch.float64))
        out = matcher.net.float().to(device)(**_on(inputs, device, torch.float32))
    logits, ref_logits = out["logits"][-1].double().cpu(), ref["logits"][-1]
    e, e_ref = out["essential"].double().cpu().reshape(2, 9), ref["essential"].reshape(2, 9)
    sign = torch.sign((e * e_ref).sum(1, keepdim=True))
    return {"preset": preset, "n": n, "logits_max_abs": float((logits - ref_logits).abs().max()),
            "essential_max_abs": float((e * sign - e_ref).abs().max()),
            "decisions_agree": float(((logits > 0) == (ref_logits > 0)).double().mean())}


def forward_cost(preset: str, device: torch.device, n: int, batch: int, repeats: int) -> dict:
    """ms a pair and peak MiB of the network of ``preset`` at ``n`` candidates, one pair a call and ``batch`` pairs."""
    net = matchers.build(preset).net.to(device)
    row = {"preset": preset, "n": n}
    for mode, b in (("single", 1), ("batched", batch)):
        inputs = _on(network_inputs(net, n, b), device, torch.float32)
        with torch.no_grad():
            net(**inputs)
            times = timed(lambda: net(**inputs), device, repeats, budget_s=5.0)
            _, peak, _ = Instrumented(device)(lambda: net(**inputs))
        row[mode] = {"ms_per_pair": 1e3 * statistics.median(times) / b, "peak_mib": peak / 2**20, "batch": b}
    return row


def training_run(device: torch.device, out: Path, small: bool) -> dict:
    """A short ``lecot-paper`` training on geometric pairs written to ``out``: iterations a second, first and last
    losses."""
    from matchers.training import data as tdata
    from matchers.training.train import parse_args, train

    from ..dump import geometric_pairs
    dump = out / "geometric.h5"
    if not dump.exists():
        tdata.write_pairs(dump, geometric_pairs(8 if small else 64, np.random.default_rng(0), n_corr=256))
    iters = 4 if small else 60
    args = parse_args(["--model", "lecot-paper", "--train", str(dump), "--iters", str(iters), "--batch", "4",
                       "--num-corr", "128" if small else "1000", "--device", device.type, "--out", str(out / "run"),
                       "--log-every", "1", "--val-every", str(iters), "--save-every", str(iters),
                       "--geo-warmup", "0", "--no-progress"])
    start = time.perf_counter()
    with contextlib.redirect_stderr(io.StringIO()):
        summary = train(args)
    wall = time.perf_counter() - start
    with open(out / "run" / "log.csv") as f:
        losses = [float(line.split(",")[1]) for line in f.read().splitlines()[1:] if line.split(",")[1]]
    return {"iterations": summary["iterations"], "wall_s": wall, "iters_per_s": summary["iterations"] / wall,
            "loss_first": losses[0], "loss_last": losses[-1]}


def localization(device: torch.device, out: Path, small: bool) -> dict:
    """``localize --matcher lecot`` on the embedded scene (or a small town) on ``device``: table and stage times."""
    from .. import localize
    argv = ["--dataset", "synthetic", "--matcher", "lecot", "--set", f"device={device.type}", "--no-report",
            "--outputs", str(out / "localize")]
    if small:
        from ..datasets import synthetic
        town = out / "town" / "synthetic"
        if not (town / "scene.json").exists():
            synthetic.generate(town, seed=0, num_db=12, num_day=3, num_night=3, width=640, height=480)
        argv += ["--data-dir", str(town), "--set", "extract.max_keypoints=1024"]
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        code = localize.main(argv)
    manifest = json.loads((out / "localize" / "manifest.json").read_text())
    return {"exit": code, "wall_s": time.perf_counter() - start, "command": "python -m loc_pipeline.localize "
            + shlex.join(argv), "timings_s": manifest["timings_s"],
            "summary": manifest.get("evaluation", {}).get("summary", {})}


def markdown(result: dict) -> str:
    """The report of one run."""
    m = result["machine"]
    lines = [f"## GPU check, {result['date']}", "", f"`{result['command']}`", "",
             f"- device `{m['device']}`" + (f" ({m['gpu']})" if m.get("gpu") else "") + f", CPU {m['cpu']}, "
             f"torch {m['torch']}", "", "### Equivalence with the CPU in float64", ""]
    lines += markdown_table(["preset", "N", "max |Δ logit|", "max |Δ ê|", "decisions agree"],
                            [[r["preset"], r["n"], f"{r['logits_max_abs']:.2e}", f"{r['essential_max_abs']:.2e}",
                              f"{100 * r['decisions_agree']:.2f} %"] for r in result["equivalence"]])
    lines += ["", "### Network forward (float32)", ""]
    lines += markdown_table(["preset", "N", "ms/pair, 1 a call", "ms/pair, batched (B)", "peak MiB (1 / B)"],
                            [[r["preset"], r["n"], f"{r['single']['ms_per_pair']:.1f}",
                              f"{r['batched']['ms_per_pair']:.1f} ({r['batched']['batch']})",
                              f"{r['single']['peak_mib']:.0f} / {r['batched']['peak_mib']:.0f}"]
                             for r in result["forward"]])
    t = result["training"]
    lines += ["", f"### Training: {t['iterations']} iterations of lecot-paper in {t['wall_s']:.1f} s "
              f"({t['iters_per_s']:.2f} it/s); loss {t['loss_first']:.4f} → {t['loss_last']:.4f}", ""]
    loc = result["localization"]
    lines += [f"### Localization: `{loc['command']}`, {loc['wall_s']:.0f} s", ""]
    lines += markdown_table(["stage", "s"], [[k, f"{v:.1f}"] for k, v in loc["timings_s"].items()])
    for split, summary in loc["summary"].items():
        lines += ["", f"{split}: " + "; ".join(f"{cond} {' / '.join(f'{x:.0f}' for x in s['recall'])} %"
                                              for cond, s in summary.items())]
    return "\n".join(lines) + "\n"


def parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m loc_pipeline.bench --gpu-check", description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    p.add_argument("--small", action="store_true", help="tiny sizes, seconds on a CPU: the test of this script")
    p.add_argument("--repeats", type=int, default=5, help="timed calls a forward, at most")
    p.add_argument("--out", type=Path, default=Path("outputs") / "bench" / "gpu_check")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the four checks; write ``gpu_check.json`` and ``gpu_check.md`` to ``--out`` after each."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    try:
        device = check_device(args.device)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "machine": machine(device),
              "command": "python -m loc_pipeline.bench --gpu-check" + "".join(f" {shlex.quote(a)}" for a in argv)}
    sizes = SIZES[args.small]
    result["equivalence"] = [equivalence(p, device, sizes[0]) for p in NETWORKS]
    result["forward"] = [forward_cost(p, device, n, BATCH, args.repeats) for p in NETWORKS for n in sizes]
    synchronize(device)
    result["training"] = training_run(device, args.out, args.small)
    result["localization"] = localization(device, args.out, args.small)
    (args.out / "gpu_check.json").write_text(json.dumps(result, indent=1, default=str))
    text = markdown(result)
    (args.out / "gpu_check.md").write_text(text)
    print(text)
    return 0
