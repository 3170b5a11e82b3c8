"""Verifying a pose hypothesis against the local map (ORB-SLAM's relocalizer).

A PnP pose from one candidate view is checked against the mapped views near it:

1. ``local_frames``: the mapped frames whose cameras are closest to the hypothesis
   (centre within ``max_distance_m``, optical axes within ``max_angle_deg``); the
   candidate itself comes first.
2. ``search_by_projection``: their 3D points are projected into the query with the
   hypothesis; a point is kept when it lies in front of the camera, inside the image,
   is seen within 60 degrees of the direction it was mapped from and at a distance
   whose predicted pyramid level exists. Each point is matched to the query keypoint
   with the smallest Hamming distance within ``radius_px`` times the scale of its
   predicted level and at a neighbouring level (best <= ``max_distance``; when the
   second best is at the same level, best < ``ratio`` * second). The matches must
   agree on the rotation between map and query keypoint angles (the three fullest
   bins of a 30-bin histogram).
3. ``verify``: hypothesis matches and projection matches are pooled, each query
   keypoint keeping the map point that reprojects closest to it (the views of one
   physical point differ by their depth noise), the pose is refined robustly with each
   residual scaled by its keypoint's pyramid scale (``reloc.core.geometry.refine_pose``),
   then searched again in a narrower window and refined again. Acceptance counts
   *distinct query keypoints* that are inliers of the final pose.
"""

from __future__ import annotations

import copy
import functools
from dataclasses import dataclass, field

import numpy as np

from reloc.core import kernels
from reloc.core.geometry import (
    cam_from_world,
    depth_point_cov_world,
    largest_std,
    pose_cov_world,
    refine_pose,
    reprojection_errors_px,
)
from reloc.mapfile.mapdb import MapData
from reloc.retrieval.matching import hamming_distances

ROTATION_BINS = 30
MIN_VIEW_COS = 0.5  # a point is matched only if seen within 60 degrees of its mapped direction
_EMPTY = np.zeros(0, np.int64)


@dataclass(frozen=True)
class QueryFeatures:
    """The query's ORB features: keypoints (N, 6) raw px (``features.KEYPOINT_COLUMNS``),
    undistorted pixels (N, 2), descriptors (N, 32) uint8."""

    keypoints: np.ndarray
    undist: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.descriptors)

    @property
    def octave(self) -> np.ndarray:
        return self.keypoints[:, 4].astype(np.int64)

    @property
    def angle_deg(self) -> np.ndarray:
        return self.keypoints[:, 3].astype(np.float64)

    @functools.cached_property
    def band_table(self) -> _BandTable:
        """The undistorted keypoints sorted for disc look-ups (built once per query)."""
        return _BandTable(self.undist)


@dataclass
class LocalMapResult:
    """The refined pose and its matches: pairs (P, 2) of (query_idx, map_row), one per
    query keypoint; ``inliers`` (P,) bool under the final pose."""

    R_cam_world: np.ndarray
    t_cam_world: np.ndarray
    pairs: np.ndarray
    inliers: np.ndarray
    n_frames: int
    # (6, 6) covariance of the refinement's perturbation (``reloc.core.geometry.RefinedPose``)
    cov: np.ndarray = field(default_factory=lambda: np.full((6, 6), np.inf))

    @property
    def pose_cov(self) -> np.ndarray:
        """(6, 6) camera-to-world covariance, order (x, y, z, rx, ry, rz) (``RefinedPose``)."""
        return pose_cov_world(self.cov, self.R_cam_world)

    @property
    def position_std_m(self) -> float:
        return largest_std(self.pose_cov[:3, :3])

    @property
    def n_inliers(self) -> int:
        """Inlier matches: one per query keypoint, so distinct query keypoints."""
        return int(self.inliers.sum())

    @property
    def inlier_pairs(self) -> np.ndarray:
        return self.pairs[self.inliers]


