"""``python -m experiments.results [--only NAME ...] [--list] --out DIR``: regenerate docs/results.md's tables.

Every section of ``docs/results.md`` names its ``--only NAME`` here. A section is a list of commands, run as
subprocesses (``sys.executable -m ...``, the very commands the doc shows, with ``$RUNS`` the runs folder
``--runs``) and a function that turns what they wrote (each localize run's ``table.md``/``manifest.json``, the
evaluator's printed table) into that section's markdown table. The tables go to ``DIR/results.md`` only, so
``docs/`` changes only with ``--out docs``. Localize runs resume, and a command whose output file exists is
skipped, so a section run twice recomputes nothing. Sections that need ``../shared/data`` skip where it is absent.
"""
from __future__ import annotations

if __name__ == "__main__":  # a command: its process set up before torch and pycolmap load OpenMP
    from loc_pipeline.runtime.cli import configure_process
    configure_process()

import argparse
import re
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from loc_pipeline.formats.io import atomic_write_text
from matchers.pruner import LOGIT_CUT_KEYS as CUT_KEYS

from experiments import results_tables as tables

ROOT = Path(__file__).resolve().parents[1]
RUNS_DEFAULT = Path("outputs/results")
COPIED = ("table.md", "manifest.json")
PLAIN = re.compile(r"[\w$./:=,@%+-]+")


class StepError(RuntimeError):
    """A section's command exited with an error."""


@dataclass(frozen=True)
class Step:
    """One command: ``key`` names its captured output (``raw/<section>/<key>.stdout`` and ``<key>/table.md``).

    ``outputs`` is the localize run's folder whose ``table.md``/``manifest.json`` are copied after it runs (the
    next matcher in the same folder overwrites them); a command whose ``creates`` file exists is skipped.
    """
    key: str
    argv: tuple[str, ...]
    outputs: str | None = None
    creates: str | None = None

    def text(self) -> str:
        """The command as the doc shows it (``$RUNS`` left for the shell)."""
        return "python -m " + " ".join(a if PLAIN.fullmatch(a) else shlex.quote(a) for a in self.argv)


@dataclass(frozen=True)
class Section:
    """A table of docs/results.md: its commands, ``render(section, raw_dir, runs_dir)`` making its table, and the
    folders it needs; ``column`` heads the table's first column."""
    name: str
    title: str
    steps: tuple[Step, ...]
    render: Callable[[Path, Path], str]
    cpu_minutes: float
    needs: tuple[str, ...] = ()
    prepare: Callable[[Path], None] | None = None
    note: str = ""
    column: str = "matcher"


def localize(key: str, run: str, *args: str) -> Step:
    return Step(key, ("loc_pipeline.localize", "--outputs", f"$RUNS/{run}", *args), outputs=f"$RUNS/{run}")


def matcher_args(key: str) -> tuple[str, ...]:
    return () if key == "NN-ratio" else ("--matcher", key)


STRECHA = ("--dataset", "strecha", "--data-dir", "../shared/data/strecha")
KITTI2 = ("--dataset", "kitti", "--data-dir", "../shared/data/train/kitti-2")
KITTI2_PAIRS = ("--set", "pairs.db.method=poses", "--set", "pairs.db.num_matched=10", "--set", "pairs.loc.method=vlad",
                "--set", "pairs.loc.num_matched=10")
VLAD10 = ("--set", "pairs.loc.method=vlad", "--set", "pairs.loc.num_matched=10")
PRUNERS = ("lecot", "oanet", "cne")
RATIO_PRUNERS = ("lecot-ratio", "oanet-ratio", "cne-ratio")
CASTLE_DUMP = Step("dump", ("loc_pipeline.dump", *STRECHA[:2], "--data-dir", "../shared/data/strecha/castle-P19",
                            "--out", "$RUNS/dumps/castle.h5"), creates="$RUNS/dumps/castle.h5")
KITTI2_DUMP = Step("dump", ("loc_pipeline.dump", *KITTI2, "--night-fraction", "0.5", "--night-seed", "2",
                            "--max-pairs", "200", "--out", "$RUNS/dumps/kitti2_val.h5"),
                   creates="$RUNS/dumps/kitti2_val.h5")
