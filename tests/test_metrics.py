"""reloc.evaluation.metrics on fabricated results with known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from reloc.evaluation import metrics

# -------------------------------------------------------------------- statistics


def test_error_stats_known():
    s = metrics.error_stats([4.0, 1.0, np.nan, 3.0, None, 2.0])
    assert s["n"] == 4
    assert s["median"] == pytest.approx(2.5)
    assert s["mean"] == pytest.approx(2.5)
    assert s["rmse"] == pytest.approx(math.sqrt((1 + 4 + 9 + 16) / 4))
    assert s["p90"] == pytest.approx(3.7)  # linear interpolation: 3 + 0.7 * (4 - 3)
    assert s["max"] == 4.0


@pytest.mark.parametrize("values", [[], [np.nan, np.nan], np.zeros(0), [None]])
def test_error_stats_empty(values):
    s = metrics.error_stats(values)
    assert s == {"n": 0, "median": None, "mean": None, "rmse": None, "p90": None, "max": None}
    assert metrics.latency_stats(values) == {"median": None, "p95": None}


def test_latency_and_stage_stats():
    s = metrics.latency_stats(np.arange(1, 101, dtype=float))
    assert s["median"] == pytest.approx(50.5)
    assert s["p95"] == pytest.approx(95.05)
    st = metrics.stage_stats([{"extract": 1.0, "retrieve": 10.0}, {"extract": 3.0}])
    assert set(st) == set(metrics.STAGES)
    assert st["extract"]["median"] == pytest.approx(2.0)
    assert st["retrieve"]["median"] == pytest.approx(5.0)  # missing stage = 0 ms
    assert st["pose"]["median"] == 0.0
    assert metrics.stage_stats([])["verify"] == {"median": None, "p95": None}


def test_within_fractions_denominator_is_all_queries():
    t = np.array([0.005, 0.01, 0.015, 0.04, 0.5, np.nan, np.nan, 0.001])
    r = np.array([0.5, 1.0, 0.5, 4.0, 0.1, np.nan, np.nan, 3.0])
    w = metrics.within_fractions(t, r)
    assert list(w) == ["1cm_1deg", "2cm_2deg", "5cm_5deg", "10cm_10deg"]
    # 1cm/1deg: rows 0 and 1 (inclusive bounds); row 7 fails on rotation
    assert w["1cm_1deg"] == pytest.approx(2 / 8)
    assert w["2cm_2deg"] == pytest.approx(3 / 8)
    assert w["5cm_5deg"] == pytest.approx(5 / 8)
    assert w["10cm_10deg"] == pytest.approx(5 / 8)
    assert all(v is None for v in metrics.within_fractions([], []).values())


def test_false_accepts():
    loc = np.array([True, True, True, True, False, True])
    t = np.array([0.01, 0.26, 0.01, 0.25, 5.0, np.nan])
    r = np.array([1.0, 1.0, 10.5, 10.0, 90.0, np.nan])
    fa = metrics.false_accept_mask(loc, t, r)
    # off in translation, off in rotation; the bounds are not false accepts; a no-match
    # is never one; unknown error (no ground truth) is not counted
    assert fa.tolist() == [False, True, True, False, False, False]


def test_overlap_hits():
    hits = metrics.overlap_hits([0.3, 0.2999, 1.0, np.nan, 0.0])
    assert hits.tolist() == [True, False, True, False, False]
    assert metrics.overlap_hits([0.5], min_overlap=0.6).tolist() == [False]


def test_distance_errors_signed():
    d = metrics.distance_errors([1.0, 2.0, None, np.nan], [1.1, 1.5, 1.0, 1.0])
    np.testing.assert_allclose(d[:2], [-0.1, 0.5])
    assert np.isnan(d[2:]).all()


# ----------------------------------------------------------------------- summary


def _summary(n_loc_err, n_nomatch, negatives=None):
    errs = list(n_loc_err)
    n = len(errs) + n_nomatch
    loc = np.array([True] * len(errs) + [False] * n_nomatch)
    t = np.array([e[0] for e in errs] + [np.nan] * n_nomatch)
    r = np.array([e[1] for e in errs] + [np.nan] * n_nomatch)
    timings = [{"total": 100.0 + i, **{s: 1.0 for s in metrics.STAGES}} for i in range(n)]
    return metrics.summarize_queries(
        localized=loc, trans_err_m=t, rot_err_deg=r, recall_hit=loc.copy(), timings_ms=timings,
        theta_deg=np.full(n, 3.0), homography_rot_err_deg=np.full(n, 0.5),
        essential_rot_err_deg=np.full(n, 0.25), distance_err_m=np.full(n, -0.02),
        negatives_localized=negatives)


def test_summarize_queries_counts():
    s = _summary([(0.005, 0.5), (0.03, 0.2), (0.4, 1.0), (0.01, 12.0)], 2,
                 negatives=np.array([False, True, False]))
    assert (s["n_queries"], s["n_localized"], s["n_no_match"]) == (6, 4, 2)
    assert s["n_false_accepts_queries"] == 2
    assert s["n_false_accepts"] == 3  # two bad poses + one accepted negative
    assert s["negatives"] == {"n": 3, "n_accepted": 1, "rate": pytest.approx(1 / 3)}
    assert s["recall_at_1"] == pytest.approx(4 / 6)
    assert s["localized_rate"] == pytest.approx(4 / 6)
    assert s["trans_err_m"]["n"] == 4
    assert s["trans_err_m"]["median"] == pytest.approx(0.02)
    assert s["within"]["1cm_1deg"] == pytest.approx(1 / 6)
    assert s["distance_err_m"]["median"] == pytest.approx(0.02)  # absolute values
    assert s["latency_ms"]["median"] == pytest.approx(102.5)
    assert s["stage_ms"]["extract"]["median"] == 1.0


def test_summarize_queries_empty_and_all_failed_are_json_safe():
    for s in (_summary([], 0), _summary([], 3)):
        text = json.dumps(s, allow_nan=False)  # no NaN sneaks into the JSON
        back = json.loads(text)
        assert back["trans_err_m"]["median"] is None
        assert back["rot_err_deg"]["rmse"] is None
        assert back["negatives"] is None
        assert back["n_false_accepts"] == 0
    s = _summary([], 3)
    assert s["within"]["10cm_10deg"] == 0.0 and s["recall_at_1"] == 0.0
    assert _summary([], 0)["recall_at_1"] is None


def test_summarize_queries_length_mismatch():
    with pytest.raises(ValueError):
        metrics.summarize_queries(localized=[True], trans_err_m=[0.0, 1.0], rot_err_deg=[0.0],
                                  recall_hit=[True], timings_ms=[{}])


def _two_groundtruths(seed: int, n: int, step_m: float):
    """A random-walk trajectory (n camera centres, steps of ``step_m`` per axis) and two
    ground truths of it, each with 1 cm of independent noise per axis, the second in
    another world frame (rotated 40 degrees, moved 3 m): (path, R, a, b)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    path = np.cumsum(rng.normal(0, step_m, (n, 3)), axis=0)
    R = Rotation.from_rotvec([0.2, -0.5, 0.5]).as_matrix()
    a = path + rng.normal(0, 0.01, (n, 3))
    b = (path + rng.normal(0, 0.01, (n, 3))) @ R.T + [3.0, -1.0, 0.5]
    return path, R, a, b


