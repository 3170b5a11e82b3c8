"""Recording folders of other datasets, detected from their contents (``open_recording``).

* ``tum``: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` (``reloc.io.tum``; ICL-NUIM too).
* ``7scenes``: a scene folder of ``seq-XX/frame-NNNNNN.color.png`` (or ``.jpg``),
  ``.depth.png`` (uint16 mm, 65535 = none) and ``.pose.txt`` (4x4 T_world_cam, metres),
  with ``TrainSplit.txt`` / ``TestSplit.txt`` (``sequenceN`` per line) when present; or one
  ``seq-XX`` folder. Camera: the ``7scenes`` preset.
* ``scannet``: ``color/N.jpg``, ``depth/N.png`` (mm, 0 = none), ``pose/N.txt`` (4x4
  T_world_cam; rows of -inf/NaN: frame skipped, counted), ``intrinsic/intrinsic_color.txt``
  and ``intrinsic_depth.txt`` (4x4, K top-left); the depth camera is registered to colour.

Every layout gives a ``reloc.io.tum.Sequence``. Frames without timestamps are stamped at
``FRAME_RATE_HZ`` from their number (7-Scenes: plus ``SEQUENCE_SPAN_S`` per sequence
number), the same whether a sequence is opened alone or in its scene. A folder of any
layout can be posed from a pose file instead of its own poses (``reloc.io.posefiles``: a TUM
trajectory matched by time, or a names list such as the 7-Scenes SfM pseudo ground truth,
matched by name).
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from reloc.core.camera import PRESETS, Camera, DepthCamera
from reloc.core.errors import FormatError, SequenceError
from reloc.core.geometry import matrix_to_pose_tum, rigidity_problem
from reloc.io.layout_kinds import LAYOUT_7SCENES, LAYOUT_SCANNET, LAYOUT_TUM, LAYOUTS
from reloc.io.posefiles import FORMAT_TUM, detect_pose_format, is_number, pose_recording
from reloc.io.tum import (
    DEFAULT_MAX_DT_S,
    Frame,
    PathOrHandle,
    Sequence,
    Trajectory,
    _lines,
    load_sequence,
)

logger = logging.getLogger(__name__)

FRAME_RATE_HZ = 30.0  # nominal rate of the Kinect / Structure sensor recordings
SEQUENCE_SPAN_S = 100_000.0  # 7-Scenes: sequence k starts at k * this (seconds)
SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}
NO_POSE_FILE = "no_pose_file"  # no pose file next to the colour image
INVALID_POSE = "invalid_pose"  # a pose of -inf / NaN (ScanNet marks lost tracking so)

_SEQ_DIR = re.compile(r"^seq-(\d+)$")
_SEVEN_COLOR = re.compile(r"^frame-(\d+)\.color\.(png|jpg)$")
_SPLIT_LINE = re.compile(r"^sequence(\d+)$", re.IGNORECASE)
_NUMBERED = re.compile(r"^(\d+)\.(jpg|png)$")


def _has_frames(folder: Path) -> bool:
    try:
        return any(_SEVEN_COLOR.match(p.name) for p in folder.iterdir())
    except OSError:
        return False


def _seq_dirs(root: Path) -> dict[int, Path]:
    try:
        return {int(m.group(1)): p for p in root.iterdir()
                if p.is_dir() and (m := _SEQ_DIR.match(p.name))}
    except OSError:
        return {}


def detect_layout(root: str | Path) -> str:
    """The layout of a recording folder (``LAYOUTS``); ``tum`` when nothing else fits,
    so that ``reloc.io.tum.load_sequence`` says what is missing."""
    root = Path(root)
    if (root / "rgb.txt").exists() or not root.is_dir():
        return LAYOUT_TUM
    if (root / "color").is_dir() and (root / "pose").is_dir():
        return LAYOUT_SCANNET
    if _has_frames(root) or any((root / f).is_file() for f in SPLIT_FILES.values()) \
            or any(_has_frames(p) for p in _seq_dirs(root).values()):
        return LAYOUT_7SCENES
    return LAYOUT_TUM


def count_frames(root: str | Path) -> int:
    """Colour frames of a folder without reading them (an upper bound of the mappable
    frames; 0 when it cannot be told -- ``open_recording`` then says why)."""
    root = Path(root)
    try:
        layout = detect_layout(root)
        if layout == LAYOUT_TUM:
            with open(root / "rgb.txt", "rb") as f:
                return sum(1 for ln in f if ln.strip() and not ln.lstrip().startswith(b"#"))
        if layout == LAYOUT_SCANNET:
            return sum(1 for p in (root / "color").iterdir() if _NUMBERED.match(p.name))
        folders = [root] if _has_frames(root) else list(_seq_dirs(root).values())
        return sum(1 for d in folders for p in d.iterdir() if _SEVEN_COLOR.match(p.name))
    except (OSError, ValueError):
        return 0


# --------------------------------------------------------------------- 4x4 text files


def read_matrix_4x4(source: PathOrHandle) -> tuple[np.ndarray, list[int], str]:
    """A 4x4 matrix as 4 rows of 4 numbers (blank and ``#`` lines skipped; -inf, inf and
    nan are read as such). Returns the (4, 4) float64 matrix, the line of each row and
    the file's name; a malformed file raises ``FormatError`` naming the line."""
    rows: list[list[float]] = []
    lines: list[int] = []
    name = str(source) if isinstance(source, (str, Path)) else "<stream>"
    for name, lineno, raw in _lines(source):
        text = raw.strip()
        if not text or text.startswith("#"):
            continue
        tokens = text.split()
        if len(rows) == 4:
            raise FormatError(f"a fifth row: {text[:60]!r}", where=f"{name}:{lineno}",
                              hint="a 4x4 matrix has 4 rows of 4 numbers")
        if len(tokens) != 4:
            raise FormatError(f"expected 4 columns of a 4x4 matrix, found {len(tokens)}: "
                              f"{text[:60]!r}", where=f"{name}:{lineno}")
        try:
            rows.append([float(t) for t in tokens])
        except ValueError:
            bad = next(t for t in tokens if not is_number(t))
            raise FormatError(f"not a number: {bad!r}", where=f"{name}:{lineno}") from None
        lines.append(lineno)
    if len(rows) != 4:
        raise FormatError(f"{len(rows)} rows, a 4x4 matrix has 4",
                          where=f"{name}:{lines[-1] if lines else 1}")
    return np.asarray(rows, np.float64), lines, name