def local_frames(data: MapData, t_world_cam: np.ndarray, anchor: int, *, max_frames: int = 6,
                 max_distance_m: float = 1.0, max_angle_deg: float = 45.0) -> np.ndarray:
    """The ``max_frames`` mapped frames closest to a camera pose (centre within
    ``max_distance_m``, optical axes within ``max_angle_deg``; 10 cm count as much as 10
    degrees), ``anchor`` first."""
    poses = np.asarray(data.frames.t_world_cam, np.float64)
    R_cw, _ = cam_from_world(t_world_cam)
    centre_q = np.asarray(t_world_cam, np.float64)[:3]
    dist = np.linalg.norm(poses[:, :3] - centre_q, axis=1)
    angle = np.degrees(np.arccos(np.clip(optical_axes(poses) @ R_cw[2], -1.0, 1.0)))
    near = np.flatnonzero((dist <= max_distance_m) & (angle <= max_angle_deg)
                          & (np.arange(len(poses)) != anchor))
    order = near[np.argsort(dist[near] / 0.1 + angle[near] / 10.0, kind="stable")]
    return np.concatenate([[int(anchor)], order[:max_frames - 1]]).astype(np.int64)


def optical_axes(poses: np.ndarray) -> np.ndarray:
    """(F, 3) world direction of each camera's z axis, from (F, 7) TUM poses."""
    q = poses[:, 3:7] / np.linalg.norm(poses[:, 3:7], axis=1, keepdims=True)
    x, y, z, w = q.T
    # third column of the rotation matrix R_world_cam
    return np.stack([2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)], axis=1)


