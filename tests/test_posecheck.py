"""A map that checks its own poses (``reloc.build.posecheck``): on 3 s of fr1_xyz, the
correct map passes and each planted mistake -- w-x-y-z quaternions, world-to-camera
poses, depth x5 and x0.2, focal length x1.5 -- is refused with its cause named and
nothing written; forced, it is written and ``reloc info --check`` names the cause."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from helpers import assert_one_line_error, run_cli, tum_rows

from reloc.build.builder import build_map
from reloc.build.posecheck import PASS_MEDIAN_PX, check_map
from reloc.core.camera import PRESETS
from reloc.core.errors import MapError, PoseCheckError

RANGE_S = (0.0, 3.0)  # 31 mapped frames of the shared fr1_xyz (10 Hz)
FR1 = PRESETS["fr1"]


def _quat_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation of a unit quaternion (x, y, z, w), written out (not reloc's)."""
    x, y, z, w = q_xyzw / np.linalg.norm(q_xyzw)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _matrix_quat(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()  # x y z w


def _write(path, rows: np.ndarray) -> None:
    path.write_text("# timestamp tx ty tz qx qy qz qw\n"
                    + "".join(" ".join(f"{v:.7f}" for v in r) + "\n" for r in rows))


@pytest.fixture(scope="module")
def planted(fr1_dir, tmp_path_factory):
    """Trajectory files of fr1_xyz's ground truth with a planted mistake: w-x-y-z
    quaternions, and world-to-camera poses."""
    out = tmp_path_factory.mktemp("planted")
    gt = np.array(tum_rows(fr1_dir / "groundtruth.txt"), np.float64)
    wxyz = gt.copy()
    wxyz[:, 4:8] = gt[:, [7, 4, 5, 6]]
    _write(out / "wxyz.txt", wxyz)
    inv = gt.copy()
    for i, row in enumerate(gt):
        R = _quat_matrix(row[4:8])
        inv[i, 1:4] = -R.T @ row[1:4]
        inv[i, 4:8] = _matrix_quat(R.T)
    _write(out / "inverted.txt", inv)
    return out


MISTAKES = {  # name: (build_map arguments, cause, words of the message)
    "wxyz": (lambda p: {"poses": p / "wxyz.txt"}, "quat_wxyz",
             ["quaternion order", "w-x-y-z given where x-y-z-w"]),
    "inverted": (lambda p: {"poses": p / "inverted.txt"}, "inverted",
                 ["poses inverted", "world-to-camera given where camera-to-world"]),
    # depth PNGs of 5000 per metre read as 1000 per metre: depths 5x too large
    "depth_x5": (lambda p: {"camera": dataclasses.replace(FR1, depth_scale=1000.0)},
                 "depth_scale", ["depth units", "5x too large", "depth scale 5000, not 1000"]),
    "depth_x0.2": (lambda p: {"camera": dataclasses.replace(FR1, depth_scale=25000.0)},
                   "depth_scale", ["depth units", "5x too small", "depth scale 5000, not 25000"]),
    "focal_x1.5": (lambda p: {"camera": dataclasses.replace(FR1, fx=FR1.fx * 1.5,
                                                             fy=FR1.fy * 1.5)},
                   "focal", ["the camera (intrinsics)", "a focal length x0."]),
}


@pytest.fixture(scope="module")
def forced(fr1_dir, planted, tmp_path_factory):
    """name -> the BuildReport of the map of each mistake, built with pose_check="warn"."""
    out = tmp_path_factory.mktemp("forced")
    return {name: _build(fr1_dir, out / f"{name}.h5", pose_check="warn", **args(planted))
            for name, (args, _, _) in MISTAKES.items()}


def _build(fr1_dir, out, **kw):
    return build_map(fr1_dir, out, range_s=RANGE_S, jobs=1, index="none", **kw)


@pytest.fixture(scope="module")
def good_map(fr1_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("good") / "fr1.h5"
    return _build(fr1_dir, out)


def test_correct_map_passes(good_map):
    check = good_map.pose_check
    assert check["passed"] is True
    (rc,) = check["recordings"]
    assert rc["passed"] is True and rc["cause"] == ""
    assert rc["n_pairs"] >= 12 and rc["n_errors"] > 2000
    # correct fr1_xyz maps reproject within ~3 px (2.9 px measured); the pairs have a
    # baseline that shows a depth scale mistake (several cm)
    assert 0.5 < rc["median_px"] < 5.0, rc
    assert rc["baseline_m"] > 0.04, rc
    assert 0 < good_map.timings_s["pose_check"] < 5


@pytest.mark.parametrize("name", list(MISTAKES))
def test_planted_mistake_is_refused_or_forced(name, fr1_dir, planted, forced, tmp_path):
    args, cause, words = MISTAKES[name]
    out = tmp_path / "map.h5"
    with pytest.raises(PoseCheckError) as exc:
        _build(fr1_dir, out, **args(planted))
    msg = str(exc.value)
    assert isinstance(exc.value, MapError) and "\n" not in msg
    for w in words:
        assert w in msg, msg
    assert "--ignore-pose-check" in msg and "not written" in msg
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing half-written
    report = forced[name]
    assert report.path.is_file() and report.n_mapped == 31
    (rc,) = report.pose_check["recordings"]
    assert rc["passed"] is False and rc["cause"] == cause, rc
    # the mistake's error, and the cause's alternative re-scoring it like a correct map
    assert rc["median_px"] > 2 * rc["fixed_px"], rc
    assert rc["fixed_px"] < 5.0, rc
    if name != "depth_x5":  # on 3 s of fr1: 12 px, caught by the 2x rule
        assert rc["median_px"] > PASS_MEDIAN_PX, rc
    assert rc["alternatives_px"][cause] == pytest.approx(rc["fixed_px"], abs=1e-3)
    if cause == "depth_scale":
        assert rc["factor"] == (0.2 if name == "depth_x5" else 5.0)
    if cause == "focal":  # 1 / 1.5 = 0.67; depth and focal trade off on 3 s of fr1
        assert 0.55 < rc["factor"] < 0.75, rc


def test_info_check_good_and_bad_map(good_map, forced):
    res = run_cli("info", good_map.path, "--check")
    assert res.exit_code == 0, res.output
    assert "pose check" in res.output and "consistent, median reprojection" in res.output
    js = json.loads(run_cli("info", good_map.path, "--check", "--json").output)
    assert js["pose_check"]["passed"] is True
    assert js["build"]["pose_check"]["recordings"][0]["median_px"] == pytest.approx(
        js["pose_check"]["recordings"][0]["median_px"])
    bad = forced["inverted"].path
    res = run_cli("info", bad, "--check")
    assert "FAILED" in res.output and "likely cause inverted" in res.output
    assert_one_line_error(res, str(bad), "poses inverted")
    res = run_cli("info", bad)  # without --check: described, the stored check shown
    assert res.exit_code == 0 and "poses at build" in res.output and "FAILED" in res.output
    assert check_map(bad).recordings[0].cause == "inverted"


def test_cli_refuses_and_ignore_pose_check_writes(fr1_dir, planted, tmp_path):
    out = tmp_path / "m.h5"
    common = ["build-map", fr1_dir, "-o", out, "--range", "0:3", "--jobs", "1",
              "--index", "none", "--poses", planted / "wxyz.txt"]
    res = run_cli(*common)
    line = assert_one_line_error(res, str(planted / "wxyz.txt"), "quaternion order",
                                 "--ignore-pose-check")
    assert "Traceback" not in line and not out.exists()
    res = run_cli(*common, "--ignore-pose-check")
    assert res.exit_code == 0, res.output
    assert out.is_file() and "FAILED, median reprojection" in res.output


def test_synthetic_map_passes(synth_dir, tmp_path):
    report = build_map(synth_dir, tmp_path / "s.h5", jobs=1, index="none")
    (rc,) = report.pose_check["recordings"]
    # noise-free renders: well under a pixel (0.8 px measured)
    assert rc["passed"] is True and rc["median_px"] < 1.5, rc


def test_too_few_frames_are_not_checked(fr1_dir, tmp_path):
    report = build_map(fr1_dir, tmp_path / "two.h5", range_s=(0.0, 0.2), jobs=1,
                       index="none")
    assert report.n_mapped == 2
    (rc,) = report.pose_check["recordings"]
    assert rc["passed"] is None and rc["n_pairs"] < 3  # written, not judged
    assert report.pose_check["passed"] is True
    off = build_map(fr1_dir, tmp_path / "off.h5", range_s=(0.0, 0.2), jobs=1,
                    index="none", pose_check="off")
    assert off.pose_check == {}


def test_sparse_map_of_a_turning_camera_is_not_refused(fr3_dir, fr1_dir, planted, tmp_path):
    """Mapped frames far apart (fr3_teddy every 10th / 20th frame: 0.7 / 1.3 s, turned by up
    to 30 degrees round the teddy) match mostly wrongly; the pose-free epipolar filter keeps
    a correct map from being refused (47 px without it at stride 20), and a planted
    mistake in a sparse map is still named."""
    s10 = build_map(fr3_dir, tmp_path / "s10.h5", stride=10, jobs=1, index="none")
    (rc,) = s10.pose_check["recordings"]
    assert rc["passed"] is True and rc["median_px"] < 5.0 and rc["n_pairs"] >= 3, rc
    s20 = build_map(fr3_dir, tmp_path / "s20.h5", stride=20, jobs=1, index="none")
    assert s20.pose_check["passed"] is True
    with pytest.raises(PoseCheckError, match="quaternion order"):
        build_map(fr1_dir, tmp_path / "wxyz.h5", stride=10, jobs=1, index="none",
                  poses=planted / "wxyz.txt")
