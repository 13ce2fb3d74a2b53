"""The code's shape as a checked contract: the import layers of pyproject.toml (docs/usage.md), no import cycle
between any two modules, no function too long to hold in mind (the synthetic renderer's texture painters
excepted), and no help text or Markdown link that sends the reader to a page that is not there."""
from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("loc_pipeline", "matchers")
MAX_FUNCTION_LINES = 80
LONG_FUNCTIONS_ALLOWED = {"loc_pipeline/datasets/synthetic/render.py"}


def test_import_layers_are_kept():
    """import-linter's contracts of pyproject.toml: a lower layer never imports a higher one.

    It runs in a process of its own: import-linter configures logging with ``dictConfig``, which disables every
    logger that exists, the project's included.
    """
    code = ("import sys; from importlinter.cli import lint_imports; "
            f"sys.exit(lint_imports(config_filename={str(ROOT / 'pyproject.toml')!r}, no_cache=True))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, f"an import breaks a contract of [tool.importlinter] in pyproject.toml:\n{done.stdout}"


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's components of ``graph`` with more than one member (import cycles)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []
    counter = [0]
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10 * len(graph) + 100))

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_strongly_connected_finds_a_cycle():
    assert strongly_connected({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert strongly_connected({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_between_modules():
    """Also inside a layer (a package's modules among themselves), which the layer contracts do not see.

    A package's ``__init__`` that re-exports its own modules is the package, not a cycle: the edges from a
    package to its own descendants are left out.
    """
    graph = grimp.build_graph(*PACKAGES, cache_dir=None)
    edges = {m: {t for t in graph.find_modules_directly_imported_by(m) if not t.startswith(m + ".")}
             for m in graph.modules}
    assert strongly_connected(edges) == []


def long_functions(path: Path) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text(), str(path))
    return [(node.name, node.end_lineno - node.lineno + 1) for node in ast.walk(tree)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES]


@pytest.mark.parametrize("package", PACKAGES)
def test_no_function_over_80_lines(package):
    found = {f"{p.relative_to(ROOT).as_posix()}:{name}": n for p in sorted((ROOT / package).rglob("*.py"))
             if p.relative_to(ROOT).as_posix() not in LONG_FUNCTIONS_ALLOWED for name, n in long_functions(p)}
    assert found == {}, f"functions over {MAX_FUNCTION_LINES} lines: split them by what their parts do"


DOC_NAME = re.compile(r"\bdocs/[A-Za-z0-9_]+\.md\b")
MD_LINK = re.compile(r"\]\(([^)#\s]+\.md)(?:#[^)]*)?\)")


def test_every_doc_the_code_names_exists():
    """A help text or docstring that sends the reader to docs/NAME.md must name a page that is there."""
    named = {(p.relative_to(ROOT).as_posix(), m) for package in PACKAGES + ("experiments",)
             for p in sorted((ROOT / package).rglob("*.py")) for m in DOC_NAME.findall(p.read_text())}
    missing = sorted(f"{where}: {doc}" for where, doc in named if not (ROOT / doc).is_file())
    assert missing == []


def test_every_markdown_link_resolves():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "matchers").rglob("*.md")),
             *sorted((ROOT / "experiments").glob("*.md"))]
    broken = sorted(f"{page.relative_to(ROOT).as_posix()} -> {link}" for page in pages
                    for link in MD_LINK.findall(page.read_text())
                    if "://" not in link and not (page.parent / link).resolve().is_file())
    assert broken == []
