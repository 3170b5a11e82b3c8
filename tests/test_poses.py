"""Maps posed from a trajectory file (``build-map --poses``): association, keyframe-only
trajectories, where the poses came from, evaluation against the folder's ground truth, and
bad trajectory files (one-line error naming file and line, nothing written)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from helpers import assert_one_line_error, gt_pose_at, make_mini_sequence, run_cli, tum_rows

from reloc.core.errors import FormatError
from reloc.io.tum import (
    NO_POSE_GAP,
    NO_POSE_OUTSIDE,
    interpolate_poses,
    pose_coverage,
    read_trajectory,
)
from reloc.mapfile.mapdb import read_map

SHIFT_M = np.array([0.05, 0.0, 0.0])  # a trajectory that is the ground truth moved by 5 cm


def _gt(seq_dir) -> np.ndarray:
    return np.array(tum_rows(seq_dir / "groundtruth.txt"), dtype=np.float64)


def _write_traj(path, stamps, positions, quats) -> None:
    lines = ["# t tx ty tz qx qy qz qw"]
    lines += [f"{t:.6f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {q[0]:.7f} {q[1]:.7f} {q[2]:.7f} "
              f"{q[3]:.7f}" for t, p, q in zip(stamps, positions, quats, strict=True)]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def mini(fr1_dir, tmp_path_factory):
    """20 colour frames of fr1_xyz (10 Hz) with their depth and ground truth."""
    dst = tmp_path_factory.mktemp("poses") / "rgbd_dataset_freiburg1_mini"
    return make_mini_sequence(fr1_dir, dst, n_frames=20, start=30)


def _rgb_stamps(seq) -> np.ndarray:
    return np.array([float(r[0]) for r in tum_rows(seq.root / "rgb.txt")])


def test_keyframe_trajectory_maps_only_the_frames_it_covers(mini, tmp_path):
    stamps = _rgb_stamps(mini)
    gt = _gt(mini.root)
    keys = stamps[2:15:4]  # frames 2, 6, 10, 14 are keyframes; nothing after frame 14
    poses = [gt_pose_at(gt, t) for t in keys]
    from scipy.spatial.transform import Rotation

    quats = [Rotation.from_matrix(R).as_quat() for R, _ in poses]
    _write_traj(tmp_path / "kf.txt", keys, [p + SHIFT_M for _, p in poses], quats)
    out = tmp_path / "kf.h5"
    res = run_cli("build-map", mini.root, "-o", out, "--poses", tmp_path / "kf.txt",
                  "--jobs", "1")
    assert res.exit_code == 0, res.output
    # frames 0-1 and 15-19 lie outside the trajectory, 3-5, 7-9, 11-13 in its gaps
    assert "4 mapped, 0 held out, 16 skipped (7 without a pose: outside the trajectory, " \
        "9 without a pose: in a gap between its samples) of 20" in res.output, res.output
    data = read_map(out)
    np.testing.assert_array_equal(data.frames.index, [2, 6, 10, 14])
    for f, (R, p) in enumerate(poses):
        np.testing.assert_allclose(data.frames.t_world_cam[f, :3], p + SHIFT_M, atol=2e-6)
        np.testing.assert_allclose(Rotation.from_quat(data.frames.t_world_cam[f, 3:]).as_matrix(),
                                   R, atol=1e-6)
        # the 3D points are placed with the file's pose
        rows = data.frame_slice(f)
        pc = np.asarray(data.features.points_cam[rows], np.float64)
        ok = np.isfinite(pc[:, 0])
        np.testing.assert_allclose(data.features.points_world[rows][ok],
                                   pc[ok] @ R.T + p + SHIFT_M, atol=1e-4)
    rec = data.recordings[0].poses
    assert rec["kind"] == "file" and rec["path"] == str((tmp_path / "kf.txt").resolve())
    assert rec["n_samples"] == 4
    assert data.build["skipped"] == {"no_depth": 0, "no_pose_outside_trajectory": 7,
                                     "no_pose_trajectory_gap": 9}
    info = run_cli("info", out)
    assert f"poses from {(tmp_path / 'kf.txt').resolve()} (4 samples)" in info.output
    js = json.loads(run_cli("info", out, "--json").output)
    assert js["recordings"][0]["poses"]["kind"] == "file"


def test_dense_trajectory_is_interpolated_like_ground_truth(mini, tmp_path):
    gt = _gt(mini.root)
    _write_traj(tmp_path / "dense.txt", gt[:, 0], gt[:, 1:4] + SHIFT_M, gt[:, 4:8])
    out = tmp_path / "dense.h5"
    res = run_cli("build-map", mini.root, "-o", out, "--poses", tmp_path / "dense.txt",
                  "--jobs", "1", "--holdout-every", "4")
    assert res.exit_code == 0, res.output
    data = read_map(out)
    assert data.n_frames == 15 and len(data.heldout) == 5
    for t, pose in zip(data.frames.timestamp_s, data.frames.t_world_cam, strict=True):
        _, p = gt_pose_at(gt, t)
        np.testing.assert_allclose(pose[:3], p + SHIFT_M, atol=2e-6)


def test_evaluate_measures_against_the_folders_ground_truth(mini, tmp_path):
    """A map posed 5 cm off the ground truth: its queries are 5 cm off; the ground-truth
    map of the same frames is not."""
    from reloc.build.builder import build_map
    from reloc.evaluation.evaluator import evaluate

    gt = _gt(mini.root)
    _write_traj(tmp_path / "off.txt", gt[:, 0], gt[:, 1:4] + SHIFT_M, gt[:, 4:8])
    errs = {}
    for name, poses in (("gt", None), ("off", tmp_path / "off.txt")):
        out = tmp_path / f"{name}.h5"
        build_map(mini.root, out, holdout_every=4, holdout_offset=1, jobs=1, poses=poses)
        res = evaluate(mini.root, out)
        assert res.summary["n_queries"] == 5 and res.summary["n_localized"] == 5
        errs[name] = res.summary["trans_err_m"]["median"]
    assert errs["gt"] < 0.02
    assert 0.04 < errs["off"] < 0.06, errs


def test_nearest_fallback_and_coverage_reasons():
    traj = read_trajectory(io.StringIO("1.0 0 0 0 0 0 0 1\n1.5 1 0 0 0 0 0 1\n"))
    q = np.array([0.9, 0.99, 1.01, 1.2, 1.49, 1.6])
    _, plain = interpolate_poses(traj, q, 0.02)
    assert not plain.any()  # the samples are 0.5 s apart: never interpolated between
    poses, valid = interpolate_poses(traj, q, 0.02, nearest_fallback=True)
    np.testing.assert_array_equal(valid, [False, True, True, False, True, False])
    np.testing.assert_allclose(poses[valid, 0], [0, 0, 1])
    assert pose_coverage(traj, q, valid, 0.02) == [
        NO_POSE_OUTSIDE, "", "", NO_POSE_GAP, "", NO_POSE_OUTSIDE]


def test_small_quaternion_deviation_is_normalised():
    traj = read_trajectory(io.StringIO("1.0 0 0 0 0 0 0 1.005\n2.0 0 0 0 0 0 0.6 0.8\n"))
    np.testing.assert_allclose(traj.quats_xyzw[0], [0, 0, 0, 1])
    np.testing.assert_allclose(np.linalg.norm(traj.quats_xyzw, axis=1), 1)


BAD = {
    "unsorted": ("1.0 0 0 0 0 0 0 1\n3.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n", 4,
                 "decreasing timestamp 2.0"),
    "duplicate": ("1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n", 3, "duplicate timestamp 1.0"),
    "nan": ("1.0 0 0 0 0 0 0 1\n2.0 0 nan 0 0 0 0 1\n", 3, "column 3 (ty) is not finite"),
    "not_unit": ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0.5 0.5\n", 3, "has norm 0.7071"),
    "one_sample": ("1.0 0 0 0 0 0 0 1\n", 2, "1 pose sample, a trajectory needs at least 2"),
    "empty": ("", 1, "0 pose samples"),
    "columns": ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n", 3, "expected 8 columns"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_trajectory_is_one_line_naming_file_and_line(case, mini, tmp_path):
    text, line, message = BAD[case]
    bad = tmp_path / "traj.txt"
    bad.write_text("# t tx ty tz qx qy qz qw\n" + text)
    out = tmp_path / "map.h5"
    res = run_cli("build-map", mini.root, "-o", out, "--poses", bad, "--jobs", "1")
    assert_one_line_error(res, f"{bad}:{line}: ", message)
    assert not out.exists() and not list(tmp_path.glob(".map.h5*"))
    with pytest.raises(FormatError):
        read_trajectory(bad, min_samples=2)


def test_poses_file_missing_and_count_mismatch(mini, tmp_path):
    out = tmp_path / "map.h5"
    missing = tmp_path / "nope.txt"
    assert_one_line_error(run_cli("build-map", mini.root, "-o", out, "--poses", missing),
                          f"{missing}: file not found")
    res = run_cli("build-map", mini.root, mini.root, "-o", out, "--poses", tmp_path / "x.txt")
    assert res.exit_code == 2 and "once per folder" in res.stderr
    assert not out.exists()
