"""Another ground truth for any layout (``build-map --poses``, ``evaluate --groundtruth``):
pose-file format detection, name matching (``.png`` names, ``.jpg`` frames), the 7-Scenes SfM
pseudo ground truth read against the KinectFusion poses, maps posed by keyframes only
evaluated on their own folder, scoring against a file, and malformed files."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_data_dir
from helpers import assert_one_line_error, gt_pose_at, make_mini_sequence, run_cli, tum_rows

from reloc.core.errors import FormatError, SequenceError
from reloc.core.geometry import cam_from_world, pose_errors
from reloc.io.layouts import open_recording
from reloc.io.posefiles import (
    FORMAT_NAMES,
    FORMAT_TUM,
    detect_pose_format,
    match_names,
    name_key,
    read_named_poses,
)
from reloc.io.tum import Frame, Sequence, Trajectory

SEVEN = "7scenes/redkitchen"
SFM_FILE = "sfm_pgt_seq-01.txt"


@pytest.fixture(scope="module")
def kitchen() -> Path:
    """The shared 7-Scenes redkitchen folder (250 frames of seq-01, both ground truths)."""
    root = shared_data_dir() / SEVEN
    if not (root / SFM_FILE).is_file():
        msg = f"shared 7-Scenes data not found at {root} (set RELOC_SHARED_DATA)"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(msg)
        pytest.skip(msg)
    return root


def _names_row(name: str, t_world_cam: np.ndarray, focal: bool = True) -> str:
    """A names-format row (world to camera, qw first) of a t_world_cam pose."""
    from scipy.spatial.transform import Rotation

    R_cw, t_cw = cam_from_world(t_world_cam)
    x, y, z, w = Rotation.from_matrix(R_cw).as_quat()
    return (f"{name} {w:.9f} {x:.9f} {y:.9f} {z:.9f} {t_cw[0]:.9f} {t_cw[1]:.9f} "
            f"{t_cw[2]:.9f}" + (" 525.0" if focal else ""))


# ------------------------------------------------------------------------ format, names


def test_format_is_told_by_the_first_data_row(mini, tmp_path):
    tum = tmp_path / "t.txt"
    tum.write_text("# timestamp tx ty tz qx qy qz qw\n\n1.5 0 0 0 0 0 0 1\n")
    names = tmp_path / "n.txt"
    names.write_text("# image qw qx qy qz tx ty tz f\nseq-01/frame-000000.color.png "
                     "1 0 0 0 0.1 0.2 0.3 525\n")
    short = tmp_path / "s.txt"  # names without the focal length
    short.write_text("rgb/1305031102.175304.png 1 0 0 0 0.1 0.2 0.3\n")
    assert detect_pose_format(tum) == FORMAT_TUM
    assert detect_pose_format(names) == FORMAT_NAMES
    assert detect_pose_format(short) == FORMAT_NAMES
    bad = tmp_path / "bad.txt"
    bad.write_text("# header\n1 2 3 4 5 6 7\n")
    with pytest.raises(FormatError, match=r"bad.txt:2: not a pose row \(7 columns\)"):
        detect_pose_format(bad)
    empty = tmp_path / "empty.txt"  # the TUM reader reports it
    empty.write_text("# only comments\n")
    assert detect_pose_format(empty) == FORMAT_TUM
    with pytest.raises(FormatError, match=r"empty.txt:1: 0 pose samples"):
        open_recording(mini.root, poses=empty)


def test_names_are_world_to_camera_scalar_first(tmp_path):
    """A camera at (1, 2, 3) turned 90 deg about the world z axis: written as 7-Scenes
    SfM rows (R_cam_world, t = -R c), it reads back as that camera centre and rotation."""
    t_world_cam = np.array([1.0, 2.0, 3.0, 0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    f = tmp_path / "n.txt"
    f.write_text(_names_row("a.png", t_world_cam) + "\n")
    got = read_named_poses(f)
    trans, rot = pose_errors(got.t_world_cam, t_world_cam[None])
    assert trans[0] < 1e-8 and rot[0] < 1e-6
    assert got.focal_px[0] == 525.0 and got.lines == [1]
    # the row itself: qw = cos 45 deg, and t = -R_cw c is not the centre
    tokens = f.read_text().split()
    assert float(tokens[1]) == pytest.approx(np.cos(np.pi / 4))
    assert [float(v) for v in tokens[5:8]] != pytest.approx([1.0, 2.0, 3.0])


def test_name_key_drops_the_image_extension_and_the_colour_marker():
    assert name_key("seq-01/frame-000000.color.png") == ("seq-01", "frame-000000")
    assert name_key("seq-01/frame-000000.color.jpg") == ("seq-01", "frame-000000")
    assert name_key("seq-01\\frame-000000.COLOR.JPG") == ("seq-01", "frame-000000")
    assert name_key("./frame-000000") == ("frame-000000",)
    # TUM: only the final extension goes, the timestamp's decimal point stays
    assert name_key("rgb/1305031102.175304.png") == ("rgb", "1305031102.175304")
    # a depth image is another key than its colour frame
    assert name_key("frame-000000.depth.png") == ("frame-000000.depth",)


def _fake_scene(root: Path, seqs: tuple[int, ...], n: int) -> Sequence:
    frames = [Frame(index=k * n + i, timestamp_s=float(k * 100 + i), depth=None,
                    rgb=f"seq-{s:02d}/frame-{i:06d}.color.jpg", depth_timestamp_s=None,
                    t_world_cam=None) for k, s in enumerate(seqs) for i in range(n)]
    empty = Trajectory(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)))
    return Sequence(root=root, frames=frames, groundtruth=empty, max_dt_s=0.02)


def test_names_match_by_trailing_path(tmp_path):
    scene = _fake_scene(tmp_path / "redkitchen", (1, 2), 3)
    names = ["seq-01/frame-000001.color.png", "seq-02/frame-000002.color.png",
             "redkitchen/seq-02/frame-000000.color.png", "seq-03/frame-000000.color.png",
             "elsewhere/seq-01/frame-000000.color.png"]
    rows = match_names(scene, names, [1, 2, 3, 4, 5], "gt.txt")
    assert {scene.frames[i].rgb: r for i, r in rows.items()} == {
        "seq-01/frame-000001.color.jpg": 0, "seq-02/frame-000002.color.jpg": 1,
        "seq-02/frame-000000.color.jpg": 2}
    # one sequence folder opened alone: its frames are matched, seq-02's names are not
    alone = Sequence(root=tmp_path / "redkitchen" / "seq-01", max_dt_s=0.02,
                     frames=[Frame(index=i, timestamp_s=float(i), rgb=f"frame-{i:06d}.color.jpg",
                                   depth=None, depth_timestamp_s=None, t_world_cam=None)
                             for i in range(3)], groundtruth=scene.groundtruth)
    rows = match_names(alone, ["seq-02/frame-000001.color.png", "seq-01/frame-000002.color.png"],
                       [1, 2], "gt.txt")
    assert rows == {2: 1}
    # a name without its sequence folder matches a frame of each sequence: an error
    with pytest.raises(FormatError, match=r"gt.txt:7: frame-000001.color.png matches 2 frames"):
        match_names(scene, ["frame-000001.color.png"], [7], "gt.txt")
    with pytest.raises(FormatError, match=r"gt.txt:9: .* again \(line 8 did\)"):
        match_names(scene, ["seq-01/frame-000001.color.png", "seq-01/frame-000001.png"],
                    [8, 9], "gt.txt")


# ------------------------------------------------------ the two ground truths of 7-Scenes

# Measured on the shared 250 frames: the SfM pseudo ground truth, read as world-to-camera
# with qw first, is 9.4 cm (median; max 19 cm) and 4.0 deg (median; max 7.5 deg) from the
# KinectFusion poses. The tolerances below leave room above that and fail by far for every
# other reading of the file (>= 1.4 m or >= 32 deg median, asserted).
SFM_VS_KF_MEDIAN_M, SFM_VS_KF_MAX_M = 0.15, 0.25
SFM_VS_KF_MEDIAN_DEG, SFM_VS_KF_MAX_DEG = 6.0, 10.0


def test_sfm_pseudo_groundtruth_agrees_with_kinectfusion(kitchen):
    kf = open_recording(kitchen)
    sfm = open_recording(kitchen, poses=kitchen / SFM_FILE, nearest_fallback=False)
    assert sfm.poses_source["format"] == FORMAT_NAMES and sfm.poses_source["n_posed"] == 250
    assert len(kf.frames) == len(sfm.frames) == 250
    assert all(f.rgb.endswith(".color.jpg") for f in sfm.frames)  # the names say .color.png
    a = np.array([f.t_world_cam for f in kf.frames])
    b = np.array([f.t_world_cam for f in sfm.frames])
    trans, rot = pose_errors(b, a)
    assert np.median(trans) < SFM_VS_KF_MEDIAN_M and trans.max() < SFM_VS_KF_MAX_M, trans
    assert np.median(rot) < SFM_VS_KF_MEDIAN_DEG and rot.max() < SFM_VS_KF_MAX_DEG, rot
    # they are not the same numbers either: the two ground truths differ by centimetres
    assert np.median(trans) > 0.02
    # the same seq-01 folder opened alone gets the same poses
    alone = open_recording(kitchen / "seq-01", poses=kitchen / SFM_FILE)
    np.testing.assert_allclose(np.array([f.t_world_cam for f in alone.frames]), b)

    # planted misreadings of the file are caught by the tolerances above
    from scipy.spatial.transform import Rotation

    raw = np.array([[float(v) for v in r[1:8]] for r in tum_rows(kitchen / SFM_FILE)])
    q_wxyz, t = raw[:, :4], raw[:, 4:7]
    wrong = {
        "camera-to-world": np.hstack([t, q_wxyz[:, [1, 2, 3, 0]]]),
        "qx first": np.array([[*(-Rotation.from_quat(q).inv().apply(tt)),
                               *Rotation.from_quat(q).inv().as_quat()]
                              for q, tt in zip(q_wxyz, t, strict=True)]),
    }
    for what, poses in wrong.items():
        tr, ro = pose_errors(poses, a)
        assert np.median(tr) > 1.0 or np.median(ro) > 30.0, what


def test_sfm_keyframes_pose_a_seven_scenes_build(kitchen, tmp_path):
    """``--poses`` with a names file on a 7-Scenes folder: the listed frames get the file's
    poses, the others are skipped as not in the file (counted by the build)."""
    from reloc.build.builder import FrameSelection, _split

    lines = [ln for ln in (kitchen / SFM_FILE).read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    kf = tmp_path / "keyframes.txt"
    kf.write_text("\n".join(lines[::10]) + "\n")
    seq = open_recording(kitchen, poses=kf)
    mapped, heldout, skipped = _split(seq, FrameSelection())
    assert [f.index for f in mapped] == list(range(0, 250, 10))
    assert heldout == [] and skipped == {"no_depth": 0, "no_pose_outside_trajectory": 0,
                                         "no_pose_trajectory_gap": 0, "no_pose_not_in_file": 225}
    full = open_recording(kitchen, poses=kitchen / SFM_FILE)
    np.testing.assert_array_equal(mapped[3].t_world_cam, full.frames[30].t_world_cam)


def test_tum_trajectory_poses_seven_scenes_frames_by_time(kitchen, tmp_path):
    """A TUM trajectory on a 7-Scenes folder is matched by the layout's stamps (sequence
    number * 100000 s + frame number / 30 Hz): the KinectFusion poses written so, every
    4th frame, read back as those poses; the frames between are not interpolated (samples
    0.27 s apart), so they have no pose."""
    from reloc.io.tum import write_trajectory

    kf = open_recording(kitchen)
    keep = kf.frames[::4]
    poses = np.array([f.t_world_cam for f in keep])
    traj = tmp_path / "kf.txt"
    write_trajectory(traj, np.array([f.timestamp_s for f in keep]), poses[:, :3], poses[:, 3:])
    seq = open_recording(kitchen, poses=traj)
    posed = [f for f in seq.frames if f.t_world_cam is not None]
    assert [f.index for f in posed] == [f.index for f in keep]
    trans, rot = pose_errors(np.array([f.t_world_cam for f in posed]), poses)
    assert trans.max() < 1e-5 and rot.max() < 1e-4
    assert seq.poses_source["format"] == FORMAT_TUM
    assert keep[-1].index == 248  # frame 249 lies after the last sample
    assert seq.dropped["no_pose_outside_trajectory"] == 1
    assert seq.dropped["no_pose_trajectory_gap"] == 250 - len(keep) - 1


def test_seven_scenes_keyframe_map_queries_the_other_frames(kitchen, tmp_path):
    """A 7-Scenes map posed by every 25th SfM pose: the 240 other frames (all with depth and
    KinectFusion ground truth) are its queries on its own folder."""
    from reloc.build.builder import build_map
    from reloc.evaluation.evaluator import evaluate

    lines = [ln for ln in (kitchen / SFM_FILE).read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    kf = tmp_path / "keyframes.txt"
    kf.write_text("\n".join(lines[::25]) + "\n")
    out = tmp_path / "kf.h5"
    report = build_map(kitchen, out, poses=kf, jobs=2)
    assert report.n_mapped == 10 and report.skipped["no_pose_not_in_file"] == 240
    res = evaluate(kitchen, out, every=60)
    q = res.summary["queries"]
    assert q["source"] == "unmapped" and q["n_available"] == 240 and q["n_unposed_in_map"] == 240
    assert [r.index for r in res.queries] == [1, 63, 126, 188]  # every 60th of the 240
    assert res.summary["groundtruth"]["source"] == "layout"


# ------------------------------------------------------------- evaluation, TUM frames


@pytest.fixture(scope="module")
def mini(fr1_dir, tmp_path_factory):
    """20 colour frames of fr1_xyz (10 Hz) with their depth and ground truth."""
    dst = tmp_path_factory.mktemp("groundtruth") / "rgbd_dataset_freiburg1_mini"
    return make_mini_sequence(fr1_dir, dst, n_frames=20, start=30)


@pytest.fixture(scope="module")
def mini_map(mini, tmp_path_factory) -> Path:
    from reloc.build.builder import build_map

    out = tmp_path_factory.mktemp("groundtruth") / "mini.h5"
    build_map(mini.root, out, holdout_every=3, holdout_offset=1, jobs=1)
    return out


def _frame_poses(mini) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Timestamps, rgb names and ground-truth t_world_cam (N, 7) of the mini frames."""
    from scipy.spatial.transform import Rotation

    gt = np.array(tum_rows(mini.root / "groundtruth.txt"), dtype=np.float64)
    rows = tum_rows(mini.root / "rgb.txt")
    stamps = np.array([float(r[0]) for r in rows])
    poses = []
    for t in stamps:
        R, p = gt_pose_at(gt, t)
        poses.append(np.concatenate([p, Rotation.from_matrix(R).as_quat()]))
    return stamps, [r[1] for r in rows], np.array(poses)


