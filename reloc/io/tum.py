"""Reading and writing the TUM RGB-D benchmark's text formats, and associating them.

Formats (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats)
------------------------------------------------------------------------
* ``rgb.txt`` / ``depth.txt``: ``timestamp filename`` per line (2 columns).
* ``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw`` per line (8 columns):
  the pose of the camera's optical centre in the world (motion-capture) frame,
  i.e. ``t_world_cam`` and the rotation ``R_world_cam`` as a unit quaternion in
  scalar-last (x, y, z, w) order.
* Lines starting with ``#`` are comments; blank lines are ignored.

The readers are strict: every problem raises ``FormatError`` naming the file, the
line number, the column count and the offending token. Timestamps must increase
strictly. Quaternions within ``QUAT_NORM_TOL`` of unit length are normalised;
others are rejected. q and -q are the same rotation; we keep the sign as read.

Association (``load_sequence``): every colour frame gets the nearest depth frame within
``max_dt_s`` (0.02 s) and a pose interpolated between the two bracketing samples (linear
translation, slerp rotation) when both lie within ``max_dt_s``; with a ``poses`` file (any
SLAM run, keyframes only too) instead of ground truth, else the nearest sample within
``max_dt_s`` (``pose_coverage`` says why the other frames have none).
"""

from __future__ import annotations

import io
import logging
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TextIO, Union

import numpy as np

from reloc.core.errors import FormatError, SequenceError

if TYPE_CHECKING:
    from reloc.core.camera import Camera

logger = logging.getLogger(__name__)

PathOrHandle = Union[str, Path, TextIO]  # noqa: UP007 - a runtime alias

DEFAULT_MAX_DT_S = 0.02
QUAT_NORM_TOL = 0.01  # |‖q‖ - 1| above this is an error, below it q is normalised
TIME_EPS_S = 1e-6  # slack on time tolerances: float64 timestamps near 1.3e9 s resolve ~2e-7 s


@dataclass(frozen=True)
class Trajectory:
    """Timestamped poses ``t_world_cam``.

    timestamps_s: (N,) float64, strictly increasing; positions_xyz: (N, 3) float64
    metres; quats_xyzw: (N, 4) float64 unit quaternions of R_world_cam.
    """

    timestamps_s: np.ndarray
    positions_xyz: np.ndarray
    quats_xyzw: np.ndarray

    def __len__(self) -> int:
        return len(self.timestamps_s)

    @property
    def poses_tum(self) -> np.ndarray:
        """(N, 7) rows tx ty tz qx qy qz qw."""
        return np.hstack([self.positions_xyz, self.quats_xyzw])


@dataclass(frozen=True)
class Frame:
    """One colour frame of a sequence.

    index: position in rgb.txt (0-based, among data rows); rgb / depth: paths
    relative to the sequence folder (depth None when no depth frame is close
    enough); t_world_cam: (7,) tx ty tz qx qy qz qw or None without ground truth;
    split: "train" / "test" when the folder's split files name it (``reloc.io.layouts``).
    """

    index: int
    timestamp_s: float
    rgb: str
    depth: str | None
    depth_timestamp_s: float | None
    t_world_cam: np.ndarray | None
    split: str | None = None


@dataclass
class Sequence:
    """A TUM RGB-D sequence folder with its frames associated.

    groundtruth: the trajectory the frames were posed from (``groundtruth.txt``, or
    the ``poses`` file of ``load_sequence``); poses_source: where it came from
    (``{"kind": "groundtruth" | "file", "path", "sha256", "n_samples", "span_s"}``).
    Other layouts (``reloc.io.layouts``) fill the same fields: layout names the layout,
    camera is the camera it implies (None for TUM), no_pose_reason says why a frame
    (by index) has no pose when that is not "no_groundtruth".
    """

    root: Path
    frames: list[Frame]
    groundtruth: Trajectory
    max_dt_s: float
    n_depth: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    poses_source: dict = field(default_factory=dict)
    layout: str = "tum"
    camera: Camera | None = None
    no_pose_reason: dict[int, str] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.root.resolve().name

    def path(self, relative: str) -> Path:
        return self.root / relative


# --------------------------------------------------------------------------- parsing


_LINE_BREAK = re.compile(r"\r\n|\r|\n")
_LINE_BREAK_B = re.compile(rb"\r\n|\r|\n")


