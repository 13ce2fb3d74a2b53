"""The markdown tables of docs/results.md, made from what ``experiments.results`` ran: a localize run's
``table.md`` and ``manifest.json`` (copied to ``raw/<section>/<key>/``), the evaluator's and the bf16 benchmark's
printed output (``raw/<section>/<key>.stdout``). Cells keep the digits the tools printed; ``100.0`` is shown as
``100``, nothing is rounded."""
from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass
from pathlib import Path

POOLED = re.compile(r"^all \d+ splits pooled$")
RELEVANT_SHARE = 0.2


class TableError(ValueError):
    """A run's output is not what the section's table is made from."""


@dataclass
class Table:
    """One accuracy table of ``table.md``: threshold labels and, per condition, recall cells, localized, medians."""
    title: str
    thresholds: list[str]
    rows: dict[str, dict]


def parse_localize_tables(text: str) -> list[Table]:
    """Every table of a ``table.md`` (loc_pipeline.evaluate.format_table), in order."""
    found: list[Table] = []
    title = ""
    for line in (s.strip() for s in text.splitlines()):
        if line.startswith("**") and line.endswith("**"):
            title = line.strip("*")
        elif line.startswith("| condition |"):
            found.append(Table(title, [c.strip() for c in line.strip("|").split("|")[1:-2]], {}))
        elif line.startswith("| ") and found:
            cond, *recall, localized, median = (c.strip() for c in line.strip("|").split("|"))
            found[-1].rows[cond] = {"recall": recall, "localized": localized, "median": median}
    return found


def main_table(text: str, source: Path | str = "table.md") -> Table:
    """The table a section reports: the pooled one of a multi-split run, else the only one."""
    found = parse_localize_tables(text)
    pooled = [t for t in found if POOLED.match(t.title)]
    if pooled:
        return pooled[0]
    if len(found) != 1:
        raise TableError(f"{source}: expected one accuracy table or a pooled one, found {len(found)}")
    return found[0]


def read_table(raw: Path, key: str) -> Table:
    path = raw / key / "table.md"
    if not path.exists():
        raise TableError(f"{path}: missing (the localize run of '{key}' wrote no table.md)")
    return main_table(path.read_text(), path)


def short(cell: str) -> str:
    return cell[:-2] if cell.endswith(".0") else cell


def recall_cell(row: dict) -> str:
    """``100 / 100 / 100``, with ``(k/n localized)`` where some queries got no pose."""
    done, total = row["localized"].split("/")
    return " / ".join(short(c) for c in row["recall"]) + (f" ({row['localized']} localized)" if done != total else "")


def condition_table(table: Table) -> str:
    """The table as ``format_table`` printed it, without its title."""
    lines = ["| condition | " + " | ".join(table.thresholds) + " | localized | median e_t, e_R |",
             "|" + "---|" * (len(table.thresholds) + 3)]
    lines += [f"| {c} | {' | '.join(r['recall'])} | {r['localized']} | {r['median']} |" for c, r in table.rows.items()]
    return "\n".join(lines)


def render_condition_table(section, raw: Path, runs: Path) -> str:
    return condition_table(read_table(raw, section.steps[0].key))


def conditions(table: Table) -> list[str]:
    named = [c for c in table.rows if c != "all"]
    return named or ["all"]