def _frame_rows(data: MapData, frames: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Feature rows of ``frames`` that have a 3D point, the position in ``frames`` of the
    frame of each, and the points (R, 3) float64 (world)."""
    off = data.feature_offsets
    rows = np.concatenate([np.arange(off[f], off[f + 1]) for f in frames])
    owner = np.repeat(np.arange(len(frames)), [off[f + 1] - off[f] for f in frames])
    X = np.asarray(data.features.points_world[rows], np.float64)
    ok = np.isfinite(X[:, 2])
    return rows[ok], owner[ok], X[ok]


class ProjectionSearch:
    """Search by projection over the 3D points of ``frames`` (see the module docstring).

    The map side (points, their mapped views, levels, descriptors) and the query's band
    table (``_BandTable``) are gathered once; ``search`` then projects them under a pose
    and keeps, per projected point, the nearest and second nearest query keypoint within
    the window (compiled by ``reloc.core.kernels`` when numba is installed, else numpy; the
    same answers).
    """

    def __init__(self, query: QueryFeatures, data: MapData, frames: np.ndarray,
                 K: np.ndarray, image_size: tuple[int, int], *, threads: int = 1):
        self.query, self.K, self.image_size = query, K, image_size
        self.threads = threads  # 2: the compiled search split with a free pool thread
        self.scale_factor = float(data.orb_config.scale_factor)
        self.n_levels = int(data.orb_config.n_levels)
        self.rows, owner, self.X = (_frame_rows(data, frames) if len(frames)
                                    else (_EMPTY, _EMPTY, np.zeros((0, 3))))
        feats = data.features
        # the direction each point was mapped from, and its level and depth there (along
        # the mapped camera's optical axis)
        poses = np.asarray(data.frames.t_world_cam, np.float64)[np.asarray(frames, np.int64)]
        dm = self.X - poses[owner, :3]
        axis = optical_axes(poses)[owner]
        with np.errstate(divide="ignore", invalid="ignore"):
            self.dir_m = dm / np.linalg.norm(dm, axis=1, keepdims=True)
            self.log_depth_m = np.log((dm * axis).sum(axis=1))
        level, self.angle_m = feats.octave_angle(self.rows)
        self.level_m = level.astype(np.float64)
        self.descriptors = np.ascontiguousarray(feats.descriptors[self.rows])
        self.descriptors64 = self.descriptors.view(np.uint64)  # (M, 4) for the kernel
        self.table = query.band_table

    def for_query(self, query: QueryFeatures) -> ProjectionSearch:
        """The same map side searched for another query's features (a stream's next
        frame: the points are gathered once)."""
        other = copy.copy(self)
        other.query, other.table = query, query.band_table
        return other

    @classmethod
    def concatenate(cls, parts: list[ProjectionSearch], query: QueryFeatures
                    ) -> ProjectionSearch:
        """One search over the points of ``parts`` (searches of one map, e.g. one frame
        each, gathered once and combined per query) for ``query``'s features."""
        other = parts[0].for_query(query)
        for name in cls._POINT_ARRAYS:
            setattr(other, name, np.concatenate([getattr(p, name) for p in parts]))
        other.descriptors64 = other.descriptors.view(np.uint64)
        return other

    _POINT_ARRAYS = ("rows", "X", "dir_m", "log_depth_m", "level_m", "angle_m", "descriptors")

    def subset(self, keep: np.ndarray) -> ProjectionSearch:
        """This search over the points ``keep`` (a mask or indices into ``rows``) only."""
        other = copy.copy(self)
        for name in self._POINT_ARRAYS:
            setattr(other, name, np.ascontiguousarray(getattr(self, name)[keep]))
        other.descriptors64 = other.descriptors.view(np.uint64)
        return other

    def project(self, R_cam_world: np.ndarray, t_cam_world: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Under a pose: mask (M,) of the points that may be matched (in front, inside
        the image, seen within 60 degrees of their mapped direction, at an existing
        level), their pixels (M, 2) and predicted levels (M,) int. (Spelled out term by
        term, in the order of ``kernels.best_two_projected``.)"""
        X, R, t = self.X, R_cam_world, t_cam_world
        x, y, z = (X[:, 0] * R[i, 0] + X[:, 1] * R[i, 1] + X[:, 2] * R[i, 2] + t[i]
                   for i in range(3))
        w, h = self.image_size
        K = self.K
        d = X - _centre(R_cam_world, t_cam_world)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2]], axis=1)
            cos = ((d[:, 0] * self.dir_m[:, 0] + d[:, 1] * self.dir_m[:, 1]
                    + d[:, 2] * self.dir_m[:, 2])
                   / np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]))
            level_f = self.level_m + (self.log_depth_m - np.log(z)) / np.log(self.scale_factor)
            ok = ((z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0)
                  & (uv[:, 1] < h) & (cos >= MIN_VIEW_COS) & (level_f > -1.0)
                  & (level_f < self.n_levels))
        pred = np.clip(np.rint(np.nan_to_num(level_f)), 0, self.n_levels - 1).astype(np.int64)
        return ok, uv, pred

    def search(self, R_cam_world: np.ndarray, t_cam_world: np.ndarray, *, radius_px: float,
               max_distance: int = 64, ratio: float = 0.9) -> np.ndarray:
        """Matches (P, 3) of (query_idx, map_row, Hamming distance) under the pose. A
        query keypoint may be matched by several map points (of several views)."""
        query = self.query
        if len(query) == 0 or len(self.rows) == 0:
            return np.zeros((0, 3), np.int64)
        radii = radius_px * self.scale_factor ** np.arange(self.n_levels)
        if kernels.enabled():
            best_j, best_d, second_j, second_d = kernels.best_two_projected(
                self.X, self.dir_m, self.level_m, self.log_depth_m, self.descriptors64,
                R_cam_world, t_cam_world, _centre(R_cam_world, t_cam_world), self.K,
                self.image_size, MIN_VIEW_COS, self.n_levels, self.scale_factor, radii,
                self.table, query.octave, np.ascontiguousarray(query.descriptors).view(np.uint64),
                threads=self.threads)
            rows, angle_m = self.rows, self.angle_m
        else:
            ok, uv, pred = self.project(R_cam_world, t_cam_world)
            vis = np.flatnonzero(ok)
            best_j, best_d, second_j, second_d = self._best_two(uv[vis], radii[pred[vis]],
                                                                pred[vis], vis)
            rows, angle_m = self.rows[vis], self.angle_m[vis]
        q_oct = query.octave
        has_second = second_j >= 0
        same_level = has_second & (q_oct[second_j] == q_oct[best_j])
        good = ((best_j >= 0) & (best_d <= max_distance)
                & ~(same_level & (best_d >= ratio * second_d)))
        p = np.flatnonzero(good)
        rot_ok = _rotation_consistent(query.angle_deg[best_j[p]], angle_m[p])
        p = p[rot_ok]
        return np.stack([best_j[p], rows[p], best_d[p]], axis=1).astype(np.int64)

    def _best_two(self, uv: np.ndarray, radius: np.ndarray, pred: np.ndarray, vis: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """numpy twin of ``reloc.core.kernels.best_two_projected`` over the visible points
        ``vis`` (pixels uv, radii and predicted levels of those points)."""
        query = self.query
        n = len(vis)
        best_j, second_j = np.full(n, -1, np.int64), np.full(n, -1, np.int64)
        best_d, second_d = np.zeros(n, np.int64), np.zeros(n, np.int64)
        p_idx, q_idx = self.table.pairs(uv, radius)
        keep = np.abs(query.octave[q_idx] - pred[p_idx]) <= 1
        p_idx, q_idx = p_idx[keep], q_idx[keep]
        if len(p_idx) == 0:
            return best_j, best_d, second_j, second_d
        d = hamming_distances(self.descriptors[vis[p_idx]], query.descriptors[q_idx])
        # per point: nearest first, ties in band order (the order of ``pairs``; d < 512)
        order = np.argsort(p_idx * 512 + d, kind="stable")
        p_idx, q_idx, d = p_idx[order], q_idx[order], d[order]
        starts = np.flatnonzero(np.concatenate([[True], p_idx[1:] != p_idx[:-1]]))
        has_second = np.diff(np.append(starts, len(p_idx))) > 1
        pts = p_idx[starts]
        best_j[pts], best_d[pts] = q_idx[starts], d[starts]
        sec = starts[has_second] + 1
        second_j[pts[has_second]], second_d[pts[has_second]] = q_idx[sec], d[sec]
        return best_j, best_d, second_j, second_d


def search_by_projection(
    query: QueryFeatures, data: MapData, frames: np.ndarray, R_cam_world: np.ndarray,
    t_cam_world: np.ndarray, K: np.ndarray, image_size: tuple[int, int], *,
    radius_px: float, max_distance: int = 64, ratio: float = 0.9,
) -> np.ndarray:
    """Matches (P, 3) of (query_idx, map_row, Hamming distance) found by projecting the
    3D points of ``frames`` into the query with the pose (``ProjectionSearch``)."""
    return ProjectionSearch(query, data, frames, K, image_size).search(
        R_cam_world, t_cam_world, radius_px=radius_px, max_distance=max_distance, ratio=ratio)


BAND_PX = 8  # _BandTable: height of the bands the targets are sorted into


def _centre(R_cam_world: np.ndarray, t_cam_world: np.ndarray) -> np.ndarray:
    """Camera centre (3,) in the world frame."""
    return -R_cam_world.T @ t_cam_world


class _BandTable:
    """Targets (N, 2) pixels sorted into horizontal bands of ``BAND_PX`` and by x within
    a band, with a table ``left`` (bands, width): per band b and integer column c, the
    number of targets (in ``order``) before band b plus those of band b left of c. A
    disc then finds the targets of every band it touches by two look-ups (a superset,
    cut to the disc by the caller)."""

    band_px = BAND_PX

    def __init__(self, targets: np.ndarray):
        self.x = np.ascontiguousarray(targets[:, 0], np.float64).reshape(-1)
        self.y = np.ascontiguousarray(targets[:, 1], np.float64).reshape(-1)
        if len(self.x) == 0:
            self.x0 = self.y0 = 0
            self.order, self.left = _EMPTY, np.zeros((1, 1), np.int64)
            return
        self.x0 = int(np.floor(min(self.x.min(), 0.0)))  # columns: x - x0 in [0, width)
        width = int(np.floor(self.x.max())) - self.x0 + 2
        self.y0 = int(np.floor(self.y.min() / BAND_PX))
        band = np.floor(self.y / BAND_PX).astype(np.int64) - self.y0
        col = np.floor(self.x).astype(np.int64) - self.x0
        self.order = np.lexsort((self.x, band))
        counts = np.zeros((int(band.max()) + 1, width), np.int64)
        np.add.at(counts, (band, col + 1), 1)
        self.left = np.cumsum(counts.ravel()).reshape(counts.shape)

    def pairs(self, points: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All (i, j) with |points[i] - target j| <= radius[i], sorted by i and, for
        one i, in band order."""
        if len(points) == 0 or len(self.x) == 0:
            return _EMPTY, _EMPTY
        n_bands, width = self.left.shape
        r = radius.astype(np.float64)
        px, py = points[:, 0].astype(np.float64), points[:, 1].astype(np.float64)
        b0 = np.maximum(np.floor((py - r) / BAND_PX).astype(np.int64) - self.y0, 0)
        b1 = np.minimum(np.floor((py + r) / BAND_PX).astype(np.int64) - self.y0, n_bands - 1)
        n_b = np.maximum(b1 - b0 + 1, 0)
        pi = np.repeat(np.arange(len(points)), n_b)
        bands = np.arange(len(pi)) + np.repeat(b0 - (np.cumsum(n_b) - n_b), n_b)
        c_lo = np.clip(np.floor(px[pi] - r[pi]).astype(np.int64) - self.x0, 0, width - 1)
        c_hi = np.clip(np.floor(px[pi] + r[pi]).astype(np.int64) - self.x0 + 1, 0, width - 1)
        lo, hi = self.left[bands, c_lo], self.left[bands, c_hi]
        count = np.maximum(hi - lo, 0)
        i = np.repeat(pi, count)
        j = self.order[np.arange(int(count.sum()))
                       + np.repeat(lo - (np.cumsum(count) - count), count)]
        ok = (px[i] - self.x[j]) ** 2 + (py[i] - self.y[j]) ** 2 <= r[i] ** 2
        return i[ok], j[ok]


def _pairs_within(points: np.ndarray, radius: np.ndarray, targets: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """All (i, j) with |points[i] - targets[j]| <= radius[i] (pixels), sorted by i."""
    return _BandTable(np.asarray(targets, np.float64).reshape(-1, 2)).pairs(points, radius)


def _rotation_consistent(angle_q_deg: np.ndarray, angle_m_deg: np.ndarray) -> np.ndarray:
    """Mask of matches in the three fullest bins of the keypoint rotation histogram
    (a bin with less than a tenth of the fullest one's count is dropped)."""
    if len(angle_q_deg) == 0:
        return np.zeros(0, bool)
    rot = np.mod(angle_q_deg - angle_m_deg, 360.0)
    b = np.minimum((rot * ROTATION_BINS / 360.0).astype(np.int64), ROTATION_BINS - 1)
    counts = np.bincount(b, minlength=ROTATION_BINS)
    top = np.argsort(-counts, kind="stable")[:3]
    top = top[counts[top] >= 0.1 * counts[top[0]]]
    return np.isin(b, top)


def map_point_cov(data: MapData, rows: np.ndarray, depth_noise_per_m: float) -> np.ndarray:
    """(R, 3, 3) world-frame covariance (m^2) of the 3D points of feature ``rows``: their
    depth noise (``depth_noise_per_m`` z^2 along the ray) and their keypoint's pyramid
    scale across it, in the camera of the frame that mapped them
    (``reloc.core.geometry.depth_point_cov_world``)."""
    rows = np.asarray(rows, np.int64)
    frame = np.searchsorted(np.asarray(data.feature_offsets), rows, side="right") - 1
    uniq, inv = np.unique(frame, return_inverse=True)
    poses = np.asarray(data.frames.t_world_cam[uniq], np.float64)  # (one read of each)
    recording = np.asarray(data.frames.recording[uniq])
    R_wc = np.empty((len(uniq), 3, 3))
    f_xy = np.empty((len(uniq), 2))
    for i in range(len(uniq)):
        R_wc[i] = cam_from_world(poses[i])[0].T
        K = data.recordings[int(recording[i])].camera.K
        f_xy[i] = K[0, 0], K[1, 1]
    octave, _ = data.features.octave_angle(rows)
    sigma = data.orb_config.scale_factor ** octave.astype(np.float64)
    pc = np.asarray(data.features.points_cam[rows], np.float64)
    return depth_point_cov_world(pc, sigma, f_xy[inv, 0], f_xy[inv, 1], R_wc[inv],
                                 depth_noise_per_m=depth_noise_per_m)


def verify(
    query: QueryFeatures, data: MapData, frames: np.ndarray, seed_pairs: np.ndarray,
    R_cam_world: np.ndarray, t_cam_world: np.ndarray, K: np.ndarray,
    image_size: tuple[int, int], *, radii_px: tuple[float, ...] = (10.0, 3.0),
    max_distance: int = 64, inlier_px: float = 3.0, threads: int = 1,
    depth_noise_per_m: float | None = None,
) -> LocalMapResult:
    """Pool ``seed_pairs`` (P, 3) (query_idx, map_row, distance) -- the hypothesis'
    inlier matches -- with matches found by projection, refine, search again with
    each radius of ``radii_px`` in turn (see the module docstring). ``threads`` 2: the
    searches are shared with a free pool thread (the same matches).
    ``depth_noise_per_m``: the map points' noise model (``map_point_cov``) weighs the
    refinement and enters the covariance; None leaves only the keypoints' pixel noise."""
    sigma = data.orb_config.scale_factor ** query.octave.astype(np.float64)
    chi2 = float(inlier_px) ** 2
    R, t = np.asarray(R_cam_world, np.float64), np.asarray(t_cam_world, np.float64)
    seeds = np.asarray(seed_pairs, np.int64).reshape(-1, 3)
    pairs = seeds
    inl = np.ones(len(pairs), bool)
    cov = np.full((6, 6), np.inf)
    search = ProjectionSearch(query, data, frames, K, image_size, threads=threads)
    for radius in radii_px:
        found = search.search(R, t, radius_px=radius, max_distance=max_distance)
        pairs = best_reprojecting(np.concatenate([pairs[inl], found]), query, data, K, R, t)
        if len(pairs) < 6:
            break
        pcov = (None if depth_noise_per_m is None
                else map_point_cov(data, pairs[:, 1], depth_noise_per_m))
        ref = refine_pose(data.features.points_world[pairs[:, 1]], query.undist[pairs[:, 0]],
                          K, R, t, sigma_px=sigma[pairs[:, 0]], chi2=chi2,
                          point_cov_world=pcov)
        R, t, inl, cov = ref.R_cam_world, ref.t_cam_world, ref.inliers, ref.cov
    if len(pairs) < 6:
        inl = np.zeros(len(pairs), bool)
        cov = np.full((6, 6), np.inf)
    return LocalMapResult(R, t, pairs[:, :2], inl, len(frames), cov)


def best_reprojecting(matches: np.ndarray, query: QueryFeatures, data: MapData, K: np.ndarray,
                      R_cam_world: np.ndarray, t_cam_world: np.ndarray) -> np.ndarray:
    """Of (P, 3) matches, per query keypoint the map point (of any view) that reprojects
    closest to it under the pose, sorted by query_idx (the views of one physical point
    differ by their depth noise; the pose picks the copy that fits it best)."""
    if len(matches) == 0:
        return matches.reshape(0, 3)
    if kernels.enabled():
        return matches[kernels.best_reprojecting(
            matches[:, 0], data.features.points_world[matches[:, 1]], query.undist,
            R_cam_world, t_cam_world, K)]
    err = reprojection_errors_px(data.features.points_world[matches[:, 1]],
                                 query.undist[matches[:, 0]], K, R_cam_world, t_cam_world)
    # one int64 key: query_idx, then the error's float32 bits (ordered as the non-negative
    # errors are; +inf too); equal errors keep the order of ``matches``
    err_bits = np.ascontiguousarray(err, np.float32).view(np.int32).astype(np.int64)
    order = np.argsort((matches[:, 0] << 32) | err_bits, kind="stable")
    m = matches[order]
    first = np.concatenate([[True], m[1:, 0] != m[:-1, 0]])
    return m[first]
