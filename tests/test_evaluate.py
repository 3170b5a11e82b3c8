"""``reloc evaluate`` end to end on the shared TUM maps, cross-checked
with evo (a tool nobody here wrote)."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from helpers import gt_pose_at, nearest_depth_file, tum_rows

from reloc.core.errors import EvaluationError
from reloc.evaluation.evaluator import evaluate, select_queries
from reloc.evaluation.report import MARKER, PLOTS, write_report
from reloc.io.tum import interpolate_poses, load_sequence, read_trajectory
from reloc.localization.localize import LocalizeConfig

SUMMARY_KEYS = {
    "n_queries", "n_localized", "n_no_match", "n_false_accepts", "recall_at_1",
    "trans_err_m", "rot_err_deg", "within", "latency_ms", "stage_ms", "negatives",
    "theta_deg", "homography_rot_err_deg", "essential_rot_err_deg", "distance_err_m",
    "map", "config", "reloc_version",
}
STATS_KEYS = {"median", "mean", "rmse", "p90", "max"}
REPORT_FILES = {"summary.json", "per_query.csv", "per_query.jsonl", "estimated.txt",
                "groundtruth_at_queries.txt", "report.md", MARKER, *PLOTS}


def _retrieval() -> str:
    """The default (index) retrieval once reloc.retrieval.index exists; exact until then."""
    try:
        import reloc.retrieval.index  # noqa: F401
    except ImportError:
        return "exact"
    return "index"


RETRIEVAL = _retrieval()
CONFIG = LocalizeConfig(retrieval=RETRIEVAL)
# exact retrieval costs 1-3 s per query on 2 cores: then every 3rd fr1 held-out frame
FR1_EVERY = 1 if RETRIEVAL == "index" else 3


@pytest.fixture(scope="module")
def fr1_localizer(fr1_map):
    """One Localizer for the fr1 tests: the session maps store no index, so loading one
    for index retrieval trains the index in memory (seconds); do that once."""
    from reloc.localization.localize import load_localizer

    return load_localizer(fr1_map, CONFIG)


@pytest.fixture(scope="module")
def fr1_report(tmp_path_factory, fr1_dir, fr1_localizer):
    result = evaluate(fr1_dir, fr1_localizer, every=FR1_EVERY)
    out = write_report(result, tmp_path_factory.mktemp("eval") / "fr1-report")
    return result, out


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _check_accuracy(s: dict) -> None:
    assert s["n_localized"] >= 0.95 * s["n_queries"], s
    assert s["trans_err_m"]["median"] <= 0.02
    assert s["rot_err_deg"]["median"] <= 1.0
    assert s["recall_at_1"] >= 0.9
    assert s["n_false_accepts"] == 0


# ------------------------------------------------------------------------- fr1


def test_fr1_accuracy(fr1_report, fr1_map, fr1_localizer, fr1_dir):
    result, _ = fr1_report
    result_map = fr1_localizer.data
    s = result.summary
    assert s["queries"]["source"] == "heldout"
    assert s["queries"]["n_available"] == 54  # fr1_xyz: 266 frames, every 5th held out
    assert s["n_queries"] == len(range(0, 54, FR1_EVERY))
    _check_accuracy(s)
    assert s["within"]["5cm_5deg"] >= 0.95
    assert s["config"]["retrieval"] == RETRIEVAL
    assert s["map"]["path"] == str(Path(fr1_map).resolve())
    # the queries are the held-out frames (index % 5 == 0), with ground truth
    assert all(q.index % 5 == 0 for q in result.queries)
    # distance to the scene estimated without the query's depth, compared with it
    assert s["distance_err_m"]["n"] >= 0.9 * s["n_localized"]
    assert s["distance_err_m"]["median"] < 0.03
    assert s["distance_err_m"]["p90"] < 0.10
    assert s["homography_rot_err_deg"]["n"] > 0 and s["essential_rot_err_deg"]["n"] > 0
    _check_against_raw_files(result, result_map, fr1_dir)


def _check_against_raw_files(result, data, seq_dir: Path) -> None:
    """Errors and distances of the localized queries against references computed here:
    ground truth interpolated by hand from groundtruth.txt, the query's depth PNG read
    with cv2 at the inlier keypoints (raw, /5000; no edge rejection)."""
    from scipy.spatial.transform import Rotation

    gt = np.array(tum_rows(seq_dir / "groundtruth.txt"), dtype=np.float64)
    to_measured, ref_to_measured = [], []
    for q in result.localized:
        r = q.result
        R_gt, c_gt = gt_pose_at(gt, q.timestamp_s)
        est = np.asarray(r.t_world_cam, np.float64)
        R_est = Rotation.from_quat(est[3:7]).as_matrix()
        dc = float(np.linalg.norm(est[:3] - c_gt))
        angle = float(np.arccos(np.clip((np.trace(R_est.T @ R_gt) - 1) / 2, -1.0, 1.0)))
        assert q.trans_err_m == pytest.approx(dc, abs=1e-6)
        assert q.rot_err_deg == pytest.approx(np.degrees(angle), abs=1e-4)
        # distance_m, estimated without the query's depth: the median depth of the inlier
        # map points in the estimated camera. Seen from the true camera instead, each
        # point's depth moves by at most |dc| + |X - c| * angle, and so does the median.
        assert r.distance_source == "map_points"
        X = np.asarray(data.features.points_world[r.inlier_pairs[:, 1]], np.float64)
        depth_from_gt = ((X - c_gt) @ R_gt)[:, 2]
        bound = dc + np.linalg.norm(X - c_gt, axis=1).max() * angle + 1e-4  # float32 points
        assert abs(r.distance_m - np.median(depth_from_gt)) <= bound
        # what the query's own depth image measures at the inlier keypoints
        assert q.depth == nearest_depth_file(seq_dir, q.timestamp_s)
        depth = cv2.imread(str(seq_dir / q.depth), cv2.IMREAD_UNCHANGED)
        px = np.rint(r.query_keypoints_px[r.inlier_pairs[:, 0]]).astype(int)
        measured = depth[px[:, 1], px[:, 0]].astype(np.float64) / 5000.0
        measured = measured[measured > 0]
        assert 0 < q.distance_n <= len(measured)  # the reference drops depth edges too
        assert measured.min() <= q.distance_ref_m <= measured.max()
        to_measured.append(abs(r.distance_m - np.median(measured)))
        ref_to_measured.append(abs(q.distance_ref_m - np.median(measured)))
    # medians over different point sets (edges, layers) can differ by decimetres on a
    # query; over the queries they agree to about a centimetre on fr1_xyz
    assert np.median(to_measured) < 0.03
    assert np.median(ref_to_measured) < 0.02


def test_fr1_report_files(fr1_report):
    result, out = fr1_report
    names = {p.name for p in out.iterdir()}
    assert REPORT_FILES <= names
    assert "negatives.csv" not in names
    assert not [p for p in out.parent.iterdir() if ".partial-" in p.name]
    s = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(s)
    assert s["negatives"] is None
    for key in ("trans_err_m", "rot_err_deg", "theta_deg", "homography_rot_err_deg",
                "essential_rot_err_deg", "distance_err_m"):
        assert STATS_KEYS <= set(s[key])
    assert set(s["within"]) == {"1cm_1deg", "2cm_2deg", "5cm_5deg", "10cm_10deg"}
    assert set(s["stage_ms"]) == {"extract", "retrieve", "match", "verify", "pose"}
    assert set(s["latency_ms"]) == {"median", "p95"}
    rows = _read_csv(out / "per_query.csv")
    assert len(rows) == s["n_queries"]
    loc_rows = [r for r in rows if r["status"] == "localized"]
    assert len(loc_rows) == s["n_localized"]
    t = np.array([float(r["trans_err_m"]) for r in loc_rows])
    assert np.sqrt(np.mean(t**2)) == pytest.approx(s["trans_err_m"]["rmse"], rel=1e-6)
    for col in ("distance_ref_m", "theta_deg", "total_ms", "gt_qw", "est_tx", "recall_hit"):
        assert col in rows[0]
    lines = [json.loads(x) for x in (out / "per_query.jsonl").read_text().splitlines()]
    assert len(lines) == s["n_queries"]
    assert [x["status"] for x in lines] == [r["status"] for r in rows]
    assert float(rows[0]["trans_err_m"] or "nan") == pytest.approx(
        lines[0]["evaluation"]["trans_err_m"] or float("nan"), nan_ok=True)
    est = read_trajectory(out / "estimated.txt")
    assert len(est) == s["n_localized"]
    assert np.all(np.diff(est.timestamps_s) > 0)
    gt = read_trajectory(out / "groundtruth_at_queries.txt")
    assert len(gt) == s["n_queries"]
    md = (out / "report.md").read_text()
    for png in PLOTS:
        assert f"]({png})" in md
        assert (out / png).stat().st_size > 5000
    assert f"| queries | {s['n_queries']} |" in md


def test_calibration_with_a_groundtruth_error_by_baseline(fr1_report):
    """A ground truth's relative error measured by baseline replaces the map's assumed
    error: 6 mm x sqrt(2) at every baseline (the default's two 6 mm) gives the default's
    normalised errors; one growing with the baseline is read at each query's distance to
    its nearest mapped view."""
    from reloc.evaluation.evaluator import summarize_records
    from reloc.evaluation.metrics import GroundTruthError

    result, _ = fr1_report
    queries = result.queries
    try:
        summarize_records(queries)
        default = np.array([q.position_nees for q in queries])
        assert np.isfinite(default).sum() >= 0.9 * len(queries)
        flat = GroundTruthError((0.01, 1.0), (0.006 * np.sqrt(2.0),) * 2, (10, 10))
        s = summarize_records(queries, groundtruth_std_m=flat)
        np.testing.assert_allclose([q.position_nees for q in queries], default, rtol=1e-9)
        assert s["calibration"]["groundtruth_std_m"] is None
        assert s["calibration"]["groundtruth_error"]["std_m"] == list(flat.std_m)
        growing = GroundTruthError((0.0, 0.2), (0.0, 0.05), (10, 10))  # 25 % of the baseline
        summarize_records(queries, groundtruth_std_m=growing)
        checked = 0
        for q in queries:
            if not np.isfinite(q.position_nees):
                continue
            e = q.est_t_world_cam[:3] - q.gt_t_world_cam[:3]
            C = (np.asarray(q.result.pose_cov)[:3, :3] - np.eye(3) * 0.006 ** 2
                 + np.eye(3) * (0.25 * min(q.nearest_view_m, 0.2)) ** 2)
            assert q.position_nees == pytest.approx(e @ np.linalg.solve(C, e), rel=1e-9)
            checked += 1
        assert checked >= 0.9 * len(queries)
    finally:
        summarize_records(queries)  # (the fixture's records as they were)


def test_fr1_evo_cross_check(fr1_report, fr1_dir):
    """evo's APE (translation, no alignment) against our summary's RMSE.

    1. estimated.txt vs groundtruth_at_queries.txt (our interpolated ground truth at
       the very query timestamps): the same pairs, so it must agree to the rounding
       of the text files (micrometres); asserted within 1 mm.
    2. estimated.txt vs the raw groundtruth.txt with evo's own interpolation
       (SyncMethod.interpolation): independent interpolation; within 1 mm.
    3. vs the raw groundtruth.txt with evo's default nearest-timestamp association
       (max_diff 0.02 s): evo compares against the ground-truth sample nearest in
       time (up to 5 ms away at 100 Hz), not our interpolated pose. By Minkowski,
       |RMSE(est - gt_nearest) - RMSE(est - gt_interp)| <= RMS(gt_nearest - gt_interp),
       which we compute from evo's associated poses; that bound is the tolerance.
    """
    from evo import main_ape
    from evo.core import sync
    from evo.core.metrics import PoseRelation
    from evo.core.sync_method import SyncMethod
    from evo.tools import file_interface

    result, out = fr1_report
    ours = result.summary["trans_err_m"]["rmse"]
    n_loc = result.summary["n_localized"]
    est = file_interface.read_tum_trajectory_file(str(out / "estimated.txt"))

    def ape(ref_path: Path, method=SyncMethod.nearest_time):
        ref = file_interface.read_tum_trajectory_file(str(ref_path))
        ref_s, est_s = sync.associate_trajectories(ref, est, max_diff=0.02, sync_method=method)
        assert est_s.num_poses == n_loc
        res = main_ape.ape(ref_s, est_s, pose_relation=PoseRelation.translation_part,
                           align=False, correct_scale=False)
        return res.stats["rmse"], ref_s, est_s

    exact, _, _ = ape(out / "groundtruth_at_queries.txt")
    assert exact == pytest.approx(ours, abs=1e-3)
    assert exact == pytest.approx(ours, abs=2e-5)  # in fact only text rounding

    interp, _, _ = ape(fr1_dir / "groundtruth.txt", SyncMethod.interpolation)
    assert interp == pytest.approx(ours, abs=1e-3)

    nearest, ref_s, est_s = ape(fr1_dir / "groundtruth.txt")
    our_gt, valid = interpolate_poses(read_trajectory(fr1_dir / "groundtruth.txt"),
                                      est_s.timestamps, 0.02)
    assert valid.all()
    bound = float(np.sqrt(np.mean(np.sum((ref_s.positions_xyz - our_gt[:, :3]) ** 2, axis=1))))
    assert bound < 0.01  # nearest-sample ground truth is within 1 cm of the interpolated
    assert abs(nearest - ours) <= bound + 2e-5


# -------------------------------------------------------------------- fr3 (CLI)


def test_cli_evaluate_fr3(tmp_path, fr3_dir, fr3_map):
    from reloc.cli.main import cli

    out = tmp_path / "fr3-report"
    res = CliRunner().invoke(cli, ["evaluate", str(fr3_dir), "--map", str(fr3_map), "-o",
                                   str(out), "--retrieval", RETRIEVAL])
    assert res.exit_code == 0, res.output
    for label in ("queries", "localized", "no match", "false accepts", "recall@1",
                  "translation", "rotation", "within", "latency", "report"):
        assert label in res.stdout
    assert str(out / "report.md") in res.stdout
    s = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(s)
    assert s["n_queries"] == 19  # fr3_teddy: 20 held out, the first before ground truth
    _check_accuracy(s)
    assert len(_read_csv(out / "per_query.csv")) == s["n_queries"]
    assert len(read_trajectory(out / "estimated.txt")) == s["n_localized"]

    # an existing report needs --overwrite; --json prints summary.json on stdout
    args = ["evaluate", str(fr3_dir), "--map", str(fr3_map), "-o", str(out), "--retrieval",
            RETRIEVAL, "--limit", "2", "--no-plots", "--json", "-q"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2 and "--overwrite" in res.output
    assert (out / "summary.json").is_file()  # the old report is still whole
    res = CliRunner().invoke(cli, [*args, "--overwrite"])
    assert res.exit_code == 0, res.output
    s2 = json.loads(res.stdout)
    assert s2 == json.loads((out / "summary.json").read_text())
    assert s2["n_queries"] == 2 and s2["queries"]["limit"] == 2
    assert not (out / "top_view.png").exists()

    # --groundtruth-std-m: the calibration allows for that much ground-truth error (NEES
    # falls as the allowance grows; the default is the map's assumed pose error)
    assert s2["calibration"]["groundtruth_std_m"] == pytest.approx(0.006)
    res = CliRunner().invoke(cli, [*args, "--overwrite", "--groundtruth-std-m", "0.05"])
    assert res.exit_code == 0, res.output
    s3 = json.loads(res.stdout)
    assert s3["calibration"]["groundtruth_std_m"] == 0.05
    assert s3["calibration"]["nees_median"] < s2["calibration"]["nees_median"]
    assert s3["trans_err_m"] == s2["trans_err_m"]  # (the answers are the same)


# ------------------------------------------------------------------- negatives


def test_negatives_fr3_against_fr1(tmp_path, fr1_dir, fr3_dir, fr1_localizer):
    result = evaluate(fr1_dir, fr1_localizer, limit=2, negatives_dir=fr3_dir)
    s = result.summary
    assert s["negatives"]["n"] == 2
    assert s["negatives"]["n_accepted"] == 0 and s["negatives"]["rate"] == 0.0
    assert s["n_false_accepts"] == 0
    assert all(n.result.status == "no_match" and n.result.reason for n in result.negatives)
    out = write_report(result, tmp_path / "neg", plots=False)
    rows = _read_csv(out / "negatives.csv")
    assert len(rows) == 2 and {r["status"] for r in rows} == {"no_match"}
    assert rows[0]["rgb"].startswith("rgb/")
    assert json.loads((out / "summary.json").read_text())["negatives"]["n"] == 2


# ----------------------------------------------------------- query selection


def test_other_folder_queries_every_frame_not_in_the_map(tmp_path, fr3_dir, fr3_map):
    """A folder that is not the map's (another name and place, same recording's files):
    the queries are its frames with ground truth whose timestamps are not mapped."""
    from reloc.mapfile.mapdb import read_map

    other = tmp_path / "teddy_copy"
    other.mkdir()
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        (other / name).write_bytes((fr3_dir / name).read_bytes())
    for name in ("rgb", "depth"):
        os.symlink(fr3_dir / name, other / name)
    data = read_map(fr3_map, load_index=False)
    seq = load_sequence(other)
    frames, source, left_out = select_queries(seq, data)
    assert source == "sequence"
    mapped = set(data.frames.index.tolist())
    assert left_out["in_map"] == len(mapped)
    assert {f.index for f in frames} == {f.index for f in seq.frames
                                         if f.t_world_cam is not None and f.index not in mapped}
    same, source2, _ = select_queries(load_sequence(fr3_dir), data)
    assert source2 == "heldout" and [f.index for f in same] == list(range(5, 100, 5))


def test_bad_inputs(tmp_path, fr3_dir, fr3_map):
    with pytest.raises(ValueError):
        evaluate(fr3_dir, fr3_map, config=CONFIG, every=0)
    with pytest.raises(EvaluationError, match="negatives"):
        evaluate(fr3_dir, fr3_map, config=CONFIG, negatives_dir=tmp_path / "missing")
    with pytest.raises(EvaluationError, match="itself"):
        evaluate(fr3_dir, fr3_map, config=CONFIG, negatives_dir=fr3_dir)


# ---------------------------------------------------------------- report folder


def test_report_folder_rules(tmp_path, fr1_report, monkeypatch):
    import reloc.evaluation.report as report

    result, _ = fr1_report
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(EvaluationError, match="not a reloc report"):
        write_report(result, foreign, overwrite=True, plots=False)
    assert (foreign / "notes.txt").read_text() == "mine"

    def boom(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(report, "plot_latency", boom)
    with pytest.raises(RuntimeError):
        write_report(result, tmp_path / "half")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["foreign"]  # nothing half-written
