"""LeCoT in bf16 on the CPU against fp32: time per pair at N candidates, and how often the inlier decision agrees.

``python -m loc_pipeline.bench.amp --data kitti2_val.h5 [--weights W] [--n 2000] [--every 10] [--threads 1]``
prints both timings (median of ``--repeats`` calls, after a warm-up) and the share of candidates whose
paper-rule decision (residual to E below ``matchers.protocol.GT_INLIER_THRESHOLD``) is the same under
``torch.autocast("cpu", torch.bfloat16)`` as in fp32, over every ``--every``-th pair of an OANet-format dump.
On a CPU without bf16 units it says so.
"""
from __future__ import annotations

if __name__ == "__main__":  # a command: its process set up before torch and pycolmap load OpenMP
    from loc_pipeline.runtime.cli import configure_process
    configure_process()

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from matchers.protocol import GT_INLIER_THRESHOLD
from matchers.training.data import read_pairs
from matchers.training.evaluate import load_model
from matchers.training.train import cpu_has_bf16


def forward(net, xs: torch.Tensor, amp: bool) -> dict:
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
        return net(xs)


def time_per_pair(net, xs: torch.Tensor, amp: bool, repeats: int) -> float:
    forward(net, xs, amp)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        forward(net, xs, amp)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def agreement(net, pairs: list[dict], amp: tuple[bool, bool] = (False, True)) -> tuple[int, int, float]:
    """Candidates whose paper-rule decision is the same under the two precisions ``amp`` (fp32, bf16 autocast):
    ``(agreeing, total, largest share differing in one pair)``."""
    agree = total = 0
    worst = 0.0
    for pair in pairs:
        x = torch.from_numpy(np.ascontiguousarray(pair["xs"].reshape(-1, 4), np.float32))[None, None]
        da, db = (forward(net, x, on)["residuals"][0].float() < GT_INLIER_THRESHOLD for on in amp)
        agree += int((da == db).sum())
        total += da.numel()
        worst = max(worst, float((da != db).float().mean()))
    return agree, total, worst


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, required=True, help="OANet-format dump (loc_pipeline.dump)")
    p.add_argument("--weights", type=Path, default=None, help="LeCoT weights (default: the lecot-paper preset's bundled file)")
    p.add_argument("--n", type=int, default=2000, help="candidates of the timed pair")
    p.add_argument("--every", type=int, default=10, help="use every k-th pair for the agreement")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    if not cpu_has_bf16():
        print("this CPU has no bf16 units (AVX512-BF16 or AMX): bf16 autocast would be emulated; keep fp32")
        return 0
    torch.set_num_threads(a.threads)
    net = load_model("lecot-paper", a.weights).eval()
    pairs = read_pairs(a.data)[:: a.every]
    xs = torch.from_numpy(np.ascontiguousarray(pairs[0]["xs"].reshape(-1, 4)[: a.n], np.float32))[None, None]
    t32, t16 = (time_per_pair(net, xs, amp, a.repeats) for amp in (False, True))
    agree, total, worst = agreement(net, pairs)
    print(f"LeCoT, N = {xs.shape[2]}, {a.threads} thread(s): fp32 {1000 * t32:.0f} ms, bf16 autocast "
          f"{1000 * t16:.0f} ms ({t32 / t16:.2f}x)")
    print(f"decisions agree on {100 * agree / total:.2f} % of {total} candidates over {len(pairs)} pairs of "
          f"{a.data.name}; in the worst pair {100 * worst:.1f} % differ")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
