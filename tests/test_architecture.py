"""The package's shape: subpackages by role, imports pointing down only, no cycles.

The layers are import-linter contracts in pyproject.toml ([tool.importlinter]); these tests
run them, look for import cycles between any two modules (lazy imports inside functions
count), and keep the top of the package small."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]
# the API, the entry point and the version; everything else lives in a subpackage
TOP_LEVEL_MODULES = {"__init__.py", "__main__.py", "_version.py"}


def _cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    for start in sorted(graph.modules):
        if start in index:
            continue
        work = [(start, iter(sorted(graph.find_modules_directly_imported_by(start))))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.find_modules_directly_imported_by(w)))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        found.append(sorted(comp))
    return found


def test_the_layer_contracts_hold():
    exe = Path(sys.executable).with_name("lint-imports")
    assert exe.exists(), "import-linter is part of the test extra"
    run = subprocess.run([str(exe), "--config", str(ROOT / "pyproject.toml")], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert "2 kept, 0 broken" in run.stdout


def test_no_import_cycles_between_modules():
    graph = grimp.build_graph("reloc")
    assert len(graph.modules) > 40  # the whole package was read
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_planted_cycle():
    graph = grimp.ImportGraph()
    for m in ("p", "p.a", "p.b", "p.c"):
        graph.add_module(m)
    graph.add_import(importer="p.a", imported="p.b")
    graph.add_import(importer="p.b", imported="p.c")
    assert _cycles(graph) == []
    graph.add_import(importer="p.c", imported="p.a")
    assert _cycles(graph) == [["p.a", "p.b", "p.c"]]


def test_the_top_of_the_package_is_small():
    top = {p.name for p in (ROOT / "reloc").glob("*.py")}
    assert top == TOP_LEVEL_MODULES
    packages = sorted(p.parent.name for p in (ROOT / "reloc").glob("*/__init__.py"))
    assert packages == ["build", "core", "distributed", "evaluation", "features", "io",
                        "localization", "mapfile", "retrieval", "service", "synth"]


@pytest.mark.parametrize("package", ["build", "core", "distributed", "evaluation", "features",
                                     "io", "localization", "mapfile", "retrieval", "service"])
def test_each_subpackage_says_what_it_owns_and_imports_nothing(package):
    """A subpackage's ``__init__`` is a docstring only, so importing one of its modules
    (the CLI imports small ones for its choices) costs no more than that module."""
    source = (ROOT / "reloc" / package / "__init__.py").read_text()
    tree = compile(source, package, "exec", flags=0x400, dont_inherit=True)  # ast only
    body = tree.body  # type: ignore[attr-defined]
    assert len(body) == 1 and isinstance(body[0].value.value, str)
    assert 2 <= len(body[0].value.value.splitlines()) <= 15