def read_pose_4x4(source: PathOrHandle) -> np.ndarray | None:
    """A camera-to-world pose file (4x4, metres) -> (7,) t_world_cam tx ty tz qx qy qz qw;
    None for a pose of -inf / NaN values (ScanNet's "no pose"). A matrix that is not
    rigid raises ``FormatError`` naming the file and the row's line."""
    T_world_cam_4x4, lines, name = read_matrix_4x4(source)
    if not np.isfinite(T_world_cam_4x4).all():
        return None
    problem = rigidity_problem(T_world_cam_4x4)
    if problem:
        raise FormatError(f"not a rigid camera-to-world pose: {problem[0]}",
                          where=f"{name}:{lines[problem[1]]}")
    return matrix_to_pose_tum(T_world_cam_4x4)


def read_intrinsics_4x4(path: Path) -> np.ndarray:
    """ScanNet's ``intrinsic_*.txt``: a 4x4 matrix with K in the top-left -> K (3, 3)."""
    M, lines, name = read_matrix_4x4(path)
    K = M[:3, :3]
    if not np.isfinite(M).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 1] != 0 \
            or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise FormatError("not an intrinsic matrix [[fx 0 cx] [0 fy cy] [0 0 1]] in the "
                          "top-left", where=f"{name}:{lines[0]}")
    return K


# ------------------------------------------------------------------------- 7-Scenes


def read_split(path: Path, root: Path) -> list[int]:
    """Sequence numbers of a ``TrainSplit.txt`` / ``TestSplit.txt`` (``sequenceN`` per
    line); a malformed line or a sequence without its ``seq-XX`` folder raises, naming
    the split file and line."""
    have = _seq_dirs(root)
    out: list[int] = []
    for name, lineno, raw in _lines(path):
        text = raw.strip()
        if not text or text.startswith("#"):
            continue
        m = _SPLIT_LINE.match(text)
        if not m:
            raise FormatError(f"expected 'sequenceN', found {text[:60]!r}",
                              where=f"{name}:{lineno}")
        n = int(m.group(1))
        if n not in have:
            raise SequenceError(f"{text} names folder seq-{n:02d}, which is missing",
                                where=f"{name}:{lineno}")
        out.append(n)
    return out


