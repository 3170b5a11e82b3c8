"""A map that checks its own poses: do the poses, the camera and the depths agree?

ORB features matched between neighbouring mapped frames of a recording are the
evidence. A keypoint of frame A, back-projected with its depth (as ``points_cam``) and
moved through A's pose ``t_world_cam`` and B's inverse, must project (camera K) within
a few pixels of its match in B, and the other way round. A bounded sample of frame
pairs (``MAX_PAIRS``, each with a baseline of several centimetres or degrees where
the recording has one: a small baseline hides a wrong depth scale) is matched with
the map's own descriptors (nothing is extracted again); the median of the pooled
reprojection errors must be at most ``PASS_MEDIAN_PX``.

A recording that fails is diagnosed by re-scoring the same matches under each
alternative -- quaternions read as w-x-y-z, the poses inverted (world-to-camera),
both, the depths rescaled (a grid of factors), the focal length rescaled -- and naming
the one that makes the reprojection consistent; if none does, the poses and camera
do not agree. ``check_poses`` returns a ``PoseCheck`` (one ``RecordingCheck`` per
recording); ``PoseCheck.raise_if_failed`` raises ``PoseCheckError`` with one line.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from reloc.core.camera import Camera
from reloc.core.errors import PoseCheckError
from reloc.core.geometry import pose_tum_to_matrix, quat_angles_deg
from reloc.mapfile.mapdb import MapData

logger = logging.getLogger(__name__)

# Thresholds, chosen on the shared recordings (default ORB, 16 pairs; medians of the
# pooled errors, measured 2026-12-18). Correct maps: fr1_xyz 2.6 px (all frames), 3.1
# (0-3 s), 3.8 (--stride 10); fr3_teddy 3.1, 3.2 (0-3 s); 7-Scenes redkitchen seq-01 2.7,
# 3.5 (0-5 s; its depth is not registered to colour), synthetic 0.8. Mistakes planted on
# them: w-x-y-z quaternions 36-87 px, inverted poses 30-54, depth x5 12-39, depth x0.2
# 55-185 (7-Scenes 0-10 s: x5 13, x0.2 70), focal x1.25 9-15. A pass needs a median
# <= 10 px (2.6x the worst correct map, 3x below the pose mistakes) and no alternative
# that explains the matches 2x better: on correct maps every alternative is 2.2-10x
# *worse*, while a depth-unit mistake on a short recording (12.3 px at 0-3 s of fr1)
# re-scores to 3.1 px. Measured again with the epipolar filter (``_epipolar_inliers``),
# which came after them: correct maps fr1 2.3 / 2.9 (0-3 s) / 3.3 (--stride 10) / 3.8
# (--stride 30), fr3 2.9 / 2.9 / 3.6 (--stride 10), 7-Scenes 2.4 / 3.1 (0-5 s) / 3.8
# (--stride 10); fr1 0-3 s with w-x-y-z quaternions 62.9, inverted 30.4, depth x5 12.4,
# x0.2 60.6, focal x1.25 9.7 (--stride 10: 67.1, 76.8, 18.1). Before it, fr3 --stride 20
# (frames 1.3 s apart, turned by up to 30 degrees) failed at 47 px, wrong matches
# outnumbering right ones; with it, too few pairs keep 20 matches, and it is not checked.
PASS_MEDIAN_PX = 10.0
FIX_GAIN = 2.0  # an alternative explains the matches: it passes and is this much better
MAX_PAIRS = 16  # frame pairs matched per recording (the check's cost: a few ms a pair)
MIN_PAIRS = 3  # fewer usable pairs: the recording cannot be checked (not a failure)
MIN_MATCHES = 20  # a pair with fewer depth-backed matches is not used
# A partner of frame A: the first later frame at least this far away (camera centres,
# metres) or turned (degrees), within PARTNER_WINDOW frames; else the farthest of them
TARGET_BASELINE_M = 0.08
TARGET_TURN_DEG = 8.0
PARTNER_WINDOW = 30
MAX_TURN_DEG = 30.0  # partners turned further are not considered (little overlap)
RATIO = 0.8  # Lowe ratio of the matches (Hamming, 2-NN), as reloc query
EPIPOLAR_PX = 3.0  # matches farther from the pair's epipolar line are dropped (OpenCV's default)
MAX_HAMMING = 64
BEHIND_PX = 1e4  # the error of a point that lands behind camera B (or at z < 1 cm)
# depth factors tried on every map: depth scales of 1000 / 5000 / 1 (millimetres, TUM,
# metres) mixed up, and x10
UNIT_FACTORS = (0.2, 5.0, 0.1, 10.0, 1e-3, 1e3, 2e-4, 5e3)
DEPTH_FACTORS = np.geomspace(1e-3, 1e3, 121)  # re-scored depth scales (x1.12 a step)
FOCAL_FACTORS = np.geomspace(1 / 3, 3.0, 41)  # re-scored focal lengths (x1.06 a step)

CAUSES = {  # the likely cause of a failure, by the alternative that explains it
    "quat_wxyz": "quaternion order -- w-x-y-z given where x-y-z-w (TUM: qx qy qz qw) "
                 "is expected",
    "inverted": "poses inverted -- world-to-camera given where camera-to-world (TUM) "
                "is expected",
    "quat_wxyz_inverted": "quaternion order and poses inverted -- w-x-y-z world-to-camera "
                          "given where x-y-z-w camera-to-world is expected",
    "depth_scale": "depth units",
    "focal": "the camera (intrinsics)",
    "unknown": "the poses and the camera (or the depths) do not agree",
}


@dataclass
class _Pair:
    """The matches of two mapped frames, as the arrays the scoring needs."""

    a: int
    b: int
    kp_raw: tuple[np.ndarray, np.ndarray]  # (P, 2) raw pixels in A, in B
    kp_undist: tuple[np.ndarray, np.ndarray]  # (P, 2) undistorted pixels in A, in B
    depth_m: tuple[np.ndarray, np.ndarray]  # (P,) NaN = none
    pose: tuple[np.ndarray, np.ndarray]  # (7,) t_world_cam of A, of B


@dataclass
class RecordingCheck:
    """The check of one recording. median_px: the median reprojection error (pixels)
    as the map is; passed: None when fewer than ``MIN_PAIRS`` pairs could be scored;
    cause: a key of ``CAUSES`` ('' when passed); fixed_px: the median under the
    alternative named (NaN for 'unknown'); factor: its depth or focal factor;
    alternatives_px: the median under each alternative tried."""

    index: int  # position in the map's recordings
    recording: str
    n_pairs: int
    n_errors: int
    median_px: float
    passed: bool | None
    baseline_m: float = float("nan")  # median camera-centre distance of the pairs
    turn_deg: float = float("nan")  # median rotation between the pairs' frames
    cause: str = ""
    fixed_px: float = float("nan")
    factor: float = 1.0
    depth_scale: float = float("nan")  # the recording camera's, for the message
    alternatives_px: dict[str, float] = field(default_factory=dict)

    def message(self, named: bool = True) -> str:
        """One line: the likely cause and the evidence (empty when it passed); named:
        starting with the recording's name."""
        if self.passed is not False:
            return ""
        f = self.factor
        cause, fixed = {
            "quat_wxyz": (CAUSES["quat_wxyz"], "with the quaternions read as w-x-y-z"),
            "inverted": (CAUSES["inverted"], "with the poses inverted"),
            "quat_wxyz_inverted": (CAUSES["quat_wxyz_inverted"], "with both undone"),
            "depth_scale": (f"{CAUSES['depth_scale']}: the depths are "
                            + (f"{1 / f:.3g}x too large" if f < 1 else f"{f:.3g}x too small")
                            + f" for the poses (depth scale {self.depth_scale / f:.4g}, not "
                            f"{self.depth_scale:g}, would fit; or the poses are in other "
                            "units)", f"with the depths x{f:.3g}"),
            "focal": (f"{CAUSES['focal']}: a focal length x{f:.3g} would fit",
                      f"with the focal length x{f:.3g}"),
        }.get(self.cause, (CAUSES["unknown"], ""))
        how = (f"{self.fixed_px:.1f} px {fixed}" if fixed else
               "and no single fix (quaternion order, inverted poses, depth scale, focal "
               "length) helps")
        return ((f"recording {self.recording}: " if named else "")
                + f"likely cause: {cause}; matched features of neighbouring frames "
                f"reproject with a median error of {self.median_px:.1f} px, {how} (a "
                f"correct map: <= {PASS_MEDIAN_PX:g} px; {self.n_pairs} frame pairs)")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                for k, v in d.items()}