KITTI2_DUMP_V2 = Step("dump", ("loc_pipeline.dump", *KITTI2, "--night-fraction", "0.5", "--night-seed", "2",
                               "--max-pairs", "200", "--workdir", "$RUNS/dumps/work",
                               "--out", "$RUNS/dumps/kitti2_val_v2.h5"), creates="$RUNS/dumps/kitti2_val_v2.h5")
HARD20_DUMP = Step("dump", ("loc_pipeline.dump", *STRECHA, "--exclude", "castle-P19", "--night-fraction", "1",
                            "--night-seed", "11", "--min-angle", "20", "--workdir", "$RUNS/dumps/work",
                            "--out", "$RUNS/dumps/hard20.h5"), creates="$RUNS/dumps/hard20.h5")
KITTI2_DUMP_V3 = Step("dump", ("loc_pipeline.dump", *KITTI2, "--night-fraction", "0.5", "--night-seed", "2",
                               "--max-pairs", "200", "--workdir", "$RUNS/dumps/work",
                               "--out", "$RUNS/dumps/kitti2_val_v3.h5"), creates="$RUNS/dumps/kitti2_val_v3.h5")
NO_POST_STEP = ("--set", "matcher.ransac=null")
FLOOR_15 = ("--set", "matcher.min_matches=15")
RANSAC_POST_STEP = ("--set", "matcher.ransac=opencv")
RANSAC_CUTS = {"lecot": ("logit", 1.0), "oanet": (None, 2.0), "cne": (None, 1.0)}
"""Each network's logit cut that scores highest on hard20 over ten RANSAC draws a pair (LeCoT's with the decision
``logit``; the ``cuts`` section). The presets keep the cut at 0: with PROSAC, their post-step, these cuts score
lower (the headroom section)."""


def cut_spec(name: str) -> str:
    """The evaluator's ``--model`` entry of network ``name`` at its ``RANSAC_CUTS`` cut, e.g. ``lecot:logit@1``."""
    decision, cut = RANSAC_CUTS[name]
    return f"{name}{':' + decision if decision else ''}@{cut:g}"


def cut_args(name: str) -> tuple[str, ...]:
    """``--set`` arguments giving preset ``name`` its ``RANSAC_CUTS`` cut."""
    decision, cut = RANSAC_CUTS[name]
    return (*(("--set", f"matcher.decision={decision}") if decision else ()),
            "--set", f"matcher.{CUT_KEYS[name]}={cut:g}")


MEAN_ORDER = ("--set", "matcher.prosac_order=mean")
"""LeCoT's PROSAC post-step in the order of the mean of its two rules' scores instead of its decision's confidence
(``matchers.lecot``): ahead in relative pose, behind at night within (0.25 m, 2°) on the embedded scene and KITTI-2,
so not the default."""
DECISION_ORDER = ("--set", "matcher.prosac_order=decision")
"""LeCoT's PROSAC post-step in its decision's confidence, the preset's order until 2026-12-23; since then the preset
samples in the fitted order that ``lecot_wide.pth`` records (``matchers.training.fit_order``)."""


def wide_rows(name: str) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """Pruner ``name``'s localization rows on the wide candidates: without the post-step, with PROSAC (the default),
    with PROSAC and COLMAP's 15-match floor per pair (``min_matches``), with OpenCV's RANSAC as the post-step
    instead, and with PROSAC after the logit cut of ``RANSAC_CUTS``; LeCoT also with PROSAC in ``MEAN_ORDER`` and in
    ``DECISION_ORDER``."""
    plain = ("--matcher", name)
    rows = ((f"{name} without its post-step", (*plain, *NO_POST_STEP)),
            (f"{name} (the default: PROSAC post-step)", plain),
            (f"{name}, PROSAC and at least 15 matches a pair", (*plain, *FLOOR_15)),
            (f"{name}, RANSAC post-step", (*plain, *RANSAC_POST_STEP)),
            (f"{name}, logit > {RANSAC_CUTS[name][1]:g}, PROSAC post-step", (*plain, *cut_args(name))))
    if name == "lecot":
        rows += ((f"{name}, PROSAC in the mean order", (*plain, *MEAN_ORDER)),
                 (f"{name}, PROSAC in the decision's order", (*plain, *DECISION_ORDER)))
    return rows


WIDE_LOCALIZATION = (("NN-ratio", ()), *wide_rows("lecot"), *wide_rows("oanet"), *wide_rows("cne"),
                     ("AdaLAM", ("--matcher", "AdaLAM")))