def _frame(root: Path, index: int, stamp: float, color: Path, depth: Path, pose_file: Path,
           split: str | None, no_pose: dict[int, str]) -> Frame:
    """One frame of a layout with a pose file per frame; ``no_pose`` gets the reason
    when it has no pose (no file, or a pose of -inf / NaN)."""
    pose = None
    if pose_file.is_file():
        pose = read_pose_4x4(pose_file)
        if pose is None:
            no_pose[index] = INVALID_POSE
    else:
        no_pose[index] = NO_POSE_FILE
    has_depth = depth.is_file()
    return Frame(index=index, timestamp_s=stamp, rgb=str(color.relative_to(root)),
                 depth=str(depth.relative_to(root)) if has_depth else None,
                 depth_timestamp_s=stamp if has_depth else None, t_world_cam=pose,
                 split=split)


def _seven_frames(root: Path, folder: Path, seq_number: int, split: str | None,
                  first_index: int, no_pose: dict[int, str]) -> list[Frame]:
    frames = []
    found = sorted((int(m.group(1)), p.name) for p in folder.iterdir()
                   if (m := _SEVEN_COLOR.match(p.name)))
    for number, color in found:
        stem = color.split(".")[0]  # frame-NNNNNN
        frames.append(_frame(root, first_index + len(frames),
                             seq_number * SEQUENCE_SPAN_S + number / FRAME_RATE_HZ,
                             folder / color, folder / f"{stem}.depth.png",
                             folder / f"{stem}.pose.txt", split, no_pose))
    return frames


def _load_seven_scenes(root: Path) -> tuple[list[Frame], dict[int, str], dict[str, list[int]]]:
    no_pose: dict[int, str] = {}
    if _has_frames(root):  # one seq-XX folder
        m = _SEQ_DIR.match(root.resolve().name)
        number = int(m.group(1)) if m else 0
        return _seven_frames(root, root, number, None, 0, no_pose), no_pose, {}
    dirs = _seq_dirs(root)
    splits = {kind: read_split(root / name, root) for kind, name in SPLIT_FILES.items()
              if (root / name).is_file()}
    both = set(splits.get("train", [])) & set(splits.get("test", []))
    if both:
        raise SequenceError(f"sequence{min(both)} is in both {SPLIT_FILES['train']} and "
                            f"{SPLIT_FILES['test']}", where=root / SPLIT_FILES["test"])
    role = {n: kind for kind, ns in splits.items() for n in ns}
    numbers = sorted(role) if splits else sorted(dirs)
    frames: list[Frame] = []
    for n in numbers:
        frames += _seven_frames(root, dirs[n], n, role.get(n), len(frames), no_pose)
    return frames, no_pose, splits


# -------------------------------------------------------------------------- ScanNet


def _image_size(path: Path) -> tuple[int, int]:
    from reloc.io.images import read_depth, read_gray

    img = read_depth(path) if path.parent.name == "depth" else read_gray(path)
    return img.shape[1], img.shape[0]


def scannet_camera(root: Path, color: Path, depth: Path | None) -> Camera:
    """The camera of a ScanNet export: ``intrinsic/intrinsic_color.txt`` for colour (size
    of ``color``), ``intrinsic_depth.txt`` for the depth sensor (size of ``depth``), the
    extrinsic taken as identity; mm depth, no distortion."""
    K = read_intrinsics_4x4(root / "intrinsic" / "intrinsic_color.txt")
    w, h = _image_size(color)
    depth_camera = None
    if depth is not None:
        Kd = read_intrinsics_4x4(root / "intrinsic" / "intrinsic_depth.txt")
        wd, hd = _image_size(depth)
        depth_camera = DepthCamera(Kd[0, 0], Kd[1, 1], Kd[0, 2], Kd[1, 2], wd, hd)
    return Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], (0.0,) * 5, w, h, 1000.0,
                  f"{root.resolve().name}-intrinsics", depth_camera=depth_camera)


def _load_scannet(root: Path) -> tuple[list[Frame], dict[int, str], Camera]:
    for rel in ("depth", "intrinsic/intrinsic_color.txt", "intrinsic/intrinsic_depth.txt"):
        if not (root / rel).exists():
            raise SequenceError(f"{rel} is missing", where=root,
                                hint="a ScanNet export has color/, depth/, pose/ and intrinsic/")
    found = sorted((int(m.group(1)), p.name) for p in (root / "color").iterdir()
                   if (m := _NUMBERED.match(p.name)))
    frames: list[Frame] = []
    no_pose: dict[int, str] = {}
    for number, color in found:
        frames.append(_frame(root, len(frames), number / FRAME_RATE_HZ, root / "color" / color,
                             root / "depth" / f"{number}.png", root / "pose" / f"{number}.txt",
                             None, no_pose))
    if not frames:
        raise SequenceError("color/ holds no N.jpg images", where=root / "color")
    first_depth = next((root / f.depth for f in frames if f.depth), None)
    return frames, no_pose, scannet_camera(root, root / frames[0].rgb, first_depth)