@dataclass
class PoseCheck:
    """The check of a map's recordings (``check_poses``)."""

    recordings: list[RecordingCheck]
    seconds: float

    @property
    def passed(self) -> bool:
        """False when a recording failed (one that could not be checked does not fail)."""
        return all(r.passed is not False for r in self.recordings)

    def failures(self) -> list[RecordingCheck]:
        return [r for r in self.recordings if r.passed is False]

    def message(self) -> str:
        named = len(self.recordings) > 1
        return "; ".join(r.message(named) for r in self.failures())

    def raise_if_failed(self, where: object = None, hint: str | None = None) -> None:
        if not self.passed:
            raise PoseCheckError(self.message(), where=where, hint=hint)

    def to_dict(self) -> dict[str, Any]:
        return {"passed": self.passed, "threshold_px": PASS_MEDIAN_PX,
                "seconds": round(self.seconds, 4),
                "recordings": [r.to_dict() for r in self.recordings]}


# ---------------------------------------------------------------------- the check


def check_poses(data: MapData, recordings: list[int] | None = None,
                max_pairs: int = MAX_PAIRS) -> PoseCheck:
    """Check the mapped frames of ``recordings`` (positions in ``data.recordings``;
    None = all) of a map (built or read): see the module docstring."""
    t0 = time.perf_counter()
    which = range(len(data.recordings)) if recordings is None else recordings
    out = []
    for r in which:
        frames = np.flatnonzero(np.asarray(data.frames.recording) == r)
        pairs = _pairs(data, frames, max_pairs)
        out.append(_score_recording(r, data.recordings[r].name, data.recordings[r].camera,
                                    data, pairs))
    check = PoseCheck(out, time.perf_counter() - t0)
    for rc in check.recordings:
        logger.info("pose check %s: median %.2f px over %d reprojections of %d pairs%s",
                    rc.recording, rc.median_px, rc.n_errors, rc.n_pairs,
                    "" if rc.passed else f" -- {rc.cause or 'not checked'}")
    return check


