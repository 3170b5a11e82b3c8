"""TUM readers: round trips, malformed rows, association and interpolation."""

import io

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reloc.core.errors import FormatError, SequenceError
from reloc.io.tum import (
    Trajectory,
    interpolate_poses,
    load_sequence,
    nearest_within,
    read_file_list,
    read_trajectory,
    write_trajectory,
)

GT = """# ground truth trajectory
# timestamp tx ty tz qx qy qz qw
1.0 0.0 0.0 0.0 0 0 0 1
1.01 1.0 2.0 3.0 0 0 0.7071068 0.7071068

1.02 2.0 4.0 6.0 0 0 1 0
"""


def test_trajectory_round_trip():
    traj = read_trajectory(io.StringIO(GT))
    assert len(traj) == 3
    np.testing.assert_allclose(traj.positions_xyz[1], [1, 2, 3])
    np.testing.assert_allclose(np.linalg.norm(traj.quats_xyzw, axis=1), 1.0, atol=1e-12)
    buf = io.StringIO()
    write_trajectory(buf, traj.timestamps_s, traj.positions_xyz, traj.quats_xyzw)
    again = read_trajectory(io.StringIO(buf.getvalue()))
    np.testing.assert_allclose(again.poses_tum, traj.poses_tum, atol=1e-6)
    np.testing.assert_allclose(again.timestamps_s, traj.timestamps_s)


def test_trailing_spaces_comments_and_crlf_are_fine():
    text = "# c\r\n1.0 0 0 0 0 0 0 1   \r\n  \r\n# another\r\n2.0 1 1 1 0 0 0 1\t\r\n"
    traj = read_trajectory(io.StringIO(text))
    assert len(traj) == 2


@pytest.mark.parametrize("row,needle", [
    ("1.0 0 0 0 0 0 1", "found 7"),
    ("1.0 0 0 0 0 0 0 1 5", "found 9"),
    ("1.0 0 0 x 0 0 0 1", "'x'"),
    ("1.0 0 0 nan 0 0 0 1", "not finite"),
    ("1.0 0 0 inf 0 0 0 1", "not finite"),
    ("1.0 0 0 0 0 0 0 2", "norm"),
])
def test_malformed_row_names_line_columns_and_token(row, needle):
    text = "# header\n0.5 0 0 0 0 0 0 1\n" + row + "\n"
    with pytest.raises(FormatError) as exc:
        read_trajectory(io.StringIO(text))
    msg = str(exc.value)
    assert ":3:" in msg and needle in msg


def test_near_unit_quaternion_is_normalized():
    traj = read_trajectory(io.StringIO("1.0 0 0 0 0 0 0 1.004\n"))
    np.testing.assert_allclose(traj.quats_xyzw[0], [0, 0, 0, 1])


@pytest.mark.parametrize("text,kind", [("2.0 a.png\n1.0 b.png\n", "decreasing"),
                                       ("1.0 a.png\n1.0 b.png\n", "duplicate")])
def test_file_list_rejects_unsorted(text, kind):
    with pytest.raises(FormatError, match=kind):
        read_file_list(io.StringIO(text))


def test_file_list_columns():
    ts, names = read_file_list(io.StringIO("# x\n1.5 rgb/1.5.png\n2.5 rgb/2.5.png\n"))
    assert names == ["rgb/1.5.png", "rgb/2.5.png"]
    np.testing.assert_allclose(ts, [1.5, 2.5])
    with pytest.raises(FormatError, match="expected 2 columns"):
        read_file_list(io.StringIO("1.5 rgb/1.5.png extra\n"))


def test_nearest_within_tolerance_edge():
    stamps = np.array([1.0, 2.0])
    idx = nearest_within(stamps, np.array([1.02, 1.0201, 1.98, 1.5]), 0.02)
    assert idx.tolist() == [0, -1, 1, -1]


def _traj(ts, pos, rotvecs):
    quats = Rotation.from_rotvec(rotvecs).as_quat()
    return Trajectory(np.asarray(ts, float), np.asarray(pos, float), quats)


def test_interpolation_against_hand_computed_pose():
    traj = _traj([0.0, 0.01], [[0, 0, 0], [1.0, 2.0, -1.0]], [[0, 0, 0], [0, 0, np.pi / 2]])
    poses, valid = interpolate_poses(traj, np.array([0.0025, 0.01]), 0.02)
    assert valid.all()
    np.testing.assert_allclose(poses[0, :3], [0.25, 0.5, -0.25])
    # a quarter of the way along a 90 degree yaw is 22.5 degrees about z
    expected = Rotation.from_rotvec([0, 0, np.pi / 8]).as_quat()
    assert min(np.abs(poses[0, 3:] - expected).max(), np.abs(poses[0, 3:] + expected).max()) < 1e-9
    np.testing.assert_allclose(poses[1, :3], [1, 2, -1])