def test_keyframe_map_is_evaluated_on_its_own_folder(mini, tmp_path):
    """A map posed by every 4th frame only: every other frame with ground truth is a query
    (no --holdout-every needed), and the answers are scored against groundtruth.txt."""
    stamps, _, poses = _frame_poses(mini)
    kf = tmp_path / "kf.txt"
    kf.write_text("".join(f"{t:.6f} " + " ".join(f"{v:.9f}" for v in p) + "\n"
                          for t, p in zip(stamps[::4], poses[::4], strict=True)))
    out = tmp_path / "kf.h5"
    res = run_cli("build-map", mini.root, "-o", out, "--poses", kf, "--jobs", "1")
    assert res.exit_code == 0, res.output
    assert "5 mapped, 0 held out, 15 skipped" in res.output, res.output
    report = tmp_path / "report"
    res = run_cli("evaluate", mini.root, "--map", out, "-o", report, "--json", "--no-plots")
    assert res.exit_code == 0, res.output
    import json

    s = json.loads(res.output)
    assert s["queries"]["source"] == "unmapped" and s["n_queries"] == 15, s["queries"]
    assert s["queries"]["n_unposed_in_map"] == 15
    assert s["groundtruth"]["source"] == "layout" and s["groundtruth"]["format"] == "tum"
    assert s["groundtruth"]["path"] == str((mini.root / "groundtruth.txt").resolve())
    assert s["n_localized"] >= 12 and s["trans_err_m"]["median"] < 0.03, s["trans_err_m"]


