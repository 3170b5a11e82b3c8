"""build-map through the CLI on the shared sequences and on a synthetic one."""

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from reloc.cli.main import cli
from reloc.mapdb import read_map
from reloc.tum import load_sequence


def _build(args):
    result = CliRunner().invoke(cli, ["build-map", *map(str, args)], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result


@pytest.fixture(scope="module", params=["fr1", "fr3"])
def built(request, tmp_path_factory, fr1_dir, fr3_dir):
    seq = fr1_dir if request.param == "fr1" else fr3_dir
    out = tmp_path_factory.mktemp("b") / "map.h5"
    res = _build([seq, "-o", out, "--holdout-every", 7, "--holdout-offset", 3, "-q",
                  "--index", "exact"])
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


def test_points_reproject_to_their_keypoints(built):
    _, path, _ = built
    data = read_map(path)
    f = data.features
    valid = np.isfinite(f.depth_m)
    assert valid.mean() > 0.5
    pc = f.points_cam[valid].astype(np.float64)
    K = data.camera.K
    u = pc[:, 0] / pc[:, 2] * K[0, 0] + K[0, 2]
    v = pc[:, 1] / pc[:, 2] * K[1, 1] + K[1, 2]
    err = np.hypot(u - f.keypoints_undist[valid, 0], v - f.keypoints_undist[valid, 1])
    assert err.max() < 0.5
    np.testing.assert_allclose(pc[:, 2], f.depth_m[valid], rtol=1e-6)
    # world points are the camera points moved by the frame pose
    from scipy.spatial.transform import Rotation

    frame = data.feature_frame
    for fi in (0, data.n_frames - 1):
        sel = (frame == fi) & valid
        pose = data.frames.t_world_cam[fi]
        world = Rotation.from_quat(pose[3:]).apply(f.points_cam[sel].astype(np.float64)) + pose[:3]
        np.testing.assert_allclose(world, f.points_world[sel], atol=1e-5)


def test_summary_and_info(built):
    _, path, res = built
    info = CliRunner().invoke(cli, ["info", str(path)], catch_exceptions=False)
    assert info.exit_code == 0
    data = read_map(path)
    assert f"{data.n_frames} mapped, {len(data.heldout)} held out" in info.output
    assert "format         version 1" in info.output


def test_build_summary_printed(tmp_path, fr3_dir):
    res = _build([fr3_dir, "-o", tmp_path / "m.h5", "--jobs", 1, "--index", "exact"])
    data = read_map(tmp_path / "m.h5")
    assert f"{data.n_frames} mapped, 0 held out" in res.output
    assert "no depth" in res.output and "MiB" in res.output


def test_jobs_give_identical_maps(tmp_path, fr3_dir):
    from reloc.build import build_map

    a = build_map(fr3_dir, tmp_path / "a.h5", jobs=1, index="none")
    b = build_map(fr3_dir, tmp_path / "b.h5", jobs=2, index="none")
    ma, mb = read_map(a.path), read_map(b.path)
    for name in ("keypoints", "descriptors", "points_world", "depth_m"):
        np.testing.assert_array_equal(getattr(ma.features, name), getattr(mb.features, name))


def test_synthetic_world_points_of_one_corner_agree(tmp_path, synth_dir):
    out = tmp_path / "synth.h5"
    _build([synth_dir, "-o", out, "-q", "--index", "exact"])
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
    assert same.sum() > 100
    gap = np.linalg.norm(f.points_world[ia[same]] - f.points_world[ib[same]], axis=1)
    assert np.median(gap) < 0.005
    assert np.percentile(gap, 95) < 0.01
