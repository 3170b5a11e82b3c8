"""build-map through the CLI on the shared sequences and on a synthetic one."""

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from helpers import gt_pose_at, nearest_depth_file, tum_rows

from reloc.cli.main import cli
from reloc.io.tum import load_sequence
from reloc.mapfile.mapdb import read_map


def _build(args):
    result = CliRunner().invoke(cli, ["build-map", *map(str, args)], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result


@pytest.fixture(scope="module", params=["fr1", "fr3"])
def built(request, tmp_path_factory, fr1_dir, fr3_dir):
    seq = fr1_dir if request.param == "fr1" else fr3_dir
    out = tmp_path_factory.mktemp("b") / "map.h5"
    res = _build([seq, "-o", out, "--holdout-every", 7, "--holdout-offset", 3, "-q",
                  "--index", "flat"])
    return seq, out, res


def test_frame_counts_match_the_lists(built):
    seq_dir, path, _ = built
    seq = load_sequence(seq_dir)
    data = read_map(path)
    n = len(seq.frames)
    held = [f.index for f in seq.frames if f.index % 7 == 3]
    mappable = [f.index for f in seq.frames if f.index % 7 != 3 and f.depth is not None
                and f.t_world_cam is not None]
    assert data.heldout.index.tolist() == held
    assert data.frames.index.tolist() == mappable
    assert data.build["n_frames"] == n
    assert data.n_frames + len(held) + sum(data.build["skipped"].values()) == n
    counts = np.diff(data.feature_offsets)
    assert counts.min() > 500 and counts.max() <= 1000
    assert data.camera.name == ("fr1" if "freiburg1" in str(seq_dir) else "fr3")


# The TUM calibration of the colour cameras (vision.in.tum.de, "Intrinsic Camera
# Calibration of the Kinect"): fx fy cx cy, then k1 k2 p1 p2 k3. Typed here, not taken
# from reloc.core.camera, so that the reference below shares nothing with the pipeline.
TUM_CALIBRATION = {
    "fr1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
}


def test_points_match_an_independent_back_projection(built):
    """Undistorted keypoints, depths, camera and world points of the map against a
    reference computed here from the raw files: the raw keypoint undistorted by
    cv2.undistortPoints with TUM's calibration, the depth PNG read with cv2 at that pixel
    (/5000), the depth frame associated and the ground truth interpolated by hand."""
    seq_dir, path, _ = built
    data = read_map(path)
    f, off = data.features, data.feature_offsets
    assert np.isfinite(f.depth_m).mean() > 0.5
    fx, fy, cx, cy = TUM_CALIBRATION[data.camera.name][0]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    dist = np.array(TUM_CALIBRATION[data.camera.name][1])
    rgb_time = {name: float(t) for t, name in tum_rows(seq_dir / "rgb.txt")}
    gt = np.array(tum_rows(seq_dir / "groundtruth.txt"), dtype=np.float64)
    n_checked = 0
    for fi in np.linspace(0, data.n_frames - 1, 6).round().astype(int):
        t = rgb_time[data.frames.rgb[fi]]
        depth_name = nearest_depth_file(seq_dir, t)
        assert data.frames.depth[fi] == depth_name
        depth = cv2.imread(str(seq_dir / depth_name), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16
        sl = slice(off[fi], off[fi + 1])
        has_point = np.isfinite(f.points_world[sl, 0])
        assert has_point.mean() > 0.4
        px = f.keypoints[sl, :2].astype(np.float64)[has_point]
        col, row = np.rint(px[:, 0]).astype(int), np.rint(px[:, 1]).astype(int)
        z = depth[row, col].astype(np.float64) / 5000.0
        assert (z > 0).all()  # a map point only where the depth image has a reading
        xy = cv2.undistortPoints(px.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
        np.testing.assert_allclose(f.keypoints_undist[sl][has_point], xy * [fx, fy] + [cx, cy],
                                   atol=0.01)  # pixels
        points_cam = np.column_stack([xy * z[:, None], z])
        R_wc, t_wc = gt_pose_at(gt, t)
        points_world = points_cam @ R_wc.T + t_wc
        # The map stores float32 (~5e-7 m at 4 m): they agree to that. 0.1 mm leaves room
        # for another undistortion solver, and still catches the ground truth taken 3 ms
        # off (1.3 mm on fr1) or the distortion left out (3 cm).
        np.testing.assert_allclose(f.depth_m[sl][has_point], z, atol=1e-6)
        np.testing.assert_allclose(f.points_cam[sl][has_point], points_cam, atol=1e-4)
        np.testing.assert_allclose(f.points_world[sl][has_point], points_world, atol=1e-4)
        n_checked += len(px)
    assert n_checked > 1500


def test_summary_and_info(built):
    _, path, res = built
    info = CliRunner().invoke(cli, ["info", str(path)], catch_exceptions=False)
    assert info.exit_code == 0
    data = read_map(path)
    assert f"{data.n_frames} mapped, {len(data.heldout)} held out" in info.output
    assert "format         version 3" in info.output


def test_build_summary_printed(tmp_path, fr3_dir):
    res = _build([fr3_dir, "-o", tmp_path / "m.h5", "--jobs", 1, "--index", "flat"])
    data = read_map(tmp_path / "m.h5")
    assert f"{data.n_frames} mapped, 0 held out" in res.output
    assert "no depth" in res.output and "MiB" in res.output


def test_jobs_give_identical_maps(tmp_path, fr3_dir):
    from reloc.build.builder import build_map

    a = build_map(fr3_dir, tmp_path / "a.h5", jobs=1, index="none")
    b = build_map(fr3_dir, tmp_path / "b.h5", jobs=2, index="none")
    ma, mb = read_map(a.path), read_map(b.path)
    np.testing.assert_array_equal(ma.feature_offsets, mb.feature_offsets)
    for name in ("keypoints", "keypoints_undist", "descriptors", "depth_m", "points_cam",
                 "points_world"):
        np.testing.assert_array_equal(getattr(ma.features, name), getattr(mb.features, name))


def test_synthetic_world_points_of_one_corner_agree(tmp_path, synth_dir):
    out = tmp_path / "synth.h5"
    _build([synth_dir, "-o", out, "-q", "--index", "flat"])
    data = read_map(out)
    f, off = data.features, data.feature_offsets
    K = data.camera.K
    a, b = 0, data.n_frames - 1
    sa, sb = slice(off[a], off[a + 1]), slice(off[b], off[b + 1])
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(
        f.descriptors[sa], f.descriptors[sb])
    ia = np.array([m.queryIdx for m in matches]) + off[a]
    ib = np.array([m.trainIdx for m in matches]) + off[b]
    # keypoints found at the two finest pyramid levels: position error well under a pixel
    # (a coarse-level keypoint is only localized to ~1.2^level px: ~1 cm at 3 m)
    fine = (f.keypoints[ia, 4] <= 1) & (f.keypoints[ib, 4] <= 1)
    ok = np.isfinite(f.depth_m[ia]) & np.isfinite(f.depth_m[ib]) & fine
    ia, ib = ia[ok], ib[ok]
    # the same corner: frame a's world point projects onto frame b's keypoint (GT pose)
    from scipy.spatial.transform import Rotation

    pose_b = data.frames.t_world_cam[b]
    R_wb = Rotation.from_quat(pose_b[3:]).as_matrix()
    pc = (f.points_world[ia].astype(np.float64) - pose_b[:3]) @ R_wb
    u = pc[:, 0] / pc[:, 2] * K[0, 0] + K[0, 2]
    v = pc[:, 1] / pc[:, 2] * K[1, 1] + K[1, 2]
    same = np.hypot(u - f.keypoints_undist[ib, 0], v - f.keypoints_undist[ib, 1]) < 2.0
    assert same.sum() > 50  # (87 with the grid detector, 60 frames of seed 0)
    gap = np.linalg.norm(f.points_world[ia[same]] - f.points_world[ib[same]], axis=1)
    assert np.median(gap) < 0.005
    assert np.percentile(gap, 95) < 0.01


def test_world_points_equal_scipy_rotation_bitwise(fr1_dir, fr3_dir):
    """The workers rotate without scipy; the result is scipy's, bit for bit."""
    from scipy.spatial.transform import Rotation

    from reloc.features.frames import camera_to_world

    rng = np.random.default_rng(0)
    for seq_dir in (fr1_dir, fr3_dir):
        for frame in load_sequence(seq_dir).frames[::5]:
            if frame.t_world_cam is None:
                continue
            pose = frame.t_world_cam
            pts = (rng.normal(size=(500, 3)) * 2.0).astype(np.float32).astype(np.float64)
            expected = Rotation.from_quat(pose[3:7]).apply(pts) + pose[:3]
            np.testing.assert_array_equal(camera_to_world(pts, pose), expected)


def test_worker_task_imports_neither_scipy_nor_h5py(tmp_path, fr1_dir):
    """A worker process only imports what a frame needs (start-up time of --jobs N)."""
    import pickle
    import subprocess
    import sys

    from reloc.build.builder import frame_spec
    from reloc.core.camera import resolve_camera
    from reloc.features.orb import OrbConfig

    seq = load_sequence(fr1_dir)
    frame = next(f for f in seq.frames if f.depth and f.t_world_cam is not None)
    task = tmp_path / "task.pkl"
    task.write_bytes(pickle.dumps((seq.root, resolve_camera(None, seq.root), OrbConfig(),
                                   [frame_spec(frame)])))
    code = ("import pickle, sys; from reloc.features.frames import run_chunk; "
            f"out = run_chunk(*pickle.load(open({str(task)!r}, 'rb'))); "
            "print(len(out[0].descriptors), "
            "sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'h5py', 'faiss'}))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    n, heavy = res.stdout.split(" ", 1)
    assert int(n) > 500 and heavy.strip() == "[]", res.stdout


def test_error_in_a_worker_is_the_error_of_jobs_1(tmp_path, fr1_dir):
    from helpers import make_mini_sequence

    from reloc.build.builder import build_map
    from reloc.core.errors import ImageError

    s = make_mini_sequence(fr1_dir, tmp_path / "rgbd_dataset_freiburg1_mini", n_frames=6)
    bad = s.root / s.depth[3]
    cv2.imwrite(str(bad), np.full((480, 640), 100, np.uint8))
    errors = []
    for jobs in (1, 2):
        with pytest.raises(ImageError) as exc:
            build_map(s.root, tmp_path / f"m{jobs}.h5", jobs=jobs, index="none")
        errors.append(str(exc.value))
        assert not (tmp_path / f"m{jobs}.h5").exists()
    assert errors[0] == errors[1]
    assert str(bad) in errors[0] and "expected 16-bit" in errors[0]
