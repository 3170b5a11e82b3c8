"""The command line itself: help texts, options every command takes, the index kinds,
and the process settings the entry point makes (OMP_WAIT_POLICY before faiss loads)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from reloc.process import configure_process

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ OMP_WAIT_POLICY


def _python(code: str, **env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**base, **env}, cwd=REPO, timeout=120, check=True)


def test_importing_the_library_leaves_the_environment_alone():
    out = _python("import os, reloc.index, reloc.localize, reloc.build, reloc.evaluate\n"
                  "print(os.environ.get('OMP_WAIT_POLICY'))")
    assert out.stdout.split() == ["None"]


def test_cli_imports_no_faiss_before_main():
    out = _python("import sys, reloc.cli.main\nprint('faiss' in sys.modules)")
    assert out.stdout.split() == ["False"]


MAIN = ("import os, sys\n{before}from reloc.cli.main import main\n"
        "sys.argv = ['reloc', 'info', '--help']\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        "print('policy', os.environ.get('OMP_WAIT_POLICY'))")


def test_entry_point_sets_passive_waits():
    out = _python(MAIN.format(before=""))
    assert out.stdout.splitlines()[-1] == "policy PASSIVE"
    assert out.stderr == ""
    chosen = _python(MAIN.format(before=""), OMP_WAIT_POLICY="ACTIVE")
    assert chosen.stdout.splitlines()[-1] == "policy ACTIVE"


def test_entry_point_warns_when_faiss_came_first():
    out = _python(MAIN.format(before="import faiss\n"))
    assert out.stdout.splitlines()[-1] == "policy None"  # one faiss thread, not spinning ones
    assert "WARNING reloc.cli: faiss was imported before OMP_WAIT_POLICY=PASSIVE" in out.stderr


def test_benchmarks_configure_the_process_like_the_cli():
    out = _python("import os\nfrom benchmarks.common import configure_process\n"
                  "configure_process()\nprint(os.environ.get('OMP_WAIT_POLICY'))")
    assert out.stdout.split() == ["PASSIVE"]


def test_configure_process(monkeypatch):
    monkeypatch.delitem(sys.modules, "faiss", raising=False)
    env: dict[str, str] = {}
    assert configure_process(env) is None and env == {"OMP_WAIT_POLICY": "PASSIVE"}
    env = {"OMP_WAIT_POLICY": "active"}
    assert configure_process(env) is None and env == {"OMP_WAIT_POLICY": "active"}
    monkeypatch.setitem(sys.modules, "faiss", object())
    env = {}
    assert "faiss was imported before" in configure_process(env) and env == {}
