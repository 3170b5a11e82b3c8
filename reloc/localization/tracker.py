"""Continuous localization of a camera stream against a saved map (ORB-SLAM's
localization-only mode): ``Tracker.track`` takes one frame at a time.

1. extract     ORB with the map's pyramid and descriptors (``Localizer.extract``; no
               retrieval), by OpenCV's detector (``TrackConfig.detector``): about half the
               cost of the map's grid detector, which relocalization keeps.
2. predict     constant velocity on SE(3): the last frame-to-frame motion applied again,
               scaled by the time since the last frame.
3. track       the 3D points of the mapped views near the predicted pose and near the last
               pose are projected into the frame (``localmap.ProjectionSearch``), matched,
               and the pose refined as the local-map verification does it: search (first
               the points that were inliers of the last frame, ORB-SLAM's motion-model
               step; all of them, twice as wide, if too few match), keep per keypoint the
               best-reprojecting point, robust refinement, narrower search of all points,
               refinement. Accepted with ``min_inliers`` distinct inlier keypoints and a
               camera-centre standard deviation within ``max_position_std_m``. If that
               fails, once more from the last pose (zero velocity).
4. relocalize  the first frame, and every frame after a loss: ``Localizer``'s stages
               (extract, retrieve, match, verify, pose), accepted by its own rules.

A frame that fails both tracking attempts is "lost" and has no pose; the frames after it
are relocalized until one succeeds ("relocalized"), then tracking resumes ("tracked").
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from reloc.core.geometry import (
    RefinedPose,
    cam_from_world,
    cam_from_world_to_tum,
    largest_std,
    pose_errors,
    refine_pose,
)
from reloc.core.timing import Stopwatch
from reloc.core.workers import background
from reloc.features.orb import DETECTORS
from reloc.localization import localmap
from reloc.localization.localize import (
    MAX_POSITION_STD_M,
    Localization,
    Localizer,
    QueryInput,
)
from reloc.localization.localmap import ProjectionSearch, QueryFeatures

logger = logging.getLogger(__name__)

STATUS_TRACKED = "tracked"
STATUS_RELOCALIZED = "relocalized"
STATUS_LOST = "lost"
STATUSES = (STATUS_TRACKED, STATUS_RELOCALIZED, STATUS_LOST)
TRACK_STAGES = ("extract", "track", "relocalize")  # the keys of TrackedFrame.timings_ms
FRAME_CACHE = 64  # mapped frames whose points the tracker keeps gathered


@dataclass(frozen=True)
class TrackConfig:
    """Settings of frame-to-frame tracking (relocalization uses the Localizer's config)."""

    min_inliers: int = 30  # distinct inlier keypoints to accept a tracked pose (ORB-SLAM: 30)
    # camera-centre 1-sigma (worst axis, the map's error included) to accept: as a
    # relocalized pose (``LocalizeConfig.max_position_std_m``)
    max_position_std_m: float = MAX_POSITION_STD_M
    search_radii_px: tuple[float, ...] = (15.0, 3.0)  # projection windows, in turn (level 0)
    min_search_matches: int = 40  # fewer in the first window: searched again twice as wide
    coarse_max_matches: int = 200  # refinements before the last use at most this many
    # matches (evenly spread over the keypoints); the last one uses them all
    refine_rounds: int = 2  # inlier re-classifications per refinement (refine_pose's rounds)
    local_map_frames: int = 6  # mapped views around the predicted pose (and the last pose)
    max_speed_ratio: float = 3.0  # time scaling of the velocity is capped at this
    # ORB detector of tracked frames ("opencv", "grid"; None: the map's). The descriptors
    # and pyramid stay the map's; a relocalized frame always extracts as the map did.
    # chosen on fr1_xyz (dev, bench_track): OpenCV's 7.7 ms per frame against 13.6, ATE
    # 1.04 cm against 0.94 (the target: 1.5)
    detector: str | None = "opencv"

    def __post_init__(self) -> None:
        if self.min_inliers < 6:
            raise ValueError("min_inliers must be >= 6")
        if not self.max_position_std_m > 0:
            raise ValueError("max_position_std_m must be > 0 (inf for no gate)")
        if not self.search_radii_px or min(self.search_radii_px) <= 0:
            raise ValueError("positive search radii are required")
        if self.local_map_frames < 1:
            raise ValueError("local_map_frames must be >= 1")
        if self.detector is not None and self.detector not in DETECTORS:
            raise ValueError(f"detector must be one of {', '.join(DETECTORS)} (or None)")


@dataclass
class TrackedFrame:
    """The answer for one frame of a stream. ``t_world_cam`` (7,) tx ty tz qx qy qz qw
    (None when lost); ``position_cov_m2`` (3, 3) covariance of the camera centre in the
    world frame, m^2; ``timings_ms``: extract, track, relocalize and total."""

    status: str
    reason: str = ""
    name: str = ""
    timestamp_s: float | None = None
    t_world_cam: np.ndarray | None = None
    position_cov_m2: np.ndarray | None = None
    n_keypoints: int = 0
    n_inliers: int = 0
    n_local_frames: int = 0
    from_prediction: bool | None = None  # tracked: from the motion model (else the last pose)
    timings_ms: dict[str, float] = field(default_factory=dict)
    gt: dict[str, float] | None = None  # trans_err_m, rot_err_deg when the true pose is known
    localization: Localization | None = None  # of a relocalization attempt

    @property
    def has_pose(self) -> bool:
        return self.t_world_cam is not None

    @property
    def position_std_m(self) -> float | None:
        """The largest 1-sigma of the camera centre along any direction, metres."""
        return None if self.position_cov_m2 is None else largest_std(self.position_cov_m2)

    def to_dict(self) -> dict[str, Any]:
        """One line of ``frames.jsonl`` (docs/cli.md, "reloc track")."""
        return {
            "timestamp": self.timestamp_s,
            "image": self.name,
            "status": self.status,
            "reason": self.reason or None,
            "t_world_cam": None if self.t_world_cam is None else self.t_world_cam.tolist(),
            "position_cov_m2": (None if self.position_cov_m2 is None
                                else self.position_cov_m2.tolist()),
            "n_keypoints": self.n_keypoints,
            "n_inliers": self.n_inliers,
            "n_local_frames": self.n_local_frames,
            "gt": self.gt,
            "timings_ms": self.timings_ms,
        }


def position_cov_m2(refined: RefinedPose, map_pose_std_m: float) -> np.ndarray | None:
    """Covariance (3, 3) of the camera centre in the world frame, m^2, of a refined pose
    (``RefinedPose.position_cov_m2``) plus the map's own pose error, as a relocalized
    pose's (``Localizer.pose_cov``). None when the covariance is unknown."""
    C = refined.position_cov_m2
    if not np.isfinite(C).all():
        return None
    return C + np.eye(3) * map_pose_std_m ** 2


def _std_m(cov: np.ndarray | None) -> float:
    return np.inf if cov is None else largest_std(cov)


@dataclass
class _Attempt:
    """One tracking attempt: the refined pose, its matches (P, 3) and the frames."""

    refined: RefinedPose
    pairs: np.ndarray
    frames: np.ndarray
    cov: np.ndarray | None

    @property
    def n_inliers(self) -> int:
        return int(self.refined.inliers.sum())


def _as_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


class Tracker:
    """Tracks a camera stream against the map of a ``Localizer`` (see the module docstring).

    One Tracker follows one camera; ``track`` is called with its frames in time order.
    ``reset`` forgets the motion (the next frame is relocalized)."""

    def __init__(self, localizer: Localizer, config: TrackConfig | None = None):
        if not hasattr(localizer, "data") or not hasattr(localizer, "conclude"):
            raise TypeError("Tracker needs a Localizer of one map (not a map set)")
        self.localizer = localizer
        self.config = config or TrackConfig()
        self._frame_searches: dict[int, ProjectionSearch] = {}  # map side per mapped frame
        self._frame_point_covs: dict[int, np.ndarray | None] = {}  # noise model per frame
        self._offsets = np.asarray(localizer.data.feature_offsets, np.int64)
        orb = localizer.data.orb_config  # tracked frames: the map's, with the tracking detector
        self._track_orb = (orb if self.config.detector is None
                           else dataclasses.replace(orb, detector=self.config.detector))
        self.reset()

    def reset(self) -> None:
        """Forget the last poses: the next frame is relocalized."""
        self._last: np.ndarray | None = None  # 4x4 T_cam_world of the last posed frame
        self._prev: np.ndarray | None = None  # of the one before, when consecutive
        self._last_s: float | None = None
        self._dt_s: float | None = None  # time between _prev and _last
        self._anchor = 0  # the mapped frame with most inliers in the last posed frame
        self._last_rows: np.ndarray | None = None  # map rows of the last frame's inliers

    @property
    def is_tracking(self) -> bool:
        """Whether the next frame is tracked (else relocalized)."""
        return self._last is not None

    # ----------------------------------------------------------------------- one frame

    def track(self, query: QueryInput) -> TrackedFrame:
        """Localize the next frame of the stream (``QueryInput``: image, timestamp)."""
        watch = Stopwatch()
        ms = {k: 0.0 for k in TRACK_STAGES}
        if self._last is None:
            out = self._relocalize(query, ms)
        else:
            out = self._track(query, ms)
        ms["total"] = watch.timings()["total"]
        out.timings_ms = ms
        if query.gt_t_world_cam is not None and out.t_world_cam is not None:
            te, re = pose_errors(out.t_world_cam, query.gt_t_world_cam)
            out.gt = {"trans_err_m": te, "rot_err_deg": re}
        return out

    def _track(self, query: QueryInput, ms: dict[str, float]) -> TrackedFrame:
        cfg, loc = self.config, self.localizer
        watch = Stopwatch()
        feats = loc.extract(query.image, self._track_orb)
        ms["extract"] = watch.timings()["total"]
        watch = Stopwatch()
        base = {"name": query.name, "timestamp_s": query.timestamp_s,
                "n_keypoints": len(feats)}
        if len(feats) < loc.config.min_keypoints:
            self._lose()
            ms["track"] = watch.timings()["total"]
            return TrackedFrame(STATUS_LOST, f"too few features ({len(feats)} < "
                                f"{loc.config.min_keypoints})", **base)
        assert self._last is not None
        predicted = self._predict(query.timestamp_s)
        last_frames = self._frames_near(self._last)
        tries = [(predicted, True)] if predicted is not None else []
        tries.append((self._last, False))
        best: _Attempt | None = None
        for T, from_prediction in tries:
            frames = last_frames if not from_prediction else np.unique(
                np.concatenate([self._frames_near(T), last_frames]))
            att = self._search(feats, T[:3, :3], T[:3, 3], frames)
            if att is not None and (best is None or att.n_inliers > best.n_inliers):
                best = att
            if att is not None and self._accepted(att):
                ms["track"] = watch.timings()["total"]
                R, t = att.refined.R_cam_world, att.refined.t_cam_world
                self._advance(_as_matrix(R, t), query.timestamp_s, consecutive=True)
                self._anchor = self._most_inliers_frame(att)
                self._last_rows = np.unique(att.pairs[att.refined.inliers, 1])
                return TrackedFrame(STATUS_TRACKED, "", **base,
                                    t_world_cam=cam_from_world_to_tum(R, t),
                                    position_cov_m2=att.cov, n_inliers=att.n_inliers,
                                    n_local_frames=len(att.frames),
                                    from_prediction=from_prediction)
        self._lose()
        ms["track"] = watch.timings()["total"]
        if best is None:
            reason = "tracking failed (too few matches by projection)"
        else:
            reason = (f"tracking failed ({best.n_inliers} inliers, need "
                      f"{cfg.min_inliers}; position std {_std_m(best.cov) * 100:.1f} cm, "
                      f"at most {cfg.max_position_std_m * 100:.1f})")
        return TrackedFrame(STATUS_LOST, reason, **base,
                            n_inliers=0 if best is None else best.n_inliers)

    def _relocalize(self, query: QueryInput, ms: dict[str, float]) -> TrackedFrame:
        """``Localizer.localize``'s stages, keeping the features for the covariance."""
        loc = self.localizer
        watch = Stopwatch()
        feats, votes = loc.extract_overlapped(query.image)
        watch.lap("extract")
        if loc.config.threads >= 2 and loc.config.local_map and len(feats):
            background(getattr, feats, "band_table")  # as Localizer.localize does
        cands = (loc.retrieve(feats, votes) if len(feats) >= loc.config.min_keypoints
                 else [])
        watch.lap("retrieve")
        res = loc.conclude(query, feats, [(loc, c) for c in cands], watch)
        ms["extract"] = res.timings_ms.get("extract", 0.0)
        ms["relocalize"] = res.timings_ms["total"] - ms["extract"]
        base = {"name": query.name, "timestamp_s": query.timestamp_s,
                "n_keypoints": len(feats), "localization": res}
        if not res.localized or res.t_world_cam is None:
            return TrackedFrame(STATUS_LOST, f"relocalization: {res.reason}", **base,
                                n_inliers=res.n_inliers)
        R, t = cam_from_world(res.t_world_cam)
        cov = self._covariance_at(feats, res, R, t)
        self._advance(_as_matrix(R, t), query.timestamp_s, consecutive=False)
        if res.best_frame is not None:
            self._anchor = int(res.best_frame)
        if res.inlier_pairs is not None:
            self._last_rows = np.unique(res.inlier_pairs[:, 1])
        return TrackedFrame(STATUS_RELOCALIZED, "", **base, t_world_cam=res.t_world_cam,
                            position_cov_m2=cov, n_inliers=res.n_inliers,
                            n_local_frames=res.n_local_frames)

    # ------------------------------------------------------------------------- steps

    def _predict(self, timestamp_s: float | None) -> np.ndarray | None:
        """T_cam_world predicted by constant velocity (None without a velocity)."""
        if self._prev is None or self._last is None:
            return None
        V = self._last @ np.linalg.inv(self._prev)  # the last motion, T_last_prev
        s = 1.0
        if (timestamp_s is not None and self._last_s is not None and self._dt_s
                and self._dt_s > 0):
            s = float(np.clip((timestamp_s - self._last_s) / self._dt_s, 0.0,
                              self.config.max_speed_ratio))
        if s != 1.0:
            w = cv2.Rodrigues(V[:3, :3])[0].reshape(3)
            V = _as_matrix(cv2.Rodrigues(w * s)[0], V[:3, 3] * s)
        return V @ self._last

    def _frames_near(self, T_cam_world: np.ndarray) -> np.ndarray:
        t_world_cam = cam_from_world_to_tum(T_cam_world[:3, :3], T_cam_world[:3, 3])
        return localmap.local_frames(self.localizer.data, t_world_cam, self._anchor,
                                     max_frames=self.config.local_map_frames)

    def _search(self, feats: QueryFeatures, R: np.ndarray, t: np.ndarray,
                frames: np.ndarray) -> _Attempt | None:
        """Projection search and robust refinement from the pose (R, t), each window of
        ``search_radii_px`` in turn (``localmap.verify``'s loop, without seed matches)."""
        cfg, loc = self.config, self.localizer
        data, K = loc.data, loc.camera.K
        sigma = data.orb_config.scale_factor ** feats.octave.astype(np.float64)
        chi2 = float(loc.config.pnp_ransac_px) ** 2
        search = self._projection_search(feats, frames)
        first = search  # the first window: the last frame's inlier points (ORB-SLAM's
        if self._last_rows is not None and len(self._last_rows) >= cfg.min_search_matches:
            first = search.subset(np.isin(search.rows, self._last_rows))  # motion model)
        pairs = np.zeros((0, 3), np.int64)
        inl = np.zeros(0, bool)
        ref = None
        for i, radius in enumerate(cfg.search_radii_px):
            found = (first if i == 0 else search).search(R, t, radius_px=radius,
                                                         max_distance=loc.config.max_distance)
            if i == 0 and len(found) < cfg.min_search_matches:  # all points, twice as wide
                found = search.search(R, t, radius_px=2 * radius,
                                      max_distance=loc.config.max_distance)
            pairs = localmap.best_reprojecting(np.concatenate([pairs[inl], found]), feats,
                                               data, K, R, t)
            if len(pairs) < 6:
                return None
            last = i == len(cfg.search_radii_px) - 1
            use = pairs
            if not last and len(pairs) > cfg.coarse_max_matches:
                use = pairs[np.linspace(0, len(pairs) - 1, cfg.coarse_max_matches).astype(int)]
            ref = refine_pose(data.features.points_world[use[:, 1]],
                              feats.undist[use[:, 0]], K, R, t,
                              sigma_px=sigma[use[:, 0]], chi2=chi2, rounds=cfg.refine_rounds,
                              point_cov_world=self._point_cov(use[:, 1]))
            R, t = ref.R_cam_world, ref.t_cam_world
            inl = ref.inliers if use is pairs else np.zeros(len(pairs), bool)
        assert ref is not None
        return _Attempt(ref, pairs, frames, position_cov_m2(ref, loc.config.map_pose_std_m))

    def _projection_search(self, feats: QueryFeatures, frames: np.ndarray) -> ProjectionSearch:
        """A ``ProjectionSearch`` of ``frames`` for this frame's features, combined from the
        map side of each frame (its points, gathered once and kept while it is used)."""
        loc, cache = self.localizer, self._frame_searches
        parts = []
        for f in (int(f) for f in frames):
            part = cache.pop(f, None)
            if part is None:
                part = ProjectionSearch(feats, loc.data, np.array([f]), loc.camera.K,
                                        (loc.camera.width, loc.camera.height),
                                        threads=loc.config.threads)
            cache[f] = part  # (most recently used last)
            parts.append(part)
        while len(cache) > FRAME_CACHE:
            cache.pop(next(iter(cache)))
        return ProjectionSearch.concatenate(parts, feats)

    def _point_cov(self, rows: np.ndarray) -> np.ndarray | None:
        """``Localizer.point_cov`` of map rows, from the covariances of each mapped frame's
        points, computed once per frame and kept for the FRAME_CACHE frames used last."""
        loc, cache, off = self.localizer, self._frame_point_covs, self._offsets
        frame = np.searchsorted(off, rows, side="right") - 1
        out = None
        for f in np.unique(frame).tolist():
            cov = cache.pop(f) if f in cache else loc.point_cov(np.arange(off[f], off[f + 1]))
            cache[f] = cov  # (most recently used last)
            if cov is None:
                return None
            if out is None:
                out = np.empty((len(rows), 3, 3))
            sel = frame == f
            out[sel] = cov[rows[sel] - off[f]]
        while len(cache) > FRAME_CACHE:
            cache.pop(next(iter(cache)))
        return out

    def _accepted(self, att: _Attempt) -> bool:
        return (att.n_inliers >= self.config.min_inliers
                and _std_m(att.cov) <= self.config.max_position_std_m)

    def _covariance_at(self, feats: QueryFeatures, res: Localization, R: np.ndarray,
                       t: np.ndarray) -> np.ndarray | None:
        """The camera-centre covariance of a relocalized pose (``Localization.pose_cov``)."""
        return res.position_cov_m2

    def _most_inliers_frame(self, att: _Attempt) -> int:
        rows = att.pairs[att.refined.inliers, 1]
        owner = np.searchsorted(np.asarray(self.localizer.data.feature_offsets), rows,
                                side="right") - 1
        if len(owner) == 0:
            return self._anchor
        return int(np.bincount(owner).argmax())

    def _advance(self, T: np.ndarray, timestamp_s: float | None, consecutive: bool) -> None:
        if consecutive and self._last is not None:
            self._prev = self._last
            self._dt_s = (timestamp_s - self._last_s if timestamp_s is not None
                          and self._last_s is not None else None)
        else:
            self._prev, self._dt_s = None, None
        self._last, self._last_s = T, timestamp_s

    def _lose(self) -> None:
        anchor = self._anchor
        self.reset()
        self._anchor = anchor
