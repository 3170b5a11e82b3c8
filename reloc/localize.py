"""The query pipeline: one image in, a ``Localization`` out.

Steps (timings in ``Localization.timings_ms``):

1. extract   ORB with the map's settings; keypoints undistorted with the query camera.
2. retrieve  top-K candidate map frames by ratio-tested descriptor votes (``reloc.matching``).
3. match     per candidate, the ratio-tested (optionally mutual) matches with a valid 3D point.
4. verify    per candidate with >= ``min_matches`` matches: PnP + RANSAC on the map's world
             points, LM refinement on the inliers. The best view has the most inliers.
5. pose      the accepted pose is refined once more on the matches of all candidates
             that agree with it; homography and essential-matrix relative rotations to
             the best view; distance to the scene.

"No match" is an answer with a ``reason``: too few features, too few matches,
too few inliers, or (when ``min_match_ratio`` is set) the seed paper's rule that
too small a fraction of the query's keypoints found a match in the best view.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from reloc.camera import Camera
from reloc.features import extract
from reloc.geometry import (
    PnPResult,
    RelativePose,
    axis_angle,
    essential_pose,
    homography_pose,
    pose_errors,
    quat_angle_deg,
    relative_rotation,
    reprojection_errors_px,
    rotation_error_deg,
    solve_pnp,
)
from reloc.images import sample_depth_m
from reloc.mapdb import MapData
from reloc.matching import Candidate, RetrievalMode, Retriever

logger = logging.getLogger(__name__)

STATUS_LOCALIZED = "localized"
STATUS_NO_MATCH = "no_match"
MAX_TWO_VIEW_POINTS = 300  # correspondences used for the homography and essential matrix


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
    min_inliers: int = 50  # PnP inliers (after refinement) to accept a pose
    min_match_ratio: float = 0.0  # seed paper's rule; 0 disables it
    pnp_ransac_px: float = 3.0  # PnP RANSAC / inlier threshold in pixels
    pnp_iterations: int = 300
    homography_ransac_px: float = 3.0
    essential_ransac_px: float = 1.0
    retrieval: str = "index"  # "index" or "exact"
    pool_candidates: bool = True  # final refinement on all agreeing candidates' matches

    def __post_init__(self) -> None:
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError("ratio must lie in (0, 1]")
        if self.top_k < 1 or self.min_inliers < 4 or self.min_matches < 4:
            raise ValueError("top_k >= 1, min_matches >= 4 and min_inliers >= 4 are required")
        if not 0.0 <= self.min_match_ratio <= 1.0:
            raise ValueError("min_match_ratio must lie in [0, 1]")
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
    n_matches: int = 0
    n_inliers: int = 0  # of the final pose, over the matches of all agreeing candidates
    n_inliers_best_view: int = 0  # PnP inliers among the best view's matches alone
    match_ratio: float = 0.0
    n_candidates: int = 0
    t_world_cam: np.ndarray | None = None
    reproj_rmse_px: float | None = None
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

    @property
    def localized(self) -> bool:
        return self.status == STATUS_LOCALIZED

    def to_dict(self) -> dict[str, Any]:
        """The JSON schema documented in README (section "JSON output")."""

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


class Localizer:
    """Holds a map (and its retrieval index) and localizes query images against it."""

    def __init__(self, data: MapData, config: LocalizeConfig | None = None,
                 camera: Camera | None = None):
        self.data = data
        self.config = config or LocalizeConfig()
        self.camera = camera or data.camera
        self.retriever = Retriever(data, self.config.retrieval)

    def frame_info(self, f: int) -> dict[str, Any]:
        fr = self.data.frames
        return {"index": int(fr.index[f]), "timestamp": float(fr.timestamp_s[f]),
                "rgb": fr.rgb[f], "map_frame": int(f)}

    def localize(self, query: QueryInput) -> Localization:
        cfg = self.config
        cam = self.camera
        t0 = time.perf_counter()
        timings: dict[str, float] = {}

        def lap(name: str, since: float) -> float:
            now = time.perf_counter()
            timings[name] = (now - since) * 1e3
            return now

        def answer(status: str, reason: str, **kw: Any) -> Localization:
            timings["total"] = (time.perf_counter() - t0) * 1e3
            for k in ("extract", "retrieve", "match", "verify", "pose"):
                timings.setdefault(k, 0.0)
            res = Localization(status=status, reason=reason, image=query.name,
                               timestamp_s=query.timestamp_s, timings_ms=timings, **kw)
            if query.gt_t_world_cam is not None and res.best_frame is not None:
                res.gt = self._gt_block(res, query.gt_t_world_cam)
            return res

        keypoints, desc = extract(query.image, self.data.orb_config)
        n_kp = len(keypoints)
        undist = cam.undistort_points(keypoints[:, :2]) if n_kp else np.zeros((0, 2))
        t = lap("extract", t0)
        if n_kp < cfg.min_keypoints:
            return answer(STATUS_NO_MATCH, f"too few features ({n_kp} < {cfg.min_keypoints})",
                          n_keypoints=n_kp)

        cands = self.retriever.candidates(desc, top_k=cfg.top_k, ratio=cfg.ratio,
                                          max_distance=cfg.max_distance, knn=cfg.knn,
                                          mutual=cfg.mutual)
        t = lap("retrieve", t)
        if not cands:
            return answer(STATUS_NO_MATCH, "too few matches (no map frame shares a feature)",
                          n_keypoints=n_kp)
        match_ratio = cands[0].votes / n_kp
        # keep the matches that have a 3D point
        usable = []
        for c in cands:
            # (looked up per candidate: a map-wide mask would read every point at load)
            ok = np.isfinite(self.data.features.points_world[c.map_rows]).all(axis=1)
            usable.append(Candidate(c.frame, c.query_idx[ok], c.map_rows[ok], c.distances[ok]))
        t = lap("match", t)
        base = {"n_keypoints": n_kp, "match_ratio": match_ratio, "n_candidates": len(cands),
                "query_keypoints_px": keypoints[:, :2]}
        if cfg.min_match_ratio > 0 and match_ratio < cfg.min_match_ratio:
            return answer(STATUS_NO_MATCH,
                          f"match ratio {match_ratio:.2f} below {cfg.min_match_ratio:.2f}",
                          best_frame=cands[0].frame, best_frame_info=self.frame_info(
                              cands[0].frame), n_matches=cands[0].votes, **base)

        K = cam.K
        pts_world = self.data.features.points_world
        best: tuple[Candidate, PnPResult] | None = None
        most_matches = max(c.votes for c in usable)
        # candidates come sorted by votes; inliers <= matches, so once a candidate has
        # fewer matches than the best inlier count it cannot win and the rest are skipped
        for c in sorted(usable, key=lambda c: -c.votes):
            if c.votes < cfg.min_matches or (best is not None and c.votes <= best[1].n_inliers):
                break
            res = solve_pnp(pts_world[c.map_rows], undist[c.query_idx], K,
                            ransac_px=cfg.pnp_ransac_px, iterations=cfg.pnp_iterations)
            if res is not None and (best is None or res.n_inliers > best[1].n_inliers):
                best = (c, res)
        t = lap("verify", t)
        if best is None:
            if most_matches < cfg.min_matches:
                reason = f"too few matches (best view {most_matches} < {cfg.min_matches})"
            else:
                reason = "too few inliers (no candidate gave a PnP pose)"
            return answer(STATUS_NO_MATCH, reason, n_matches=most_matches, **base)
        cand, pnp = best
        info = self.frame_info(cand.frame)
        if pnp.n_inliers < cfg.min_inliers:
            return answer(STATUS_NO_MATCH,
                          f"too few inliers (best view {pnp.n_inliers} < {cfg.min_inliers})",
                          best_frame=cand.frame, best_frame_info=info, n_matches=cand.votes,
                          n_inliers=pnp.n_inliers, n_inliers_best_view=pnp.n_inliers, **base)

        if cfg.pool_candidates and len(usable) > 1:
            pnp = self._pooled_refine(usable, pnp, undist, K) or pnp
        t_world_cam = pnp.t_world_cam
        # two-view relative pose to the best view (the paper's homography, and E), on the
        # best view's PnP inliers (verified matches), at most MAX_TWO_VIEW_POINTS of them
        feats = self.data.features
        best_inl = best[1].inliers
        if len(best_inl) > MAX_TWO_VIEW_POINTS:
            best_inl = best_inl[np.linspace(0, len(best_inl) - 1, MAX_TWO_VIEW_POINTS).astype(int)]
        pm = feats.keypoints_undist[cand.map_rows[best_inl]].astype(np.float64)
        pq2 = undist[cand.query_idx[best_inl]]
        K_m = self.data.camera.K
        ess = essential_pose(pm, pq2, K_m, K, ransac_px=cfg.essential_ransac_px)
        hom = homography_pose(pm, pq2, K_m, K, ransac_px=cfg.homography_ransac_px,
                              reference_R=None if ess is None else ess.R_q_m)
        pq = undist[cand.query_idx]
        map_pose = self.data.frames.t_world_cam[cand.frame]
        pnp_rel = relative_rotation(map_pose, t_world_cam)
        # inliers of the best view under the final pose (for drawing and distance)
        err = reprojection_errors_px(pts_world[cand.map_rows], pq, K, pnp.R_cam_world,
                                     pnp.t_cam_world)
        inl = err <= cfg.pnp_ransac_px
        inlier_pairs = np.stack([cand.query_idx[inl], cand.map_rows[inl]], axis=1)
        distance, source, centre = self._distance(query, keypoints, inlier_pairs, pnp)
        lap("pose", t)
        return answer(
            STATUS_LOCALIZED, "", best_frame=cand.frame, best_frame_info=info,
            n_matches=cand.votes, n_inliers=pnp.n_inliers,
            n_inliers_best_view=best[1].n_inliers, t_world_cam=t_world_cam,
            reproj_rmse_px=pnp.reproj_rmse_px, homography=hom, essential=ess,
            pnp_relative_R=pnp_rel, distance_m=distance, distance_source=source,
            distance_centre_m=centre, inlier_pairs=inlier_pairs, **base,
        )

    def _pooled_refine(self, usable: list[Candidate], pnp: PnPResult, undist: np.ndarray,
                       K: np.ndarray) -> PnPResult | None:
        """Refine on the union of all candidates' matches that agree with ``pnp``.

        One map point per query keypoint: the one with the smallest reprojection error.
        """
        import cv2

        q = np.concatenate([c.query_idx for c in usable])
        r = np.concatenate([c.map_rows for c in usable])
        X = self.data.features.points_world[r].astype(np.float64)
        err = reprojection_errors_px(X, undist[q], K, pnp.R_cam_world, pnp.t_cam_world)
        order = np.lexsort((err, q))
        q, r, err, X = q[order], r[order], err[order], X[order]
        first = np.concatenate([[True], q[1:] != q[:-1]])
        keep = first & (err <= self.config.pnp_ransac_px)
        if keep.sum() < max(pnp.n_inliers, 6):
            return None
        obj, img = X[keep], undist[q[keep]]
        rvec = cv2.Rodrigues(pnp.R_cam_world)[0]
        rvec, tvec = cv2.solvePnPRefineLM(obj.reshape(-1, 1, 3), img.reshape(-1, 1, 2), K, None,
                                          rvec, pnp.t_cam_world.reshape(3, 1).copy())
        R = cv2.Rodrigues(rvec)[0]
        t = tvec.reshape(3)
        e = reprojection_errors_px(obj, img, K, R, t)
        good = e <= self.config.pnp_ransac_px
        if good.sum() < 6:
            return None
        # inliers index the pooled (query, map point) pairs
        return PnPResult(R, t, np.flatnonzero(good), float(np.sqrt(np.mean(e[good] ** 2))))

    def _distance(self, query: QueryInput, keypoints: np.ndarray, inlier_pairs: np.ndarray,
                  pnp: PnPResult) -> tuple[float | None, str, float | None]:
        """Median distance to the scene: query depth at inliers, else map points in view."""
        cam = self.camera
        if query.depth_raw is not None:
            d = sample_depth_m(query.depth_raw, keypoints[inlier_pairs[:, 0], :2],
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
        X = self.data.features.points_world[inlier_pairs[:, 1]].astype(np.float64)
        z = (X @ pnp.R_cam_world.T + pnp.t_cam_world)[:, 2]
        z = z[np.isfinite(z) & (z > 0)]
        return (float(np.median(z)) if len(z) else None), "map_points", None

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


def load_localizer(map_path: str | Path, config: LocalizeConfig | None = None,
                   camera: Camera | None = None) -> Localizer:
    from reloc.mapdb import read_map

    config = config or LocalizeConfig()
    data = read_map(map_path, load_index=config.retrieval == "index")
    if config.retrieval == "index" and data.index_blob is not None:
        from reloc.errors import MapError
        from reloc.index_kinds import INDEX_KINDS, canonical_index_kind

        if canonical_index_kind(data.index_kind) not in INDEX_KINDS:
            raise MapError(f"the map's retrieval index is of unknown kind {data.index_kind!r} "
                           f"(known: {', '.join(INDEX_KINDS)})", where=map_path,
                           hint="query with --retrieval exact, or rebuild the map")
    return Localizer(data, config, camera)