# ------------------------------------------------------------------------ the reader


def open_recording(root: str | Path, max_dt_s: float = DEFAULT_MAX_DT_S,
                   check_files: bool = True, poses: str | Path | None = None,
                   nearest_fallback: bool = True) -> Sequence:
    """Read a recording folder of any layout (``detect_layout``) as a ``Sequence``.

    TUM folders go to ``reloc.io.tum.load_sequence`` (with ``max_dt_s``, ``check_files``).
    poses: a pose file (TUM trajectory or names list, ``reloc.io.posefiles``) posing the
    frames instead of the layout's own poses (``groundtruth.txt``, per-frame pose files);
    nearest_fallback: a frame between two distant TUM samples takes the nearest one within
    ``max_dt_s`` (True for ``--poses``; False for a ground truth, as ``groundtruth.txt``).
    Raises ``SequenceError`` / ``FormatError`` naming the file (and line).
    """
    root = Path(root)
    layout = detect_layout(root)
    fmt = None if poses is None else detect_pose_format(poses)
    if layout == LAYOUT_TUM:
        if fmt != FORMAT_TUM:  # the layout's ground truth, or a names list posing the frames
            seq = load_sequence(root, max_dt_s=max_dt_s, check_files=check_files,
                                require_groundtruth=poses is None)
            return seq if poses is None else pose_recording(seq, poses, nearest_fallback)
        return load_sequence(root, max_dt_s=max_dt_s, check_files=check_files, poses=poses,
                             nearest_fallback=nearest_fallback)
    seq = _open_layout(root, layout, max_dt_s, require_poses=poses is None)
    return seq if poses is None else pose_recording(seq, poses, nearest_fallback)


def _open_layout(root: Path, layout: str, max_dt_s: float, require_poses: bool) -> Sequence:
    """A 7-Scenes or ScanNet folder with its own poses (a frame without one is allowed
    when ``require_poses`` is False: the caller poses the frames from a file)."""
    splits: dict[str, list[int]] = {}
    if layout == LAYOUT_SCANNET:
        frames, no_pose, camera = _load_scannet(root)
    else:
        frames, no_pose, splits = _load_seven_scenes(root)
        camera = PRESETS["7scenes"]
        if not frames:
            raise SequenceError("no frame-NNNNNN.color.png in the sequences", where=root)
    posed = [f for f in frames if f.t_world_cam is not None]
    if not posed and require_poses:
        raise SequenceError("no frame has a valid pose", where=root)
    poses_tum = np.array([f.t_world_cam for f in posed]).reshape(-1, 7)
    traj = Trajectory(np.array([f.timestamp_s for f in posed]), poses_tum[:, :3].copy(),
                      poses_tum[:, 3:].copy())
    dropped = {"no_depth": sum(f.depth is None for f in frames),
               NO_POSE_FILE: sum(v == NO_POSE_FILE for v in no_pose.values()),
               INVALID_POSE: sum(v == INVALID_POSE for v in no_pose.values())}
    source = {"kind": "groundtruth", "layout": layout, "format": "pose_4x4",
              "path": str(root.resolve()), "n_samples": len(traj)}
    if len(traj):
        source["span_s"] = [float(traj.timestamps_s[0]), float(traj.timestamps_s[-1])]
    if splits:
        source["splits"] = {k: [f"sequence{n}" for n in v] for k, v in splits.items()}
    logger.info("%s: %s layout, %d colour frames, %d without depth, %d without a pose "
                "(%d invalid)", root, layout, len(frames), dropped["no_depth"], len(no_pose),
                dropped[INVALID_POSE])
    return Sequence(root=root, frames=frames, groundtruth=traj, max_dt_s=max_dt_s,
                    n_depth=len(frames) - dropped["no_depth"], dropped=dropped,
                    poses_source=source, layout=layout, camera=camera,
                    no_pose_reason=no_pose)


__all__ = ["FRAME_RATE_HZ", "INVALID_POSE", "LAYOUTS", "NO_POSE_FILE", "SEQUENCE_SPAN_S",
           "count_frames", "detect_layout", "open_recording", "read_matrix_4x4",
           "read_pose_4x4", "read_split"]
