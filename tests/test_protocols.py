"""The evaluation protocols of ../shared/PROTOCOLS.md, end to end with the default
settings (index retrieval): maps built with ``build-map --range`` / ``--stride``, every
query measured against ground truth, floors asserted (they can fail: the pipeline of
release 0.1 localized 42 % of the fr1 revisit queries within 5 cm)."""

from __future__ import annotations

import numpy as np
import pytest

from reloc.build.builder import build_map
from reloc.evaluation.evaluator import evaluate
from reloc.io.tum import read_file_list
from reloc.localization.localize import LocalizeConfig, load_localizer


def _half(seq_dir) -> float:
    stamps, _ = read_file_list(seq_dir / "rgb.txt")
    return float(stamps[-1] - stamps[0]) / 2


@pytest.fixture(scope="module")
def revisit_fr1(tmp_path_factory, fr1_dir):
    out = tmp_path_factory.mktemp("revisit") / "fr1.h5"
    build_map(fr1_dir, out, range_s=(None, _half(fr1_dir)), jobs=2)
    return out


def _eval(seq_dir, map_path, negatives=None, **config):
    loc = load_localizer(map_path, LocalizeConfig(**config))
    return evaluate(seq_dir, loc, negatives_dir=negatives, jobs=2)


def test_revisit_fr1_floors(revisit_fr1, fr1_dir, fr3_dir):
    res = _eval(fr1_dir, revisit_fr1, negatives=fr3_dir)
    s = res.summary
    # every query lies in the second half of the recording, after every mapped frame
    last_mapped = float(np.max(load_localizer(revisit_fr1).data.frames.timestamp_s))
    assert all(q.timestamp_s > last_mapped for q in res.queries)
    assert s["n_queries"] >= 130
    assert s["within"]["5cm_5deg"] >= 0.97
    assert s["within"]["2cm_2deg"] >= 0.85
    assert s["n_false_accepts_queries"] == 0
    assert s["trans_err_m"]["median"] < 0.015
    # the queries are hard: a mapped view is 10-30 cm away, not a few millimetres
    assert s["nearest_view_m"]["median"] > 0.05
    assert s["negatives"]["n"] == 100 and s["negatives"]["n_accepted"] == 0
    # recall@1 by view overlap, and every localized query was verified on several views
    assert s["recall_at_1"] >= 0.95
    assert all(q.result.n_local_frames > 1 for q in res.localized)
    assert all(q.result.n_inliers >= 50 for q in res.localized)


def test_revisit_fr1_local_map_beats_one_view(revisit_fr1, fr1_dir):
    """The local map is what closes the gap: with one view only, fewer queries pass."""
    one = _eval(fr1_dir, revisit_fr1, local_map=False).summary
    full = _eval(fr1_dir, revisit_fr1).summary
    assert full["within"]["5cm_5deg"] >= one["within"]["5cm_5deg"] + 0.02


def test_revisit_fr3_no_false_accepts(tmp_path, fr3_dir, fr1_dir):
    out = tmp_path / "fr3.h5"
    build_map(fr3_dir, out, range_s=(None, _half(fr3_dir)), jobs=2)
    s = _eval(fr3_dir, out, negatives=fr1_dir).summary
    assert s["n_queries"] == 50
    # the second half of the shared teddy frames turns away from the mapped views: a third
    # of the queries (those closest to the map) can be localized, none wrongly
    assert s["within"]["5cm_5deg"] >= 0.30
    assert s["n_false_accepts_queries"] == 0 and s["n_accepted_worse_5cm_5deg"] <= 1
    assert s["negatives"]["n_accepted"] == 0
    assert s["overlap"]["n_with_overlapping_view"] >= s["n_localized"]


def test_sparse_fr1_every_20th_frame(tmp_path, fr1_dir):
    out = tmp_path / "sparse.h5"
    build_map(fr1_dir, out, stride=20, jobs=2)
    s = _eval(fr1_dir, out).summary
    assert s["map"]["n_frames"] == 14 and s["n_queries"] >= 250
    assert s["within"]["5cm_5deg"] >= 0.97
    assert s["within"]["2cm_2deg"] >= 0.85
    assert s["n_false_accepts_queries"] == 0
