"""The command line itself: help texts, options every command takes, the index kinds,
and the process settings the entry point makes (OMP_WAIT_POLICY before faiss loads)."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import (  # noqa: F401 - faiss_single_thread is an autouse fixture
    assert_usage_error,
    faiss_single_thread,
    make_mini_sequence,
    run_cli,
    stderr_of,
)

from reloc.cli.main import cli
from reloc.core.process import configure_process
from reloc.retrieval.index_kinds import INDEX_KINDS, canonical_index_kind

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def flat_map(tmp_path_factory, fr1_dir):
    """A 6-frame fr1 sequence and its map with a flat index."""
    from reloc.build.builder import build_map

    root = tmp_path_factory.mktemp("cli")
    s = make_mini_sequence(fr1_dir, root / "rgbd_dataset_freiburg1_mini", n_frames=6)
    build_map(s.root, root / "flat.h5", jobs=1, index="flat")
    return s, root / "flat.h5"


@pytest.fixture
def restore_logging():
    root, pkg = logging.getLogger(), logging.getLogger("reloc")
    levels = root.level, pkg.level
    yield
    root.setLevel(levels[0])
    pkg.setLevel(levels[1])


# ------------------------------------------------------------------------------ help


def test_build_map_help_shows_percent_and_index_choices():
    result = run_cli("build-map", "--help")
    assert result.exit_code == 0
    text = " ".join(result.output.split())
    assert "index % N == K" in text and "%%" not in text
    assert "--index [none|ivf|flat]" in text and "[default: ivf]" in text


def test_index_choice_rejects_old_name_before_any_work(tmp_path):
    result = run_cli("build-map", tmp_path / "nowhere", "-o", tmp_path / "m.h5",
                     "--index", "exact")
    assert_usage_error(result, "'exact' is not one of", "'none'", "'ivf'", "'flat'")
    assert not (tmp_path / "m.h5").exists()


def test_index_names_have_one_source():
    import reloc.retrieval.index

    assert reloc.retrieval.index.INDEX_KINDS is INDEX_KINDS
    choice = next(p for p in cli.commands["build-map"].params if p.name == "index_kind").type
    assert tuple(choice.choices) == ("none", *INDEX_KINDS)
    assert canonical_index_kind("exact") == "flat" and canonical_index_kind("ivf") == "ivf"


# ----------------------------------------------------------------------------- -v / -q


def test_every_command_takes_verbose_and_quiet():
    assert set(cli.commands) >= {"build-map", "info", "query", "evaluate", "demo", "synth"}
    for name, cmd in cli.commands.items():
        opts = {o for p in cmd.params for o in p.opts}
        assert {"-v", "--verbose", "-q", "--quiet"} <= opts, name


def test_info_quiet_still_prints_the_answer(flat_map, restore_logging):
    _, m = flat_map
    result = run_cli("info", m, "-q")
    assert result.exit_code == 0, stderr_of(result)
    assert "frames         6 mapped, 0 held out" in result.output
    assert "index          flat\n" in result.output
    assert logging.getLogger("reloc").level == logging.ERROR


def test_query_verbose_and_quiet(flat_map, restore_logging):
    s, m = flat_map
    one = s.root / s.rgb[2]
    result = run_cli("query", one, "--map", m, "-v")
    assert result.exit_code == 0, stderr_of(result)
    assert "status       localized" in result.output
    assert logging.getLogger("reloc").level == logging.INFO
    two = [s.root / s.rgb[1], s.root / s.rgb[4]]
    loud = run_cli("query", *two, "--map", m)
    assert loud.exit_code == 0 and "2/2 localized" in stderr_of(loud)
    quiet = run_cli("query", *two, "--map", m, "-q")
    assert quiet.exit_code == 0 and stderr_of(quiet) == ""

    def answers(result):  # without the timings
        return [ln for ln in result.stdout.splitlines() if not ln.startswith("time")]

    assert answers(quiet) == answers(loud)  # -q drops the summary line, not the answers
    assert answers(quiet).count("status       localized") == 2


# ------------------------------------------------------------------- the "exact" alias


def test_map_written_with_old_index_kind_exact_loads_and_queries(flat_map, tmp_path):
    from reloc.mapfile.mapdb import read_map, write_map

    s, m = flat_map
    data = read_map(m)
    assert data.index_kind == "flat" and len(data.index_blob) == 0
    data.index_kind = "exact"  # what reloc wrote before the rename, otherwise the same map
    old = write_map(tmp_path / "old.h5", data)
    assert read_map(old).index_kind == "exact"

    info = run_cli("info", old)
    assert info.exit_code == 0, stderr_of(info)
    assert "index          flat (stored as 'exact' by an earlier reloc)" in info.output
    image = s.root / s.rgb[3]
    answers = []
    for path in (m, old):
        result = run_cli("query", image, "--map", path, "--retrieval", "index", "--json")
        assert result.exit_code == 0, stderr_of(result)
        answers.append(json.loads(result.output))
    new, was = answers
    assert was["status"] == "localized" and was["best_frame"]["map_frame"] == 3
    assert was["n_inliers"] == new["n_inliers"] > 50
    assert was["pose"]["t_world_cam"] == new["pose"]["t_world_cam"]


# ------------------------------------------------------------------ OMP_WAIT_POLICY


def _python(code: str, **env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**base, **env}, cwd=REPO, timeout=120, check=True)


def test_importing_the_library_leaves_the_environment_alone():
    out = _python("import os, reloc.retrieval.index, reloc.localization.localize, "
                  "reloc.build.builder, reloc.evaluation.evaluator\n"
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
    out = _python("import os, sys\nfrom benchmarks.common import configure_process\n"
                  "before = sys.getswitchinterval()\n"
                  "configure_process()\nprint(os.environ.get('OMP_WAIT_POLICY'))\n"
                  "print(sys.getswitchinterval() == before)")
    assert out.stdout.split() == ["PASSIVE", "True"]  # the GIL switch interval is Python's


def test_configure_process(monkeypatch):
    monkeypatch.delitem(sys.modules, "faiss", raising=False)
    env: dict[str, str] = {}
    assert configure_process(env) is None and env == {"OMP_WAIT_POLICY": "PASSIVE"}
    env = {"OMP_WAIT_POLICY": "active"}
    assert configure_process(env) is None and env == {"OMP_WAIT_POLICY": "active"}
    monkeypatch.setitem(sys.modules, "faiss", object())
    env = {}
    assert "faiss was imported before" in configure_process(env) and env == {}