"""The localization rows of the wide candidates (the pruners' default presets): NN-ratio; LeCoT, OANet and CNe
with side information on every 1-NN match up to ratio 0.95 (:func:`wide_rows`); AdaLAM."""
EVAL = ("matchers.training.evaluate",)
SEEDED = ("--threads", "1", "--seed", "0")


def evaluate(key: str, data: str, models: tuple[str, ...], *args: str) -> Step:
    return Step(key, (*EVAL, "--model", *models, "--data", f"$RUNS/dumps/{data}", *args, *SEEDED))


def headroom_steps(data: str) -> tuple[Step, ...]:
    """The headroom table's rows on one dump: every pruner on both candidate kinds with RANSAC and PROSAC, the
    baselines and the oracle, NG-RANSAC's released networks on both kinds and AdaLAM, each with both estimators; the
    wide rows are also scored over ten draws a pair of either estimator (``--draws``); on the wide candidates the
    networks decide both with their default cut at 0 and with the cuts of ``RANSAC_CUTS``, and LeCoT's default
    also with PROSAC in its mean and its fitted order."""
    nets = ("lecot:residual_or_logit", "oanet", "cne")
    cuts = tuple(cut_spec(name) for name in PRUNERS)
    steps = [evaluate(f"{kind} {est}", data, nets + (cuts if kind == "wide" else ()), "--candidates", kind,
                      "--oracle", "--estimator", est,
                      *(("--candidate-recall",) if kind == "wide" and est == "ransac" else ()),
                      *(("--draws", "10") if kind == "wide" else ()))
             for kind in ("ratio-mutual", "wide") for est in ("ransac", "prosac")]
    steps += [evaluate(f"wide prosac {order} order", data, ("lecot:residual_or_logit",), "--candidates", "wide",
                       "--no-baselines", "--estimator", "prosac", "--draws", "10", "--set", f"prosac_order={order}")
              for order in ("mean", "fitted")]
    ngransac = ("cne", "cne")
    weights = ("--weights", "ngransac-rs-r1.00", "ngransac-rs-r0.80")
    for est in ("ransac", "prosac"):
        steps += [evaluate(f"ngransac {kind} {est}", data, ngransac, *weights, "--candidates", kind, "--no-baselines",
                           "--estimator", est) for kind in ("nn", "ratio-mutual")]
        steps.append(Step(f"adalam {est}", ("experiments.adalam_eval", "--data", f"$RUNS/dumps/{data}",
                                            "--estimator", est)))
    return tuple(steps)


SWEEP_CUTS = ("-1", "-0.5", "0", "0.5", "1", "1.5", "2", "3")
SWEEPS = (("lecot:logit", SWEEP_CUTS), ("lecot:residual_or_logit", ("0", "0.5", "1", "2")), ("oanet", SWEEP_CUTS),
          ("cne", SWEEP_CUTS), ("NN-ratio", ("0.7", "0.75", "0.8", "0.85", "0.9")))
"""The cut sweeps of the wide presets' choice: each network's logit cut over one grid, LeCoT's union rule too, and
the reference's own knob, NN-ratio's ratio threshold (with the mutual check)."""


PROSAC_SWEEPS = (("lecot:logit", ("-2", "-1.5", "-1", "-0.5", "0", "0.5", "1", "2")),
                 ("lecot:residual_or_logit", ("-2", "-1.5", "-1", "-0.5", "0", "1")),
                 ("oanet", ("-2", "-1.5", "-1", "-0.5", "0", "0.5", "1", "2")))
"""The same sweeps with PROSAC, the presets' post-step, around the cuts RANSAC prefers and below 0."""


def sweep_steps(data: str) -> tuple[Step, ...]:
    """``cut_sweep`` of every network of ``SWEEPS`` on the wide candidates of one dump, ten RANSAC draws a pair, and
    of ``PROSAC_SWEEPS`` with ten PROSAC draws."""
    def step(model, cuts, *prosac):
        return Step(f"{Path(data).stem} {model}{' prosac' if prosac else ''}",
                    ("experiments.cut_sweep", "--model", model, "--data", f"$RUNS/dumps/{data}", "--cuts", *cuts,
                     "--draws", "10", *prosac, "--threads", "1"))
    return (*(step(model, cuts) for model, cuts in SWEEPS),
            *(step(model, cuts, "--estimator", "prosac") for model, cuts in PROSAC_SWEEPS))