def test_evaluate_scores_against_the_groundtruth_file(mini, mini_map, tmp_path):
    """The same map and queries scored against a names file whose poses are the ground truth
    moved by 10 cm (and without the frames 0-3): the errors grow by about those 10 cm, the
    unlisted frames have no ground truth, and the summary names the file."""
    from reloc.evaluation.evaluator import evaluate

    _, names, poses = _frame_poses(mini)
    shifted = poses.copy()
    shifted[:, 0] += 0.10
    gt_file = tmp_path / "gt_names.txt"
    gt_file.write_text("# name qw qx qy qz tx ty tz\n" + "".join(
        _names_row(n.replace(".png", ".jpg"), p, focal=False) + "\n"
        for n, p in zip(names[4:], shifted[4:], strict=True)))
    plain = evaluate(mini.root, mini_map)
    moved = evaluate(mini.root, mini_map, groundtruth=gt_file)
    assert plain.summary["n_queries"] == 7  # frames 1, 4, 7, ..., 19
    assert moved.summary["n_queries"] == 6  # frame 1 is not in the file
    assert moved.summary["queries"]["left_out"]["no_groundtruth"] == 1
    g = moved.summary["groundtruth"]
    assert g == {"source": "file", "layout": "tum", "path": str(gt_file.resolve()),
                 "format": "names", "n_frames_posed": 16, "sha256": g["sha256"]}
    assert plain.summary["groundtruth"]["source"] == "layout"
    e_plain = {q.index: q.trans_err_m for q in plain.queries if q.localized}
    e_moved = {q.index: q.trans_err_m for q in moved.queries if q.localized}
    assert len(e_moved) >= 5
    for i, e in e_moved.items():
        assert abs(e - 0.10) <= e_plain[i] + 1e-6, (i, e, e_plain[i])  # triangle inequality
    from reloc.evaluation.report import write_report

    write_report(moved, tmp_path / "r", plots=False)
    text = (tmp_path / "r" / "report.md").read_text()
    assert f"Scored against the ground truth `{gt_file.resolve()}` (names format; given as " \
        "`--groundtruth`, 16 frames posed)" in text


