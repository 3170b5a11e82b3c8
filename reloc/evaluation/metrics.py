"""Evaluation metrics of ``reloc evaluate``: pure functions on arrays.

Every function takes plain arrays (one entry per query) and returns numbers or
JSON-ready dicts; none reads files or knows about maps. Missing values are NaN
in the inputs and ``None`` (JSON ``null``) in the outputs, so an empty set of
queries gives ``None`` statistics instead of an exception or a NaN in JSON.

Definitions (docs/evaluation.md copies them)
------------------------------------
* **Translation error** of an estimated pose: the Euclidean distance in metres
  between the estimated and the ground-truth camera centre (``t_world_cam``),
  no alignment of any kind (the map is in the ground-truth frame already).
* **Rotation error**: the angle of ``R_est^T R_gt`` in degrees, computed from the
  quaternions as ``2 atan2(|vec(q_est * conj(q_gt))|, |w(q_est * conj(q_gt))|)``:
  sign-invariant (q and -q are the same rotation), in [0, 180], and accurate
  near 0 and near 180 degrees (no ``acos`` of a number close to 1).
* **Error statistics** (``error_stats``) over the finite values only: median,
  mean, RMSE ``sqrt(mean(e^2))``, 90th percentile and maximum, plus ``n`` (how
  many values). Percentiles use numpy's default linear interpolation.
* **Within (t, r)** (``within_fractions``): the fraction of *all* queries that
  were localized with translation error <= t **and** rotation error <= r.
  Queries that were not localized count as misses (in the denominator).
* **False accept** (``false_accept_mask``): a localized query whose pose is off
  by more than 0.25 m or more than 10 degrees. Every negative (an image of
  another scene) that is localized at all is a false accept too.
* **Accepted worse than 5 cm / 5 deg** (``false_accept_mask`` with 0.05 m / 5 deg):
  localized queries off by more than 5 cm or 5 degrees, counted beside the false
  accepts.
* **View overlap** of a mapped view for a query: the fraction of the query's valid
  depth points (back-projected with the query's ground-truth pose) that lie in front
  of the mapped view's camera and inside its image (its ground-truth pose, the map's
  camera). ``reloc.evaluation.evaluator.view_overlaps`` computes it.
* **Recall@1** (``overlap_hits``): a query is a hit when its best map view (the view
  the pose was verified against) has a view overlap of at least 0.3 with it. Queries
  without a best view or without depth are misses. Recall@1 = hits / queries. The
  *ceiling* counts the queries that have some mapped view with overlap >= 0.3.
* **theta** (the seed paper's angle): the ground-truth rotation angle between the
  query and its best map view, from their ground-truth quaternions.
* **Homography / essential rotation error**: the angle between the relative
  rotation ``R_q_m`` (best view -> query) that the homography or the essential
  matrix gives and the ground-truth relative rotation.
* **Distance error** (``distance_errors``): the query is localized *without* its
  depth image; over the best view's inlier keypoints that have a valid reading in
  the query's own depth image, the median depth of the matched map points in the
  estimated camera frame minus the median measured depth. Signed per query; the
  statistics are of its absolute value.
* **Latency statistics** (``latency_stats``): median and 95th percentile of the
  pipeline time per query (``Localization.timings_ms``; image reading excluded),
  in total and per stage (extract, retrieve, match, verify, pose), over all queries.
* theta, the homography / essential errors and the distance error are summarised
  over the localized queries (``summarize_queries``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from reloc.core.geometry import CHI2_3DOF_95
from reloc.core.timing import STAGES

WITHIN_THRESHOLDS: tuple[tuple[str, float, float], ...] = (
    ("1cm_1deg", 0.01, 1.0),
    ("2cm_2deg", 0.02, 2.0),
    ("5cm_5deg", 0.05, 5.0),
    ("10cm_10deg", 0.10, 10.0),
)
FALSE_ACCEPT_M = 0.25
FALSE_ACCEPT_DEG = 10.0
WORSE_M = 0.05
WORSE_DEG = 5.0
RECALL_OVERLAP = 0.3


def as_float(values: Iterable[Any] | np.ndarray) -> np.ndarray:
    """1-D float64 array; ``None`` entries become NaN."""
    if isinstance(values, np.ndarray):
        return values.astype(np.float64, copy=False).reshape(-1)
    return np.array([np.nan if v is None else float(v) for v in values], dtype=np.float64)


def _none_if_nan(x: float) -> float | None:
    return None if not np.isfinite(x) else float(x)


# ----------------------------------------------------------------------- statistics


def error_stats(values: Iterable[Any] | np.ndarray) -> dict[str, Any]:
    """``{n, median, mean, rmse, p90, max}`` over the finite entries of ``values``.

    NaN / None entries are ignored; with no finite entry every statistic is None
    (and n is 0).
    """
    v = as_float(values)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {"n": 0, "median": None, "mean": None, "rmse": None, "p90": None, "max": None}
    return {
        "n": int(len(v)),
        "median": float(np.median(v)),
        "mean": float(np.mean(v)),
        "rmse": float(np.sqrt(np.mean(v * v))),
        "p90": float(np.percentile(v, 90)),
        "max": float(np.max(v)),
    }


def latency_stats(values_ms: Iterable[Any] | np.ndarray) -> dict[str, float | None]:
    """``{median, p95}`` over the finite entries (None when there is none)."""
    v = as_float(values_ms)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {"median": None, "p95": None}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))}


def stage_stats(timings_ms: Sequence[Mapping[str, float]],
                stages: Sequence[str] = STAGES) -> dict[str, dict[str, float | None]]:
    """Per stage ``{median, p95}`` in ms over the queries' ``timings_ms`` dicts.

    A stage a query never reached counts as 0 ms (``Localizer.localize`` reports it so).
    """
    return {s: latency_stats([t.get(s, 0.0) for t in timings_ms]) for s in stages}


def fraction(count: int, total: int) -> float | None:
    """count / total, None when total is 0."""
    return None if total <= 0 else float(count) / float(total)


# --------------------------------------------------------------------- pass / fail


def within_fractions(
    trans_err_m: np.ndarray, rot_err_deg: np.ndarray,
    thresholds: Sequence[tuple[str, float, float]] = WITHIN_THRESHOLDS,
) -> dict[str, float | None]:
    """Fraction of ALL entries with translation <= t and rotation <= r, per threshold.

    The arrays hold one entry per query, NaN for queries without a pose (misses).
    None for an empty input.
    """
    t = as_float(trans_err_m)
    r = as_float(rot_err_deg)
    if t.shape != r.shape:
        raise ValueError("translation and rotation errors differ in length")
    out: dict[str, float | None] = {}
    with np.errstate(invalid="ignore"):
        for name, t_max, r_max in thresholds:
            hit = (t <= t_max) & (r <= r_max)  # NaN compares False: a miss
            out[name] = fraction(int(hit.sum()), len(t))
    return out


def false_accept_mask(
    localized: np.ndarray, trans_err_m: np.ndarray, rot_err_deg: np.ndarray,
    max_m: float = FALSE_ACCEPT_M, max_deg: float = FALSE_ACCEPT_DEG,
) -> np.ndarray:
    """(N,) bool: localized, and translation error > max_m or rotation error > max_deg.

    A localized query whose error is unknown (NaN: no ground truth) is not counted.
    """
    loc = np.asarray(localized, dtype=bool).reshape(-1)
    t = as_float(trans_err_m)
    r = as_float(rot_err_deg)
    with np.errstate(invalid="ignore"):
        return loc & ((t > max_m) | (r > max_deg))


def overlap_hits(overlap: np.ndarray, min_overlap: float = RECALL_OVERLAP) -> np.ndarray:
    """(N,) bool: view overlap >= ``min_overlap`` (NaN, i.e. unknown, is a miss)."""
    with np.errstate(invalid="ignore"):
        return as_float(overlap) >= min_overlap


def distance_errors(distance_m: np.ndarray, reference_m: np.ndarray) -> np.ndarray:
    """Signed distance-to-scene errors (N,) ``estimate - reference``, NaN where either is
    missing. Statistics are taken over the absolute values."""
    return as_float(distance_m) - as_float(reference_m)


# -------------------------------------------------------------------------- summary




def normalized_position_errors(err_m: np.ndarray, cov_m2: np.ndarray,
                               groundtruth_std_m: float | np.ndarray) -> np.ndarray:
    """(N,) squared Mahalanobis norms e^T (C + s^2 I)^-1 e of position errors e (N, 3)
    under their covariances C (N, 3, 3) plus the ground truth's own error s (m, each
    axis; one for all, or (N,)); NaN where an error or a covariance is missing. For a
    calibrated covariance they follow chi-square with 3 degrees of freedom (95 % at most
    7.815)."""
    e = np.asarray(err_m, np.float64).reshape(-1, 3)
    s = np.asarray(groundtruth_std_m, np.float64).reshape(-1, 1, 1)
    C = np.asarray(cov_m2, np.float64).reshape(-1, 3, 3) + np.eye(3) * s ** 2
    out = np.full(len(e), np.nan)
    ok = np.isfinite(e).all(axis=1) & np.isfinite(C).all(axis=(1, 2))
    if ok.any():
        out[ok] = np.einsum("ni,ni->n", e[ok], np.linalg.solve(C[ok], e[ok][:, :, None])[:, :, 0])
    return out


# baselines (m) at which ``groundtruth_error_by_baseline`` measures a ground truth's
# relative error: pairs of frames are binned by the distance between their camera centres
BASELINE_EDGES_M = (0.0, 0.03, 0.06, 0.1, 0.2, 0.4, 0.8, 1.6, np.inf)
MIN_PAIRS_PER_BIN = 10
MAX_PAIRS = 200_000  # pairs sampled (fixed seed) from longer recordings


@dataclass(frozen=True)
class GroundTruthError:
    """A ground truth's relative position error (m, each axis) between two of its frames,
    by the distance between their camera centres: what it contributes to a query's
    position error when the query's pose comes from mapped views ``baseline_m`` away and
    both are posed by it. ``std_m_at`` interpolates (constant beyond the ends)."""

    baseline_m: tuple[float, ...]  # increasing: the median distance of each bin's pairs
    std_m: tuple[float, ...]
    n_pairs: tuple[int, ...]
    source: str = ""  # how it was measured

    def std_m_at(self, baseline_m: np.ndarray) -> np.ndarray:
        d = as_float(baseline_m)
        d = np.where(np.isfinite(d), d, self.baseline_m[-1])  # unknown: the widest
        return np.interp(d, self.baseline_m, self.std_m)

    def to_dict(self) -> dict[str, Any]:
        return {"baseline_m": list(self.baseline_m), "std_m": list(self.std_m),
                "n_pairs": list(self.n_pairs), "source": self.source}


def _aligned(centres_a_m: np.ndarray, centres_b_m: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """The frames posed by both, b rigidly aligned to a (Kabsch, no scale)."""
    a = np.asarray(centres_a_m, np.float64).reshape(-1, 3)
    b = np.asarray(centres_b_m, np.float64).reshape(-1, 3)
    ok = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    a, b = a[ok], b[ok]
    if len(a) < 3:
        raise ValueError("fewer than 3 frames posed by both ground truths")
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    U, _, Vt = np.linalg.svd((a - ma).T @ (b - mb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt  # a - ma ~ R (b - mb)
    return a, ma + (b - mb) @ R.T


def groundtruth_error_by_baseline(centres_a_m: np.ndarray, centres_b_m: np.ndarray
                                  ) -> GroundTruthError:
    """One ground truth's relative position error by baseline, measured by a second
    ground truth of the same frames (camera centres (N, 3), NaN where unposed). b is
    rigidly aligned to a (``groundtruth_disagreement_std_m``); for each pair of frames i, j
    the two disagree on the displacement c_j - c_i by a vector whose squared length, over
    3 axes and 2 ground truths (independent, alike), is one ground truth's relative
    variance; pairs are binned by their distance (``BASELINE_EDGES_M``; bins with fewer
    than ``MIN_PAIRS_PER_BIN`` pairs are left out). Raises ValueError with fewer than 3
    frames posed by both."""
    a, b = _aligned(centres_a_m, centres_b_m)
    i, j = np.triu_indices(len(a), 1)
    if len(i) > MAX_PAIRS:
        pick = np.random.default_rng(0).choice(len(i), MAX_PAIRS, replace=False)
        i, j = i[pick], j[pick]
    dist = np.linalg.norm(a[j] - a[i], axis=1)
    var = np.sum(((a[j] - a[i]) - (b[j] - b[i])) ** 2, axis=1) / 6.0
    out_d, out_s, out_n = [], [], []
    for lo, hi in zip(BASELINE_EDGES_M[:-1], BASELINE_EDGES_M[1:], strict=True):
        m = (dist >= lo) & (dist < hi)
        if m.sum() >= MIN_PAIRS_PER_BIN:
            out_d.append(float(np.median(dist[m])))
            out_s.append(float(np.sqrt(var[m].mean())))
            out_n.append(int(m.sum()))
    if not out_d:
        raise ValueError("too few pairs of frames posed by both ground truths")
    return GroundTruthError(tuple(out_d), tuple(out_s), tuple(out_n),
                            "two ground truths of the same frames, by baseline")


def groundtruth_disagreement_std_m(centres_a_m: np.ndarray, centres_b_m: np.ndarray) -> float:
    """One ground truth's own position error (m, each axis), measured by a second ground
    truth of the same frames: the RMS over frames and axes of the difference of their
    camera centres (N, 3) after the rotation and translation that best align b to a
    (Kabsch; the two may use different world frames), over sqrt(2), as for two that err
    independently and alike. No scale is fitted: a map's depth fixes its scale, and a
    ground truth of another scale is wrong by as much. Raises ValueError with fewer than 3
    frames posed by both."""
    a, b = _aligned(centres_a_m, centres_b_m)
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.sqrt(2.0))


def calibration_stats(nees: np.ndarray,
                      groundtruth_std_m: float | GroundTruthError) -> dict[str, Any]:
    """``summary.json``'s ``calibration``: of the localized queries with a covariance, the
    fraction whose position error lies inside the 95 % ellipsoid (``nees`` <= 7.815),
    the median normalised error (2.37 when calibrated) and the ground truth's error
    allowed for: ``groundtruth_std_m`` (one figure, assumed or measured) or
    ``groundtruth_error`` (measured by baseline, ``GroundTruthError.to_dict``)."""
    v = as_float(nees)
    v = v[np.isfinite(v)]
    by_baseline = isinstance(groundtruth_std_m, GroundTruthError)
    return {"n": int(len(v)),
            "inside_95": fraction(int((v <= CHI2_3DOF_95).sum()), len(v)),
            "nees_median": float(np.median(v)) if len(v) else None,
            "groundtruth_std_m": None if by_baseline else groundtruth_std_m,
            "groundtruth_error": groundtruth_std_m.to_dict() if by_baseline else None}


def summarize_queries(
    *,
    localized: np.ndarray,
    trans_err_m: np.ndarray,
    rot_err_deg: np.ndarray,
    recall_hit: np.ndarray,
    timings_ms: Sequence[Mapping[str, float]],
    max_overlap: np.ndarray | None = None,
    best_view_overlap: np.ndarray | None = None,
    nearest_view_m: np.ndarray | None = None,
    theta_deg: np.ndarray | None = None,
    homography_rot_err_deg: np.ndarray | None = None,
    essential_rot_err_deg: np.ndarray | None = None,
    distance_err_m: np.ndarray | None = None,
    negatives_localized: np.ndarray | None = None,
) -> dict[str, Any]:
    """The metric part of ``summary.json`` from per-query arrays (one entry per query).

    Pose errors, theta, homography / essential rotation errors and distance errors
    are summarised over the localized queries only (entries of the others are
    ignored); ``within`` and ``recall_at_1`` divide by all queries; latency and
    stage times are over all queries. ``distance_err_m`` is signed; its statistics
    are of the absolute value. ``max_overlap`` / ``best_view_overlap`` (view overlap
    of the most-overlapping mapped view and of the best view, NaN without depth) and
    ``nearest_view_m`` (distance to the nearest mapped view) describe how hard the
    queries were; their statistics are over all queries. ``negatives_localized`` (one
    bool per negative image) or None when no negatives were given.
    """
    loc = np.asarray(localized, dtype=bool).reshape(-1)
    n = len(loc)
    t = as_float(trans_err_m)
    r = as_float(rot_err_deg)
    hits = np.asarray(recall_hit, dtype=bool).reshape(-1)
    if not (len(t) == len(r) == len(hits) == len(timings_ms) == n):
        raise ValueError("per-query arrays differ in length")

    def over_localized(a: np.ndarray | None, absolute: bool = False) -> dict[str, Any]:
        if a is None:
            return error_stats([])
        v = as_float(a)
        if len(v) != n:
            raise ValueError("per-query arrays differ in length")
        v = np.where(loc, v, np.nan)
        return error_stats(np.abs(v) if absolute else v)

    t_loc = np.where(loc, t, np.nan)
    r_loc = np.where(loc, r, np.nan)
    fa = false_accept_mask(loc, t, r)
    worse = false_accept_mask(loc, t, r, WORSE_M, WORSE_DEG)
    n_loc = int(loc.sum())

    def over_all(a: np.ndarray | None) -> np.ndarray:
        v = np.full(n, np.nan) if a is None else as_float(a)
        if len(v) != n:
            raise ValueError("per-query arrays differ in length")
        return v

    ov_max, ov_best = over_all(max_overlap), over_all(best_view_overlap)
    negatives = None
    n_neg_accepted = 0
    if negatives_localized is not None:
        neg = np.asarray(negatives_localized, dtype=bool).reshape(-1)
        n_neg_accepted = int(neg.sum())
        negatives = {"n": int(len(neg)), "n_accepted": n_neg_accepted,
                     "rate": fraction(n_neg_accepted, len(neg))}
    return {
        "n_queries": n,
        "n_localized": n_loc,
        "n_no_match": n - n_loc,
        "n_false_accepts": int(fa.sum()) + n_neg_accepted,
        "n_false_accepts_queries": int(fa.sum()),
        "n_accepted_worse_5cm_5deg": int(worse.sum()),
        "localized_rate": fraction(n_loc, n),
        "recall_at_1": fraction(int(hits.sum()), n),
        "overlap": {
            "min_overlap": RECALL_OVERLAP,
            "n_with_depth": int(np.isfinite(ov_max).sum()),
            "n_with_overlapping_view": int(overlap_hits(ov_max).sum()),
            "max_view": error_stats(ov_max),
            "best_view": error_stats(ov_best),
        },
        "nearest_view_m": error_stats(over_all(nearest_view_m)),
        "trans_err_m": error_stats(t_loc),
        "rot_err_deg": error_stats(r_loc),
        "within": within_fractions(t_loc, r_loc),
        "latency_ms": latency_stats([tm.get("total", np.nan) for tm in timings_ms]),
        "stage_ms": stage_stats(timings_ms),
        "theta_deg": over_localized(theta_deg),
        "homography_rot_err_deg": over_localized(homography_rot_err_deg),
        "essential_rot_err_deg": over_localized(essential_rot_err_deg),
        "distance_err_m": over_localized(distance_err_m, absolute=True),
        "negatives": negatives,
    }
