"""Pose files for a recording of any layout (``build-map --poses``, ``evaluate --groundtruth``).

Formats, told apart by the first data row (``detect_pose_format``; ``#`` and blank lines skipped):

* ``tum``: ``timestamp tx ty tz qx qy qz qw`` (``reloc.io.tum.read_trajectory``): ``t_world_cam``,
  scalar-last quaternion. Matched to the frames by time (interpolated, see ``reloc.io.tum``);
  7-Scenes / ScanNet frames carry the stamps of ``reloc.io.layouts`` (frame number / 30 Hz).
* ``names``: ``name qw qx qy qz tx ty tz [focal_px]`` (COLMAP's image order; the 7-Scenes and
  12-Scenes SfM pseudo ground truth of Brachmann et al., ICCV 2021): the world-to-camera pose
  ``X_cam = R(q) X_world + t`` with a scalar-first quaternion, converted once on reading to
  ``t_world_cam`` (camera centre ``-R^T t``). The focal length is read and not used.

Names are matched to frames by ``name_key``: the path with a final image extension (``.png``,
``.jpg``, ...) and then a 7-Scenes ``.color`` marker removed, so ``seq-01/frame-000000.color.png``
(the release) is ``seq-01/frame-000000``, as is the JPEG copy ``seq-01/frame-000000.color.jpg``;
TUM's ``rgb/1305031102.175304.png`` is ``rgb/1305031102.175304`` (the decimal point stays). A
name matches a frame when its key is the trailing part of the frame's key (the absolute path of
the frame's image), so ``seq-01/frame-000000`` matches in the scene folder and in ``seq-01``,
but not in ``seq-02``. A name matching two frames, or a frame matched by two names, is an error.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from reloc.core.errors import FormatError, SequenceError
from reloc.core.geometry import cam_from_world_to_tum, quat_xyzw_to_matrix
from reloc.io.tum import (
    NO_POSE_GAP,
    NO_POSE_OUTSIDE,
    QUAT_NORM_TOL,
    PathOrHandle,
    Sequence,
    Trajectory,
    _file_digest,
    _float,
    _lines,
    interpolate_poses,
    pose_coverage,
    read_trajectory,
)

logger = logging.getLogger(__name__)

FORMAT_TUM = "tum"
FORMAT_NAMES = "names"
POSE_FORMATS = (FORMAT_TUM, FORMAT_NAMES)
NO_POSE_NOT_IN_FILE = "no_pose_not_in_file"  # a frame the names file does not list

_NAMES_COLUMNS = ("name", "qw", "qx", "qy", "qz", "tx", "ty", "tz", "focal_px")
_NAMES_HINT = "rows: name qw qx qy qz tx ty tz [focal_px] (world-to-camera, COLMAP order)"
_IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")
_COLOR_MARKER = ".color"  # 7-Scenes: frame-NNNNNN.color.png


def is_number(token: str) -> bool:
    """Whether a text token parses as a float."""
    try:
        float(token)
    except ValueError:
        return False
    return True


def _data_rows(source: PathOrHandle):
    for name, lineno, raw in _lines(source):
        text = raw.strip()
        if text and not text.startswith("#"):
            yield name, lineno, text.split()


def detect_pose_format(source: str | Path) -> str:
    """``FORMAT_TUM`` or ``FORMAT_NAMES`` from the first data row of a pose file: 8 numbers
    is TUM; a name that is not a number followed by 7 or 8 numbers is a names list; a file
    without rows is TUM. Anything else raises ``FormatError`` naming the file and line."""
    for name, lineno, tokens in _data_rows(source):
        if len(tokens) == 8 and all(is_number(t) for t in tokens):
            return FORMAT_TUM
        if len(tokens) in (8, 9) and not is_number(tokens[0]) \
                and all(is_number(t) for t in tokens[1:]):
            return FORMAT_NAMES
        raise FormatError(
            f"not a pose row ({len(tokens)} columns): {' '.join(tokens)[:80]!r}",
            where=f"{name}:{lineno}",
            hint="TUM: timestamp tx ty tz qx qy qz qw; or name qw qx qy qz tx ty tz [focal_px]")
    return FORMAT_TUM  # no rows: the TUM reader says so, at line 1


@dataclass(frozen=True)
class NamedPoses:
    """A names pose file: names (N,) as written; t_world_cam (N, 7) tx ty tz qx qy qz qw
    (converted from world-to-camera); focal_px (N,) NaN where absent; lines (N,) the file's
    line of each row; path: the file's name."""

    names: list[str]
    t_world_cam: np.ndarray
    focal_px: np.ndarray
    lines: list[int]
    path: str

    def __len__(self) -> int:
        return len(self.names)


