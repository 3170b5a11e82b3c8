"""Tracking a camera stream against a map, and the folder ``reloc track`` writes.

``track_stream`` feeds a ``reloc.io.streams`` stream to a ``reloc.localization.tracker.Tracker``
frame by frame and writes, into a hidden sibling swapped into place at the end:

``trajectory.txt``  the posed frames as a TUM trajectory (timestamp tx ty tz qx qy qz qw)
``frames.jsonl``    one line per frame (``TrackedFrame.to_dict``), written as it is tracked
``summary.json``    counts, frame rate, times per status and, with ground truth, the errors

Errors (``tracking_summary``), against the ground truth at each frame's own time, no
alignment (the map frame is the ground-truth frame): ATE = evo's APE of the translation
part over the posed frames with ground truth (RMSE, mean, median, max); RPE = evo's RPE
with a delta of one frame between consecutive posed frames (translation m, rotation
deg); frames off = posed frames more than 10 cm or 10 degrees from the ground truth.
An interrupted run (Ctrl-C) still writes the folder, with ``"interrupted": true``.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import shutil
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from reloc._version import __version__
from reloc.core.errors import EvaluationError
from reloc.core.fsutil import swap_into_place
from reloc.evaluation.metrics import error_stats, fraction, latency_stats
from reloc.evaluation.report import check_output_dir
from reloc.io.streams import FrameStream, StreamFrame
from reloc.localization.localize import QueryInput
from reloc.localization.tracker import (
    STATUS_LOST,
    STATUS_RELOCALIZED,
    STATUS_TRACKED,
    TrackedFrame,
    Tracker,
)

logger = logging.getLogger(__name__)

MARKER = ".reloc-track"  # names a folder written by track_stream (may be replaced)
OFF_M, OFF_DEG = 0.10, 10.0


@dataclass
class TrackResult:
    """What ``track_stream`` wrote: the summary (``summary.json``) and the folder."""

    summary: dict[str, Any]
    out_dir: Path


def check_track_dir(out_dir: str | Path, overwrite: bool) -> Path:
    """Fail early if the folder may not be written (not ours, or there and no overwrite)."""
    return check_output_dir(out_dir, overwrite, marker=MARKER, kind="a reloc track output")


def _query(frame: StreamFrame, tracker: Tracker) -> QueryInput:
    depth = frame.depth_raw
    cam = tracker.localizer.camera
    if depth is not None:
        h, w = depth.shape
        depth = cam.register_depth(depth) if (w, h) == cam.depth_size else None
    return QueryInput(frame.image, name=frame.name, timestamp_s=frame.timestamp_s,
                      depth_raw=depth, gt_t_world_cam=frame.gt_t_world_cam)


def _json_line(d: dict[str, Any]) -> str:
    return json.dumps(d, default=lambda o: o.item() if isinstance(o, np.generic)
                      else o.tolist())


def track_stream(stream: FrameStream | Iterable[StreamFrame], tracker: Tracker,
                 out_dir: str | Path, *, overwrite: bool = False,
                 progress: Callable[[Iterable], Iterable] | None = None,
                 info: dict[str, Any] | None = None) -> TrackResult:
    """Track every frame of ``stream`` and write ``out_dir`` (see the module docstring).

    progress: wraps the frame iterator (a tqdm bar: its postfix shows the lost frames);
    info: extra entries for ``summary.json`` (the map, the settings)."""
    out_dir = check_track_dir(out_dir, overwrite)
    parent = out_dir.parent if str(out_dir.parent) else Path(".")
    tmp = parent / f".{out_dir.name}.partial-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        tmp.mkdir()
    except OSError as exc:
        raise EvaluationError(f"cannot create folder: {exc.strerror or exc}", where=tmp) from exc
    records: list[dict[str, Any]] = []  # the numbers of each frame (no images)
    interrupted = False
    t0 = time.perf_counter()
    try:
        (tmp / MARKER).write_text(f"reloc {__version__} track output\n", encoding="utf-8")
        with open(tmp / "frames.jsonl", "w", encoding="utf-8") as jl, \
                open(tmp / "trajectory.txt", "w", encoding="utf-8") as tj:
            tj.write("# timestamp tx ty tz qx qy qz qw\n")
            frames = progress(stream) if progress is not None else stream
            n_lost = 0
            try:
                for frame in frames:
                    out = tracker.track(_query(frame, tracker))
                    jl.write(_json_line(out.to_dict()) + "\n")
                    if out.t_world_cam is not None and out.timestamp_s is not None:
                        p = out.t_world_cam
                        tj.write(f"{out.timestamp_s:.6f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} "
                                 f"{p[3]:.7f} {p[4]:.7f} {p[5]:.7f} {p[6]:.7f}\n")
                    records.append(_record(out, frame))
                    n_lost += out.status == STATUS_LOST
                    if hasattr(frames, "set_postfix"):
                        frames.set_postfix(lost=n_lost, refresh=False)  # type: ignore[attr-defined]
            except KeyboardInterrupt:
                interrupted = True
        wall_s = time.perf_counter() - t0
        summary = tracking_summary(records, wall_s)
        if isinstance(stream, FrameStream):
            summary["source"] = {"kind": stream.kind, "path": str(stream.path),
                                 "n_frames": stream.n_frames}
        summary.update(info or {})
        summary["interrupted"] = interrupted
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n",
                                          encoding="utf-8")
        swap_into_place(tmp, out_dir)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):
            raise EvaluationError(f"cannot write: {exc.strerror or exc}", where=out_dir) from exc
        raise
    if interrupted:
        raise KeyboardInterrupt
    return TrackResult(summary, out_dir)


def _record(out: TrackedFrame, frame: StreamFrame) -> dict[str, Any]:
    return {"status": out.status, "timestamp_s": out.timestamp_s,
            "t_world_cam": out.t_world_cam, "gt_t_world_cam": frame.gt_t_world_cam,
            "total_ms": out.timings_ms.get("total", np.nan)}


def tracking_summary(records: list[dict[str, Any]], wall_s: float | None = None
                     ) -> dict[str, Any]:
    """``summary.json`` from per-frame records (status, timestamp_s, t_world_cam,
    gt_t_world_cam, total_ms); see the module docstring for the errors."""
    status = [r["status"] for r in records]
    n = len(records)
    posed = [r for r in records if r["t_world_cam"] is not None]
    ms = {s: latency_stats([r["total_ms"] for r in records if r["status"] == s])
          for s in (STATUS_TRACKED, STATUS_RELOCALIZED, STATUS_LOST)}
    ms["all"] = latency_stats([r["total_ms"] for r in records])
    out: dict[str, Any] = {
        "n_frames": n,
        "n_posed": len(posed),
        "posed_rate": fraction(len(posed), n),
        "n_tracked": status.count(STATUS_TRACKED),
        "n_relocalized": status.count(STATUS_RELOCALIZED),
        "n_lost": status.count(STATUS_LOST),
        "ms": ms,
        "wall_s": wall_s,
        "frames_per_s": (n / wall_s) if wall_s else None,
    }
    with_gt = [r for r in posed if r["gt_t_world_cam"] is not None
               and r["timestamp_s"] is not None]
    out["n_with_groundtruth"] = sum(r["gt_t_world_cam"] is not None for r in records)
    out["groundtruth"] = out["n_with_groundtruth"] > 0
    if not out["groundtruth"]:
        return out
    from reloc.core.geometry import pose_errors

    est = np.array([r["t_world_cam"] for r in with_gt]).reshape(-1, 7)
    gt = np.array([r["gt_t_world_cam"] for r in with_gt]).reshape(-1, 7)
    stamps = np.array([r["timestamp_s"] for r in with_gt])
    te, re = pose_errors(est, gt) if len(est) else (np.zeros(0), np.zeros(0))
    out["n_posed_with_groundtruth"] = len(with_gt)
    out["posed_rate_with_groundtruth"] = fraction(len(with_gt), out["n_with_groundtruth"])
    out["trans_err_m"] = error_stats(te)
    out["rot_err_deg"] = error_stats(re)
    off = (te > OFF_M) | (re > OFF_DEG)
    out["n_off_10cm_10deg"] = int(off.sum())
    out.update(evo_errors(stamps, est, gt))
    return out


def evo_errors(stamps_s: np.ndarray, est: np.ndarray, gt: np.ndarray) -> dict[str, Any]:
    """ATE and RPE by evo (see the module docstring) of poses (N, 7) TUM order at the
    same stamps; ``{"ate_m": None, ...}`` when evo is not installed or N < 2."""
    empty = {"ate_m": None, "rpe_trans_m": None, "rpe_rot_deg": None}
    if len(stamps_s) < 2:
        return empty
    try:
        from evo import main_ape, main_rpe
        from evo.core.metrics import PoseRelation, Unit
        from evo.core.trajectory import PoseTrajectory3D
    except ImportError:
        logger.warning("evo is not installed: no ATE / RPE (pip install 'reloc[track]')")
        return empty

    def traj(p: np.ndarray) -> PoseTrajectory3D:
        return PoseTrajectory3D(positions_xyz=p[:, :3],
                                orientations_quat_wxyz=p[:, [6, 3, 4, 5]],
                                timestamps=np.asarray(stamps_s, np.float64))

    ref, ours = traj(gt), traj(est)

    def stats(res: Any) -> dict[str, Any]:
        return {k: float(res.stats[k]) for k in ("rmse", "mean", "median", "max")} | {
            "n": int(len(res.np_arrays["error_array"]))}

    ate = main_ape.ape(ref, ours, pose_relation=PoseRelation.translation_part, align=False,
                       correct_scale=False)
    rpe_t = main_rpe.rpe(ref, ours, pose_relation=PoseRelation.translation_part, delta=1,
                         delta_unit=Unit.frames, all_pairs=False, align=False)
    rpe_r = main_rpe.rpe(ref, ours, pose_relation=PoseRelation.rotation_angle_deg, delta=1,
                         delta_unit=Unit.frames, all_pairs=False, align=False)
    return {"ate_m": stats(ate), "rpe_trans_m": stats(rpe_t), "rpe_rot_deg": stats(rpe_r)}
