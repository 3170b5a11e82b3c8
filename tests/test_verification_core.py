"""Known-answer tests of the verification core, on synthetic points (no images, no ORB).

Each test is built so that one specific wrong turn of the code gives another answer
(issue 21, item 7): acceptance by the local map's inlier count, the best view chosen
by it, the keypoint-rotation check of the projection search, the per-level inlier
threshold, the homography decomposition picked by most evidence, the local frames
chosen by the direction a camera looks, and the query's keypoints undistorted.

The scene: a pinhole camera (no distortion unless a test says so), 3D points placed by
back-projecting chosen pixels, mapped frames that hold a set of points each (their
keypoints the exact projections), and query keypoints at the projections under the
query's true pose with a descriptor equal to the map point's (every other descriptor
is random, ~128 bits away).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reloc.core.camera import Camera
from reloc.core.geometry import (
    cam_from_world,
    camera_to_world,
    homography_pose,
    pose_errors,
    rotation_error_deg,
    world_to_camera,
)
from reloc.core.timing import Stopwatch
from reloc.features.orb import OrbConfig
from reloc.localization import localmap
from reloc.localization.localize import LocalizeConfig, Localizer, QueryInput
from reloc.localization.localmap import QueryFeatures
from reloc.mapfile.mapdb import Features, FrameTable, MapData
from reloc.retrieval.matching import Candidate

CAM = Camera(fx=500.0, fy=500.0, cx=319.5, cy=239.5, name="synthetic")
ORB = OrbConfig()  # scale factor 1.2, 8 levels
ORIGIN = np.array([0, 0, 0, 0, 0, 0, 1.0])  # the query's true pose (t_world_cam)


def pose(x=0.0, y=0.0, z=0.0, yaw_deg=0.0) -> np.ndarray:
    """t_world_cam of a camera at (x, y, z) turned by yaw about its y axis (OpenCV axes:
    a positive yaw looks towards +x)."""
    half = np.radians(yaw_deg) / 2
    return np.array([x, y, z, 0.0, np.sin(half), 0.0, np.cos(half)])


def points_seen(rng, n, t_world_cam, depth_m=(2.0, 3.0), margin_px=60, camera=CAM):
    """n world points (n, 3) in front of the camera at ``t_world_cam``, at random pixels
    at least ``margin_px`` inside its image and depths in ``depth_m``."""
    px = np.stack([rng.uniform(margin_px, camera.width - margin_px, n),
                   rng.uniform(margin_px, camera.height - margin_px, n)], axis=1)
    return camera_to_world(camera.backproject(px, rng.uniform(*depth_m, n)), t_world_cam)


def project(X, t_world_cam, camera=CAM):
    """Undistorted pixels (n, 2) of world points seen from ``t_world_cam``."""
    return camera.project(world_to_camera(X, t_world_cam))


@dataclass
class MapFrame:
    """A mapped frame: its pose and the world points it holds, with their pyramid
    levels, keypoint angles (degrees) and descriptors."""

    t_world_cam: np.ndarray
    X: np.ndarray
    octave: np.ndarray
    angle_deg: np.ndarray
    desc: np.ndarray


def map_frame(rng, t_world_cam, X, octave=0) -> MapFrame:
    n = len(X)
    return MapFrame(np.asarray(t_world_cam, np.float64), np.asarray(X, np.float64),
                    np.broadcast_to(octave, (n,)).astype(np.int64), rng.uniform(0, 360, n),
                    rng.integers(0, 256, (n, 32), dtype=np.uint8))


def make_map(frames: list[MapFrame], camera: Camera = CAM) -> MapData:
    """A MapData whose frame f holds the points of ``frames[f]``, each keypoint the point's
    exact projection into its frame (an ideal camera: raw = undistorted)."""
    kps, und, pc = [], [], []
    for f in frames:
        Xc = world_to_camera(f.X, f.t_world_cam)
        uv = camera.project(Xc)
        assert (Xc[:, 2] > 0).all()
        kp = np.zeros((len(f.X), 6), np.float32)
        kp[:, :2] = uv
        kp[:, 2] = 31.0 * ORB.scale_factor ** f.octave
        kp[:, 3] = f.angle_deg
        kp[:, 4] = f.octave
        kps.append(kp)
        und.append(uv)
        pc.append(Xc)
    feats = Features(
        keypoints=np.concatenate(kps).astype(np.float32),
        keypoints_undist=np.concatenate(und).astype(np.float32),
        descriptors=np.concatenate([f.desc for f in frames]),
        depth_m=np.concatenate([p[:, 2] for p in pc]).astype(np.float32),
        points_cam=np.concatenate(pc).astype(np.float32),
        points_world=np.concatenate([f.X for f in frames]).astype(np.float32),
    )
    n = len(frames)
    table = FrameTable(index=np.arange(n, dtype=np.int64), timestamp_s=np.arange(n) * 0.1,
                       rgb=[f"rgb/{i}.png" for i in range(n)],
                       depth=[f"depth/{i}.png" for i in range(n)],
                       t_world_cam=np.stack([f.t_world_cam for f in frames]))
    offsets = np.concatenate([[0], np.cumsum([len(f.X) for f in frames])]).astype(np.int64)
    return MapData(camera=camera, orb_config=ORB, frames=table, feature_offsets=offsets,
                   features=feats, sequence_dir="/synthetic", sequence_name="synthetic")


class QueryBuilder:
    """Query keypoints added set by set; ``features()`` gives the QueryFeatures."""

    def __init__(self, camera: Camera = CAM):
        self.camera = camera
        self.kp: list[np.ndarray] = []
        self.desc: list[np.ndarray] = []
        self.n = 0

    def add(self, uv, octave, angle_deg, desc) -> np.ndarray:
        """Keypoints at undistorted pixels uv (n, 2); returns their indices."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        k = len(uv)
        kp = np.zeros((k, 6))
        kp[:, :2] = uv
        kp[:, 2] = 31.0
        kp[:, 3] = np.broadcast_to(angle_deg, (k,))
        kp[:, 4] = np.broadcast_to(octave, (k,))
        self.kp.append(kp)
        self.desc.append(np.asarray(desc, np.uint8).reshape(k, 32))
        self.n += k
        return np.arange(self.n - k, self.n)

    def add_seen(self, frame: MapFrame, t_world_cam, rng=None, noise_px=0.0, rotation_deg=0.0
                 ) -> np.ndarray:
        """The points of ``frame`` as the query at ``t_world_cam`` sees them (same level
        and descriptor, angle turned by ``rotation_deg``, pixel noise)."""
        uv = project(frame.X, t_world_cam, self.camera)
        if noise_px:
            uv = uv + rng.normal(0, noise_px, uv.shape)
        return self.add(uv, frame.octave, frame.angle_deg + rotation_deg, frame.desc)

    def features(self, distorted: bool = False) -> QueryFeatures:
        """The QueryFeatures; ``distorted``: the keypoints' pixels are the undistorted
        ones passed through the camera's distortion (raw), undistorted kept as given."""
        kp = np.concatenate(self.kp)
        und = kp[:, :2].copy()
        if distorted:
            kp[:, :2] = self.camera.distort_points(und)
        return QueryFeatures(kp.astype(np.float32), und, np.concatenate(self.desc))