def _read_source(source: PathOrHandle) -> tuple[str | bytes, str]:
    """The whole content of a path or an open handle (text or binary), and its name."""
    if isinstance(source, (str, Path)):
        path = Path(source)
        try:
            return path.read_bytes(), str(path)
        except FileNotFoundError:
            raise SequenceError("file not found", where=path) from None
        except IsADirectoryError:
            raise SequenceError("is a folder, expected a text file", where=path) from None
        except OSError as exc:
            raise SequenceError(f"cannot read: {exc.strerror or exc}", where=path) from None
    name = getattr(source, "name", None)
    name = str(name) if isinstance(name, str) else "<stream>"
    try:
        content = source.read()
    except UnicodeDecodeError:
        raise FormatError("not UTF-8 text", where=name) from None
    if not isinstance(content, (str, bytes)):
        raise TypeError(f"expected a text or binary stream, got {type(content).__name__}")
    return content, name


def _lines(source: PathOrHandle) -> Iterator[tuple[str, int, str]]:
    """(name, line number, text) of every line; line breaks LF, CRLF or CR; a UTF-8
    byte-order mark is skipped; bytes that are not UTF-8 raise FormatError at their line."""
    content, name = _read_source(source)
    if isinstance(content, bytes):
        raw_lines: list = _LINE_BREAK_B.split(content)
    else:
        raw_lines = _LINE_BREAK.split(content)
    for lineno, raw in enumerate(raw_lines, start=1):
        if isinstance(raw, bytes):
            try:
                raw = raw.decode("utf-8", errors="strict")
            except UnicodeDecodeError as exc:
                raise FormatError(f"not UTF-8 text (byte {raw[exc.start]:#04x} at column "
                                  f"{exc.start + 1})", where=f"{name}:{lineno}",
                                  hint="TUM list files are plain ASCII") from None
        if lineno == 1 and raw.startswith("\ufeff"):
            raw = raw[1:]
        yield name, lineno, raw


def _rows(source: PathOrHandle, n_cols: int, what: str) -> Iterator[tuple[str, int, list[str]]]:
    for name, lineno, raw in _lines(source):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        tokens = line.split()
        if len(tokens) != n_cols:
            raise FormatError(
                f"expected {n_cols} columns ({what}), found {len(tokens)}: {line[:80]!r}",
                where=f"{name}:{lineno}",
            )
        yield name, lineno, tokens


