"""The README and docs/ against the code and the results they describe.

- README.md is short: at most 250 lines, none over 120 characters (docs/: prose lines too).
- Every results table is generated from ``benchmarks/results/*.json`` by
  ``benchmarks/doc_tables.py`` (between ``<!-- table:NAME -->`` and ``<!-- /table -->``) and
  must equal what the JSON gives; a table outside such a region quotes no measurement.
- Every relative link (and ``#anchor``) of README.md, CHANGELOG.md and docs/*.md points at
  something that exists.
- Every option of every command is in docs/cli.md, and every option docs/cli.md names exists.
- The README's ```bash and ```python blocks run as written, in order, in an empty folder whose
  ``../shared/data`` is the shared data (a symbolic link, nothing copied); its ```sh blocks
  (install, tests) are what .ci/run runs.
"""

from __future__ import annotations

import copy
import importlib.util
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
MARKDOWN = [README, REPO / "CHANGELOG.md", *DOCS]
README_MAX_LINES = 250
MAX_LINE = 120
INSTALL = 'pip install -e ".[test]"'
TEST_COMMAND = "pytest -q -p no:cacheprovider"

FENCE = re.compile(r"^```(?P<lang>[\w-]*)[^\n]*\n(?P<code>.*?)^```[ \t]*$", re.M | re.S)
LINK = re.compile(r"!?\[(?P<text>[^\]]*)\]\((?P<target>[^)\s]+)\)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*$", re.M)


def _doc_tables():
    """benchmarks/doc_tables.py, loaded from its file (the repository is not on sys.path)."""
    path = REPO / "benchmarks" / "doc_tables.py"
    spec = importlib.util.spec_from_file_location("doc_tables", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _without_code(text: str) -> str:
    """The text with fenced code blocks and inline code spans blanked (line count kept)."""
    text = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)
    return re.sub(r"`[^`\n]*`", "``", text)


def _prose_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) outside fenced code blocks."""
    out, in_code = [], False
    for i, line in enumerate(text.splitlines(), 1):
        if line.startswith("```"):
            in_code = not in_code
            continue
        if not in_code:
            out.append((i, line))
    return out


# ------------------------------------------------------------------------------ length

def test_readme_is_short():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, (
        f"README.md has {len(lines)} lines (at most {README_MAX_LINES})")
    long = [f"README.md:{i}: {len(line)} characters" for i, line in enumerate(lines, 1)
            if len(line) > MAX_LINE]
    assert not long, "\n".join(long)


@pytest.mark.parametrize("doc", [REPO / "CHANGELOG.md", *DOCS], ids=lambda p: p.name)
def test_doc_prose_lines_are_short(doc):
    long = [f"{doc.name}:{i}: {len(line)} characters"
            for i, line in _prose_lines(doc.read_text(encoding="utf-8"))
            if len(line) > MAX_LINE and not line.startswith("|")]
    assert not long, "\n".join(long)


# ------------------------------------------------------------------------------ results tables

def test_results_tables_equal_the_results_json():
    stale = _doc_tables().check()
    assert not stale, ("tables differ from benchmarks/results "
                       "(python -m benchmarks.doc_tables --write):\n" + "\n".join(stale))


def test_every_table_region_is_known_and_used():
    dt = _doc_tables()
    used = []
    for doc in dt.doc_files():
        text = doc.read_text(encoding="utf-8")
        assert text.count("<!-- table:") == text.count("<!-- /table -->"), (
            f"{doc.name}: unclosed region")
        used += dt.regions(text)
    assert set(used) <= set(dt.TABLES), set(used) - set(dt.TABLES)
    unused = set(dt.TABLES) - set(used)
    assert not unused, f"tables defined but never shown: {unused}"
    assert {"readme-protocols"} <= set(dt.regions(README.read_text(encoding="utf-8")))


def test_a_changed_result_makes_the_check_fail():
    """The check can fail: one median changed in protocols.json makes the README's table stale."""
    dt = _doc_tables()
    real = dt.results_loader()

    def planted(name):
        data = real(name)
        if name == "protocols":
            data = copy.deepcopy(data)
            data["rows"][0]["median_cm"] += 0.5
        return data

    stale = dt.check(planted)
    assert "README.md: readme-protocols" in stale
    assert "docs/evaluation.md: protocols" in stale
    assert not any("performance.md" in s for s in stale)


def test_no_measurement_outside_generated_tables():
    """A table row outside a generated region quotes no time or percentage."""
    dt = _doc_tables()
    measurement = re.compile(r"\d\s?(ms|%)(?![\w])")
    found = []
    for doc in dt.doc_files():
        text = dt.REGION.sub("", doc.read_text(encoding="utf-8"))
        for _, line in _prose_lines(text):
            if line.startswith("|") and measurement.search(line):
                found.append(f"{doc.name}: {line[:100]}")
    assert not found, "\n".join(found)


# ------------------------------------------------------------------------------ links

def _slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    text = re.sub(r"[`*_]", "", heading).strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(doc: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for m in HEADING.finditer(_without_code_blocks(doc.read_text(encoding="utf-8"))):
        slug = _slug(m.group(2))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def _without_code_blocks(text: str) -> str:
    return FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)