def sections() -> list[Section]:
    """The registry, in the order of docs/results.md."""
    nn_4096 = localize("NN-ratio", "synthetic-4096")
    south = "$RUNS/south-queries.txt"
    return [
        Section("embedded-nn-ratio", "The embedded scene, NN-ratio", (nn_4096,), tables.render_condition_table, 4),
        Section("embedded-matchers", "The embedded scene, every matcher on the NN-ratio matches", (nn_4096, *(
            localize(m, "synthetic-4096", "--matcher", m) for m in (*RATIO_PRUNERS, "NN-mutual"))),
            tables.render_matcher_rows, 25),
        Section("embedded-paper-protocol", "The embedded scene, LeCoT with the papers' protocol", (
            nn_4096, localize("lecot, the papers' protocol", "synthetic-4096", "--matcher", "lecot-paper")),
            tables.render_matcher_rows, 50),
        Section("embedded-1024", "The embedded scene at 1024 keypoints, NN-ratio",
                (localize("NN-ratio", "synthetic-1024", "--set", "extract.max_keypoints=1024"),),
                tables.render_matcher_rows, 2),
        Section("strecha-night", "Strecha with night-like queries, every matcher", tuple(
            localize(m, "strecha-night", *STRECHA, "--night-queries", "100", *matcher_args(m))
            for m in ("NN-ratio", *RATIO_PRUNERS)), tables.render_matcher_rows, 40, needs=("../shared/data/strecha",)),
        Section("kitti2-night", "KITTI-2 with night-like queries, every matcher", tuple(
            localize(m, "kitti2-night", *KITTI2, "--night-queries", "100", *KITTI2_PAIRS, *matcher_args(m))
            for m in ("NN-ratio", *RATIO_PRUNERS)), tables.render_matcher_rows, 40,
            needs=("../shared/data/train/kitti-2",)),
        Section("strecha-night-wide", "Strecha with night-like queries, wide candidates", tuple(
            localize(key, "strecha-night-wide", *STRECHA, "--night-queries", "100", *args)
            for key, args in WIDE_LOCALIZATION), tables.render_matcher_rows, 106, needs=("../shared/data/strecha",)),
        Section("kitti2-night-wide", "KITTI-2 with night-like queries, wide candidates", tuple(
            localize(key, "kitti2-night", *KITTI2, "--night-queries", "100", *KITTI2_PAIRS, *args)
            for key, args in (("NN-ratio", ()), *wide_rows("lecot"))), tables.render_matcher_rows, 125,
            needs=("../shared/data/train/kitti-2",)),
        Section("embedded-wide", "The embedded scene, wide candidates", tuple(
            localize(key, "synthetic-4096", *args) for key, args in WIDE_LOCALIZATION),
            tables.render_matcher_rows, 103),
        Section("castle-pose", "Relative pose on castle-P19, every pruner and candidates", (
            CASTLE_DUMP,
            evaluate("ratio-mutual", "castle.h5", ("lecot:residual_or_logit", "oanet", "cne", "lecot"),
                     "--candidates", "ratio-mutual", "--no-baselines"),
            evaluate("nn", "castle.h5", PRUNERS)), tables.render_evaluator_rows, 15,
            needs=("../shared/data/strecha/castle-P19",)),
        Section("kitti2-pose", "Relative pose on held-out KITTI-2, every pruner and candidates", (
            KITTI2_DUMP,
            evaluate("ratio-mutual", "kitti2_val.h5", ("lecot:residual_or_logit", "lecot", "lecot:logit", "oanet",
                                                       "cne"), "--candidates", "ratio-mutual", "--no-baselines"),
            evaluate("union", "kitti2_val.h5", ("lecot",), "--candidates", "union", "--no-baselines"),
            evaluate("nn", "kitti2_val.h5", ("lecot", "lecot:logit", "lecot:residual_or_logit", "oanet", "cne"))),
            tables.render_evaluator_rows, 25, needs=("../shared/data/train/kitti-2",)),
        Section("vlad-embedded", "VLAD retrieval against exhaustive query pairs, the embedded scene", (
            localize("exhaustive", "synthetic-4096"),
            localize("VLAD top-10, re-ranked from the top 30 (default)", "synthetic-vlad10", *VLAD10),
            localize("VLAD top-10, re-ranked from the top 20", "synthetic-vlad10-rerank20", *VLAD10,
                     "--set", "retrieval.rerank_candidates=20"),
            localize("VLAD top-10, no re-ranking", "synthetic-vlad10-norerank", *VLAD10,
                     "--set", "retrieval.rerank_candidates=0")),
            tables.render_retrieval_rows, 15, column="pairs"),
        Section("vlad-strecha", "VLAD retrieval against exhaustive query pairs, Strecha", (
            localize("exhaustive", "strecha", *STRECHA),
            localize("VLAD top-5, re-ranked (default)", "strecha-vlad5", *STRECHA, "--set", "pairs.loc.method=vlad",
                     "--set", "pairs.loc.num_matched=5")), tables.render_pooled_rows, 10,
            needs=("../shared/data/strecha",), column="pairs"),
        Section("custom-photos", "Photos only: South Building with --dataset custom", (
            localize("south", "south-custom", "--dataset", "custom", "--images",
                     "../shared/data/train/south-building/images", "--queries", south,
                     "--set", "extract.max_keypoints=2048"),), tables.render_custom, 30,
            needs=("../shared/data/train/south-building",), prepare=write_south_queries),
        Section("lecot-bf16", "LeCoT in bf16 on the CPU", (
            KITTI2_DUMP, Step("amp", ("loc_pipeline.bench.amp", "--data", "$RUNS/dumps/kitti2_val.h5",
                                      "--every", "10", "--threads", "1"))), tables.render_amp, 8,
            needs=("../shared/data/train/kitti-2",)),
        Section("headroom", "The headroom above NN-ratio: wide candidates, side information, estimators", (
            HARD20_DUMP, KITTI2_DUMP_V3, *headroom_steps("hard20.h5"), *headroom_steps("kitti2_val_v3.h5")),
            tables.render_evaluator_rows, 275, needs=("../shared/data/strecha", "../shared/data/train/kitti-2")),
        Section("cuts", "The logit cut of the wide candidates, swept on hard20", (
            HARD20_DUMP, KITTI2_DUMP_V3, *sweep_steps("hard20.h5"), *sweep_steps("kitti2_val_v3.h5")),
            tables.render_sweeps, 75, needs=("../shared/data/strecha", "../shared/data/train/kitti-2")),
        Section("dumps", "Bundled weights on dumps of the pipeline's features", (
            KITTI2_DUMP_V2,
            evaluate("nn", "kitti2_val_v2.h5", PRUNERS, "--candidates", "nn"),
            evaluate("ratio-mutual", "kitti2_val_v2.h5", ("lecot", "lecot:residual_or_logit", "oanet", "cne"),
                     "--candidates", "ratio-mutual")), tables.render_evaluator_rows, 60,
            needs=("../shared/data/train/kitti-2",)),
    ]


