"""Evaluating a map on frames with ground truth (``reloc evaluate``).

Queries
-------
The frames of ``sequence_dir`` that have ground truth and are not in the map:

* if the map was built from this recording (same resolved folder, or same
  sequence name and every mapped frame's timestamp and file found in the
  folder), the held-out frames the map records (``MapData.heldout``) and the
  frames its build skipped for want of a pose although they have depth (a map
  posed by keyframes only: ``build-map --poses``), those that have a ground-truth
  pose (source ``heldout``, or ``unmapped`` when skipped frames are among them);
* otherwise every frame of the folder with ground truth whose timestamp is not
  one of the map's frames (e.g. map the first half of a recording, evaluate on a
  folder holding the second half).

The ground truth is the folder layout's (``groundtruth.txt``, per-frame pose files), or
a pose file (``groundtruth``: a TUM trajectory or a names list, ``reloc.io.posefiles``);
``summary["groundtruth"]`` says which. Then ``every`` keeps every N-th of them and
``limit`` the first N. Each query
is read as ``reloc query`` reads it and localized by the same
``Localizer.localize``, *without* its depth image, so the distance to the scene
(``Localization.distance_m``) is the estimate from the map points seen from the
estimated pose: the median depth of the best view's inlier map points in the
estimated camera frame. Afterwards the query's own (associated) depth image gives
the reference (``scene_distances``): the median measured depth at those inlier
keypoints where the depth image has a valid reading, compared with the median
estimated depth at the *same* keypoints. (Comparing against ``distance_m`` itself
would compare medians over different sets of points; in a scene with a near and a
far layer, e.g. fr3_teddy, such medians jump between the layers by metres.)

Negatives (``negatives_dir``): images of other scenes; every one of them is
queried, and each that comes back localized is a false accept. ``every`` and
``limit`` apply to them as well.

The metrics are defined in ``metrics``; ``report`` writes the files.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from reloc._version import __version__
from reloc.core.camera import Camera
from reloc.core.errors import EvaluationError
from reloc.core.geometry import (
    cam_from_world,
    camera_to_world,
    pose_errors,
    quat_angle_deg,
    world_to_camera,
)
from reloc.evaluation import metrics
from reloc.io.images import IMAGE_SUFFIXES, read_gray, read_registered_depth, sample_depth_m
from reloc.io.layouts import open_recording
from reloc.localization.localize import (
    Localization,
    LocalizeConfig,
    Localizer,
    QueryInput,
)
from reloc.mapfile.mapdb import MapData, map_info

if TYPE_CHECKING:
    from reloc.localization.mapset import MapSet
from reloc.io.names import timestamp_from_name
from reloc.io.tum import DEFAULT_MAX_DT_S, Frame, Sequence, read_file_list
from reloc.localization.runner import map_in_order

logger = logging.getLogger(__name__)

SOURCE_HELDOUT = "heldout"  # queries = the map's held-out frames
SOURCE_SEQUENCE = "sequence"  # queries = the frames of another folder of the recording
SOURCE_UNMAPPED = "unmapped"  # queries = held-out frames and frames the build had no pose for

_NAN7 = np.full(7, np.nan)
# the ground truth's own error (m, each axis) when a covariance is scored against it: that
# of the ground truth that posed the map (``LocalizeConfig.map_pose_std_m``)
DEFAULT_GROUNDTRUTH_STD_M = LocalizeConfig.map_pose_std_m


@dataclass
class QueryRecord:
    """One evaluated image (a query with ground truth, or a negative)."""

    rgb: str  # path relative to the sequence folder (queries) or as given (negatives)
    index: int | None  # position in rgb.txt; None for a negative from a plain folder
    timestamp_s: float | None
    depth: str  # '' when none
    gt_t_world_cam: np.ndarray  # (7,) NaN when none
    result: Localization
    best_gt_t_world_cam: np.ndarray  # (7,) ground truth of the best map view, NaN when none
    trans_err_m: float = math.nan
    rot_err_deg: float = math.nan
    distance_est_m: float | None = None  # estimated, at the keypoints with valid query depth
    distance_ref_m: float | None = None  # measured by the query's depth at those keypoints
    distance_n: int = 0  # how many inlier keypoints have a valid query depth
    recall_hit: bool = False
    false_accept: bool = False
    # how hard the query was (ground truth): the nearest mapped view and the view overlaps
    nearest_view_m: float = math.nan
    nearest_view_deg: float = math.nan
    overlap_best_view: float = math.nan
    overlap_max: float = math.nan
    overlap_max_frame: int | None = None
    # the position error's squared Mahalanobis norm under its covariance (with the ground
    # truth's own error, ``metrics.normalized_position_errors``); NaN when not localized
    position_nees: float = math.nan

    @property
    def localized(self) -> bool:
        return self.result.localized

    @property
    def est_t_world_cam(self) -> np.ndarray:
        r = self.result
        return _NAN7 if r.t_world_cam is None else np.asarray(r.t_world_cam, np.float64)

    def gt_value(self, key: str) -> float | None:
        g = self.result.gt or {}
        v = g.get(key)
        return None if v is None else float(v)

    @property
    def distance_err_m(self) -> float | None:
        if self.distance_est_m is None or self.distance_ref_m is None:
            return None
        return float(self.distance_est_m - self.distance_ref_m)

    @classmethod
    def columns(cls) -> list[str]:
        """The CSV header (the keys of ``row``)."""
        blank = cls(rgb="", index=None, timestamp_s=None, depth="", gt_t_world_cam=_NAN7,
                    result=Localization(status="", reason=""), best_gt_t_world_cam=_NAN7)
        return list(blank.row())

    def row(self) -> dict[str, Any]:
        """The CSV row (``per_query.csv`` / ``negatives.csv``); None = empty cell."""
        r = self.result
        d = r.to_dict()
        bf = r.best_frame_info or {}
        est = self.est_t_world_cam
        gt = self.gt_t_world_cam
        row: dict[str, Any] = {
            "index": self.index,
            "timestamp": self.timestamp_s,
            "rgb": self.rgb,
            "depth": self.depth,
            "status": r.status,
            "reason": r.reason,
            "best_map_frame": bf.get("map_frame"),
            "best_index": bf.get("index"),
            "best_timestamp": bf.get("timestamp"),
            "best_rgb": bf.get("rgb"),
            "n_keypoints": r.n_keypoints,
            "n_matches": r.n_matches,
            "n_inliers": r.n_inliers,
            "n_inliers_best_view": r.n_inliers_best_view,
            "match_ratio": r.match_ratio,
            "n_candidates": r.n_candidates,
            "n_verified": r.n_verified,
            "n_local_frames": r.n_local_frames,
            "reproj_rmse_px": r.reproj_rmse_px,
            "position_std_m": r.position_std_m,
            "rotation_std_deg": r.rotation_std_deg,
        }
        for prefix, pose in (("est", est), ("gt", gt)):
            for name, v in zip(("tx", "ty", "tz", "qx", "qy", "qz", "qw"), pose, strict=True):
                row[f"{prefix}_{name}"] = v
        row.update({
            "trans_err_m": self.trans_err_m,
            "rot_err_deg": self.rot_err_deg,
            "position_nees": self.position_nees,
            "false_accept": int(self.false_accept),
            "recall_hit": int(self.recall_hit),
            "nearest_view_m": self.nearest_view_m,
            "nearest_view_deg": self.nearest_view_deg,
            "overlap_best_view": self.overlap_best_view,
            "overlap_max": self.overlap_max,
            "overlap_max_map_frame": self.overlap_max_frame,
            "theta_deg": self.gt_value("theta_deg"),
            "view_distance_m": self.gt_value("view_distance_m"),
            "homography_rot_err_deg": self.gt_value("homography_rot_err_deg"),
            "essential_rot_err_deg": self.gt_value("essential_rot_err_deg"),
            "homography_rotation_deg": (d["homography"] or {}).get("rotation_deg"),
            "essential_rotation_deg": (d["essential"] or {}).get("rotation_deg"),
            "pnp_relative_rotation_deg": (d["pose"] or {}).get("relative_rotation_deg"),
            "homography_vs_essential_deg": d["homography_vs_essential_deg"],
            "distance_m": r.distance_m,
            "distance_n": self.distance_n,
            "distance_est_m": self.distance_est_m,
            "distance_ref_m": self.distance_ref_m,
            "distance_err_m": self.distance_err_m,
        })
        for k in (*metrics.STAGES, "total"):
            row[f"{k}_ms"] = r.timings_ms.get(k)
        return row


@dataclass
class EvaluationResult:
    """What ``evaluate`` measured: ``summary`` is ``summary.json``."""

    summary: dict[str, Any]
    queries: list[QueryRecord]
    negatives: list[QueryRecord] | None
    sequence_dir: Path
    sequence_name: str
    map_positions_xyz: np.ndarray  # (F, 3) camera centres of the mapped frames
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def localized(self) -> list[QueryRecord]:
        return [q for q in self.queries if q.localized]


# ---------------------------------------------------------------------- selection


def _stamp_key(t: float) -> int:
    """Timestamps compared at the microsecond (TUM writes 6 decimals)."""
    return int(round(float(t) * 1e6))


def matching_recording(seq: Sequence, data: MapData) -> int | None:
    """The map's recording built from this folder (see the module docstring), or None."""
    for r, rec in enumerate(data.recordings):
        try:
            if rec.sequence_dir and Path(rec.sequence_dir).resolve() == seq.root.resolve():
                return r
        except OSError:
            pass
    by_stamp = {_stamp_key(f.timestamp_s): f.rgb for f in seq.frames}
    for r, rec in enumerate(data.recordings):
        if not rec.name or rec.name != seq.name:
            continue
        mine = np.flatnonzero(data.frames.recording == r)
        if all(by_stamp.get(_stamp_key(data.frames.timestamp_s[f])) == data.frames.rgb[f]
               for f in mine):
            return r
    return None