def _partner_candidates(poses: np.ndarray, k: int) -> list[int]:
    """Later frames (positions in ``poses``) to pair with frame k, best first: the first
    reaching the target baseline, then the farthest, then the next frame."""
    stop = min(len(poses), k + 1 + PARTNER_WINDOW)
    if stop <= k + 1:
        return []
    later = poses[k + 1:stop]
    dist = np.linalg.norm(later[:, :3] - poses[k, :3], axis=1)
    turn = quat_angles_deg(later[:, 3:7], np.broadcast_to(poses[k, 3:7], later[:, 3:7].shape))
    ok = turn <= MAX_TURN_DEG
    reach = np.flatnonzero(ok & ((dist >= TARGET_BASELINE_M) | (turn >= TARGET_TURN_DEG)))
    out = []
    if len(reach):
        out.append(int(reach[0]))
    if ok.any():
        out.append(int(np.flatnonzero(ok)[np.argmax(dist[ok])]))
    out.append(0)
    return list(dict.fromkeys(k + 1 + j for j in out))


def _pairs(data: MapData, frames: np.ndarray, max_pairs: int) -> list[_Pair]:
    """Up to ``max_pairs`` matched pairs of the mapped frames ``frames`` (one recording,
    in sequence order), their first frames spread evenly over the recording."""
    from reloc.retrieval.index import threads_here

    if len(frames) < 2:
        return []
    # one OpenMP thread: a pair is a small search (1000 x 1000), and a parallel region
    # waits a scheduler slice per barrier on a busy machine (~20x slower, measured)
    with threads_here(1):
        return _match_pairs(data, frames, max_pairs)


def _match_pairs(data: MapData, frames: np.ndarray, max_pairs: int) -> list[_Pair]:
    from reloc.retrieval.matching import nearest_query, ratio_matches

    poses = np.asarray(data.frames.t_world_cam, np.float64)[frames]
    anchors = np.unique(np.linspace(0, len(frames) - 2, min(max_pairs, len(frames) - 1))
                        .round().astype(np.int64))
    feats = data.features
    out = []
    for k in anchors:
        a = int(frames[k])
        sa = data.frame_slice(a)
        desc_a = np.asarray(feats.descriptors[sa])
        depth_a = np.asarray(feats.depth_m[sa])
        for j in _partner_candidates(poses, int(k))[:2]:
            b = int(frames[j])
            sb = data.frame_slice(b)
            desc_b = np.asarray(feats.descriptors[sb])
            qa, tb, _ = ratio_matches(desc_a, desc_b, RATIO, MAX_HAMMING)
            if len(qa):  # mutual: a's descriptor is also b's feature's nearest of a
                keep = nearest_query(desc_a, desc_b[tb]) == qa
                qa, tb = qa[keep], tb[keep]
            ra, rb = qa + sa.start, tb + sb.start
            undist = (np.asarray(feats.keypoints_undist[ra], np.float64),
                      np.asarray(feats.keypoints_undist[rb], np.float64))
            keep = _epipolar_inliers(*undist)
            qa, tb, ra, rb = qa[keep], tb[keep], ra[keep], rb[keep]
            undist = (undist[0][keep], undist[1][keep])
            depth_b = np.asarray(feats.depth_m[sb])
            n_depth = np.isfinite(depth_a[qa]).sum() + np.isfinite(depth_b[tb]).sum()
            if n_depth < 2 * MIN_MATCHES:
                continue
            out.append(_Pair(
                a, b,
                (np.asarray(feats.keypoints[ra])[:, :2].astype(np.float64),
                 np.asarray(feats.keypoints[rb])[:, :2].astype(np.float64)),
                undist,
                (depth_a[qa].astype(np.float64), depth_b[tb].astype(np.float64)),
                (poses[k], poses[j])))
            break
    return out