def render_matcher_rows(section, raw: Path, runs: Path, extra=None) -> str:
    """One row per command: ``| key | day | night |`` (the conditions of the first run)."""
    first = read_table(raw, section.steps[0].key)
    conds = conditions(first)
    head = f"| {section.column} | " + " | ".join(
        f"{c} {' / '.join(first.thresholds)}" if i == 0 else f"{c}, same thresholds" for i, c in enumerate(conds))
    lines = [head + (" | " + extra[0] if extra else "") + " |", "|---|" + "---|" * (len(conds) + bool(extra))]
    for step in section.steps:
        table = read_table(raw, step.key)
        cells = [recall_cell(table.rows[c]) if c in table.rows else "—" for c in conds]
        if extra:
            cells.append(extra[1](raw, step))
        lines.append(f"| {step.key} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def recall_at_10(raw: Path, step) -> str:
    """Recall@K of a VLAD run's query pairs against the rendered covisibility (share ≥ 20 % of the query's view),
    ``day / night / all``; ``—`` for exhaustive pairs."""
    manifest = json.loads((raw / step.key / "manifest.json").read_text())
    pairs_path = Path(manifest["pairs_loc"])
    if "vlad" not in pairs_path.name:
        return "—"
    scene = json.loads((Path(manifest["image_dir"]).parent / "scene.json").read_text())
    got: dict[str, set[str]] = {}
    for line in pairs_path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            q, db = line.split()[:2]
            got.setdefault(q, set()).add(db)
    hits: dict[str, list[bool]] = {}
    for q, entry in scene["query_overlap"].items():
        relevant = {db for db, share in entry["covisible"] if float(share) >= RELEVANT_SHARE}
        if relevant:
            hit = bool(got.get(q, set()) & relevant)
            hits.setdefault(q.split("/")[-2], []).append(hit)
            hits.setdefault("all", []).append(hit)
    return " / ".join(f"{sum(h) / len(h):.2f}" for c, h in sorted(hits.items(), key=lambda kv: kv[0] == "all"))


def render_retrieval_rows(section, raw: Path, runs: Path) -> str:
    return render_matcher_rows(section, raw, runs, extra=("Recall@10 day / night / all", recall_at_10))


def render_pooled_rows(section, raw: Path, runs: Path) -> str:
    """``| pairs | recall | localized | median |`` of each run's pooled table (one condition)."""
    first = read_table(raw, section.steps[0].key)
    lines = [f"| {section.column} | {' / '.join(first.thresholds)} | localized | median e_t, e_R |",
             "|---|---|---|---|"]
    for step in section.steps:
        table = read_table(raw, step.key)
        cond = "all" if "all" in table.rows else next(iter(table.rows))
        row = table.rows[cond]
        lines.append(f"| {step.key} | {' / '.join(short(c) for c in row['recall'])} | {row['localized']} | "
                     f"{row['median']} |")
    return "\n".join(lines)


DRAWS_HEAD_RE = re.compile(r"^\| method \| mAP5° \w+, mean ± sd \|")
"""How the evaluator's table of draws (``--draws``) begins, whichever its estimator."""


def evaluator_rows(path: Path) -> tuple[list[str], str]:
    """The method rows and the ``N pairs; values in %.`` line of one evaluator run's main printed table."""
    if not path.exists():
        raise TableError(f"{path}: missing (the evaluator's printed table)")
    lines = path.read_text().splitlines()
    end = next((i for i, s in enumerate(lines) if re.match(r"^\d+ pairs; values in %\.", s)), None)
    rows = [s for s in lines[:end] if s.startswith("| ") and not s.startswith("| method |")]
    if not rows or end is None:
        raise TableError(f"{path}: no evaluator table in it")
    return rows, lines[end]


def draws_rows(path: Path) -> tuple[list[str], list[str], str]:
    """The header lines, rows and footer of one evaluator run's table of draws (``--draws``), as printed."""
    lines = path.read_text().splitlines() if path.exists() else []
    start = next((i for i, s in enumerate(lines) if DRAWS_HEAD_RE.match(s)), None)
    if start is None:
        raise TableError(f"{path}: no table of draws in it")
    end = next(i for i in range(start, len(lines)) if " draws each (" in lines[i])
    rows = [s for s in lines[start + 2:end] if s.startswith("| ")]
    return lines[start:start + 2], rows, lines[end]


def render_evaluator_rows(section, raw: Path, runs: Path) -> str:
    """Every evaluator run's rows in one table, in the order of the commands; the rows of the runs with
    ``--draws`` also in a table of their draws, one per estimator."""
    rows, footer, draws = [], "", {}
    for step in section.steps:
        if step.argv[0] != "matchers.training.evaluate":
            continue
        got, footer = evaluator_rows(raw / f"{step.key}.stdout")
        rows += [estimator_named(row, step.argv) for row in got]
        if "--draws" in step.argv:
            draws_head, got, draws_footer = draws_rows(raw / f"{step.key}.stdout")
            kept, _ = draws.setdefault(tuple(draws_head), ([], draws_footer))
            kept += got
    head = ("| method | precision | recall | F-score | mAP5° RANSAC | mAP20° RANSAC | mAP5° no RANSAC | "
            "mAP20° no RANSAC |\n|---|---|---|---|---|---|---|---|")
    out = [head, *rows, "", footer.split(" Pose by ")[0]]
    for draws_head, (got, draws_footer) in draws.items():
        out += ["", *draws_head, *got, "", draws_footer]
    return "\n".join(out)


def estimator_named(row: str, argv) -> str:
    """An evaluator row of a run with ``--estimator prosac`` or ``magsac`` with the estimator in its method cell
    (the baselines' rows name it already), so that it reads right under the section's RANSAC columns."""
    est = argv[list(argv).index("--estimator") + 1] if "--estimator" in argv else "ransac"
    label = {"prosac": "PROSAC", "magsac": "MAGSAC"}.get(est)
    cells = row.split("|")
    if label is None or label in cells[1]:
        return row
    return "|".join([cells[0], f" {cells[1].strip()}, {label} ", *cells[2:]])


def render_sweeps(section, raw: Path, runs: Path) -> str:
    """Each ``cut_sweep`` run's printed table under the run's name, in the order of the commands."""
    out = []
    for step in section.steps:
        if step.argv[0] != "experiments.cut_sweep":
            continue
        path = raw / f"{step.key}.stdout"
        lines = path.read_text().splitlines() if path.exists() else []
        if not any(s.startswith("| ") for s in lines):
            raise TableError(f"{path}: no cut_sweep table in it")
        out += [f"**{step.key}**", "", *"\n".join(lines).strip().splitlines(), ""]
    return "\n".join(out).rstrip()


def render_custom(section, raw: Path, runs: Path) -> str:
    """The map's statistics (``derived/reference/manifest.json``) and how many queries got a pose."""
    manifest = json.loads((raw / section.steps[0].key / "manifest.json").read_text())
    folder = Path(manifest["results"]).parent
    stats = json.loads((folder / "derived" / "reference" / "manifest.json").read_text())["stats"]
    with open(manifest["log"]) as f:
        log = list(csv.DictReader(f))
    localized = sum(r["success"].strip().lower() in ("1", "true") for r in log)
    return "\n".join([
        "| map images registered | models | 3D points | mean track length | mean reprojection error | "
        "queries localized |", "|---|---|---|---|---|---|",
        f"| {stats['registered']}/{stats['images']} | {stats['models'] or 1} | {stats['points3D']:,} | "
        f"{stats['mean_track_length']:.2f} | {stats['mean_reprojection_error_px']:.2f} px | {localized}/{len(log)} |"])


AMP_TIME = re.compile(r"fp32 (\d+) ms, bf16 autocast (\d+) ms \(([\d.]+)x\)")
AMP_AGREE = re.compile(r"decisions agree on ([\d.]+ %) of (\d+) candidates over (\d+) pairs of \S+; "
                       r"in the worst pair ([\d.]+ %) differ")


def render_amp(section, raw: Path, runs: Path) -> str:
    """``loc_pipeline.bench.amp``'s two printed lines as one row (or its 'no bf16 units' line)."""
    text = (raw / "amp.stdout").read_text()
    timing, agree = AMP_TIME.search(text), AMP_AGREE.search(text)
    if not timing or not agree:
        return text.strip()
    return "\n".join([
        "| fp32 | bf16 autocast | speed-up | decisions that agree | worst pair differs |",
        "|---|---|---|---|---|",
        f"| {timing[1]} ms | {timing[2]} ms | {timing[3]}x | {agree[1]} of {agree[2]} candidates over {agree[3]} pairs "
        f"| {agree[4]} |"])


def render_placeholder(section, raw: Path, runs: Path) -> str:
    return f"({section.note})"