def same_recording(seq: Sequence, data: MapData) -> bool:
    """True when (one recording of) the map was built from this folder."""
    return matching_recording(seq, data) is not None


def _unposed_frames(seq: Sequence, data: MapData, recording: int) -> list[int]:
    """Positions in ``seq.frames`` of the frames of the map's ``recording`` that its build
    neither mapped nor held out although they have depth: it had no pose for them."""
    rec = np.asarray(data.frames.recording) == recording
    held = np.asarray(data.heldout.recording) == recording
    known = {_stamp_key(t) for t in data.frames.timestamp_s[rec]} | \
        {_stamp_key(t) for t in data.heldout.timestamp_s[held]}
    return [i for i, f in enumerate(seq.frames)
            if f.depth is not None and _stamp_key(f.timestamp_s) not in known]


def select_queries(seq: Sequence, data: MapData) -> tuple[list[Frame], str, dict[str, int]]:
    """The query frames (with ground truth, not in the map), the source (module docstring),
    and counts: of frames left out (``no_groundtruth``, ``in_map``) and of the queries the
    map's build had no pose for (``unposed``)."""
    recording = matching_recording(seq, data)
    if recording is not None:
        held = data.heldout
        mine = np.flatnonzero(np.asarray(held.recording) == recording)
        unposed = _unposed_frames(seq, data, recording)
        if len(mine) == 0 and not unposed:
            raise EvaluationError(
                "the map was built from this sequence without held-out frames, so it has "
                "no queries", where=seq.root,
                hint="rebuild the map with --holdout-every N, or evaluate another folder")
        frames: list[Frame] = []
        no_gt = 0
        for row in mine:
            i, stamp = int(held.index[row]), held.timestamp_s[row]
            if not (0 <= i < len(seq.frames)) or \
                    _stamp_key(seq.frames[i].timestamp_s) != _stamp_key(stamp):
                raise EvaluationError(
                    f"held-out frame {i} (t={float(stamp):.6f}) of the map is not frame {i} "
                    "of this folder", where=seq.root,
                    hint="the folder changed after the map was built; rebuild the map")
            fr = seq.frames[i]
            if fr.t_world_cam is None:
                no_gt += 1
                continue
            frames.append(fr)
        n_unposed = 0
        for i in unposed:  # without ground truth too they were never candidates
            if seq.frames[i].t_world_cam is not None:
                frames.append(seq.frames[i])
                n_unposed += 1
        frames.sort(key=lambda f: f.index)
        return frames, SOURCE_UNMAPPED if n_unposed else SOURCE_HELDOUT, {
            "no_groundtruth": no_gt, "in_map": 0, "unposed": n_unposed}
    mapped = {_stamp_key(t) for t in data.frames.timestamp_s}
    frames = []
    no_gt = in_map = 0
    for fr in seq.frames:
        if fr.t_world_cam is None:
            no_gt += 1
        elif _stamp_key(fr.timestamp_s) in mapped:
            in_map += 1
        else:
            frames.append(fr)
    if in_map:
        logger.warning("%d frames of %s are in the map and are not queried", in_map, seq.root)
    return frames, SOURCE_SEQUENCE, {"no_groundtruth": no_gt, "in_map": in_map, "unposed": 0}