def candidate(data: MapData, frame: int, query_idx: np.ndarray) -> Candidate:
    """Frame ``frame`` matched to the query: its rows in order, to ``query_idx``."""
    rows = np.arange(data.feature_offsets[frame], data.feature_offsets[frame + 1])
    assert len(rows) == len(query_idx)
    return Candidate(frame, len(rows), np.asarray(query_idx, np.int64), rows.astype(np.int64),
                     np.zeros(len(rows), np.int32))


def localizer(data: MapData, camera: Camera = CAM, **config) -> Localizer:
    cfg = LocalizeConfig(retrieval="exact", threads=1, **config)
    return Localizer(data, cfg, camera)


def conclude(loc: Localizer, feats: QueryFeatures, cands: list[Candidate]):
    """Stages match (the candidates come matched), verify and pose."""
    return loc.conclude(QueryInput(np.zeros((480, 640), np.uint8), name="q"), feats,
                        [(loc, c) for c in cands], Stopwatch())


# ------------------------------------------- 1. acceptance and choice by the local map


@pytest.fixture(scope="module")
def decoy_scene():
    """A query at ORIGIN. Candidate 1 (frame 1, 5 cm away) shares 25 points with it;
    frames 2 and 3 (within 15 cm) hold 50 more each, so the local map around the true
    pose has 125 inliers. Candidate 0 (frame 0, 3 m away, turned 40 degrees) holds 40
    decoy points placed so that they project onto 40 other query keypoints under its
    own pose: a PnP hypothesis with 40 inliers whose local map (frame 0 alone; the others
    are too far) has 40."""
    rng = np.random.default_rng(11)
    wrong = pose(x=3.0, z=0.5, yaw_deg=-40.0)
    decoy = map_frame(rng, wrong, points_seen(rng, 40, wrong))
    near = map_frame(rng, pose(x=0.05), points_seen(rng, 25, ORIGIN))
    side = [map_frame(rng, pose(x=-0.1), points_seen(rng, 50, ORIGIN)),
            map_frame(rng, pose(y=0.1, z=-0.05), points_seen(rng, 50, ORIGIN))]
    data = make_map([decoy, near, *side])
    q = QueryBuilder()
    decoy_idx = q.add_seen(decoy, wrong, rng, noise_px=0.2)
    near_idx = q.add_seen(near, ORIGIN, rng, noise_px=0.2)
    for f in side:
        q.add_seen(f, ORIGIN, rng, noise_px=0.2)
    return data, q.features(), candidate(data, 0, decoy_idx), candidate(data, 1, near_idx)


