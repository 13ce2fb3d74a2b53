"""``python -m loc_pipeline.compare RUN_A RUN_B [--pair RUN_A RUN_B ...] [--threshold M DEG]``: is run A's
localization better than run B's on the same queries, beyond noise?

Both run folders (of ``loc_pipeline.localize``, with ground truth) hold ``errors.csv`` per split. For each condition
(day, night, all) the command prints each run's share of queries within the threshold, the paired difference A − B
and its 95 % bootstrap interval over queries (:func:`matchers.training.intervals.paired_interval`), and whether the
interval excludes zero. ``--pair`` adds the runs of another scene: the queries of every scene are pooled, each
paired with itself. Two runs of one scene must hold the same queries.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from matchers.base import USER_ERROR_EXIT, UserError
from matchers.training.intervals import paired_interval


class CompareError(UserError, ValueError):
    """A run folder without per-query errors, or two runs of different queries."""


def query_errors(run: Path) -> dict[str, tuple[str, float, float]]:
    """``{split/name: (condition, e_t, e_R)}`` of every ``errors.csv`` under run folder ``run``."""
    files = sorted(Path(run).rglob("errors.csv"))
    if not files:
        raise CompareError(f"{run}: no errors.csv (a run of loc_pipeline.localize with ground truth writes one)")
    out = {}
    for path in files:
        split = str(path.parent.relative_to(run))
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                out[f"{split}/{row['name']}"] = (row["condition"], float(row["error_t_m"]), float(row["error_R_deg"]))
    return out


def paired_errors(run_a: Path, run_b: Path) -> tuple[dict, dict]:
    """The per-query errors of two runs of one scene, checked to hold the same queries."""
    a, b = query_errors(run_a), query_errors(run_b)
    if set(a) != set(b):
        only = sorted(set(a) ^ set(b))[:5]
        raise CompareError(f"{run_a} and {run_b} hold other queries (e.g. {', '.join(only)}): compare runs of one "
                           "dataset and split")
    return a, b


def compare(run_a: Path, run_b: Path, metres: float, degrees: float,
            more: Sequence[tuple[Path, Path]] = ()) -> list[dict]:
    """Per condition and for all queries: the runs' shares within (``metres``, ``degrees``) and their paired
    interval; ``more`` holds further (A, B) runs of other scenes, pooled with the first."""
    a, b = {}, {}
    for scene, (ra, rb) in enumerate([(run_a, run_b), *more]):
        ea, eb = paired_errors(Path(ra), Path(rb))
        a.update({f"{scene}/{n}": e for n, e in ea.items()})
        b.update({f"{scene}/{n}": e for n, e in eb.items()})
    names = sorted(a)
    rows = []
    for condition in sorted({a[n][0] for n in names}) + ["all"]:
        chosen = [n for n in names if condition == "all" or a[n][0] == condition]
        within = [np.array([e[n][1] <= metres and e[n][2] <= degrees for n in chosen], float) for e in (a, b)]
        rows.append({"condition": condition, "queries": len(chosen), "a": float(within[0].mean()),
                     "b": float(within[1].mean()), **paired_interval(within[0], within[1])})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m loc_pipeline.compare", description=__doc__.splitlines()[0])
    p.add_argument("run_a", type=Path)
    p.add_argument("run_b", type=Path)
    p.add_argument("--pair", type=Path, nargs=2, action="append", default=[], metavar=("RUN_A", "RUN_B"),
                   help="the two runs of another scene, pooled with the first (repeatable)")
    p.add_argument("--threshold", type=float, nargs=2, default=(0.25, 2.0), metavar=("METRES", "DEGREES"))
    a = p.parse_args(argv)
    try:
        rows = compare(a.run_a, a.run_b, *a.threshold, more=a.pair)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return USER_ERROR_EXIT
    m, d = a.threshold
    print(f"| condition | queries | A within ({m:g} m, {d:g}°) | B | A − B | 95 % interval | within noise |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['condition']} | {r['queries']} | {100 * r['a']:.1f} | {100 * r['b']:.1f} | {100 * r['mean']:+.1f} | "
              f"[{100 * r['lo']:+.1f}, {100 * r['hi']:+.1f}] | {'no' if r['excludes_zero'] else 'yes'} |")
    for ra, rb in [(a.run_a, a.run_b), *a.pair]:
        print(f"\nA: {ra}\nB: {rb}", end="")
    print("\npaired percentile bootstrap over queries; values in % of queries.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
