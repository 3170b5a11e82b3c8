"""Tests of reloc.synth: layout, determinism and that colour, depth and poses agree."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from reloc.core.errors import RelocError, SequenceError
from reloc.synth import scene_planes, synthesize_sequence, synthetic_corners_world

N_FRAMES = 12
FX = FY = 525.0
CX, CY = 319.5, 239.5


# --------------------------------------------------------------------------
# A tiny local TUM reader (the project's reader is tested elsewhere).
# --------------------------------------------------------------------------


def _rows(path: Path) -> list[list[str]]:
    return [
        line.split() for line in path.read_text().splitlines() if line and not line.startswith("#")
    ]


def _read_list(path: Path) -> list[tuple[float, str]]:
    rows = _rows(path)
    assert all(len(r) == 2 for r in rows), path
    return [(float(t), name) for t, name in rows]


def _read_gt(path: Path) -> np.ndarray:
    rows = _rows(path)
    assert all(len(r) == 8 for r in rows), path
    return np.array(rows, dtype=np.float64)


def _quat_to_R(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _gt_pose(gt: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """R_world_cam (3, 3), t_world_cam (3,) at time t: lerp + normalised quaternion lerp."""
    i = int(np.searchsorted(gt[:, 0], t)) - 1
    assert 0 <= i < len(gt) - 1
    a = (t - gt[i, 0]) / (gt[i + 1, 0] - gt[i, 0])
    pos = (1 - a) * gt[i, 1:4] + a * gt[i + 1, 1:4]
    q0, q1 = gt[i, 4:], gt[i + 1, 4:]
    if q0 @ q1 < 0:
        q1 = -q1
    return _quat_to_R((1 - a) * q0 + a * q1), pos


class _Seq:
    def __init__(self, root: Path):
        self.root = root
        self.rgb = _read_list(root / "rgb.txt")
        self.depth = _read_list(root / "depth.txt")
        self.gt = _read_gt(root / "groundtruth.txt")

    def gray(self, i: int) -> np.ndarray:
        return cv2.imread(str(self.root / self.rgb[i][1]), cv2.IMREAD_GRAYSCALE)

    def depth_m(self, i: int) -> np.ndarray:
        d = cv2.imread(str(self.root / self.depth[i][1]), cv2.IMREAD_UNCHANGED)
        return d.astype(np.float64) / 5000.0

    def pose(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return _gt_pose(self.gt, self.rgb[i][0])


def _backproject(u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.stack([(u - CX) / FX * z, (v - CY) / FY * z, z], axis=-1)


def _project(X_cam: np.ndarray) -> np.ndarray:
    return np.stack(
        [FX * X_cam[:, 0] / X_cam[:, 2] + CX, FY * X_cam[:, 1] / X_cam[:, 2] + CY], axis=-1
    )


@pytest.fixture(scope="module")
def synth_seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "seq"
    info = synthesize_sequence(out, n_frames=N_FRAMES, seed=0)
    return info, _Seq(out)


# --------------------------------------------------------------------------
# Layout
# --------------------------------------------------------------------------


def test_layout(synth_seq):
    info, seq = synth_seq
    root = info.out_dir
    assert sorted(p.name for p in root.iterdir()) == [
        "camera.yaml",
        "depth",
        "depth.txt",
        "groundtruth.txt",
        "rgb",
        "rgb.txt",
    ]
    assert not [p for p in root.parent.iterdir() if p.name.startswith(".")], "leftover temp dir"
    assert (root / "rgb.txt").read_text().splitlines()[:3] == [
        "# color images",
        "# file: 'synthetic'",
        "# timestamp filename",
    ]
    assert (root / "depth.txt").read_text().splitlines()[0].startswith("# depth")
    gt_lines = (root / "groundtruth.txt").read_text().splitlines()
    assert gt_lines[0] == "# ground truth trajectory"
    assert gt_lines[2] == "# timestamp tx ty tz qx qy qz qw"

    assert len(seq.rgb) == len(seq.depth) == N_FRAMES
    assert len(list((root / "rgb").iterdir())) == N_FRAMES
    assert len(list((root / "depth").iterdir())) == N_FRAMES
    for (t_rgb, f_rgb), (t_d, f_d) in zip(seq.rgb, seq.depth, strict=True):
        assert f_rgb == f"rgb/{t_rgb:.6f}.png"
        assert f_d == f"depth/{t_d:.6f}.png"
        assert (root / f_rgb).is_file() and (root / f_d).is_file()
        assert 0.001 < t_d - t_rgb < 0.01
    assert seq.rgb[0][0] == 1_000_000_000.0
    dt = np.diff([t for t, _ in seq.rgb])
    np.testing.assert_allclose(dt, 1 / 30, atol=2e-6)
    assert [str(p.relative_to(root)) for p in info.rgb_paths] == [f for _, f in seq.rgb]
    assert [str(p.relative_to(root)) for p in info.depth_paths] == [f for _, f in seq.depth]

    # Ground truth: 100 Hz, unit quaternions, covering every frame with margin.
    gt = seq.gt
    np.testing.assert_allclose(np.diff(gt[:, 0]), 0.01, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(gt[:, 4:], axis=1), 1.0, atol=1e-6)
    assert gt[0, 0] < seq.rgb[0][0] - 0.2 and gt[-1, 0] > seq.depth[-1][0] + 0.2

    bgr = cv2.imread(str(root / seq.rgb[0][1]), cv2.IMREAD_UNCHANGED)
    assert bgr.dtype == np.uint8 and bgr.shape == (480, 640, 3)
    depth = cv2.imread(str(root / seq.depth[0][1]), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (480, 640)
    valid = depth > 0
    assert valid.mean() > 0.9
    assert 1.0 < depth[valid].min() / 5000.0 and depth.max() / 5000.0 < 5.0


def test_camera_yaml(synth_seq):
    info, _ = synth_seq
    assert (info.out_dir / "camera.yaml").read_text() == (
        "%YAML:1.0\n"
        "Camera.fx: 525.0\n"
        "Camera.fy: 525.0\n"
        "Camera.cx: 319.5\n"
        "Camera.cy: 239.5\n"
        "Camera.k1: 0.0\n"
        "Camera.k2: 0.0\n"
        "Camera.p1: 0.0\n"
        "Camera.p2: 0.0\n"
        "Camera.k3: 0.0\n"
        "Camera.width: 640\n"
        "Camera.height: 480\n"
        "DepthMapFactor: 5000.0\n"
    )
    assert (info.fx, info.fy, info.cx, info.cy) == (FX, FY, CX, CY)
    assert (info.width, info.height, info.n_frames, info.seed) == (640, 480, N_FRAMES, 0)


def test_info_matches_files(synth_seq):
    info, seq = synth_seq
    assert info.rgb_timestamps == tuple(t for t, _ in seq.rgb)
    assert info.depth_timestamps == tuple(t for t, _ in seq.depth)
    assert info.T_world_cam.shape == (N_FRAMES, 4, 4)
    for i in range(N_FRAMES):
        R, t = seq.pose(i)
        np.testing.assert_allclose(t, info.t_world_cam[i], atol=2e-5)
        np.testing.assert_allclose(R, info.R_world_cam[i], atol=2e-5)
    corners = synthetic_corners_world(0)
    assert corners.shape == (len(info.planes), 4, 3)
    np.testing.assert_array_equal(corners, np.stack([p.corners_world for p in info.planes]))
    assert len(info.planes) >= 6
    # Seed jitters the geometry (boxes / panel), not the room.
    c1 = synthetic_corners_world(1)
    assert not np.array_equal(corners, c1)
    np.testing.assert_array_equal(corners[0], c1[0])


# --------------------------------------------------------------------------
# Determinism and errors
# --------------------------------------------------------------------------


def _files(root: Path) -> dict[str, bytes]:
    files = sorted(p for p in root.rglob("*") if p.is_file())
    return {str(p.relative_to(root)): p.read_bytes() for p in files}


def test_deterministic(tmp_path, synth_seq):
    info, seq = synth_seq
    a = _files(synthesize_sequence(tmp_path / "a", n_frames=2, seed=0).out_dir)
    b = _files(synthesize_sequence(tmp_path / "b", n_frames=2, seed=0).out_dir)
    assert a == b
    # The frames do not depend on the sequence length.
    assert a["rgb/1000000000.033333.png"] == (info.out_dir / seq.rgb[1][1]).read_bytes()
    assert a["depth/1000000000.037333.png"] == (info.out_dir / seq.depth[1][1]).read_bytes()
    c = _files(synthesize_sequence(tmp_path / "c", n_frames=2, seed=1).out_dir)
    assert c.keys() == a.keys()
    for name in a:
        if name.endswith(".png") or name == "groundtruth.txt":
            assert a[name] != c[name], name


def test_errors_and_overwrite(tmp_path):
    with pytest.raises(SequenceError, match="n_frames"):
        synthesize_sequence(tmp_path / "x", n_frames=0)
    with pytest.raises(RelocError, match="seed"):
        synthesize_sequence(tmp_path / "x", n_frames=1, seed=-1)
    with pytest.raises(RelocError, match="width"):
        synthesize_sequence(tmp_path / "x", n_frames=1, width=0)
    assert not (tmp_path / "x").exists()

    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(SequenceError, match="not empty"):
        synthesize_sequence(other, n_frames=1)
    with pytest.raises(SequenceError, match="refusing"):
        synthesize_sequence(other, n_frames=1, overwrite=True)
    assert (other / "notes.txt").read_text() == "keep me"

    seq = tmp_path / "seq"
    synthesize_sequence(seq, n_frames=2, width=64, height=48)
    with pytest.raises(SequenceError):
        synthesize_sequence(seq, n_frames=1, width=64, height=48)
    info = synthesize_sequence(seq, n_frames=1, width=64, height=48, overwrite=True)
    assert len(_read_list(seq / "rgb.txt")) == 1 and len(list((seq / "rgb").iterdir())) == 1
    assert (info.cx, info.cy) == (31.5, 23.5)
    assert cv2.imread(str(info.rgb_paths[0])).shape == (48, 64, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other", "seq"]


# --------------------------------------------------------------------------
# Geometry: depth, texture and poses agree
# --------------------------------------------------------------------------


def test_depth_lies_on_scene_planes(synth_seq):
    info, seq = synth_seq
    planes = scene_planes(0)
    rng = np.random.default_rng(1)
    for i in (0, N_FRAMES - 1):
        depth = seq.depth_m(i)
        R, t = seq.pose(i)
        v, u = np.nonzero(depth > 0)
        pick = rng.choice(len(u), size=3000, replace=False)
        u, v = u[pick].astype(float), v[pick].astype(float)
        X_world = _backproject(u, v, depth[v.astype(int), u.astype(int)]) @ R.T + t
        # Distance to the nearest rectangle (infinite-plane distance where the
        # point projects into the rectangle, within 2 mm).
        dist = np.full(len(u), np.inf)
        for p in planes:
            inside = p.contains(X_world, tol_m=2e-3)
            d = np.abs(p.signed_distance(X_world))
            dist = np.where(inside, np.minimum(dist, d), dist)
        assert np.all(dist < 2e-3), f"frame {i}: max distance {dist.max():.4f} m"
        # Quantisation (0.1 mm) dominates: the median is far below.
        assert np.median(dist) < 3e-4


def test_orb_keypoints_per_frame(synth_seq):
    _, seq = synth_seq
    orb = cv2.ORB_create(nfeatures=1000, fastThreshold=20)
    for i in (0, N_FRAMES // 2, N_FRAMES - 1):
        assert len(orb.detect(seq.gray(i), None)) >= 800, f"frame {i}"


def test_orb_matches_agree_with_ground_truth(synth_seq):
    """ORB matches frame 0 -> 5 are where depth + GT poses say they must be."""
    _, seq = synth_seq
    orb = cv2.ORB_create(1000, fastThreshold=20)
    kp0, des0 = orb.detectAndCompute(seq.gray(0), None)
    kp5, des5 = orb.detectAndCompute(seq.gray(5), None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(des0, des5)
    depth0 = seq.depth_m(0)
    (R0, t0), (R5, t5) = seq.pose(0), seq.pose(5)

    uv0 = np.array([kp0[m.queryIdx].pt for m in matches])
    uv5 = np.array([kp5[m.trainIdx].pt for m in matches])
    iu, iv = np.rint(uv0).astype(int).T
    # Keep keypoints with a depth reading and no depth edge in their 3x3 neighbourhood.
    pad = np.pad(depth0, 1, mode="edge")
    nb = np.stack([pad[1 + dv + iv, 1 + du + iu] for dv in (-1, 0, 1) for du in (-1, 0, 1)])
    keep = (nb.min(axis=0) > 0) & (np.ptp(nb, axis=0) < 0.02)
    X_cam0 = _backproject(uv0[keep, 0], uv0[keep, 1], depth0[iv[keep], iu[keep]])
    X_cam5 = (X_cam0 @ R0.T + t0 - t5) @ R5
    err = np.linalg.norm(_project(X_cam5) - uv5[keep], axis=1)

    assert keep.sum() >= 200, f"only {keep.sum()} matches with depth"
    assert np.median(err) < 1.5, f"median reprojection error {np.median(err):.2f} px"
    assert np.mean(err < 3.0) > 0.85


def test_photometric_consistency(synth_seq):
    """Frame 0 warped into frame 5 with depth and GT poses reproduces frame 5."""
    _, seq = synth_seq
    g0, g5 = seq.gray(0).astype(np.float32), seq.gray(5).astype(np.float32)
    depth0, depth5 = seq.depth_m(0), seq.depth_m(5)
    (R0, t0), (R5, t5) = seq.pose(0), seq.pose(5)
    h, w = depth0.shape
    v, u = np.mgrid[0:h, 0:w].reshape(2, -1).astype(np.float64)
    z0 = depth0.reshape(-1)
    X_cam5 = (_backproject(u, v, z0) @ R0.T + t0 - t5) @ R5
    uv5 = _project(X_cam5).astype(np.float32)
    map_x, map_y = uv5[:, 0].reshape(h, w), uv5[:, 1].reshape(h, w)

    def sample(img, dx=0.0, interp=cv2.INTER_LINEAR):
        return cv2.remap(img, map_x + np.float32(dx), map_y, interp).reshape(-1)

    inside = (uv5[:, 0] > 1) & (uv5[:, 0] < w - 2) & (uv5[:, 1] > 1) & (uv5[:, 1] < h - 2)
    z5 = sample(depth5.astype(np.float32), interp=cv2.INTER_NEAREST)
    visible = (z0 > 0) & inside & (np.abs(z5 - X_cam5[:, 2]) < 0.01)
    assert visible.mean() > 0.8
    diff = np.abs(sample(g5) - g0.reshape(-1))[visible]
    diff_shifted = np.abs(sample(g5, dx=1.0) - g0.reshape(-1))[visible]
    assert np.median(diff) < 1.5
    assert diff.mean() < 0.4 * diff_shifted.mean()


def test_sequence_folder_gets_the_umask_permissions(tmp_path):
    import os

    from reloc.synth import synthesize_sequence

    umask = os.umask(0)
    os.umask(umask)
    out = tmp_path / "seq"
    synthesize_sequence(out, n_frames=2, seed=1)
    assert out.stat().st_mode & 0o777 == 0o777 & ~umask  # not mkdtemp's 0700