def _float(token: str, name: str, lineno: int, column: int, what: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise FormatError(
            f"column {column} ({what}) is not a number: {token!r}", where=f"{name}:{lineno}"
        ) from None
    if not math.isfinite(value):
        raise FormatError(
            f"column {column} ({what}) is not finite: {token!r}", where=f"{name}:{lineno}"
        )
    return value


def _check_increasing(stamps: list[float], lines: list[int], name: str) -> None:
    for i in range(1, len(stamps)):
        if stamps[i] <= stamps[i - 1]:
            kind = "duplicate" if stamps[i] == stamps[i - 1] else "decreasing"
            raise FormatError(
                f"{kind} timestamp {stamps[i]!r} (previous row: {stamps[i - 1]!r}); "
                "timestamps must increase", where=f"{name}:{lines[i]}",
            )


def _read_file_list(source: PathOrHandle) -> tuple[np.ndarray, list[str], list[int]]:
    stamps: list[float] = []
    names: list[str] = []
    lines: list[int] = []
    name = "<stream>"
    for name, lineno, tokens in _rows(source, 2, "timestamp filename"):
        stamps.append(_float(tokens[0], name, lineno, 1, "timestamp"))
        names.append(tokens[1])
        lines.append(lineno)
    _check_increasing(stamps, lines, name)
    return np.asarray(stamps, dtype=np.float64), names, lines


def read_file_list(source: PathOrHandle) -> tuple[np.ndarray, list[str]]:
    """Read ``rgb.txt`` / ``depth.txt``: returns timestamps_s (N,) float64 and file names."""
    stamps, names, _ = _read_file_list(source)
    return stamps, names


def read_trajectory(source: PathOrHandle, min_samples: int = 0) -> Trajectory:
    """Read a TUM trajectory (``groundtruth.txt`` or an estimate).

    min_samples: fewer data rows than this raise ``FormatError`` (at the last line).
    """
    cols = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
    data: list[list[float]] = []
    lines: list[int] = []
    name = str(source) if isinstance(source, (str, Path)) else "<stream>"
    for name, lineno, tokens in _rows(source, 8, "timestamp tx ty tz qx qy qz qw"):
        row = [_float(tok, name, lineno, i + 1, cols[i]) for i, tok in enumerate(tokens)]
        norm = math.sqrt(sum(v * v for v in row[4:8]))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise FormatError(
                f"quaternion (qx qy qz qw) has norm {norm:.4g}, expected 1 "
                f"(tolerance {QUAT_NORM_TOL})", where=f"{name}:{lineno}",
            )
        row[4:8] = [v / norm for v in row[4:8]]
        data.append(row)
        lines.append(lineno)
    _check_increasing([r[0] for r in data], lines, name)
    if len(data) < min_samples:
        raise FormatError(
            f"{len(data)} pose sample{'s' if len(data) != 1 else ''}, a trajectory needs at "
            f"least {min_samples}", where=f"{name}:{lines[-1] if lines else 1}",
            hint="rows: timestamp tx ty tz qx qy qz qw")
    arr = np.asarray(data, dtype=np.float64).reshape(-1, 8)
    return Trajectory(arr[:, 0].copy(), arr[:, 1:4].copy(), arr[:, 4:8].copy())


def write_trajectory(
    target: PathOrHandle,
    timestamps_s: np.ndarray,
    positions_xyz: np.ndarray,
    quats_xyzw: np.ndarray,
    header: str | None = None,
) -> None:
    """Write a TUM trajectory file: ``timestamp tx ty tz qx qy qz qw`` per line."""
    ts = np.asarray(timestamps_s, dtype=np.float64).reshape(-1)
    pos = np.asarray(positions_xyz, dtype=np.float64).reshape(-1, 3)
    quat = np.asarray(quats_xyzw, dtype=np.float64).reshape(-1, 4)
    if not (len(ts) == len(pos) == len(quat)):
        raise ValueError("timestamps, positions and quaternions differ in length")
    buf = io.StringIO()
    if header:
        for line in header.splitlines():
            buf.write(f"# {line}\n")
    buf.write("# timestamp tx ty tz qx qy qz qw\n")
    for t, p, q in zip(ts, pos, quat, strict=True):
        buf.write(f"{t:.6f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} "
                  f"{q[0]:.7f} {q[1]:.7f} {q[2]:.7f} {q[3]:.7f}\n")
    if isinstance(target, (str, Path)):
        Path(target).write_text(buf.getvalue(), encoding="utf-8")
    else:
        target.write(buf.getvalue())


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except (OSError, ValueError):  # name too long, NUL byte, ...
        return False


def _exists(path: Path) -> bool:
    try:
        return path.exists()
    except (OSError, ValueError):
        return False


# ------------------------------------------------------------------------ association


def nearest_within(stamps_s: np.ndarray, queries_s: np.ndarray, max_dt_s: float) -> np.ndarray:
    """Index of the nearest element of sorted ``stamps_s`` for each query, -1 if > max_dt_s."""
    stamps_s = np.asarray(stamps_s, dtype=np.float64)
    queries_s = np.asarray(queries_s, dtype=np.float64)
    if len(stamps_s) == 0:
        return np.full(len(queries_s), -1, dtype=np.int64)
    right = np.clip(np.searchsorted(stamps_s, queries_s), 0, len(stamps_s) - 1)
    left = np.clip(right - 1, 0, len(stamps_s) - 1)
    d_left = np.abs(queries_s - stamps_s[left])
    d_right = np.abs(stamps_s[right] - queries_s)
    best = np.where(d_left <= d_right, left, right)
    dist = np.minimum(d_left, d_right)
    return np.where(dist <= max_dt_s + TIME_EPS_S, best, -1).astype(np.int64)


def interpolate_poses(
    traj: Trajectory, queries_s: np.ndarray, max_dt_s: float = DEFAULT_MAX_DT_S,
    nearest_fallback: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Poses at ``queries_s`` by interpolation between the bracketing samples.

    A query gets a pose only if the samples just before and just after it (or
    one exactly at it) lie within ``max_dt_s``. Translation is linear, rotation
    is slerp. With ``nearest_fallback`` a query without such a pair takes the pose
    of the nearest sample when that lies within ``max_dt_s`` (keyframe-only
    trajectories: samples far apart are never interpolated between). Returns poses
    (M, 7) tx ty tz qx qy qz qw (NaN where invalid) and valid (M,) bool.
    """
    q = np.asarray(queries_s, dtype=np.float64).reshape(-1)
    out = np.full((len(q), 7), np.nan)
    valid = np.zeros(len(q), dtype=bool)
    ts = traj.timestamps_s
    if len(ts) == 0 or len(q) == 0:
        return out, valid
    hi = np.searchsorted(ts, q, side="left")  # ts[hi-1] < q <= ts[hi]
    exact = (hi < len(ts)) & (ts[np.minimum(hi, len(ts) - 1)] == q)
    inside = (hi > 0) & (hi < len(ts))
    lo = np.clip(hi - 1, 0, len(ts) - 1)
    hi_c = np.clip(hi, 0, len(ts) - 1)
    tol = max_dt_s + TIME_EPS_S
    ok = inside & (q - ts[lo] <= tol) & (ts[hi_c] - q <= tol)
    for i in np.flatnonzero(exact):
        j = hi[i]
        out[i, :3] = traj.positions_xyz[j]
        out[i, 3:] = traj.quats_xyzw[j]
        valid[i] = True
    todo = np.flatnonzero(ok & ~exact)
    if len(todo):
        a, b = lo[todo], hi_c[todo]
        w = (q[todo] - ts[a]) / (ts[b] - ts[a])
        out[todo, :3] = traj.positions_xyz[a] + w[:, None] * (
            traj.positions_xyz[b] - traj.positions_xyz[a]
        )
        from scipy.spatial.transform import Rotation, Slerp  # 0.5 s to import: only here

        rots = Rotation.from_quat(traj.quats_xyzw)
        for k, (ia, ib, wk) in enumerate(zip(a, b, w, strict=True)):
            slerp = Slerp([0.0, 1.0], rots[[ia, ib]])
            quat = slerp([wk]).as_quat()[0]
            # keep the hemisphere of the earlier sample so signs stay continuous
            if np.dot(quat, traj.quats_xyzw[ia]) < 0:
                quat = -quat
            out[todo[k], 3:] = quat
        valid[todo] = True
    if nearest_fallback:
        near = nearest_within(ts, q, max_dt_s)
        take = np.flatnonzero(~valid & (near >= 0))
        out[take, :3] = traj.positions_xyz[near[take]]
        out[take, 3:] = traj.quats_xyzw[near[take]]
        valid[take] = True
    return out, valid


NO_POSE_OUTSIDE = "outside_trajectory"  # before the first or after the last sample
NO_POSE_GAP = "trajectory_gap"  # between two samples, neither within max_dt_s


def pose_coverage(traj: Trajectory, queries_s: np.ndarray, valid: np.ndarray,
                  max_dt_s: float) -> list[str]:
    """Why each query without a pose (``valid`` False) has none: ``NO_POSE_OUTSIDE``
    or ``NO_POSE_GAP``; "" for the queries that have one."""
    q = np.asarray(queries_s, dtype=np.float64).reshape(-1)
    ts = traj.timestamps_s
    tol = max_dt_s + TIME_EPS_S
    out = []
    for t, ok in zip(q, valid, strict=True):
        if ok:
            out.append("")
        elif len(ts) == 0 or t < ts[0] - tol or t > ts[-1] + tol:
            out.append(NO_POSE_OUTSIDE)
        else:
            out.append(NO_POSE_GAP)
    return out


def _file_digest(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_sequence(
    root: str | Path, max_dt_s: float = DEFAULT_MAX_DT_S, check_files: bool = True,
    poses: str | Path | None = None, nearest_fallback: bool | None = None,
    require_groundtruth: bool = True,
) -> Sequence:
    """Read and associate a TUM RGB-D sequence folder.

    Every colour frame of rgb.txt becomes a ``Frame`` (in file order). Frames
    without depth or pose stay in the list (with ``depth``/``t_world_cam`` None)
    so that indices match rgb.txt; ``Sequence.dropped`` counts them by reason.
    poses: a TUM trajectory file to pose the frames from instead of
    ``groundtruth.txt`` (which is then not needed); see the module docstring.
    nearest_fallback: of ``interpolate_poses`` (default: with ``poses`` only).
    require_groundtruth False: without ``poses`` and ``groundtruth.txt`` the frames have no
    pose (``poses_source`` kind ``none``), for a caller that poses them itself
    (``reloc.io.posefiles.pose_recording``).
    """
    root = Path(root)
    if not _exists(root):
        raise SequenceError("sequence folder not found", where=root)
    if not root.is_dir():
        raise SequenceError("not a folder", where=root, hint="pass a TUM RGB-D sequence folder")
    try:
        empty = not any(root.iterdir())
    except OSError as exc:
        raise SequenceError(f"cannot list folder: {exc.strerror or exc}", where=root) from None
    if empty:
        raise SequenceError("folder is empty", where=root,
                            hint="a TUM RGB-D sequence has rgb.txt, depth.txt and groundtruth.txt")
    no_groundtruth = poses is None and not require_groundtruth \
        and not _exists(root / "groundtruth.txt")
    for required in ("rgb.txt", "depth.txt") + (("groundtruth.txt",) if poses is None
                                                and not no_groundtruth else ()):
        if (root / required).is_dir():
            raise SequenceError("is a folder, expected a text file", where=root / required)
        if not _is_file(root / required):
            raise SequenceError(
                f"{required} is missing", where=root,
                hint="a TUM RGB-D sequence has rgb.txt, depth.txt and groundtruth.txt",
            )
    if not (max_dt_s > 0 and math.isfinite(max_dt_s)):
        raise ValueError(f"max_dt must be a positive number of seconds, got {max_dt_s}")
    rgb_ts, rgb_names, rgb_lines = _read_file_list(root / "rgb.txt")
    depth_ts, depth_names, depth_lines = _read_file_list(root / "depth.txt")
    if no_groundtruth:
        gt_path = root / "groundtruth.txt"
        gt = Trajectory(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)))
        source_kind = "none"
    elif poses is None:
        gt_path = root / "groundtruth.txt"
        gt = read_trajectory(gt_path)
        source_kind = "groundtruth"
    else:
        gt_path = Path(poses)
        gt = read_trajectory(gt_path, min_samples=2)
        source_kind = "file"
    if len(rgb_ts) == 0:
        raise SequenceError("rgb.txt lists no frames", where=root / "rgb.txt")
    if len(gt) == 0 and not no_groundtruth:
        raise SequenceError("groundtruth.txt has no poses", where=root / "groundtruth.txt")
    if check_files:
        for list_name, names, lines in (("rgb.txt", rgb_names, rgb_lines),
                                        ("depth.txt", depth_names, depth_lines)):
            for rel, lineno in zip(names, lines, strict=True):
                if not _is_file(root / rel):
                    what = "is not a file" if _exists(root / rel) else "is missing on disk"
                    raise SequenceError(
                        f"{rel} (listed here) {what}", where=f"{root / list_name}:{lineno}",
                        hint="restore the file or remove its line")
    depth_idx = nearest_within(depth_ts, rgb_ts, max_dt_s)
    if nearest_fallback is None:
        nearest_fallback = poses is not None
    frame_poses, valid = interpolate_poses(gt, rgb_ts, max_dt_s,
                                           nearest_fallback=nearest_fallback)
    if not valid.any() and not no_groundtruth:
        raise SequenceError(
            f"no colour frame has {'ground truth' if poses is None else 'a pose'} within "
            f"{max_dt_s} s", where=gt_path,
            hint=f"check that rgb.txt and {gt_path.name} come from the same recording, "
            "or raise --max-dt",
        )
    frames = []
    for i, (t, name) in enumerate(zip(rgb_ts, rgb_names, strict=True)):
        j = int(depth_idx[i])
        frames.append(Frame(
            index=i, timestamp_s=float(t), rgb=name,
            depth=depth_names[j] if j >= 0 else None,
            depth_timestamp_s=float(depth_ts[j]) if j >= 0 else None,
            t_world_cam=frame_poses[i].copy() if valid[i] else None,
        ))
    dropped = {"no_depth": int((depth_idx < 0).sum())}
    if poses is None:
        dropped["no_groundtruth"] = int((~valid).sum())
    else:
        reasons = pose_coverage(gt, rgb_ts, valid, max_dt_s)
        for reason in (NO_POSE_OUTSIDE, NO_POSE_GAP):
            dropped[f"no_pose_{reason}"] = reasons.count(reason)
    source = {"kind": source_kind} if no_groundtruth else {
        "kind": source_kind, "format": "tum", "path": str(gt_path.resolve()),
        "sha256": _file_digest(gt_path), "n_samples": len(gt),
        "span_s": [float(gt.timestamps_s[0]), float(gt.timestamps_s[-1])]}
    logger.info(
        "%s: %d colour frames, %d depth frames, %d without depth within %.3f s, "
        "%d without a pose from %s", root, len(frames), len(depth_ts), dropped["no_depth"],
        max_dt_s, int((~valid).sum()), gt_path,
    )
    return Sequence(root=root, frames=frames, groundtruth=gt, max_dt_s=max_dt_s,
                    n_depth=len(depth_ts), dropped=dropped, poses_source=source)