def test_evaluate_measures_the_groundtruth_error_from_a_second_one(mini, mini_map, tmp_path):
    """--groundtruth-error-from: a second ground truth of the frames, the first with 1 cm
    of independent noise per frame and axis (a names file): the calibration allows for
    the relative error they measure, about 1 cm at every baseline, and names it."""
    import json

    _, names, poses = _frame_poses(mini)
    noisy = poses.copy()
    noisy[:, :3] += np.random.default_rng(5).normal(0.0, 0.01, (len(poses), 3))
    other = tmp_path / "other.txt"
    other.write_text("# name qw qx qy qz tx ty tz\n" + "".join(
        _names_row(n, p, focal=False) + "\n" for n, p in zip(names, noisy, strict=True)))
    args = ["evaluate", mini.root, "--map", mini_map, "--json", "--no-plots"]
    res = run_cli(*args, "-o", tmp_path / "a", "--groundtruth-error-from", other)
    assert res.exit_code == 0, res.output
    cal = json.loads(res.output)["calibration"]
    err = cal["groundtruth_error"]
    assert cal["groundtruth_std_m"] is None and len(err["baseline_m"]) >= 3, err
    assert "other.txt" in err["source"]
    np.testing.assert_allclose(err["std_m"], 0.01, rtol=0.4)
    plain = json.loads(run_cli(*args, "-o", tmp_path / "b").output)["calibration"]
    assert cal["nees_median"] < plain["nees_median"]  # 1 cm allowed, not 6 mm + 6 mm
    res = run_cli(*args, "-o", tmp_path / "c", "--groundtruth-error-from", other,
                  "--groundtruth-std-m", "0.01")
    assert res.exit_code == 2 and "exclude each other" in res.output


