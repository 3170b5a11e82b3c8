"""Verification against the local map (reloc.localization.localmap) on the shared fr1 map, with the
ground-truth poses as the reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from reloc.core.geometry import (
    cam_from_world,
    cam_from_world_to_tum,
    pose_errors,
    reprojection_errors_px,
)
from reloc.io.images import read_gray
from reloc.io.tum import load_sequence
from reloc.localization import localmap
from reloc.localization.localize import LocalizeConfig, load_localizer


@pytest.fixture(scope="module")
def setup(fr1_map, fr1_dir):
    loc = load_localizer(fr1_map, LocalizeConfig())
    seq = load_sequence(fr1_dir)
    held = [seq.frames[int(i)] for i in loc.data.heldout.index]
    frame = held[7]
    feats = loc.extract(read_gray(fr1_dir / frame.rgb))
    return loc, feats, np.asarray(frame.t_world_cam)


def _perturb(t_world_cam, dt_m, angle_deg, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=3)
    axis = rng.normal(size=3)
    R = Rotation.from_rotvec(np.radians(angle_deg) * axis / np.linalg.norm(axis))
    q = (R * Rotation.from_quat(t_world_cam[3:])).as_quat()
    return np.concatenate([t_world_cam[:3] + dt_m * d / np.linalg.norm(d), q])


def test_pairs_within_equals_a_kd_tree():
    rng = np.random.default_rng(4)
    for _ in range(5):
        pts = rng.uniform(-30, 670, (2000, 2))
        targets = rng.uniform(0, 640, (700, 2))
        r = rng.uniform(1, 45, 2000)
        i, j = localmap._pairs_within(pts, r, targets)
        tree = cKDTree(targets)
        ref = sorted((a, b) for a in range(len(pts)) for b in tree.query_ball_point(pts[a], r[a]))
        assert sorted(zip(i.tolist(), j.tolist(), strict=True)) == ref
    e = localmap._pairs_within(np.zeros((0, 2)), np.zeros(0), targets)
    assert len(e[0]) == 0


def test_local_frames_are_the_closest_views(setup):
    loc, _, gt = setup
    poses = loc.data.frames.t_world_cam
    anchor = int(np.argmax(np.linalg.norm(poses[:, :3] - gt[:3], axis=1)))  # a far one
    frames = localmap.local_frames(loc.data, gt, anchor, max_frames=5)
    assert frames[0] == anchor and len(frames) == 5 and len(set(frames.tolist())) == 5
    dist = np.linalg.norm(poses[frames[1:], :3] - gt[:3], axis=1)
    closest = np.sort(np.linalg.norm(poses[:, :3] - gt[:3], axis=1))[:4]
    assert dist.max() <= closest.max() + 0.05  # (ranked by distance and angle together)


def test_search_by_projection_at_the_true_pose(setup):
    loc, feats, gt = setup
    R, t = cam_from_world(gt)
    frames = localmap.local_frames(loc.data, gt, 0, max_frames=6)[1:]
    m = localmap.search_by_projection(feats, loc.data, frames, R, t, loc.camera.K, (640, 480),
                                      radius_px=3.0)
    assert len(np.unique(m[:, 0])) > 300
    assert (m[:, 2] <= 64).all()
    # the matches are where the true pose projects them, within the window at their level
    err = reprojection_errors_px(loc.data.features.points_world[m[:, 1]],
                                 feats.undist[m[:, 0]], loc.camera.K, R, t)
    limit = 3.0 * 1.2 ** np.minimum(feats.octave[m[:, 0]] + 1, 7) + 1.0
    assert np.mean(err <= limit) > 0.99


@pytest.mark.parametrize("dt_m,angle_deg", [(0.03, 1.5), (0.08, 3.0)])
def test_verify_converges_from_a_perturbed_pose(setup, dt_m, angle_deg):
    loc, feats, gt = setup
    start = _perturb(gt, dt_m, angle_deg)
    R, t = cam_from_world(start)
    frames = localmap.local_frames(loc.data, start, 0, max_frames=6)
    res = localmap.verify(feats, loc.data, frames, np.zeros((0, 3), np.int64), R, t,
                          loc.camera.K, (640, 480))
    te, re = pose_errors(cam_from_world_to_tum(res.R_cam_world, res.t_cam_world), gt)
    assert res.n_inliers >= 200
    assert te < 0.015 and re < 1.0
    assert res.position_std_m < 0.01
    # one match per query keypoint: the inlier count is a count of distinct keypoints
    assert len(np.unique(res.pairs[:, 0])) == len(res.pairs)


def test_verify_rejects_a_wrong_pose(setup):
    loc, feats, gt = setup
    start = _perturb(gt, 0.6, 40.0, seed=3)
    R, t = cam_from_world(start)
    frames = localmap.local_frames(loc.data, start, 0, max_frames=6)
    res = localmap.verify(feats, loc.data, frames, np.zeros((0, 3), np.int64), R, t,
                          loc.camera.K, (640, 480))
    assert res.n_inliers < 50


def test_best_reprojecting_keeps_the_closest_map_point(setup):
    loc, feats, gt = setup
    R, t = cam_from_world(gt)
    frames = localmap.local_frames(loc.data, gt, 0, max_frames=6)[1:]
    m = localmap.search_by_projection(feats, loc.data, frames, R, t, loc.camera.K, (640, 480),
                                      radius_px=10.0)
    best = localmap.best_reprojecting(m, feats, loc.data, loc.camera.K, R, t)
    assert len(best) == len(np.unique(m[:, 0])) < len(m)  # duplicates came from several views
    err = reprojection_errors_px(loc.data.features.points_world[m[:, 1]], feats.undist[m[:, 0]],
                                 loc.camera.K, R, t)
    for q in best[:50, 0]:
        sel = m[:, 0] == q
        chosen = best[best[:, 0] == q, 1][0]
        assert err[sel][m[sel, 1] == chosen][0] == err[sel].min()


@pytest.mark.parametrize("radius_px", [3.0, 10.0])
def test_compiled_search_equals_numpy(setup, radius_px, kernel_mode):
    """The numba kernel and its numpy twin find the same matches, in the same order."""
    from reloc.core import kernels

    assert kernels.enabled(), "numba is part of the test extra"
    loc, feats, gt = setup
    frames = localmap.local_frames(loc.data, gt, 0, max_frames=6)
    out = {}
    for mode in ("numba", "numpy"):
        kernel_mode(mode)
        search = localmap.ProjectionSearch(feats, loc.data, frames, loc.camera.K, (640, 480))
        out[mode] = search.search(*cam_from_world(_perturb(gt, 0.01, 0.5)), radius_px=radius_px)
    assert len(out["numpy"]) > 500
    assert np.array_equal(out["numba"], out["numpy"])


def test_compiled_best_reprojecting_equals_numpy(setup, kernel_mode):
    """The numba choice of the best reprojecting match per query keypoint equals numpy's,
    on matches found in several views (so that keypoints have several candidates)."""
    from reloc.core import kernels

    assert kernels.enabled(), "numba is part of the test extra"
    loc, feats, gt = setup
    frames = localmap.local_frames(loc.data, gt, 0, max_frames=6)
    R, t = cam_from_world(_perturb(gt, 0.01, 0.5))
    m = localmap.ProjectionSearch(feats, loc.data, frames, loc.camera.K, (640, 480)).search(
        R, t, radius_px=10.0)
    out = {}
    for mode in ("numba", "numpy"):
        kernel_mode(mode)
        out[mode] = localmap.best_reprojecting(m, feats, loc.data, loc.camera.K, R, t)
    assert len(np.unique(m[:, 0])) == len(out["numpy"]) < len(m) - 100
    assert np.array_equal(out["numba"], out["numpy"])