@pytest.mark.parametrize("doc", MARKDOWN, ids=lambda p: p.name)
def test_relative_links_point_at_existing_files(doc):
    broken = []
    for m in LINK.finditer(_without_code(doc.read_text(encoding="utf-8"))):
        target = m.group("target")
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        dest = doc if not path else (doc.parent / path).resolve()
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{target}: no heading #{anchor} in {dest.name}")
        elif not dest.is_relative_to(REPO):
            broken.append(f"{target}: outside the repository")
    assert not broken, f"{doc.name}:\n" + "\n".join(broken)


# ------------------------------------------------------------------------------ names

def _resolve(dotted: str) -> bool:
    """Whether ``reloc.a.b.C`` is a module, or an attribute of the longest module prefix."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        name = ".".join(parts[:i])
        try:
            obj = importlib.import_module(name)
        except ImportError:
            continue
        try:
            for attr in parts[i:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return False
        return True
    return False


@pytest.mark.parametrize("doc", [README, *DOCS], ids=lambda p: p.name)
def test_named_modules_and_objects_exist(doc):
    """Every ``reloc.…`` name in code spans (modules, functions, classes) is in the code."""
    spans = re.findall(r"`([^`\n]+)`", _without_code_blocks(doc.read_text(encoding="utf-8")))
    names = {m for span in spans for m in re.findall(r"(?<![\w/.-])reloc(?:\.[A-Za-z_]\w*)+",
                                                     span)}
    missing = sorted(n for n in names if not _resolve(n))
    assert not missing, f"{doc.name} names what the code does not have: {missing}"


# ------------------------------------------------------------------------------ commands

def test_every_command_option_is_documented_in_cli_md():
    from reloc.cli.main import cli

    text = (REPO / "docs" / "cli.md").read_text(encoding="utf-8")
    implicit = {"--help", "--debug", "--verbose", "--quiet"}
    missing, known = [], set(implicit) | {"--version"}
    for name, command in cli.commands.items():
        heading = f"\n## `reloc {name}`\n"
        assert heading in text, f"docs/cli.md has no section {heading.strip()}"
        section = text.split(heading, 1)[1].split("\n## ", 1)[0]
        for param in command.params:
            for opt in getattr(param, "opts", []) + getattr(param, "secondary_opts", []):
                if not opt.startswith("--"):
                    continue
                known.add(opt)
                if opt not in implicit and not re.search(re.escape(opt) + r"(?![\w-])", section):
                    missing.append(f"reloc {name} {opt}")
    assert not missing, "options missing from their section of docs/cli.md:\n" + "\n".join(missing)
    named = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", _without_code_blocks(text)))
    assert named <= known, f"docs/cli.md names options no command has: {sorted(named - known)}"


def test_extras_and_ci_commands_are_the_readme_s():
    text = README.read_text(encoding="utf-8")
    pyproject = (REPO / "pyproject.toml").read_text(encoding="utf-8")
    section = pyproject.split("[project.optional-dependencies]", 1)[1].split("\n[", 1)[0]
    extras = re.findall(r"^([\w-]+)\s*=", section, re.M)
    assert extras and all(f"| `{e}` |" in text for e in extras), extras
    sh = [m.group("code") for m in FENCE.finditer(text) if m.group("lang") == "sh"]
    assert any(INSTALL in code for code in sh) and any(TEST_COMMAND in code for code in sh)
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert INSTALL in ci and TEST_COMMAND in ci


def readme_examples() -> list[tuple[str, str, int]]:
    """(language, code, line) of the README's bash and python blocks, in order."""
    text = README.read_text(encoding="utf-8")
    return [(m.group("lang"), m.group("code"), text[:m.start()].count("\n") + 1)
            for m in FENCE.finditer(text) if m.group("lang") in ("bash", "python")]


def test_readme_has_the_three_commands():
    blocks = readme_examples()
    code = "\n".join(c for _, c, _ in blocks)
    assert "reloc demo" in code
    assert all(f"reloc {cmd} " in code for cmd in ("build-map", "query", "evaluate"))
    assert "rgbd_dataset_freiburg1_xyz" in code and any(lang == "python" for lang, _, _ in blocks)


def test_readme_examples_run_in_order(shared_data, tmp_path):
    """Each bash and python block of the README, as written, in a fresh folder: exit code 0."""
    work = tmp_path / "work"
    work.mkdir()
    (tmp_path / "shared").mkdir()
    (tmp_path / "shared" / "data").symlink_to(Path(shared_data).resolve(), target_is_directory=True)
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env.pop("PYTHONPATH", None)
    blocks = readme_examples()
    assert blocks
    timings = []
    for n, (lang, code, line) in enumerate(blocks):
        if lang == "bash":
            cmd = ["bash", "-euo", "pipefail", "-c", code]
        else:
            script = work.parent / f"readme_block_{n}.py"
            script.write_text(code, encoding="utf-8")
            cmd = [sys.executable, str(script)]
        t = time.perf_counter()
        r = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=600)
        timings.append(f"README.md:{line} ({lang}) {time.perf_counter() - t:.1f} s")
        assert r.returncode == 0, (
            f"README.md:{line}: the {lang} block exited {r.returncode}\n"
            f"--- stdout\n{r.stdout[-3000:]}\n--- stderr\n{r.stderr[-3000:]}")
    print("\n" + "\n".join(timings))