def _quat_about(axis, angle) -> np.ndarray:
    """(x, y, z, w) of the rotation by ``angle`` rad about ``axis``."""
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.r_[n * np.sin(angle / 2), np.cos(angle / 2)]


def _quat_mul(a, b) -> np.ndarray:
    """Hamilton product a * b of (x, y, z, w) quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])


def _matrix_of_quat(q) -> np.ndarray:
    x, y, z, w = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _rodrigues(axis, angle) -> np.ndarray:
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_interpolation_of_a_general_rotation_against_hand_computed_poses():
    """From R0 (not the identity) to R0 * rot(n, 2.5 rad) about a tilted axis n, slerp
    at fraction f is R0 * rot(n, f * 2.5 rad); the translation is linear. The second
    sample is stored as -q (the other hemisphere): the interpolation must still take
    the short way, and keep the sign of the earlier sample."""
    n, angle = np.array([0.3, -0.5, 0.8]), 2.5
    q0 = _quat_about([1.0, 2.0, -0.5], 0.7)
    q1 = -_quat_mul(q0, _quat_about(n, angle))
    assert q0 @ q1 < 0  # really stored in the other hemisphere
    p0, p1 = np.array([0.4, -1.0, 2.0]), np.array([1.0, 0.5, 1.7])
    t0, t1 = 10.0, 10.016
    traj = Trajectory(np.array([t0, t1]), np.stack([p0, p1]), np.stack([q0, q1]))
    fractions = np.array([0.125, 0.375, 0.5, 0.8])
    poses, valid = interpolate_poses(traj, t0 + fractions * (t1 - t0), 0.02)
    assert valid.all()
    for f, pose in zip(fractions, poses, strict=True):
        np.testing.assert_allclose(pose[:3], p0 + f * (p1 - p0), atol=1e-12)
        expected = _matrix_of_quat(q0) @ _rodrigues(n, f * angle)
        np.testing.assert_allclose(_matrix_of_quat(pose[3:]), expected, atol=1e-9)
        assert np.linalg.norm(pose[3:]) == pytest.approx(1.0, abs=1e-12)
        assert pose[3:] @ q0 > 0


def test_interpolation_needs_both_neighbours_within_tolerance():
    traj = _traj([0.0, 0.05, 0.06], np.zeros((3, 3)), np.zeros((3, 3)))
    poses, valid = interpolate_poses(traj, np.array([0.01, 0.021, 0.055, -0.001, 0.07]), 0.02)
    # 0.01: next sample 0.04 away -> no pose; 0.055: bracketed by 0.05/0.06 -> pose;
    # before the first or after the last sample -> no pose
    assert valid.tolist() == [False, False, True, False, False]
    assert np.isnan(poses[0]).all()


def _write_seq(root, rgb_rows, depth_rows, gt_rows, make_files=True):
    root.mkdir(parents=True, exist_ok=True)
    (root / "rgb.txt").write_text("# rgb\n" + "".join(f"{t} rgb/{t}.png\n" for t in rgb_rows))
    (root / "depth.txt").write_text("".join(f"{t} depth/{t}.png\n" for t in depth_rows))
    (root / "groundtruth.txt").write_text(
        "".join(f"{t} {t} 0 0 0 0 0 1\n" for t in gt_rows))
    if make_files:
        for sub, rows in (("rgb", rgb_rows), ("depth", depth_rows)):
            (root / sub).mkdir(exist_ok=True)
            for t in rows:
                (root / sub / f"{t}.png").write_bytes(b"x")
    return root


def test_load_sequence_counts_dropped_frames(tmp_path):
    seq = _write_seq(tmp_path / "s", rgb_rows=[1.0, 1.1, 1.2, 5.0],
                     depth_rows=[1.005, 1.13, 5.01], gt_rows=[0.99, 1.01, 1.09, 1.11, 1.19, 1.21])
    s = load_sequence(seq)
    assert [f.depth is not None for f in s.frames] == [True, False, False, True]
    assert [f.t_world_cam is not None for f in s.frames] == [True, True, True, False]
    assert s.dropped == {"no_depth": 2, "no_groundtruth": 1}
    np.testing.assert_allclose(s.frames[1].t_world_cam[0], 1.1)


def test_listed_file_missing_on_disk_is_named(tmp_path):
    seq = _write_seq(tmp_path / "s", [1.0], [1.0], [0.99, 1.01])
    (seq / "rgb" / "1.0.png").unlink()
    with pytest.raises(SequenceError, match=r"rgb/1\.0\.png"):
        load_sequence(seq)


def test_shared_sequences_frame_counts(fr1_dir, fr3_dir):
    fr1 = load_sequence(fr1_dir)
    assert len(fr1.frames) == 266
    assert sum(f.t_world_cam is not None for f in fr1.frames) >= 260
    fr3 = load_sequence(fr3_dir)
    assert len(fr3.frames) == 100
    assert fr3.dropped["no_depth"] == sum(f.depth is None for f in fr3.frames) > 0