def _epipolar_inliers(px_a: np.ndarray, px_b: np.ndarray) -> np.ndarray:
    """Which matches (undistorted pixels of the two frames) agree with one epipolar
    geometry: a fundamental matrix by RANSAC (OpenCV, ``EPIPOLAR_PX`` from its epipolar
    line). It uses neither poses nor depths, so it cannot hide a mistake in them; it
    removes the wrong matches, which dominate between frames far apart (a sparse map of
    a camera turning round an object) and would fail a correct map."""
    import cv2

    keep = np.zeros(len(px_a), bool)
    if len(px_a) < 8:
        return keep
    _, mask = cv2.findFundamentalMat(px_a, px_b, cv2.FM_RANSAC, EPIPOLAR_PX, 0.999)
    if mask is not None:
        keep[:] = mask.ravel().astype(bool)
    return keep


# ----------------------------------------------------------------- scoring


def _quat_wxyz(p: np.ndarray) -> np.ndarray:
    """The pose with its quaternion columns read as w x y z."""
    q = p[3:7]
    return np.concatenate([p[:3], [q[1], q[2], q[3], q[0]]])


_POSE_READINGS = {
    "as_given": pose_tum_to_matrix,
    "quat_wxyz": lambda p: pose_tum_to_matrix(_quat_wxyz(p)),
    "inverted": lambda p: np.linalg.inv(pose_tum_to_matrix(p)),
    "quat_wxyz_inverted": lambda p: np.linalg.inv(pose_tum_to_matrix(_quat_wxyz(p))),
}


