"""The markdown of the benchmarks' reports (``bench.md``, the sections of docs/benchmarks.md): tables, and the line
that says what machine a run measured on."""
from __future__ import annotations

from typing import Iterable, Sequence


def markdown_row(cells: Iterable) -> str:
    """``| a | b |``: one table line, each cell as ``str`` gives it."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def markdown_table(headers: Sequence[str], rows: Iterable[Sequence]) -> list[str]:
    """A markdown table's lines: the header, its separator and one line a row."""
    return [markdown_row(headers), "|" + "---|" * len(headers), *(markdown_row(r) for r in rows)]


def loads(values: Sequence[float] | None, digits: int = 2) -> str:
    """Load averages as ``0.52, 0.61, 0.70`` (empty where the platform gave none)."""
    return ", ".join(f"{x:.{digits}f}" for x in values or [])


def machine_line(result: dict) -> str:
    """``- machine: CPU, N logical CPUs, torch V with T threads; load average at start …, end …``."""
    m = result["machine"]
    return (f"- machine: {m['cpu']}, {m['logical_cpus']} logical CPUs, torch {m['torch']} with {m['threads']} "
            f"threads; load average at start {loads(m['load_average'])}, end {loads(result['load_average_end'])}")