def test_acceptance_counts_the_local_maps_inliers(decoy_scene):
    """25 hypothesis inliers, 125 on the local map, min_inliers 60 between them: the
    local map's count decides, so the query is localized (by the hypothesis' count it
    would be no match)."""
    data, feats, _, near = decoy_scene
    res = conclude(localizer(data, min_inliers=60, stop_inliers=1000), feats, [near])
    assert res.n_inliers_best_view == 25
    assert res.n_inliers == 125
    assert res.status == "localized", res.reason
    assert res.best_frame == 1 and res.n_local_frames == 3
    te, re = pose_errors(res.t_world_cam, ORIGIN)
    assert te < 0.005 and re < 0.2


def test_too_few_local_map_inliers_is_no_match(decoy_scene):
    """The same query with min_inliers 130 (above the local map's 125): no match, and the
    reason names the local map's count."""
    data, feats, _, near = decoy_scene
    res = conclude(localizer(data, min_inliers=130, stop_inliers=1000), feats, [near])
    assert res.status == "no_match"
    assert res.n_inliers == 125 and "125 < 130" in res.reason


def test_best_view_has_most_local_map_inliers(decoy_scene):
    """The decoy candidate comes first and has more hypothesis inliers (40 against 25),
    but fewer on its local map (40 against 125): the true candidate wins, and the pose is
    the true one, not the decoy's 3 m away."""
    data, feats, decoy, near = decoy_scene
    res = conclude(localizer(data, min_inliers=30, stop_inliers=1000), feats, [decoy, near])
    assert res.n_verified == 2
    assert res.status == "localized", res.reason
    assert res.best_frame == 1
    assert (res.n_inliers_best_view, res.n_inliers) == (25, 125)
    te, re = pose_errors(res.t_world_cam, ORIGIN)
    assert te < 0.005 and re < 0.2


# -------------------------------------------------- 2. keypoint rotation consistency


@pytest.mark.parametrize("consensus_deg", [42.0, 355.0])
def test_rotation_check_drops_the_matches_off_the_consensus(consensus_deg):
    """100 matches turned by about one angle (within +-4 degrees: one or two 12-degree
    bins) and 20 turned by angles one per bin elsewhere: the 20 are dropped (a bin with
    one match has less than a tenth of the consensus), the 100 kept."""
    rng = np.random.default_rng(5)
    angle_m = rng.uniform(0, 360, 120)
    rot = np.concatenate([consensus_deg + rng.uniform(-4, 4, 100),
                          consensus_deg + 60 + 12 * np.arange(20) + rng.uniform(0, 12, 20)])
    angle_q = np.mod(angle_m + rot, 360.0)
    keep = localmap._rotation_consistent(angle_q, angle_m)
    assert keep[:100].all()
    assert not keep[100:].any()


@pytest.mark.parametrize("mode", ["numba", "numpy"])
def test_projection_search_drops_wrong_angle_decoys(mode, kernel_mode):
    """60 map points whose query keypoint agrees on the rotation (+25 degrees), and 30
    whose only keypoint in the window is a decoy 1 px off with a close descriptor (5 bits)
    but a rotation of its own: the search returns the 60 true matches and no decoy, with
    the compiled kernel and with its numpy twin."""
    kernel_mode(mode)
    rng = np.random.default_rng(8)
    frame = map_frame(rng, pose(x=0.03), points_seen(rng, 90, ORIGIN), octave=1)
    data = make_map([frame])
    q = QueryBuilder()
    uv = project(frame.X, ORIGIN)
    true_idx = q.add(uv[:60], 1, frame.angle_deg[:60] + 25.0, frame.desc[:60])
    flipped = frame.desc[60:].copy()
    flipped[:, :5] ^= 1  # 5 bits differ
    decoy_rot = 100.0 + 8.0 * np.arange(30)  # about one decoy per 12-degree bin
    q.add(uv[60:] + [1.0, 0.0], 1, frame.angle_deg[60:] + decoy_rot, flipped)
    feats = q.features()
    search = localmap.ProjectionSearch(feats, data, np.array([0]), CAM.K, (640, 480))
    m = search.search(*cam_from_world(ORIGIN), radius_px=3.0)
    assert sorted(map(tuple, m[:, :2].tolist())) == list(zip(true_idx.tolist(), range(60),
                                                             strict=True))
    assert (m[:, 2] == 0).all()