class _Scorer:
    """Reprojection errors of one recording's pairs (both directions of each) under a
    reading of the poses, a depth factor and a focal factor, vectorised over the
    matches: the pixels, depths and source-target pairs are gathered once."""

    def __init__(self, pairs: list[_Pair], camera: Camera):
        self.camera = camera
        self.pairs = pairs
        src_raw, dst_raw, src_uv, dst_uv, z, group = [], [], [], [], [], []
        for i, pr in enumerate(pairs):
            for src, dst in ((0, 1), (1, 0)):
                ok = np.isfinite(pr.depth_m[src])
                src_raw.append(pr.kp_raw[src][ok])
                dst_raw.append(pr.kp_raw[dst][ok])
                src_uv.append(pr.kp_undist[src][ok])
                dst_uv.append(pr.kp_undist[dst][ok])
                z.append(pr.depth_m[src][ok])
                group.append(np.full(int(ok.sum()), 2 * i + (src == 1)))
        def cat(xs: list[np.ndarray], w: int) -> np.ndarray:
            return np.concatenate(xs) if xs else np.zeros((0, w))

        self.src_raw, self.dst_raw = cat(src_raw, 2), cat(dst_raw, 2)
        self.src_uv, self.dst_uv = cat(src_uv, 2), cat(dst_uv, 2)
        self.z = cat(z, 1).reshape(-1)
        self.group = cat(group, 1).reshape(-1).astype(np.int64)
        self._motion: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._pixels: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.z)

    def motion(self, reading: str) -> tuple[np.ndarray, np.ndarray]:
        """Per match: R (M, 3, 3) and t (M, 3) of X_dst = R X_src + t under a reading."""
        if reading not in self._motion:
            read = _POSE_READINGS[reading]
            T = np.zeros((2 * len(self.pairs), 4, 4))
            for i, pr in enumerate(self.pairs):
                Ta, Tb = read(pr.pose[0]), read(pr.pose[1])
                T[2 * i] = np.linalg.solve(Tb, Ta)  # a -> b
                T[2 * i + 1] = np.linalg.solve(Ta, Tb)  # b -> a
            self._motion[reading] = (T[self.group, :3, :3], T[self.group, :3, 3])
        return self._motion[reading]

    def pixels(self, focal: float) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted source and target pixels under a focal factor."""
        if focal == 1.0:
            return self.src_uv, self.dst_uv
        if focal not in self._pixels:
            cam = _scaled(self.camera, focal)
            self._pixels[focal] = (cam.undistort_points(self.src_raw),
                                   cam.undistort_points(self.dst_raw))
        return self._pixels[focal]

    def errors(self, reading: str = "as_given", depth: float = 1.0,
               focal: float = 1.0) -> np.ndarray:
        """(M,) pixels; ``BEHIND_PX`` for a point that lands behind the target camera."""
        cam = _scaled(self.camera, focal)
        src, dst = self.pixels(focal)
        R, t = self.motion(reading)
        X = cam.backproject(src, self.z * depth)
        Xd = np.einsum("mij,mj->mi", R, X) + t
        front = Xd[:, 2] > 0.01
        err = np.full(len(Xd), BEHIND_PX)
        err[front] = np.linalg.norm(cam.project(Xd[front]) - dst[front], axis=1)
        return np.minimum(err, BEHIND_PX)

    def median(self, **kw: Any) -> float:
        return float(np.median(self.errors(**kw))) if len(self) else float("nan")

    def best_factor(self, name: str, factors: np.ndarray) -> tuple[float, float]:
        """The factor (of ``factors``, then refined between its neighbours) with the
        lowest median, and that median."""
        meds = np.array([self.median(**{name: float(f)}) for f in factors])
        i = int(np.argmin(meds))
        fine = np.geomspace(factors[max(i - 1, 0)], factors[min(i + 1, len(factors) - 1)], 9)
        fmeds = np.array([self.median(**{name: float(f)}) for f in fine])
        j = int(np.argmin(fmeds))
        return float(fine[j]), float(fmeds[j])


def _scaled(cam: Camera, focal: float) -> Camera:
    """The camera with its focal lengths times ``focal``."""
    if focal == 1.0:
        return cam
    import dataclasses

    return dataclasses.replace(cam, fx=cam.fx * focal, fy=cam.fy * focal)


def _score_recording(index: int, name: str, camera: Camera, data: MapData,
                     pairs: list[_Pair]) -> RecordingCheck:
    scorer = _Scorer(pairs, camera)
    errors = scorer.errors()
    if pairs:
        dist = [float(np.linalg.norm(p.pose[0][:3] - p.pose[1][:3])) for p in pairs]
        turn = [float(quat_angles_deg(p.pose[0][3:7], p.pose[1][3:7])) for p in pairs]
        base, rot = float(np.median(dist)), float(np.median(turn))
    else:
        base = rot = float("nan")
    median = float(np.median(errors)) if len(errors) else float("nan")
    rc = RecordingCheck(index, name, len(pairs), len(errors), median, None, base, rot,
                        depth_scale=camera.depth_scale)
    if len(pairs) < MIN_PAIRS:
        return rc
    # every map: the pose readings and the usual depth-unit mix-ups (cheap: no search)
    alts = {k: scorer.median(reading=k) for k in _POSE_READINGS if k != "as_given"}
    units = {f: scorer.median(depth=f) for f in UNIT_FACTORS}
    best_unit = min(units, key=lambda f: units[f])
    if median <= PASS_MEDIAN_PX and not _explains(min([*alts.values(), units[best_unit]]),
                                                  median):
        rc.passed = True
        return rc
    rc.passed = False
    depth_f, alts["depth_scale"] = scorer.best_factor("depth", DEPTH_FACTORS)
    if abs(np.log(depth_f / best_unit)) < np.log(1.15):  # a unit mix-up: say it so
        depth_f, alts["depth_scale"] = best_unit, units[best_unit]
    focal_f, alts["focal"] = scorer.best_factor("focal", FOCAL_FACTORS)
    rc.alternatives_px = {k: round(v, 3) for k, v in alts.items()}
    cause = min(alts, key=lambda k: alts[k])
    if _explains(alts[cause], median):
        rc.cause, rc.fixed_px = cause, alts[cause]
        rc.factor = {"depth_scale": depth_f, "focal": focal_f}.get(cause, 1.0)
    else:
        rc.cause = "unknown"
    return rc


def _explains(alternative_px: float, median_px: float) -> bool:
    """An alternative explains the matches: it passes, and by ``FIX_GAIN`` better."""
    return alternative_px <= PASS_MEDIAN_PX and alternative_px * FIX_GAIN <= median_px


def check_map(path: str | Path, max_pairs: int = MAX_PAIRS) -> PoseCheck:
    """``check_poses`` of every recording of the map file ``path`` (``reloc info --check``)."""
    from reloc.mapfile.mapdb import read_map

    return check_poses(read_map(path, load_index=False), max_pairs=max_pairs)
