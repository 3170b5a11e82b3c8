"""The query pipeline: one image in, a ``Localization`` out.

``Localizer.localize`` is a short sequence of stages, each a method with its own
inputs and outputs (timings in ``Localization.timings_ms``):

1. extract   ORB with the map's settings; keypoints undistorted with the query camera.
             With ``threads >= 2`` the fine and coarse pyramid halves are extracted side
             by side and searched in the index as soon as they are: the coarse half by
             the worker that extracted it, the fine half in chunks by both threads.
2. retrieve  top-K candidate map frames by ratio-tested votes (``reloc.retrieval.matching``).
3. match     per candidate, in vote order: its full ratio-tested matches with a 3D point.
4. verify    PnP + RANSAC on the candidate's matches gives a pose hypothesis; with at
             least ``min_hypothesis_inliers`` inliers it is verified against the local
             map (``reloc.localization.localmap``: the 3D points of the mapped views near the
             hypothesis projected into the query, matched, the pose refined), unless it
             lies within 5 cm and 3 degrees of a pose verified before. A pose whose camera
             centre has a 1-sigma (``pose_cov``, the map's own error included) above
             ``max_position_std_m`` is rejected. Of the others, the pose with most
             distinct query keypoints as inliers wins (its candidate is the best view);
             it is accepted with at least ``min_inliers``. A pose with ``stop_inliers``
             ends the loop early.
5. pose      relative rotation to the best view from a homography and from the essential
             matrix (each on the best view's ratio-tested matches, each with its own
             RANSAC); distance to the scene. With ``threads >= 2`` the two-view geometry
             of the first candidate (nearly always the best view) is computed in a
             worker thread during its verification, and used if it is the best view.

"No match" is an answer with a ``reason``: too few features, too few matches,
too few inliers, or (when ``min_match_ratio`` is set) the seed paper's rule that
too small a fraction of the query's keypoints found a match in the best view.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from reloc.core import kernels
from reloc.core.camera import Camera
from reloc.core.geometry import (
    CHI2_3DOF_95,
    DEPTH_NOISE_PER_M,
    RelativePose,
    axis_angle,
    cam_from_world_to_tum,
    essential_pose,
    homography_pose,
    largest_std,
    pose_covariance,
    pose_errors,
    quat_angle_deg,
    relative_rotation,
    reprojection_errors_px,
    rotation_error_deg,
    solve_pnp,
    world_to_camera,
)
from reloc.core.timing import Stopwatch
from reloc.core.workers import background
from reloc.features import orb as features
from reloc.features.orb import OrbConfig, extract
from reloc.io.images import sample_depth_m
from reloc.localization import localmap
from reloc.localization.localmap import LocalMapResult, QueryFeatures
from reloc.mapfile.mapdb import MapData
from reloc.retrieval.matching import Candidate, RetrievalMode, Retriever

logger = logging.getLogger(__name__)

STATUS_LOCALIZED = "localized"
STATUS_NO_MATCH = "no_match"
MAX_TWO_VIEW_POINTS = 200  # correspondences used for the homography and essential matrix
MAX_POSITION_STD_M = 0.05 / math.sqrt(CHI2_3DOF_95)  # (LocalizeConfig.max_position_std_m)


@dataclass(frozen=True)
class LocalizeConfig:
    """Settings of the query pipeline (defaults in the spirit of ORB-SLAM's relocalizer)."""

    top_k: int = 5  # candidate frames verified geometrically
    ratio: float = 0.8  # Lowe ratio: best < ratio * second best Hamming distance
    max_distance: int = 64  # Hamming distance above which a match is never accepted
    mutual: bool = False  # also require the map feature's nearest query descriptor
    knn: int = 8  # neighbours per query descriptor in index retrieval
    min_keypoints: int = 20  # fewer query keypoints -> no match ("too few features")
    min_matches: int = 15  # matches a candidate needs to be verified
    min_hypothesis_inliers: int = 12  # PnP inliers a candidate's pose needs to be verified
    min_inliers: int = 50  # distinct query keypoints, inliers of the final pose, to accept
    stop_inliers: int = 100  # a pose with this many inliers ends the candidate loop
    min_match_ratio: float = 0.0  # seed paper's rule; 0 disables it
    pnp_ransac_px: float = 3.0  # PnP RANSAC / inlier threshold in pixels (pyramid level 0)
    pnp_iterations: int = 300
    homography_ransac_px: float = 3.0
    essential_ransac_px: float = 1.0
    retrieval: str = "index"  # "index" or "exact"
    # farther map points form no hypothesis; no limit: the noise model weighs them instead
    hypothesis_max_depth_m: float = math.inf
    # the map points' depth noise sigma_z = k z^2 (k per metre; 0: pixel noise only), in the
    # refinement's weights and covariance (``reloc.core.geometry.DEPTH_NOISE_PER_M``)
    depth_noise_per_m: float = DEPTH_NOISE_PER_M
    # the map's own pose error (1 sigma, m, each axis), added to the position covariance: a
    # pose is only as good as the map poses it is measured against. Chosen on the
    # development split (fr1_xyz, docs/evaluation.md) so that 95 % ellipsoids hold 94 %.
    map_pose_std_m: float = 0.006
    # acceptance besides min_inliers: the camera centre's 1-sigma (worst axis, map error
    # included) at most this. A pose whose 95 % ellipsoid (sqrt(7.815) sigma, chi-square
    # with 3 dof) reaches past 5 cm cannot claim the protocols' 5 cm: 5 / 2.80 = 1.79 cm.
    max_position_std_m: float = MAX_POSITION_STD_M
    local_map: bool = True  # verify against the mapped views near the pose (else one view)
    local_map_frames: int = 6  # mapped views projected into the query
    search_radii_px: tuple[float, ...] = (10.0, 3.0)  # projection search windows, in turn
    threads: int = 2  # 2: ORB's pyramid levels, and the best view's two-view geometry, in
    # two threads (same results)

    def __post_init__(self) -> None:
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError("ratio must lie in (0, 1]")
        if self.top_k < 1 or self.min_inliers < 4 or self.min_matches < 4:
            raise ValueError("top_k >= 1, min_matches >= 4 and min_inliers >= 4 are required")
        if not self.hypothesis_max_depth_m > 0:
            raise ValueError("hypothesis_max_depth_m must be > 0 (inf for no limit)")
        if (self.depth_noise_per_m < 0 or self.map_pose_std_m < 0
                or not self.max_position_std_m > 0):
            raise ValueError("depth_noise_per_m >= 0, map_pose_std_m >= 0 and "
                             "max_position_std_m > 0 are required")
        if self.min_hypothesis_inliers < 4:
            raise ValueError("min_hypothesis_inliers must be >= 4")
        if not 0.0 <= self.min_match_ratio <= 1.0:
            raise ValueError("min_match_ratio must lie in [0, 1]")
        if self.local_map_frames < 1 or not self.search_radii_px or \
                min(self.search_radii_px) <= 0:
            raise ValueError("local_map_frames >= 1 and positive search radii are required")
        if self.threads < 1:
            raise ValueError("threads must be >= 1")
        RetrievalMode(self.retrieval)


@dataclass
class QueryInput:
    """One query: the image (uint8 gray) and what else is known about it."""

    image: np.ndarray
    name: str = ""
    timestamp_s: float | None = None
    depth_raw: np.ndarray | None = None  # uint16 depth image registered to the raw image
    gt_t_world_cam: np.ndarray | None = None  # (7,) when the true pose is known


@dataclass
class Localization:
    """The answer for one query image. Poses are TUM-ordered ``t_world_cam`` (7,)."""

    status: str
    reason: str
    image: str = ""
    timestamp_s: float | None = None
    best_frame: int | None = None  # mapped-frame number
    best_frame_info: dict[str, Any] | None = None
    n_keypoints: int = 0
    n_matches: int = 0  # ratio-tested matches of the best view
    n_inliers: int = 0  # distinct query keypoints, inliers of the final pose: decides acceptance
    n_inliers_best_view: int = 0  # PnP inliers of the hypothesis among the best view's matches
    match_ratio: float = 0.0  # n_matches / n_keypoints
    n_candidates: int = 0  # candidate views retrieved
    n_verified: int = 0  # candidates whose matches were checked geometrically
    n_local_frames: int = 0  # mapped views whose points the final pose was verified on
    accepted_by: str = ""  # "local_map" or "best_view": which inlier count decided
    t_world_cam: np.ndarray | None = None
    reproj_rmse_px: float | None = None
    # (6, 6) covariance of the camera-to-world pose, order (x, y, z, rx, ry, rz): the camera
    # centre in the world frame (m), then a rotation vector about the world axes (rad); the
    # map's pose error (``LocalizeConfig.map_pose_std_m``) included
    pose_cov: np.ndarray | None = None
    # acceptance figures of the final pose (``Localizer.acceptance``)
    checks: dict[str, float] | None = None

    @property
    def position_cov_m2(self) -> np.ndarray | None:
        """(3, 3) covariance of the camera centre in the world frame, m^2."""
        return None if self.pose_cov is None else self.pose_cov[:3, :3]

    @property
    def position_std_m(self) -> float | None:
        """1-sigma uncertainty of the camera centre along its worst axis, m."""
        return None if self.pose_cov is None else largest_std(self.pose_cov[:3, :3])

    @property
    def rotation_std_deg(self) -> float | None:
        """1-sigma uncertainty of the rotation about its worst axis, degrees."""
        return (None if self.pose_cov is None
                else math.degrees(largest_std(self.pose_cov[3:, 3:])))
    homography: RelativePose | None = None
    essential: RelativePose | None = None
    pnp_relative_R: np.ndarray | None = None  # R_q_m from the PnP pose and the map pose
    distance_m: float | None = None
    distance_source: str = ""
    distance_centre_m: float | None = None
    gt: dict[str, float] | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    # for drawing: query keypoints (N,2) raw px and inlier (query_idx, map_row) pairs
    query_keypoints_px: np.ndarray | None = None
    inlier_pairs: np.ndarray | None = None
    inlier_points_world: np.ndarray | None = None  # (P, 3) float32 map points of inlier_pairs
    shard: str | None = None  # the map set's shard of the best view (None: a single map)

    @property
    def localized(self) -> bool:
        return self.status == STATUS_LOCALIZED

    def to_dict(self) -> dict[str, Any]:
        """The JSON schema documented in docs/cli.md ("JSON output")."""

        def rel(rp: RelativePose | None, with_h: bool) -> dict[str, Any] | None:
            if rp is None:
                return None
            axis, angle = axis_angle(rp.R_q_m)
            d: dict[str, Any] = {
                "rotation_deg": angle, "axis": axis.tolist(), "quat_xyzw": rp.quat_xyzw.tolist(),
                "translation_dir": rp.translation_dir.tolist(), "n_inliers": rp.n_inliers,
                "degenerate": rp.degenerate,
            }
            if with_h and rp.H is not None:
                d["H"] = rp.H.tolist()
            return d

        disagree = None
        if self.homography is not None and self.essential is not None:
            disagree = rotation_error_deg(self.homography.R_q_m, self.essential.R_q_m)
        pose = None
        if self.t_world_cam is not None:
            pose = {
                "t_world_cam": self.t_world_cam[:3].tolist(),
                "quat_world_cam_xyzw": self.t_world_cam[3:].tolist(),
                "reproj_rmse_px": self.reproj_rmse_px,
                "position_std_m": self.position_std_m,
                "rotation_std_deg": self.rotation_std_deg,
                "position_cov_m2": _finite_list(self.position_cov_m2),
                "pose_cov": _finite_list(self.pose_cov),
                "relative_rotation_deg": (None if self.pnp_relative_R is None else
                                          axis_angle(self.pnp_relative_R)[1]),
            }
        return {
            "status": self.status,
            "reason": self.reason,
            "image": self.image,
            "timestamp": self.timestamp_s,
            "best_frame": self.best_frame_info,
            "n_keypoints": self.n_keypoints,
            "n_matches": self.n_matches,
            "n_inliers": self.n_inliers,
            "n_inliers_best_view": self.n_inliers_best_view,
            "match_ratio": self.match_ratio,
            "n_candidates": self.n_candidates,
            "n_verified": self.n_verified,
            "n_local_frames": self.n_local_frames,
            "accepted_by": self.accepted_by or None,
            "checks": self.checks,
            "homography": rel(self.homography, True),
            "essential": rel(self.essential, False),
            "homography_vs_essential_deg": disagree,
            "pose": pose,
            "distance_m": self.distance_m,
            "distance_source": self.distance_source or None,
            "distance_centre_m": self.distance_centre_m,
            "gt": self.gt,
            "timings_ms": self.timings_ms,
        }

    def to_json(self) -> str:
        """``to_dict`` as one line of JSON (``dumps_localization``)."""
        return dumps_localization(self.to_dict())


def _finite_list(a: np.ndarray | None) -> list | None:
    """An array as nested lists, None when it is missing or not finite."""
    if a is None or not np.isfinite(a).all():
        return None
    return np.asarray(a, np.float64).tolist()


def _json_value(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def dumps_localization(d: dict[str, Any]) -> str:
    """One line of JSON for a ``Localization.to_dict()``: what ``reloc query --json``
    prints and what ``reloc serve`` answers, so the two are the same bytes (numpy values
    as plain numbers and lists)."""
    return json.dumps(d, default=_json_value)


@dataclass
class _Verified:
    """One candidate view after geometric verification."""

    cand: Candidate  # with all its ratio-tested matches
    hypothesis_inliers: int
    result: LocalMapResult
    owner: Localizer  # whose map the candidate is a frame of
    checks: dict[str, float] = field(default_factory=dict)  # ``Localizer.acceptance``



class Localizer:
    """Holds a map (and its retrieval index) and localizes query images against it."""

    def __init__(self, data: MapData, config: LocalizeConfig | None = None,
                 camera: Camera | None = None, *, retrieval: bool = True):
        """retrieval False: no index is loaded (a client that extracts features and
        leaves retrieval to the Dask workers holding the map, ``reloc.distributed.cluster``)."""
        self.data = data
        self.config = config or LocalizeConfig()
        self.camera = camera or data.camera
        self.retriever = Retriever(data, self.config.retrieval) if retrieval else None
        self.shard: str | None = None  # the map's name in a ``reloc.localization.mapset.MapSet``
        self.kernels = kernels.load()  # compiled now (if used), not in the first query

    def with_config(self, config: LocalizeConfig) -> Localizer:
        """A Localizer with other settings sharing this one's map and retrieval index
        (cheap: for settings chosen per query). The retrieval mode must be the same."""
        if config.retrieval != self.config.retrieval:
            raise ValueError("with_config cannot change the retrieval mode (it needs "
                             "another index)")
        other = copy.copy(self)
        other.config = config
        return other

    def for_parallel_queries(self, jobs: int) -> Localizer:
        """This Localizer, or with ``jobs > 1`` queries running side by side, one that
        uses one thread per query (``LocalizeConfig.threads``; the same answers)."""
        if jobs <= 1 or self.config.threads == 1:
            return self
        return self.with_config(dataclasses.replace(self.config, threads=1))

    def frame_info(self, f: int) -> dict[str, Any]:
        fr = self.data.frames
        info = {"index": int(fr.index[f]), "timestamp": float(fr.timestamp_s[f]),
                "rgb": fr.rgb[f], "map_frame": int(f),
                "recording": self.data.recordings[int(fr.recording[f])].name}
        if self.shard is not None:
            info["shard"] = self.shard
        return info

    # ------------------------------------------------------------------ the pipeline

    def localize(self, query: QueryInput) -> Localization:
        watch = Stopwatch()
        feats, votes = self.extract_overlapped(query.image)
        watch.lap("extract")
        if self.config.threads >= 2 and self.config.local_map and len(feats):
            # the verification's look-up table, built while retrieve and match run
            background(getattr, feats, "band_table")
        cands = (self.retrieve(feats, votes) if len(feats) >= self.config.min_keypoints
                 else [])
        watch.lap("retrieve")
        return self.conclude(query, feats, [(self, c) for c in cands], watch)

    def conclude(self, query: QueryInput, feats: QueryFeatures,
                 owned: list[tuple[Localizer, Candidate]], watch: Stopwatch) -> Localization:
        """Stages 3-5 on retrieved candidates, best first, each with the Localizer that
        owns its map (``self`` for its own; the shards of a ``mapset.MapSet``, which
        share ``self``'s config and camera). The best view's owner answers."""
        cfg = self.config
        n_kp = len(feats)
        if n_kp < cfg.min_keypoints:
            return self._answer(query, watch, STATUS_NO_MATCH,
                                f"too few features ({n_kp} < {cfg.min_keypoints})",
                                n_keypoints=n_kp)
        base: dict[str, Any] = {"n_keypoints": n_kp, "n_candidates": len(owned),
                                "query_keypoints_px": feats.keypoints[:, :2]}
        if not owned:
            return self._answer(query, watch, STATUS_NO_MATCH,
                                "too few matches (no map frame shares a feature)", **base)
        two_view: dict[tuple[int, int], Future] = {}
        verified, reason = self.verify_candidates(feats, owned, watch, two_view)
        base["n_verified"] = len(verified)
        if not verified or verified[-1].result.n_inliers < cfg.min_inliers:
            if verified:  # the one with most inliers is last
                best = verified[-1]
                base.update(best.owner._best_view_fields(best, n_kp),
                            n_local_frames=best.result.n_frames,
                            pose_cov=best.owner.pose_cov(best.result), checks=best.checks)
                reason = (f"too few inliers (best view {best.result.n_inliers} < "
                          f"{cfg.min_inliers})")
                return best.owner._answer(query, watch, STATUS_NO_MATCH, reason, **base)
            return self._answer(query, watch, STATUS_NO_MATCH, reason or "too few matches",
                                **base)
        best = verified[-1]
        return best.owner._pose_answer(query, feats, best, base, watch,
                                       two_view.get((id(best.owner), best.cand.frame)))

    def _pose_answer(self, query: QueryInput, feats: QueryFeatures, best: _Verified,
                     base: dict[str, Any], watch: Stopwatch, ahead: Future | None
                     ) -> Localization:
        """Stage 5 for the accepted best view (of this Localizer's map)."""
        n_kp = len(feats)
        t_world_cam = cam_from_world_to_tum(best.result.R_cam_world, best.result.t_cam_world)
        watch.lap("verify")
        hom, ess = ahead.result() if ahead is not None else self.relative_pose(feats, best.cand)
        inlier_pairs = best.result.inlier_pairs
        distance, source, centre = self.distance(query, feats, inlier_pairs, t_world_cam)
        watch.lap("pose")
        return self._answer(
            query, watch, STATUS_LOCALIZED, "", **base, **self._best_view_fields(best, n_kp),
            n_local_frames=best.result.n_frames,
            accepted_by="local_map" if self.config.local_map else "best_view",
            t_world_cam=t_world_cam,
            reproj_rmse_px=self._rmse(best.result, feats),
            pose_cov=self.pose_cov(best.result), checks=best.checks,
            homography=hom, essential=ess,
            pnp_relative_R=relative_rotation(self.data.frames.t_world_cam[best.cand.frame],
                                             t_world_cam),
            distance_m=distance, distance_source=source, distance_centre_m=centre,
            inlier_pairs=inlier_pairs,
            inlier_points_world=np.asarray(
                self.data.features.points_world[inlier_pairs[:, 1]], np.float32),
        )

    # -------------------------------------------------------------------- the stages

    def extract(self, image: np.ndarray, orb: OrbConfig | None = None) -> QueryFeatures:
        """ORB keypoints and descriptors with the map's settings (or ``orb``: e.g. another
        detector with the same pyramid and descriptors), undistorted."""
        keypoints, desc = extract(image, orb or self.data.orb_config,
                                  threads=self.config.threads)
        return self._features(keypoints, desc)

    def extract_overlapped(self, image: np.ndarray) -> tuple[QueryFeatures, np.ndarray | None]:
        """``extract``; with ``threads >= 2``, index retrieval and the ``grid`` detector,
        the features are searched in the index (one faiss thread per call) and their
        votes counted as soon as they are extracted (``features.extract_overlapped``:
        the coarse levels by the worker that extracts them, the fine levels in chunks by
        this thread and, once it is free, the worker). Returns the features and the
        votes of every map frame (for ``retrieve``), or None when they are not counted
        yet. (A descriptor's votes depend on its own k-NN list only: the chunks' votes
        add up to those of one search of all rows.)"""
        cfg, orb = self.config, self.data.orb_config
        if (cfg.threads < 2 or self.retriever is None
                or self.retriever.mode is not RetrievalMode.INDEX
                or orb.detector != "grid" or features.FINE_LEVELS >= orb.n_levels):
            return self.extract(image), None
        retriever = self.retriever
        keypoints, desc, _, parts = features.extract_overlapped(
            image, orb, lambda d: retriever.votes(retriever.search(d, cfg.knn, threads=1),
                                                  ratio=cfg.ratio,
                                                  max_distance=cfg.max_distance))
        return self._features(keypoints, desc), (np.sum(parts, axis=0) if parts else None)

    def _features(self, keypoints: np.ndarray, desc: np.ndarray) -> QueryFeatures:
        undist = (self.camera.undistort_points(keypoints[:, :2]) if len(keypoints)
                  else np.zeros((0, 2)))
        return QueryFeatures(keypoints, undist, desc)

    def retrieve(self, feats: QueryFeatures, votes: np.ndarray | None = None
                 ) -> list[Candidate]:
        """The top-K candidate views, most votes first. ``votes``: the votes of every map
        frame, when counted already (``extract_overlapped``)."""
        cfg = self.config
        assert self.retriever is not None, "a Localizer without retrieval"
        return self.retriever.rank(feats.descriptors, top_k=cfg.top_k, ratio=cfg.ratio,
                                   max_distance=cfg.max_distance, knn=cfg.knn,
                                   mutual=cfg.mutual, votes=votes)

    def match(self, feats: QueryFeatures, cand: Candidate) -> Candidate:
        """A candidate with its full ratio-tested matches (all its descriptors)."""
        cfg = self.config
        assert self.retriever is not None, "a Localizer without retrieval"
        return self.retriever.match(feats.descriptors, cand, ratio=cfg.ratio,
                                    max_distance=cfg.max_distance, mutual=cfg.mutual)

    def verify_candidates(self, feats: QueryFeatures,
                          owned: list[tuple[Localizer, Candidate]], watch: Stopwatch,
                          two_view: dict[tuple[int, int], Future] | None = None
                          ) -> tuple[list[_Verified], str | None]:
        """Match and verify the candidates in vote order, each by its owner (see the module
        docstring). Returns the verified ones, the one with most inliers last, and, when
        none could be verified, why. With ``threads >= 2``, the first candidate's
        ``relative_pose`` starts in a worker thread; its future is put into ``two_view``
        by (id of the owner, frame)."""
        cfg = self.config
        out: list[_Verified] = []
        most_matches = 0
        reason = None
        for i, (owner, cand) in enumerate(owned):
            m = owner.match(feats, cand)
            watch.lap("match")
            if i == 0 and two_view is not None and cfg.threads >= 2 and m.n_matches:
                two_view[(id(owner), m.frame)] = background(owner.relative_pose, feats, m)
            if cfg.min_match_ratio > 0 and m.n_matches / len(feats) < cfg.min_match_ratio:
                reason = (f"match ratio {m.n_matches / len(feats):.2f} below "
                          f"{cfg.min_match_ratio:.2f}")
                continue
            near = owner.hypothesis_matches(m)
            most_matches = max(most_matches, near.n_matches)
            if near.n_matches < cfg.min_matches:
                continue
            # poses of other shards are not compared: their world frames may differ
            v = owner.verify(feats, m, near,
                             known=[o.result for o in out if o.owner is owner])
            watch.lap("verify")
            if v is None:
                reason = reason or "too few inliers (no candidate gave a PnP pose)"
                continue
            v.checks = owner.acceptance(feats, v)
            failed = owner.failed_check(v.checks)
            if failed and v.result.n_inliers >= cfg.min_inliers:
                reason = reason or f"pose rejected ({failed})"
                continue
            out.append(v)
            if v.result.n_inliers >= max(cfg.stop_inliers, cfg.min_inliers):
                break
        out.sort(key=lambda v: v.result.n_inliers)  # the best last (stable: first of equals)
        if not out and reason is None:
            reason = (f"too few matches with a 3D point (best view {most_matches} < "
                      f"{cfg.min_matches})")
        return out, reason

    def hypothesis_matches(self, cand: Candidate) -> Candidate:
        """The candidate's matches that may form a pose hypothesis: those with a 3D point
        measured within ``hypothesis_max_depth_m`` (farther depth is too noisy)."""
        # (looked up per candidate: a map-wide mask would read every point at load); the
        # depth along the candidate camera's optical axis
        X = np.asarray(self.data.features.points_world[cand.map_rows], np.float64)
        pose = np.asarray(self.data.frames.t_world_cam[cand.frame], np.float64)
        with np.errstate(invalid="ignore"):
            depth = (X - pose[:3]) @ localmap.optical_axes(pose[None])[0]
            return cand.subset(depth <= self.config.hypothesis_max_depth_m)  # NaN is False

    def verify(self, feats: QueryFeatures, cand: Candidate, near: Candidate,
               known: list[LocalMapResult] = ()) -> _Verified | None:
        """PnP hypothesis from a candidate's ``hypothesis_matches`` (``near``), then
        (``local_map``) the check against the mapped views near it. None without a
        hypothesis, or when the hypothesis lies within 5 cm and 3 degrees of a ``known``
        verified pose."""
        cfg = self.config
        K = self.camera.K
        X = self.data.features.points_world[near.map_rows]
        hyp = solve_pnp(X, feats.undist[near.query_idx], K, ransac_px=cfg.pnp_ransac_px,
                        iterations=cfg.pnp_iterations)
        if hyp is None or hyp.n_inliers < min(cfg.min_hypothesis_inliers, cfg.min_inliers):
            return None
        for k in known:
            te, re = pose_errors(hyp.t_world_cam,
                                 cam_from_world_to_tum(k.R_cam_world, k.t_cam_world))
            if te < 0.05 and re < 3.0:
                return None
        seed = np.stack([near.query_idx[hyp.inliers], near.map_rows[hyp.inliers],
                         near.distances[hyp.inliers]], axis=1)
        if not cfg.local_map:
            rows, qi = near.map_rows[hyp.inliers], near.query_idx[hyp.inliers]
            cov = pose_covariance(
                X[hyp.inliers], feats.undist[qi], K, hyp.R_cam_world, hyp.t_cam_world,
                sigma_px=self.data.orb_config.scale_factor ** feats.octave[qi].astype(float),
                point_cov_world=self.point_cov(rows))
            inl = np.ones(len(seed), bool)
            res = LocalMapResult(hyp.R_cam_world, hyp.t_cam_world, seed[:, :2], inl, 1, cov)
            return _Verified(cand, hyp.n_inliers, res, self)
        frames = localmap.local_frames(self.data, hyp.t_world_cam, cand.frame,
                                       max_frames=cfg.local_map_frames)
        res = localmap.verify(feats, self.data, frames, seed, hyp.R_cam_world, hyp.t_cam_world,
                              K, (self.camera.width, self.camera.height),
                              radii_px=cfg.search_radii_px, max_distance=cfg.max_distance,
                              inlier_px=cfg.pnp_ransac_px, threads=cfg.threads,
                              depth_noise_per_m=cfg.depth_noise_per_m or None)
        return _Verified(cand, hyp.n_inliers, res, self)

    def point_cov(self, rows: np.ndarray) -> np.ndarray | None:
        """The noise model's covariance of map points ``rows`` (None when it is off)."""
        if not self.config.depth_noise_per_m:
            return None
        return localmap.map_point_cov(self.data, rows, self.config.depth_noise_per_m)

    def pose_cov(self, res: LocalMapResult) -> np.ndarray:
        """(6, 6) camera-to-world covariance of a verified pose (``Localization.pose_cov``):
        the refinement's, plus the map's own pose error ``map_pose_std_m`` on the position."""
        cov = res.pose_cov.copy()
        cov[:3, :3] += np.eye(3) * self.config.map_pose_std_m ** 2
        return cov

    def acceptance(self, feats: QueryFeatures, v: _Verified) -> dict[str, float]:
        """The figures of a verified pose that acceptance reads (``failed_check``) or
        reports: ``position_std_m`` (``pose_cov``) and ``inlier_cells`` (cells of an
        8 x 6 grid over the image that hold an inlier: how widely the evidence spreads)."""
        res = v.result
        pts = feats.keypoints[res.inlier_pairs[:, 0], :2]
        w, h = self.camera.width, self.camera.height
        cells = (np.clip((pts[:, 0] * 8 / w).astype(np.int64), 0, 7) * 6
                 + np.clip((pts[:, 1] * 6 / h).astype(np.int64), 0, 5))
        return {"position_std_m": largest_std(self.pose_cov(res)[:3, :3]),
                "inlier_cells": float(len(np.unique(cells)))}

    def failed_check(self, checks: dict[str, float]) -> str:
        """The acceptance check (besides ``min_inliers``) that ``checks`` fail, as a
        phrase; "" when they pass."""
        limit = self.config.max_position_std_m
        if not checks["position_std_m"] <= limit:
            return (f"position std {checks['position_std_m'] * 100:.1f} cm > "
                    f"{limit * 100:.1f} cm")
        return ""

    def relative_pose(self, feats: QueryFeatures, cand: Candidate
                      ) -> tuple[RelativePose | None, RelativePose | None]:
        """Homography and essential matrix from the best view's ratio-tested matches
        (at most ``MAX_TWO_VIEW_POINTS``), each fitted with its own RANSAC."""
        cfg = self.config
        m = cand
        sel = np.arange(m.n_matches)
        if len(sel) > MAX_TWO_VIEW_POINTS:
            sel = np.linspace(0, len(sel) - 1, MAX_TWO_VIEW_POINTS).astype(int)
        pm = self.data.features.keypoints_undist[m.map_rows[sel]].astype(np.float64)
        pq = feats.undist[m.query_idx[sel]]
        K_m, K_q = self.data.frame_camera(cand.frame).K, self.camera.K
        hom = homography_pose(pm, pq, K_m, K_q, ransac_px=cfg.homography_ransac_px)
        ess = essential_pose(pm, pq, K_m, K_q, ransac_px=cfg.essential_ransac_px)
        return hom, ess

    def distance(self, query: QueryInput, feats: QueryFeatures, inlier_pairs: np.ndarray,
                 t_world_cam: np.ndarray) -> tuple[float | None, str, float | None]:
        """Median distance to the scene: query depth at the inlier keypoints, else the
        depth of the inlier map points seen from the estimated pose."""
        cam = self.camera
        if query.depth_raw is not None:
            d = sample_depth_m(query.depth_raw, feats.keypoints[inlier_pairs[:, 0], :2],
                               cam.depth_scale, max_rel_spread=np.inf)
            d = d[np.isfinite(d)]
            h, w = query.depth_raw.shape
            centre_raw = query.depth_raw[h // 2 - 2:h // 2 + 3, w // 2 - 2:w // 2 + 3]
            centre_vals = centre_raw[centre_raw > 0]
            centre = (float(np.median(centre_vals)) / cam.depth_scale
                      if len(centre_vals) else None)
            if len(d):
                return float(np.median(d)), "query_depth", centre
            return None, "", centre
        z = inlier_depths_m(self.data, inlier_pairs, t_world_cam)
        z = z[np.isfinite(z) & (z > 0)]
        return (float(np.median(z)) if len(z) else None), "map_points", None

    # ----------------------------------------------------------------------- helpers

    def _best_view_fields(self, v: _Verified, n_kp: int) -> dict[str, Any]:
        return {"best_frame": v.cand.frame, "best_frame_info": self.frame_info(v.cand.frame),
                "n_matches": v.cand.n_matches, "match_ratio": v.cand.n_matches / n_kp,
                "n_inliers_best_view": v.hypothesis_inliers, "n_inliers": v.result.n_inliers}

    def _rmse(self, res: LocalMapResult, feats: QueryFeatures) -> float | None:
        """Reprojection RMSE (px) of the final pose over its inliers."""
        pairs = res.inlier_pairs
        if len(pairs) == 0:
            return None
        err = reprojection_errors_px(self.data.features.points_world[pairs[:, 1]],
                                     feats.undist[pairs[:, 0]], self.camera.K,
                                     res.R_cam_world, res.t_cam_world)
        return float(np.sqrt(np.mean(err ** 2)))

    def _answer(self, query: QueryInput, watch: Stopwatch, status: str, reason: str,
                **kw: Any) -> Localization:
        res = Localization(status=status, reason=reason, image=query.name,
                           timestamp_s=query.timestamp_s, timings_ms=watch.timings(),
                           shard=self.shard if "best_frame" in kw else None, **kw)
        if query.gt_t_world_cam is not None and res.best_frame is not None:
            res.gt = self._gt_block(res, query.gt_t_world_cam)
        return res

    def _gt_block(self, res: Localization, gt: np.ndarray) -> dict[str, float]:
        assert res.best_frame is not None
        map_pose = self.data.frames.t_world_cam[res.best_frame]
        out: dict[str, float] = {
            "theta_deg": quat_angle_deg(gt[3:7], map_pose[3:7]),
            "view_distance_m": float(np.linalg.norm(gt[:3] - map_pose[:3])),
        }
        if res.t_world_cam is not None:
            te, re = pose_errors(res.t_world_cam, gt)
            out["trans_err_m"], out["rot_err_deg"] = te, re
            R_gt = relative_rotation(map_pose, gt)
            if res.homography is not None:
                out["homography_rot_err_deg"] = rotation_error_deg(res.homography.R_q_m, R_gt)
            if res.essential is not None:
                out["essential_rot_err_deg"] = rotation_error_deg(res.essential.R_q_m, R_gt)
        return out


def inlier_depths_m(data: MapData, inlier_pairs: np.ndarray, t_world_cam: np.ndarray
                    ) -> np.ndarray:
    """Depth (N,) of the inlier map points ``inlier_pairs[:, 1]`` in the frame of the camera
    at ``t_world_cam``, metres. Their median is ``Localization.distance_m`` of a query
    localized without depth."""
    X = data.features.points_world[np.asarray(inlier_pairs)[:, 1]]
    return world_to_camera(X, t_world_cam)[:, 2]


def load_localizer(map_path: str | Path, config: LocalizeConfig | None = None,
                   camera: Camera | None = None) -> Localizer:
    """A ``Localizer`` for the map file ``map_path`` (read once, memory-mapped).

    config: pipeline settings (default ``LocalizeConfig()``); camera: the query camera
    when it differs from the map's. Raises ``reloc.MapError`` for a map that cannot be
    used."""
    from reloc.mapfile.mapdb import read_map

    config = config or LocalizeConfig()
    data = read_map(map_path, load_index=config.retrieval == "index")
    if config.retrieval == "index" and (data.index_blob is not None
                                        or data.index_arrays is not None):
        from reloc.core.errors import MapError
        from reloc.retrieval.index_kinds import INDEX_KINDS, canonical_index_kind

        if canonical_index_kind(data.index_kind) not in INDEX_KINDS:
            raise MapError(f"the map's retrieval index is of unknown kind {data.index_kind!r} "
                           f"(known: {', '.join(INDEX_KINDS)})", where=map_path,
                           hint="query with --retrieval exact, or rebuild the map")
    return Localizer(data, config, camera)