# ------------------------------------------------ 3. the per-level inlier threshold


@pytest.mark.parametrize("mode", ["numba", "numpy"])
def test_inlier_threshold_grows_with_the_keypoints_level(mode, kernel_mode):
    """With inlier_px 3, a keypoint at level o is an inlier within 3 * 1.2**o px of its
    point's projection. 120 exact keypoints at level 0 fix the pose; at levels 2 and 4,
    keypoints with residuals of 0.9 and 1.1 times their level's threshold (in balanced
    directions) are inliers and outliers exactly (with 1.2**(o - 1) the 0.9 ones would be
    outliers too)."""
    kernel_mode(mode)
    rng = np.random.default_rng(3)
    anchor = map_frame(rng, pose(x=0.02), points_seen(rng, 120, ORIGIN))
    levels = np.repeat([2, 4], 16)
    probe = map_frame(rng, ORIGIN, points_seen(rng, 32, ORIGIN), octave=levels)
    data = make_map([anchor, probe])
    q = QueryBuilder()
    q.add_seen(anchor, ORIGIN)
    factor = np.tile(np.repeat([0.9, 1.1], 8), 2)  # per level: 8 inside, 8 outside
    direction = np.radians(45.0 * np.arange(32))  # every 8 turn around the circle
    r_px = factor * 3.0 * ORB.scale_factor ** levels
    off = np.stack([np.cos(direction), np.sin(direction)], axis=1) * r_px[:, None]
    probe_idx = q.add(project(probe.X, ORIGIN) + off, levels, probe.angle_deg, probe.desc)
    feats = q.features()
    R, t = cam_from_world(ORIGIN)
    seeds = np.zeros((0, 3), np.int64)
    res = localmap.verify(feats, data, np.array([0, 1]), seeds, R, t, CAM.K, (640, 480),
                          radii_px=(10.0,), inlier_px=3.0)
    inlier_of = dict(zip(res.pairs[:, 0].tolist(), res.inliers.tolist(), strict=True))
    assert all(q_ in inlier_of for q_ in probe_idx), "every probe is matched (10 px window)"
    got = np.array([inlier_of[q_] for q_ in probe_idx])
    np.testing.assert_array_equal(got, factor < 1.0)
    assert res.n_inliers == 120 + 16


# ------------------------------------------------------ 4. homography decomposition