SOUTH_IMAGES = ROOT.parent / "shared" / "data" / "train" / "south-building"


def write_south_queries(runs: Path) -> None:
    """``$RUNS/south-queries.txt``: every 25th South Building image from the 13th, with the calibration of
    ``cameras_3072x2304.txt`` scaled to the 1200×900 images."""
    line = (SOUTH_IMAGES / "cameras_3072x2304.txt").read_text().splitlines()[-1].split()
    model, width, height, params = line[1], float(line[2]), float(line[3]), [float(v) for v in line[4:]]
    scale = 1200 / width
    if abs(height * scale - 900) > 1e-6 or model != "SIMPLE_RADIAL":
        raise StepError(f"{SOUTH_IMAGES / 'cameras_3072x2304.txt'}: expected a SIMPLE_RADIAL 4:3 camera")
    f, cx, cy, k = params[0] * scale, params[1] * scale, params[2] * scale, params[3]
    names = sorted(p.name for p in (SOUTH_IMAGES / "images").iterdir())[12::25]
    atomic_write_text(runs / "south-queries.txt",
                      "".join(f"{n} SIMPLE_RADIAL 1200 900 {f:g} {cx:g} {cy:g} {k:g}\n" for n in names))


def resolve(arg: str, runs: Path) -> str:
    return arg.replace("$RUNS", str(runs))