def groundtruth_info(seq: Sequence, groundtruth: str | Path | None) -> dict[str, Any]:
    """What the queries are scored against (``summary["groundtruth"]``): source ``file``
    (``evaluate(groundtruth=...)``) or ``layout`` (the folder's own), with the path, the format
    (``tum``, ``names`` or ``pose_4x4``: a 4x4 pose file per frame) and the frames it poses."""
    src = seq.poses_source
    info: dict[str, Any] = {
        "source": "layout" if groundtruth is None else "file", "layout": seq.layout,
        "path": src.get("path"), "format": src.get("format"),
        "n_frames_posed": sum(f.t_world_cam is not None for f in seq.frames)}
    if src.get("sha256"):
        info["sha256"] = src["sha256"]
    return info


def negative_images(folder: str | Path) -> list[Path]:
    """The images of a negatives folder: a TUM sequence's rgb.txt entries, else the
    images in ``folder/rgb/``, else the images in ``folder`` (sorted by name)."""
    folder = Path(folder)
    if not folder.exists():
        raise EvaluationError("negatives folder not found", where=folder)
    if not folder.is_dir():
        raise EvaluationError("negatives must be a folder of images or a TUM sequence",
                              where=folder)
    if (folder / "rgb.txt").is_file():
        _, names = read_file_list(folder / "rgb.txt")
        paths = [folder / n for n in names]
    else:
        where = folder / "rgb" if (folder / "rgb").is_dir() else folder
        paths = sorted(p for p in where.iterdir()
                       if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise EvaluationError("negatives folder holds no images", where=folder)
    return paths


def _subsample(items: list, every: int, limit: int | None) -> list:
    items = items[::every]
    return items if limit is None else items[:limit]


# ------------------------------------------------------------------------- running


def scene_distances(depth_raw: np.ndarray, result: Localization, depth_scale: float
                    ) -> tuple[float | None, float | None, int]:
    """(estimated, measured, n): medians over the best view's inlier keypoints that have
    a valid reading in the query's depth image ``depth_raw`` (uint16, raw pixels).

    measured: the query depth at the raw keypoint pixel, rejecting zeros and depth
    edges like the map builder (``reloc.io.images.sample_depth_m``); estimated: the depth
    of the matched map points (``result.inlier_points_world``) in the estimated camera frame at
    the same keypoints. (None, None, 0) without a valid reading.
    """
    if result.inlier_pairs is None or result.query_keypoints_px is None \
            or result.inlier_points_world is None \
            or len(result.inlier_pairs) == 0 or result.t_world_cam is None:
        return None, None, 0
    px = result.query_keypoints_px[result.inlier_pairs[:, 0], :2]
    measured = sample_depth_m(depth_raw, px, depth_scale).astype(np.float64)
    estimated = world_to_camera(result.inlier_points_world, result.t_world_cam)[:, 2]
    ok = np.isfinite(measured) & np.isfinite(estimated) & (estimated > 0)
    if not ok.any():
        return None, None, 0
    return float(np.median(estimated[ok])), float(np.median(measured[ok])), int(ok.sum())


def _best_view_gt(localizer: Localizer | MapSet, result: Localization) -> np.ndarray:
    if result.best_frame is None:
        return _NAN7
    return np.asarray(localizer.data.frames.t_world_cam[result.best_frame], np.float64)


OVERLAP_STRIDE_PX = 8  # the query's depth image is sampled every 8th pixel for overlaps
OVERLAP_RADIUS_M = 10.0  # mapped views farther from the query are not scanned for overlap
_OVERLAP_CHUNK = 64


def view_overlaps(depth_raw: np.ndarray, query_camera: Camera, gt_t_world_cam: np.ndarray,
                  map_poses: np.ndarray, map_camera: Camera,
                  stride_px: int = OVERLAP_STRIDE_PX) -> np.ndarray:
    """View overlap (F,) of each mapped view with a query (``reloc.evaluation.metrics``): the
    fraction of the query's valid depth points, sampled every ``stride_px`` pixels and
    placed in the world with its ground-truth pose, that lie in front of the mapped
    camera (``map_poses`` (F, 7) t_world_cam) and inside its image. NaN without a
    valid depth point."""
    h, w = depth_raw.shape
    ys, xs = np.mgrid[stride_px // 2:h:stride_px, stride_px // 2:w:stride_px]
    raw = depth_raw[ys, xs].reshape(-1)
    ok = raw > 0
    poses = np.asarray(map_poses, np.float64).reshape(-1, 7)
    if not ok.any():
        return np.full(len(poses), np.nan)
    px = np.stack([xs.reshape(-1)[ok], ys.reshape(-1)[ok]], axis=1).astype(np.float64)
    pts = query_camera.backproject(query_camera.undistort_points(px),
                                   raw[ok] / query_camera.depth_scale)
    X = camera_to_world(pts, gt_t_world_cam)
    K = map_camera.K
    out = np.empty(len(poses))
    for lo in range(0, len(poses), _OVERLAP_CHUNK):
        chunk = poses[lo:lo + _OVERLAP_CHUNK]
        R_wc = np.stack([cam_from_world(p)[0].T for p in chunk])  # (C, 3, 3) world <- cam
        Xc = np.einsum("pk,ckj->cpj", X, R_wc) - np.einsum("ck,ckj->cj", chunk[:, :3],
                                                           R_wc)[:, None, :]
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * Xc[..., 0] / z + K[0, 2]
            v = K[1, 1] * Xc[..., 1] / z + K[1, 2]
        inside = (z > 0) & (u >= 0) & (u < map_camera.width) & (v >= 0) & \
            (v < map_camera.height)
        out[lo:lo + len(chunk)] = inside.mean(axis=1)
    return out


def _difficulty(rec: QueryRecord, data: MapData, depth: np.ndarray | None,
                camera: Camera) -> None:
    """The nearest mapped view and the view overlaps of a query (ground truth): of the
    best view, and the largest of the mapped views within ``OVERLAP_RADIUS_M``."""
    poses = np.asarray(data.frames.t_world_cam, np.float64)
    gt = rec.gt_t_world_cam
    dist = np.linalg.norm(poses[:, :3] - gt[:3], axis=1)
    near = int(np.argmin(dist))
    rec.nearest_view_m = float(dist[near])
    rec.nearest_view_deg = quat_angle_deg(poses[near, 3:7], gt[3:7])
    if depth is None:
        return
    scan = np.flatnonzero(dist <= OVERLAP_RADIUS_M)
    best_view = rec.result.best_frame
    if best_view is not None and best_view not in scan:
        scan = np.append(scan, best_view)
    ov = np.full(len(scan), np.nan)
    rec_of = np.asarray(data.frames.recording)[scan]
    for r in np.unique(rec_of):  # each recording's views with its own camera
        sel = np.flatnonzero(rec_of == r)
        ov[sel] = view_overlaps(depth, camera, gt, poses[scan[sel]],
                                data.recordings[int(r)].camera)
    if np.isfinite(ov).any():
        i = int(np.nanargmax(ov))
        rec.overlap_max, rec.overlap_max_frame = float(ov[i]), int(scan[i])
        if best_view is not None:
            rec.overlap_best_view = float(ov[np.flatnonzero(scan == best_view)[0]])


def _run_query(localizer: Localizer | MapSet, root: Path, frame: Frame) -> QueryRecord:
    cam = localizer.camera
    size = (cam.width, cam.height)
    image = read_gray(root / frame.rgb, expected_size=size)
    gt = np.asarray(frame.t_world_cam, np.float64)
    # no depth: the distance to the scene is then estimated from the map points
    result = localizer.localize(QueryInput(image=image, name=frame.rgb,
                                           timestamp_s=frame.timestamp_s, depth_raw=None,
                                           gt_t_world_cam=gt))
    rec = QueryRecord(rgb=frame.rgb, index=frame.index, timestamp_s=frame.timestamp_s,
                      depth=frame.depth or "", gt_t_world_cam=gt, result=result,
                      best_gt_t_world_cam=_best_view_gt(localizer, result))
    depth = read_registered_depth(root / frame.depth, cam) if frame.depth else None
    _difficulty(rec, localizer.data, depth, cam)
    if result.localized and depth is not None:
        rec.distance_est_m, rec.distance_ref_m, rec.distance_n = scene_distances(
            depth, result, cam.depth_scale)
    return rec


def _run_negative(localizer: Localizer | MapSet, path: Path, folder: Path) -> QueryRecord:
    cam = localizer.camera
    image = read_gray(path, expected_size=(cam.width, cam.height))
    stamp = timestamp_from_name(path)
    result = localizer.localize(QueryInput(image=image, name=str(path), timestamp_s=stamp))
    try:
        name = str(path.relative_to(folder))
    except ValueError:
        name = str(path)
    return QueryRecord(rgb=name, index=None, timestamp_s=stamp, depth="",
                       gt_t_world_cam=_NAN7, result=result,
                       best_gt_t_world_cam=_best_view_gt(localizer, result),
                       false_accept=result.localized)


def summarize_records(queries: list[QueryRecord],
                      negatives: list[QueryRecord] | None = None, *,
                      groundtruth_std_m: float | metrics.GroundTruthError =
                      DEFAULT_GROUNDTRUTH_STD_M,
                      map_pose_std_m: float = LocalizeConfig.map_pose_std_m) -> dict[str, Any]:
    """The metric part of ``summary.json`` (``reloc.evaluation.metrics.summarize_queries``) from
    evaluated queries (and negatives, or None); sets each query's errors, recall hit,
    false accept and normalised position error. Records of several evaluations can be
    pooled.

    The covariance calibration (``summary["calibration"]``) allows for the ground truth's
    own error. groundtruth_std_m: the query's ground-truth error (m, each axis), added to
    the reported covariance (which holds the map's assumed error ``map_pose_std_m``); or
    a ``metrics.GroundTruthError`` measured by baseline: the ground truth's relative error
    between the query and its nearest mapped view (``nearest_view_m``), which covers the
    map's poses and the query's, and so replaces the map's assumed error."""
    est = np.array([q.est_t_world_cam for q in queries]).reshape(-1, 7)
    gt = np.array([q.gt_t_world_cam for q in queries]).reshape(-1, 7)
    trans, rot = pose_errors(est, gt)
    best_overlap = metrics.as_float([q.overlap_best_view for q in queries])
    hits = metrics.overlap_hits(best_overlap)
    localized = np.array([q.localized for q in queries], dtype=bool)
    fa = metrics.false_accept_mask(localized, trans, rot)
    cov = np.array([np.full((3, 3), np.nan) if not q.localized or q.result.pose_cov is None
                    else np.asarray(q.result.pose_cov, np.float64)[:3, :3]
                    for q in queries]).reshape(-1, 3, 3)
    if isinstance(groundtruth_std_m, metrics.GroundTruthError):
        allowance = groundtruth_std_m.std_m_at(
            metrics.as_float([q.nearest_view_m for q in queries]))
        cov = cov - np.eye(3) * map_pose_std_m ** 2
    else:
        allowance = np.full(len(queries), groundtruth_std_m)
    nees = metrics.normalized_position_errors(est[:, :3] - gt[:, :3], cov, allowance)
    for i, q in enumerate(queries):
        q.trans_err_m, q.rot_err_deg = float(trans[i]), float(rot[i])
        q.recall_hit, q.false_accept = bool(hits[i]), bool(fa[i])
        q.position_nees = float(nees[i])

    def column(key: str) -> np.ndarray:
        return metrics.as_float([q.gt_value(key) for q in queries])

    summary = metrics.summarize_queries(
        localized=localized, trans_err_m=trans, rot_err_deg=rot, recall_hit=hits,
        timings_ms=[q.result.timings_ms for q in queries],
        max_overlap=metrics.as_float([q.overlap_max for q in queries]),
        best_view_overlap=best_overlap,
        nearest_view_m=metrics.as_float([q.nearest_view_m for q in queries]),
        theta_deg=column("theta_deg"),
        homography_rot_err_deg=column("homography_rot_err_deg"),
        essential_rot_err_deg=column("essential_rot_err_deg"),
        distance_err_m=metrics.as_float([q.distance_err_m for q in queries]),
        negatives_localized=(None if negatives is None
                             else np.array([n.localized for n in negatives], dtype=bool)),
    )
    summary["calibration"] = metrics.calibration_stats(nees, groundtruth_std_m)
    return summary


def groundtruth_error_between(
    sequence_dir: str | Path, other: str | Path, *, groundtruth: str | Path | None = None,
    max_dt_s: float = DEFAULT_MAX_DT_S,
) -> metrics.GroundTruthError:
    """The relative error by baseline of the ground truth that scores the frames of
    ``sequence_dir`` (the folder's own, or the pose file ``groundtruth``), measured by a
    second ground truth of the same frames, the pose file ``other`` (TUM trajectory or
    names list, ``reloc.io.posefiles``; ``metrics.groundtruth_error_by_baseline``).
    Raises EvaluationError when the two pose fewer than 3 frames in common (or another
    RelocError for a bad file)."""
    from reloc.io.posefiles import pose_recording

    seq = open_recording(sequence_dir, max_dt_s=max_dt_s)
    scoring = seq if groundtruth is None else pose_recording(seq, groundtruth,
                                                             nearest_fallback=False)
    second = pose_recording(seq, other, nearest_fallback=False)

    def centres(frames: list[Frame]) -> np.ndarray:
        return np.array([np.full(3, np.nan) if f.t_world_cam is None
                         else np.asarray(f.t_world_cam, np.float64)[:3] for f in frames])
    try:
        err = metrics.groundtruth_error_by_baseline(centres(scoring.frames),
                                                    centres(second.frames))
    except ValueError as e:
        raise EvaluationError(f"{e} (with the ground truth of the frames)", where=other) from e
    return dataclasses.replace(err, source=f"{err.source}: against {Path(other).name}")


def evaluate(
    sequence_dir: str | Path,
    map_path_or_localizer: str | Path | Localizer | MapSet,
    *,
    config: LocalizeConfig | None = None,
    every: int = 1,
    limit: int | None = None,
    negatives_dir: str | Path | None = None,
    progress: Callable[[Iterable], Iterable] | None = None,
    max_dt_s: float | None = None,
    camera: Camera | None = None,
    jobs: int = 1,
    client: Any = None,
    groundtruth: str | Path | None = None,
    groundtruth_std_m: float | metrics.GroundTruthError | None = None,
) -> EvaluationResult:
    """Localize the query frames of ``sequence_dir`` (and the negatives) and measure.

    map_path_or_localizer: a map file or map set (``reloc.localization.mapset``; loaded with
    ``config``, default ``LocalizeConfig()``) or a ready ``Localizer`` or ``MapSet``
    (then ``config`` must be None or equal to its config). every / limit: keep every
    N-th query, then the first N (applied to the negatives as well). max_dt_s:
    association tolerance of depth and ground truth (default: the map's, or
    ``DEFAULT_MAX_DT_S`` before the map is read). progress: optional wrapper of the
    iterable of images (e.g. tqdm). camera: the query camera when it differs from the
    map's (only with a map path; default: the camera of the map's recording of
    ``sequence_dir``, else the folder layout's, else the map's first). jobs: queries run
    at once in threads (OpenCV and faiss release the GIL; the results are the same and
    in the same order). A folder of another layout (``reloc.io.layouts``) that is not one of
    the map's recordings is queried with the camera its layout implies. client: a
    ``distributed.Client`` whose workers query the map's shards (with a map path;
    ``reloc.distributed.cluster``). groundtruth: a pose file (TUM trajectory or names list,
    ``reloc.io.posefiles``) the queries are scored against instead of the folder layout's
    ground truth; it also decides which frames have ground truth (``summary["groundtruth"]``
    records it). groundtruth_std_m: the ground truth's own position error (m, each axis)
    that the covariance calibration allows for (default: the map's,
    ``LocalizeConfig.map_pose_std_m``; ``metrics.groundtruth_disagreement_std_m`` measures
    it from a second ground truth), or its relative error by baseline
    (``metrics.groundtruth_error_by_baseline``; see ``summarize_records``). Raises
    EvaluationError (or another RelocError) for bad input.
    """
    t_start = time.perf_counter()
    if (groundtruth_std_m is not None
            and not isinstance(groundtruth_std_m, metrics.GroundTruthError)
            and not groundtruth_std_m >= 0):
        raise ValueError("groundtruth_std_m must be >= 0 (or None)")
    if every < 1:
        raise ValueError("every must be >= 1")
    if jobs < 1:
        raise ValueError("jobs must be >= 1")
    if limit is not None and limit < 1:
        raise ValueError("limit must be >= 1 (or None)")
    root = Path(sequence_dir)
    neg_paths: list[Path] | None = None
    neg_root: Path | None = None
    if negatives_dir is not None:  # checked before the (slow) map loading
        neg_root = Path(negatives_dir)
        if root.exists() and neg_root.exists() and neg_root.resolve() == root.resolve():
            raise EvaluationError("the negatives folder is the evaluated sequence itself",
                                  where=neg_root, hint="negatives must show another scene")
        neg_paths = _subsample(negative_images(neg_root), every, limit)
    from reloc.distributed.cluster import load_map
    from reloc.localization.mapset import MapSet

    if isinstance(map_path_or_localizer, (Localizer, MapSet)):
        localizer = map_path_or_localizer
        if config is not None and config != localizer.config:
            raise ValueError("config differs from the given Localizer's config")
        if camera is not None:
            raise ValueError("pass camera to the Localizer, not to evaluate")
        seq = open_recording(sequence_dir, max_dt_s=max_dt_s or localizer.data.max_dt_s,
                             poses=groundtruth, nearest_fallback=False)
    else:
        # the folder first: a typo in it should not wait for the map to load
        seq = open_recording(sequence_dir, max_dt_s=max_dt_s or DEFAULT_MAX_DT_S,
                             poses=groundtruth, nearest_fallback=False)
        localizer = load_map(map_path_or_localizer, config, camera, client)
        if max_dt_s is None and localizer.data.max_dt_s != seq.max_dt_s:
            seq = open_recording(sequence_dir, max_dt_s=localizer.data.max_dt_s,
                                 poses=groundtruth, nearest_fallback=False)
        recording = matching_recording(seq, localizer.data)
        if camera is None and recording is not None:
            localizer.camera = localizer.data.recordings[recording].camera
        elif camera is None and seq.camera is not None:  # the folder's layout knows its camera
            localizer.camera = seq.camera
    data = localizer.data
    frames, source, left_out = select_queries(seq, data)
    n_unposed = left_out.pop("unposed", 0)
    n_available = len(frames)
    frames = _subsample(frames, every, limit)
    if not frames:
        raise EvaluationError(
            "no query frames (frames with ground truth that are not in the map)",
            where=seq.root)

    tasks: list[tuple[str, Any]] = [("query", f) for f in frames]
    tasks += [("negative", p) for p in (neg_paths or [])]

    worker = localizer.for_parallel_queries(jobs)

    def run(task: tuple[str, Any]) -> QueryRecord:
        kind, item = task
        if kind == "query":
            return _run_query(worker, seq.root, item)
        assert neg_root is not None
        return _run_negative(worker, item, neg_root)

    records = list((progress or (lambda it: it))(map_in_order(run, tasks, jobs)))
    queries = records[:len(frames)]
    negatives = records[len(frames):]

    summary = summarize_records(queries, None if neg_paths is None else negatives,
                                groundtruth_std_m=(localizer.config.map_pose_std_m
                                                   if groundtruth_std_m is None
                                                   else groundtruth_std_m),
                                map_pose_std_m=localizer.config.map_pose_std_m)
    summary.update({
        "reloc_version": __version__,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "sequence": {"dir": str(seq.root.resolve()), "name": seq.name,
                     "n_frames": len(seq.frames), "max_dt_s": seq.max_dt_s},
        "queries": {"source": source, "n_available": n_available, "every": every,
                    "limit": limit, "left_out": left_out, "n_unposed_in_map": n_unposed,
                    "with_depth": sum(bool(f.depth) for f in frames)},
        "groundtruth": groundtruth_info(seq, groundtruth),
        "negatives_dir": None if neg_root is None else str(neg_root.resolve()),
        "map": localizer.info() if isinstance(localizer, MapSet) else map_info(data),
        "config": dataclasses.asdict(localizer.config),
        "query_camera": localizer.camera.name,
        "thresholds": {
            "false_accept": {"m": metrics.FALSE_ACCEPT_M, "deg": metrics.FALSE_ACCEPT_DEG},
            "worse": {"m": metrics.WORSE_M, "deg": metrics.WORSE_DEG},
            "recall_at_1": {"min_overlap": metrics.RECALL_OVERLAP},
            "within": {name: {"m": m, "deg": d} for name, m, d in metrics.WITHIN_THRESHOLDS},
        },
        "seconds": time.perf_counter() - t_start,
    })
    logger.info("evaluated %d queries of %s: %d localized", len(queries), seq.root,
                summary["n_localized"])
    return EvaluationResult(
        summary=summary, queries=queries, negatives=None if neg_paths is None else negatives,
        sequence_dir=seq.root, sequence_name=seq.name,
        map_positions_xyz=np.asarray(data.frames.t_world_cam[:, :3], np.float64),
    )
