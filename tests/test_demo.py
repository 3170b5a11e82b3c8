"""``reloc demo``: the whole job on a synthetic sequence, and the rules of its folder."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from reloc.core.errors import EvaluationError
from reloc.synth.demo import DEMO_MARKER, _ordinal, _prepare_demo_dir, run_demo


def test_cli_demo(tmp_path):
    from reloc.cli.main import cli

    out = tmp_path / "demo"
    res = CliRunner().invoke(cli, ["demo", "--out", str(out), "--frames", "40", "--seed", "1"])
    assert res.exit_code == 0, res.output
    assert "report" in res.stdout and str(out / "report" / "report.md") in res.stdout
    s = json.loads((out / "report" / "summary.json").read_text())
    assert s["n_queries"] == 8 and s["n_localized"] == 8
    assert s["config"]["retrieval"] == "index"  # the CLI default
    assert s["trans_err_m"]["median"] < 0.005  # noise-free synthetic frames
    assert s["rot_err_deg"]["median"] < 0.5
    assert s["n_false_accepts"] == 0 and s["recall_at_1"] == 1.0
    assert (out / DEMO_MARKER).is_file() and (out / "map.h5").is_file()


def test_demo_folder_rules(tmp_path):
    foreign = tmp_path / "work"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("x")
    with pytest.raises(EvaluationError, match="not written by reloc demo"):
        _prepare_demo_dir(foreign)
    assert (foreign / "thesis.tex").is_file()
    old = tmp_path / "old-demo"
    _prepare_demo_dir(old)
    (old / "stale.txt").write_text("from the last run")
    _prepare_demo_dir(old)  # an earlier demo's folder is replaced
    assert sorted(p.name for p in old.iterdir()) == [DEMO_MARKER]


def test_demo_needs_two_holdout_periods(tmp_path):
    with pytest.raises(EvaluationError, match="at least 10 frames"):
        run_demo(tmp_path / "d", n_frames=9, holdout_every=5)
    assert not (tmp_path / "d").exists()  # refused before anything is written


@pytest.mark.parametrize("n, text", [(1, "1st"), (2, "2nd"), (3, "3rd"), (4, "4th"),
                                     (11, "11th"), (12, "12th"), (13, "13th"), (21, "21st"),
                                     (22, "22nd"), (111, "111th"), (101, "101st")])
def test_ordinal(n, text):
    assert _ordinal(n) == text
