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


# The floors are set between the pipeline and its ablations, measured on these maps
# (docs/evaluation.md, "Ablations"): fr1 revisit within 5 cm/5 deg 100 % (one view only 97.0 %,
# OpenCV's detector instead of the grid 97.7 %), within 2 cm/2 deg 90.2 % (85.0 %, 82.0 %),
# median 0.91 cm (1.02, 1.11); fr3 revisit within 5 cm/5 deg 52 % (one view 20 %, OpenCV's
# detector 38 %, the old 4 m depth cap 36 %), false accepts 0 (no covariance gate: 3, OpenCV's
# detector: 3); fr1 sparse (stride 20) within 2 cm/2 deg 92.4 % (one view 86.1 %; OpenCV's
# detector 91.6 %, too close to guard here: the revisit floors guard it). Each floor lies 3 or
# more queries from both sides.
FR1_REVISIT_WITHIN_5CM = 0.99
FR1_REVISIT_WITHIN_2CM = 0.88
FR1_REVISIT_MEDIAN_M = 0.0097
FR3_REVISIT_WITHIN_5CM = 0.46
FR3_REVISIT_WORSE_5CM = 4
FR1_SPARSE_WITHIN_2CM = 0.895


def test_revisit_fr1_floors(revisit_fr1, fr1_dir, fr3_dir):
    res = _eval(fr1_dir, revisit_fr1, negatives=fr3_dir)
    s = res.summary
    # every query lies in the second half of the recording, after every mapped frame
    last_mapped = float(np.max(load_localizer(revisit_fr1).data.frames.timestamp_s))
    assert all(q.timestamp_s > last_mapped for q in res.queries)
    assert s["n_queries"] >= 130
    assert s["within"]["5cm_5deg"] >= FR1_REVISIT_WITHIN_5CM
    assert s["within"]["2cm_2deg"] >= FR1_REVISIT_WITHIN_2CM
    assert s["n_false_accepts_queries"] == 0
    assert s["trans_err_m"]["median"] < FR1_REVISIT_MEDIAN_M
    # the queries are hard: a mapped view is 10-30 cm away, not a few millimetres
    assert s["nearest_view_m"]["median"] > 0.05
    assert s["negatives"]["n"] == 100 and s["negatives"]["n_accepted"] == 0
    # recall@1 by view overlap, and every localized query was verified on several views
    assert s["recall_at_1"] >= 0.95
    assert all(q.result.n_local_frames > 1 for q in res.localized)
    assert all(q.result.n_inliers >= 50 for q in res.localized)
    # the covariance is calibrated on this, the development split: 95 % ellipsoids hold
    # 93-97 % (measured 95.5 %)
    assert 0.90 <= s["calibration"]["inside_95"] <= 0.99


def test_revisit_fr1_floors_fail_with_one_view(revisit_fr1, fr1_dir):
    """The floors guard the local map: verified against one view only, the pipeline
    falls below them."""
    one = _eval(fr1_dir, revisit_fr1, local_map=False).summary
    assert one["within"]["5cm_5deg"] < FR1_REVISIT_WITHIN_5CM
    assert one["within"]["2cm_2deg"] < FR1_REVISIT_WITHIN_2CM
    assert one["trans_err_m"]["median"] > FR1_REVISIT_MEDIAN_M


@pytest.fixture(scope="module")
def revisit_fr3(tmp_path_factory, fr3_dir):
    out = tmp_path_factory.mktemp("revisit") / "fr3.h5"
    build_map(fr3_dir, out, range_s=(None, _half(fr3_dir)), jobs=2)
    return out


def test_revisit_fr3_no_false_accepts(revisit_fr3, fr3_dir, fr1_dir):
    s = _eval(fr3_dir, revisit_fr3, negatives=fr1_dir).summary
    assert s["n_queries"] == 50
    # the second half of the shared teddy frames turns away from the mapped views: half of
    # the queries (those closest to the map) are localized, none wrongly
    assert s["within"]["5cm_5deg"] >= FR3_REVISIT_WITHIN_5CM
    assert s["n_false_accepts_queries"] == 0
    assert s["n_accepted_worse_5cm_5deg"] <= FR3_REVISIT_WORSE_5CM
    assert s["negatives"]["n_accepted"] == 0
    assert s["overlap"]["n_with_overlapping_view"] >= s["n_localized"]


def test_revisit_fr3_floors_fail_without_their_guards(revisit_fr3, fr3_dir):
    """The covariance gate is what keeps the wrong poses out (without it: false accepts),
    the local map what localizes half of the queries (one view: a fifth)."""
    ungated = _eval(fr3_dir, revisit_fr3, max_position_std_m=100.0).summary
    assert ungated["n_false_accepts_queries"] > 0
    assert ungated["n_accepted_worse_5cm_5deg"] > FR3_REVISIT_WORSE_5CM
    one = _eval(fr3_dir, revisit_fr3, local_map=False).summary
    assert one["within"]["5cm_5deg"] < FR3_REVISIT_WITHIN_5CM


def test_sparse_fr1_every_20th_frame(tmp_path, fr1_dir):
    out = tmp_path / "sparse.h5"
    build_map(fr1_dir, out, stride=20, jobs=2)
    s = _eval(fr1_dir, out).summary
    assert s["map"]["n_frames"] == 14 and s["n_queries"] >= 250
    assert s["within"]["5cm_5deg"] >= 0.99
    assert s["within"]["2cm_2deg"] >= FR1_SPARSE_WITHIN_2CM
    assert s["n_false_accepts_queries"] == 0
    one = _eval(fr1_dir, out, local_map=False).summary
    assert one["within"]["2cm_2deg"] < FR1_SPARSE_WITHIN_2CM