def _tilted_plane_trial(seed: int, tilt_deg: float = 20.0, noise_px: float = 0.5):
    """Rotation error (deg) of homography_pose on a plane 2 m away tilted by
    ``tilt_deg``, seen from a map view and a query turned by 5-25 degrees and moved
    30 cm, 150 points with Gaussian pixel noise."""
    rng = np.random.default_rng(seed)
    normal = Rotation.from_euler("x", tilt_deg, degrees=True).apply([0, 0, -1.0])
    a = np.cross(normal, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    s = rng.uniform(-1, 1, (150, 2))
    X = np.array([0, 0, 2.0]) + s[:, :1] * a + s[:, 1:] * b
    R_q_m = Rotation.from_rotvec(np.radians(rng.uniform(5, 15)) * rng.normal(size=3)).as_matrix()
    t = rng.normal(size=3)
    t *= 0.3 / np.linalg.norm(t)
    Xq = X @ R_q_m.T + t
    pm = CAM.project(X) + rng.normal(0, noise_px, (len(X), 2))
    pq = CAM.project(Xq) + rng.normal(0, noise_px, (len(X), 2))
    inside = ((pm >= 0) & (pm < [640, 480])).all(1) & ((pq >= 0) & (pq < [640, 480])).all(1)
    rel = homography_pose(pm[inside], pq[inside], CAM.K, CAM.K, ransac_px=3.0)
    return np.inf if rel is None else rotation_error_deg(rel.R_q_m, R_q_m)


def test_homography_picks_the_decomposition_with_most_evidence():
    """Of the homography's decompositions the one whose inliers triangulate in front of
    both cameras most often is the true motion: within 1 degree in at least 18 of 20
    seeded trials (choosing by least evidence gives about 12)."""
    errors = np.array([_tilted_plane_trial(seed) for seed in range(20)])
    assert (errors < 1.0).sum() >= 18, np.round(errors, 2)


# ------------------------------------------- 5. local frames: where a camera looks


def test_local_frames_follow_the_direction_the_query_looks():
    """A query at the origin turned 30 degrees to the right. Frame 1 looks the same way
    (0 degrees apart), frame 2 straight ahead (30), frame 3 as far to the left (60: beyond
    45), frame 4 to the right 35 cm off (5 degrees, but far): frames 1, 2, 4 in that order
    (10 cm count as 10 degrees), frame 3 never. A query turned the other way (a dropped
    transpose of its rotation) would take frame 3 and drop frame 1."""
    rng = np.random.default_rng(0)
    poses = [pose(x=0.6), pose(yaw_deg=30.0), pose(), pose(yaw_deg=-30.0),
             pose(x=0.35, yaw_deg=35.0)]
    data = make_map([map_frame(rng, p, points_seen(rng, 3, p)) for p in poses])
    frames = localmap.local_frames(data, pose(yaw_deg=30.0), 0, max_frames=6)
    assert frames.tolist() == [0, 1, 2, 4]
    # an asymmetric rotation: 30 degrees about y, then 20 about x, and its transpose
    R_wc = Rotation.from_euler("yx", [30, 20], degrees=True)
    query = np.concatenate([[0, 0, 0], R_wc.as_quat()])
    same = np.concatenate([[0, 0, 0.05], R_wc.as_quat()])
    transposed = np.concatenate([[0, 0, 0.05], R_wc.inv().as_quat()])
    data = make_map([map_frame(rng, p, points_seen(rng, 3, p))
                     for p in (pose(x=0.6), same, transposed)])
    assert localmap.local_frames(data, query, 0).tolist() == [0, 1]


# ------------------------------------------------- 6. the query's keypoints undistorted


STRONG = Camera(fx=500.0, fy=500.0, cx=319.5, cy=239.5, dist=(0.35, -0.9, 0.004, -0.003, 1.1),
                name="strong distortion")
FR1_DIST = Camera(fx=500.0, fy=500.0, cx=319.5, cy=239.5,
                  dist=(0.2624, -0.9531, -0.0054, 0.0026, 1.1633), name="fr1's distortion")


@pytest.mark.parametrize("camera,min_shift_px", [(FR1_DIST, 15.0), (STRONG, 40.0)],
                         ids=["fr1", "strong"])
def test_query_keypoints_are_undistorted_with_the_query_camera(camera, min_shift_px):
    """A query camera with distortion (fr1's, which moves the points near the corners
    by ~17 px, and a stronger one, ~46 px); the map from an ideal camera. The query
    keypoints are raw (distorted) pixels, so the pose is right only if
    ``Localizer._features`` undistorts them: it must be within 2 mm and 0.1 degrees of
    the truth (raw pixels taken as undistorted put it 5-10 cm off; on the real fr1 map
    they moved test_localize's median error from 4.9 to 20.2 mm, 0.2 mm over its limit)."""
    rng = np.random.default_rng(21)
    truth = pose(x=0.1, y=-0.05, yaw_deg=8.0)
    frames = [map_frame(rng, pose(x=dx, y=dy), points_seen(rng, 60, truth, margin_px=10,
                                                           camera=camera))
              for dx, dy in ((0.12, -0.05), (0.05, 0.0), (0.15, -0.1))]
    data = make_map(frames)
    q = QueryBuilder(camera)
    idx = [q.add_seen(f, truth, rng, noise_px=0.2) for f in frames]
    raw = q.features(distorted=True)
    shift = np.linalg.norm(raw.keypoints[:, :2] - raw.undist, axis=1)
    assert shift.max() > min_shift_px  # the distortion matters
    loc = localizer(data, camera=camera, min_inliers=30, stop_inliers=1000)
    feats = loc._features(raw.keypoints, raw.descriptors)  # the extract stage minus ORB
    res = conclude(loc, feats, [candidate(data, 1, idx[1])])
    assert res.status == "localized", res.reason
    te, re = pose_errors(res.t_world_cam, truth)
    assert te < 0.002 and re < 0.1, (te, re)
    assert res.n_inliers == 180
    np.testing.assert_allclose(feats.undist, raw.undist, atol=1e-3)