def run_step(section: Section, step: Step, runs: Path, raw: Path) -> str:
    """Run one command (or skip it when its ``creates`` file exists); returns a one-line log entry."""
    if step.creates and Path(resolve(step.creates, runs)).exists():
        return f"{step.text()}  (skipped: {resolve(step.creates, runs)} exists)"
    raw.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", *(resolve(a, runs) for a in step.argv)]
    print(f"[{section.name}] {step.text()}", flush=True)
    start = time.perf_counter()
    with open(raw / f"{step.key}.stdout", "w") as out, open(raw / f"{step.key}.stderr", "w") as err:
        rc = subprocess.run(argv, cwd=ROOT, stdout=out, stderr=err).returncode
    wall = time.perf_counter() - start
    if rc != 0:
        tail = (raw / f"{step.key}.stderr").read_text().strip().splitlines()[-5:]
        raise StepError(f"`{step.text()}` exited with {rc} after {wall:.0f} s: " + " / ".join(tail))
    if step.outputs:
        folder = Path(resolve(step.outputs, runs))
        (raw / step.key).mkdir(exist_ok=True)
        for name in COPIED:
            if (folder / name).exists():
                shutil.copy2(folder / name, raw / step.key / name)
    return f"{step.text()}  ({wall:.0f} s)"


def missing_needs(section: Section) -> list[str]:
    return [n for n in section.needs if not (ROOT / n).exists()]


def run_section(section: Section, runs: Path) -> str:
    """The section's markdown for results.md: its commands, where and when they ran, and its table."""
    head = [f"## {section.title}", "", f"`--only {section.name}`", ""]
    missing = missing_needs(section)
    if missing:
        message = f"skipped: {', '.join(missing)} is absent (the section needs ../shared/data)"
        print(f"[{section.name}] {message}", flush=True)
        return "\n".join(head + [message, ""])
    raw = runs / "raw" / section.name
    if section.prepare is not None:
        section.prepare(runs)
    log = [run_step(section, step, runs, raw) for step in section.steps]
    when = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    table = section.render(section, raw, runs)
    if not section.steps:
        return "\n".join(head + [table, ""])
    return "\n".join(head + ["```", *log, "```", "", f"Measured {when} on {machine_line()}.", "", table, ""])


def machine_line() -> str:
    import torch

    from loc_pipeline.bench.machine import machine
    info = machine(torch.device("cpu"))
    return f"{info['cpu']} ({info['logical_cpus']} logical CPUs, torch {info['torch']}, {info['threads']} threads)"


def list_sections(chosen: list[Section]) -> str:
    lines = []
    for s in chosen:
        missing = missing_needs(s)
        lines.append(f"{s.name}: {s.title} — about {s.cpu_minutes:g} min on 2 CPU cores (rough)"
                     + (f" (needs {', '.join(missing)}: absent, would skip)" if missing else "")
                     + (f" ({s.note})" if s.note else ""))
        lines += [f"    {step.text()}" for step in s.steps]
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.results", description=__doc__.split("\n")[0])
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only these sections (see --list)")
    p.add_argument("--list", action="store_true", help="print the sections, their commands and CPU-time estimates")
    p.add_argument("--out", type=Path, help="folder of the generated results.md (docs/ only when given as docs)")
    p.add_argument("--runs", type=Path, default=RUNS_DEFAULT,
                   help=f"folder of the runs, $RUNS in the commands (default {RUNS_DEFAULT})")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    registry = {s.name: s for s in sections()}
    unknown = [n for n in args.only or [] if n not in registry]
    if unknown:
        print(f"error: --only: unknown section(s) {', '.join(unknown)}; choose from {', '.join(registry)}",
              file=sys.stderr)
        return 2
    chosen = [registry[n] for n in args.only] if args.only else list(registry.values())
    if args.list:
        print(list_sections(chosen))
        return 0
    if args.out is None:
        print("error: --out DIR is required (results.md is written there)", file=sys.stderr)
        return 2
    runs = args.runs if args.runs.is_absolute() else ROOT / args.runs
    parts, failed = [f"# Results regenerated by `python -m experiments.results`", "",
                     f"`$RUNS` is `{args.runs}`.", ""], []
    for section in chosen:
        try:
            parts.append(run_section(section, runs))
        except (StepError, OSError, ValueError, KeyError) as err:
            failed.append(section.name)
            print(f"[{section.name}] error: {err}", file=sys.stderr)
            parts.append(f"## {section.title}\n\n`--only {section.name}`\n\nfailed: {err}\n")
    atomic_write_text(args.out / "results.md", "\n".join(parts))
    print(f"results: {args.out / 'results.md'}" + (f" (failed: {', '.join(failed)})" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
