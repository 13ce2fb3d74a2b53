"""Paired differences with a bootstrap interval: what a choice between two methods measured on the same pairs (or
queries) can support.

Both methods are scored on the same items, so the interval is that of the mean of their per-item differences,
resampled over items (percentile bootstrap). A difference whose 95 % interval contains zero is within noise.
"""
from __future__ import annotations

import numpy as np

from .metrics import FAIL

BOOTSTRAP_SAMPLES = 10000


def pose_scores(rows: list[dict], degrees: float = 5.0, kind: str = "ransac") -> np.ndarray:
    """Per pair, the share of its estimates within ``degrees`` (max of the rotation and translation errors), over
    its draws (``ransac_draws``) where it has several: the mean of these is mAP at ``degrees`` (mAP5° for 5)."""
    limit = np.deg2rad(degrees)
    scores = []
    for row in rows:
        errors = [(row.get(f"err_q_{kind}", FAIL[0]), row.get(f"err_t_{kind}", FAIL[1]))]
        errors += list(row.get("ransac_draws", [])) if kind == "ransac" else []
        scores.append(float(np.mean([max(q, t) < limit for q, t in errors])))
    return np.asarray(scores)


def paired_interval(a, b, level: float = 0.95, samples: int = BOOTSTRAP_SAMPLES, seed: int = 0) -> dict:
    """The mean of ``a - b`` over items (``a``, ``b``: one score an item, the same items in the same order) and its
    ``level`` percentile bootstrap interval; ``excludes_zero`` says whether the interval lies on one side of 0."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1 or not len(a):
        raise ValueError(f"paired_interval: two score vectors of one length, got {a.shape} and {b.shape}")
    diff = a - b
    picks = np.random.default_rng(seed).integers(0, len(diff), size=(samples, len(diff)))
    means = diff[picks].mean(1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return {"mean": float(diff.mean()), "lo": float(lo), "hi": float(hi), "items": len(diff),
            "excludes_zero": bool(lo > 0 or hi < 0)}


def interval_table(scores: list[tuple[str, np.ndarray]], reference: str, what: str = "mAP5°") -> str:
    """Markdown: each method's ``what`` minus the reference's, with the 95 % interval, over the same items."""
    ref = dict(scores)[reference]
    lines = [f"| method | {what} | − {reference} | 95 % interval | within noise |", "|---|---|---|---|---|"]
    for name, s in scores:
        if name == reference:
            continue
        d = paired_interval(s, ref)
        lines.append(f"| {name} | {100 * s.mean():.2f} | {100 * d['mean']:+.2f} | "
                     f"[{100 * d['lo']:+.2f}, {100 * d['hi']:+.2f}] | {'no' if d['excludes_zero'] else 'yes'} |")
    lines.append(f"\n{len(ref)} items, reference {reference} at {100 * ref.mean():.2f}; paired percentile bootstrap "
                 f"over items, {BOOTSTRAP_SAMPLES} resamples; values in points.")
    return "\n".join(lines)