def test_groundtruth_disagreement_measures_each_ground_truths_error():
    """Two ground truths of one trajectory, in different world frames (rotated 40 degrees
    and moved 3 m), each with 1 cm of independent noise per axis: the disagreement gives
    1 cm each (the world frames are aligned away); a 5 % scale error in one is not."""
    from reloc.evaluation.metrics import groundtruth_disagreement_std_m

    _, _, a, b = _two_groundtruths(seed=3, n=400, step_m=0.05)
    assert groundtruth_disagreement_std_m(a, b) == pytest.approx(0.01, rel=0.08)
    scaled = groundtruth_disagreement_std_m(a, 1.05 * b)
    assert scaled > 0.015  # (the scale error stays in the difference)
    b[:5] = np.nan  # frames one of them does not pose are left out
    assert groundtruth_disagreement_std_m(a, b) == pytest.approx(0.01, rel=0.08)
    with pytest.raises(ValueError):
        groundtruth_disagreement_std_m(a[:2], b[5:7])


def test_groundtruth_error_by_baseline():
    """The same two ground truths, pairs of frames binned by baseline: independent 1 cm
    noise per frame gives each a relative error of 1 cm x sqrt(2) at every baseline (two
    frames' errors); a 5 % scale error in one grows with the baseline."""
    from reloc.evaluation.metrics import GroundTruthError, groundtruth_error_by_baseline

    path, R, a, b = _two_groundtruths(seed=4, n=600, step_m=0.02)
    err = groundtruth_error_by_baseline(a, b)
    assert isinstance(err, GroundTruthError) and len(err.baseline_m) >= 5
    assert np.all(np.diff(err.baseline_m) > 0) and min(err.n_pairs) >= 10
    np.testing.assert_allclose(err.std_m, 0.01 * np.sqrt(2.0), rtol=0.15)
    assert err.std_m_at(np.array([0.0, np.nan]))[1] == err.std_m[-1]  # unknown: the widest
    scaled = groundtruth_error_by_baseline(path, 1.05 * path @ R.T)
    assert scaled.std_m[-1] > 5 * scaled.std_m[0]
    far = scaled.baseline_m[-1]
    assert scaled.std_m[-1] == pytest.approx(0.05 * far / np.sqrt(6.0), rel=0.3)
    with pytest.raises(ValueError):
        groundtruth_error_by_baseline(a[:2], b[5:7])