BAD = {
    "columns": ("a.png 1 0 0 0 0 0 0 525\nb.png 1 0 0 0 0 0\n", 3, "expected 9 columns"),
    "mixed": ("a.png 1 0 0 0 0 0 0 525\nb.png 1 0 0 0 0 0 0\n", 3, "expected 9 columns"),
    "number": ("a.png 1 0 0 0 0 0 0\nb.png 1 0 x 0 0 0 0\n", 3, "column 4 (qy) is not a number"),
    "norm": ("a.png 1 0 0 0 0 0 0\nb.png 0.5 0.5 0 0 0 0 0\n", 3, "has norm 0.7071"),
    "twice": ("a.png 1 0 0 0 0 0 0\na.png 1 0 0 0 0 0 0\n", 3, "a.png is given twice "
              "(first at line 2)"),
    "garbage": ("hello world\n", 2, "not a pose row (2 columns)"),
    "tum_columns": ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n", 3, "expected 8 columns"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_groundtruth_file_is_one_line_naming_file_and_line(case, mini, mini_map, tmp_path):
    text, line, message = BAD[case]
    bad = tmp_path / "gt.txt"
    bad.write_text("# a header\n" + text)
    res = run_cli("evaluate", mini.root, "--map", mini_map, "-o", tmp_path / "rep",
                  "--groundtruth", bad)
    assert_one_line_error(res, f"{bad}:{line}: ", message)
    assert not (tmp_path / "rep").exists()


def test_groundtruth_file_posing_nothing(mini, mini_map, tmp_path):
    other = tmp_path / "other.txt"
    other.write_text("seq-01/frame-000000.color.png 1 0 0 0 0 0 0\n")
    with pytest.raises(SequenceError, match="poses no frame"):
        open_recording(mini.root, poses=other)
    res = run_cli("evaluate", mini.root, "--map", mini_map, "-o", tmp_path / "rep",
                  "--groundtruth", other)
    assert_one_line_error(res, f"{other} poses no frame of this folder")


def test_groundtruth_error_from_too_few_frames(mini, mini_map, tmp_path):
    """A second ground truth that poses two of the frames cannot measure an error: one
    line naming the file, no report."""
    _, names, poses = _frame_poses(mini)
    other = tmp_path / "two.txt"
    other.write_text("".join(_names_row(n, p, focal=False) + "\n"
                             for n, p in zip(names[:2], poses[:2], strict=True)))
    res = run_cli("evaluate", mini.root, "--map", mini_map, "-o", tmp_path / "rep",
                  "--groundtruth-error-from", other)
    assert_one_line_error(res, f"{other}: fewer than 3 frames posed by both ground truths")
    assert not (tmp_path / "rep").exists()