def read_named_poses(source: PathOrHandle) -> NamedPoses:
    """Read a names pose file (``name qw qx qy qz tx ty tz [focal_px]`` per row, world to
    camera). Strict: a wrong column count, a token that is not a finite number, a quaternion
    whose norm is off by more than ``QUAT_NORM_TOL`` (smaller deviations are normalised) or a
    name given twice raises ``FormatError`` naming the file and line."""
    names: list[str] = []
    poses: list[np.ndarray] = []
    focal: list[float] = []
    lines: list[int] = []
    seen: dict[str, int] = {}
    name = str(source) if isinstance(source, (str, Path)) else "<stream>"
    n_cols: int | None = None
    for name, lineno, tokens in _data_rows(source):
        where = f"{name}:{lineno}"
        if len(tokens) not in (8, 9) or (n_cols is not None and len(tokens) != n_cols):
            expected = "8 or 9" if n_cols is None else str(n_cols)
            raise FormatError(f"expected {expected} columns (name qw qx qy qz tx ty tz "
                              f"[focal_px]), found {len(tokens)}: {' '.join(tokens)[:80]!r}",
                              where=where)
        n_cols = len(tokens)
        values = [_float(tok, name, lineno, i + 2, _NAMES_COLUMNS[i + 1])
                  for i, tok in enumerate(tokens[1:])]
        qw, qx, qy, qz = values[0:4]
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise FormatError(f"quaternion (qw qx qy qz) has norm {norm:.4g}, expected 1 "
                              f"(tolerance {QUAT_NORM_TOL})", where=where, hint=_NAMES_HINT)
        if tokens[0] in seen:
            raise FormatError(f"{tokens[0]} is given twice (first at line {seen[tokens[0]]})",
                              where=where)
        seen[tokens[0]] = lineno
        R_cam_world = quat_xyzw_to_matrix(np.array([qx, qy, qz, qw]) / norm)
        poses.append(cam_from_world_to_tum(R_cam_world, np.array(values[4:7])))
        focal.append(values[7] if len(values) == 8 else math.nan)
        names.append(tokens[0])
        lines.append(lineno)
    if not names:
        raise FormatError("no pose rows", where=name, hint=_NAMES_HINT)
    return NamedPoses(names, np.array(poses, np.float64).reshape(-1, 7),
                      np.array(focal, np.float64), lines, name)


def name_key(name: str | Path) -> tuple[str, ...]:
    """The key a frame is matched by (module docstring): the path's parts, the last one
    without a final image extension (any case) and then without a ``.color`` marker."""
    parts = [p for p in PurePosixPath(str(name).replace("\\", "/")).parts if p not in ("/", ".")]
    if not parts:
        return ()
    last = parts[-1]
    if last.lower().endswith(_IMAGE_EXTENSIONS):
        last = last[:last.rindex(".")]
    if last.lower().endswith(_COLOR_MARKER):
        last = last[:-len(_COLOR_MARKER)]
    return (*parts[:-1], last)


def match_names(seq: Sequence, names: list[str], lines: list[int], path: str
                ) -> dict[int, int]:
    """Frame position in ``seq.frames`` -> row of ``names`` for every name that matches a
    frame (module docstring); names that match none are left out. A name matching two
    frames, or two names matching one frame, raises ``FormatError`` at the name's line."""
    root = Path(os.path.abspath(seq.root))
    frame_keys = [name_key(root / f.rgb) for f in seq.frames]
    by_length: dict[int, dict[tuple[str, ...], list[int]]] = {}
    out: dict[int, int] = {}
    for row, (text, lineno) in enumerate(zip(names, lines, strict=True)):
        key = name_key(text)
        n = len(key)
        if n == 0:
            continue
        if n not in by_length:
            table: dict[tuple[str, ...], list[int]] = {}
            for i, fk in enumerate(frame_keys):
                if len(fk) >= n:
                    table.setdefault(fk[-n:], []).append(i)
            by_length[n] = table
        hits = by_length[n].get(key, [])
        if len(hits) > 1:
            raise FormatError(
                f"{text} matches {len(hits)} frames of {seq.root} ("
                + ", ".join(seq.frames[i].rgb for i in hits[:3]) + ")",
                where=f"{path}:{lineno}", hint="name the sequence folder too (seq-XX/...)")
        if hits:
            i = hits[0]
            if i in out:
                raise FormatError(f"{text} poses frame {seq.frames[i].rgb} again (line "
                                  f"{lines[out[i]]} did)", where=f"{path}:{lineno}")
            out[i] = row
    return out


def pose_recording(seq: Sequence, path: str | Path, nearest_fallback: bool = True) -> Sequence:
    """``seq`` with its frames posed from the pose file at ``path`` (either format) instead
    of the layout's poses: a frame the file does not pose gets ``t_world_cam`` None and a
    reason in ``no_pose_reason`` (``no_pose_not_in_file``, ``no_pose_outside_trajectory`` or
    ``no_pose_trajectory_gap``). nearest_fallback: TUM files only, as ``interpolate_poses``
    (True for ``--poses``, False for a ground truth). ``poses_source`` says where the poses came
    from (kind ``file``, format, path, sha256, n_samples, n_posed). Raises ``FormatError`` for a
    malformed file and ``SequenceError`` when it poses no frame."""
    path = Path(path)
    fmt = detect_pose_format(path)
    stamps = np.array([f.timestamp_s for f in seq.frames], np.float64)
    if fmt == FORMAT_TUM:
        traj = read_trajectory(path, min_samples=2 if nearest_fallback else 1)
        poses, valid = interpolate_poses(traj, stamps, seq.max_dt_s,
                                         nearest_fallback=nearest_fallback)
        reasons = [f"no_pose_{r}" if r else ""
                   for r in pose_coverage(traj, stamps, valid, seq.max_dt_s)]
        n_samples = len(traj)
    else:
        named = read_named_poses(path)
        rows = match_names(seq, named.names, named.lines, str(path))
        poses = np.full((len(seq.frames), 7), np.nan)
        valid = np.zeros(len(seq.frames), bool)
        for i, row in rows.items():
            poses[i] = named.t_world_cam[row]
            valid[i] = True
        reasons = ["" if v else NO_POSE_NOT_IN_FILE for v in valid]
        order = np.flatnonzero(valid)
        traj = Trajectory(stamps[order], poses[order, :3].copy(), poses[order, 3:].copy())
        n_samples = len(named)
        if len(rows) < len(named):
            logger.info("%s: %d of its %d names are not frames of %s", path,
                        len(named) - len(rows), len(named), seq.root)
    if not valid.any():
        hint = ("the frames are matched by name (name_key: seq-XX/frame-NNNNNN)"
                if fmt == FORMAT_NAMES else "the frames are matched by time (the layout's "
                "stamps: 7-Scenes and ScanNet frame number / 30 Hz)")
        raise SequenceError(f"{path} poses no frame of this folder", where=seq.root, hint=hint)
    frames = [dataclasses.replace(f, t_world_cam=poses[i].copy() if valid[i] else None)
              for i, f in enumerate(seq.frames)]
    no_pose = {f.index: r for f, r in zip(seq.frames, reasons, strict=True) if r}
    kinds = ((f"no_pose_{NO_POSE_OUTSIDE}", f"no_pose_{NO_POSE_GAP}") if fmt == FORMAT_TUM
             else (NO_POSE_NOT_IN_FILE,))
    dropped = {"no_depth": sum(f.depth is None for f in frames),
               **{k: sum(r == k for r in no_pose.values()) for k in kinds}}
    source = {"kind": "file", "format": fmt, "path": str(path.resolve()),
              "sha256": _file_digest(path), "n_samples": n_samples, "n_posed": int(valid.sum())}
    if len(traj):
        source["span_s"] = [float(traj.timestamps_s[0]), float(traj.timestamps_s[-1])]
    logger.info("%s: %d of %d frames posed from %s (%s format)", seq.root, int(valid.sum()),
                len(frames), path, fmt)
    return dataclasses.replace(seq, frames=frames, groundtruth=traj, dropped=dropped,
                               poses_source=source, no_pose_reason=no_pose)


__all__ = ["FORMAT_NAMES", "FORMAT_TUM", "NO_POSE_NOT_IN_FILE", "POSE_FORMATS", "NamedPoses",
           "detect_pose_format", "match_names", "name_key", "pose_recording",
           "read_named_poses"]
