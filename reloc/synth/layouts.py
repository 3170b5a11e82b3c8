"""The synthetic room written in the 7-Scenes and ScanNet layouts (``reloc synth --layout``).

The scene and camera path are those of ``reloc.synth.sequence`` (same seed, same world);
frame ``i`` is rendered at path time ``i * STEP_S``. Both layouts are read back by
``reloc.io.layouts``, whose docstring gives the file formats.

* 7-Scenes: colour with the ``7scenes`` preset's colour camera, depth rendered from its
  depth camera (585 px focal length, placed by ``T_color_depth``), so reading it needs the
  registration. The last quarter of the frames is the test sequence ``seq-03`` (a later
  stretch of the path: new viewpoints), the others are ``seq-01`` (first half) and
  ``seq-02``; split files name them.
* ScanNet: colour JPEG of ``SCANNET_COLOR`` (half ScanNet's 1296 x 968), depth PNG of
  ``SCANNET_DEPTH`` (another focal length and principal point), ``intrinsic/*.txt``; the
  pose of every frame with ``i % 9 == 4`` is written as -inf (ScanNet's "no pose").
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from reloc.core.camera import PRESETS
from reloc.core.errors import SequenceError
from reloc.synth.render import FAR_M
from reloc.synth.scene import _check_seed, make_scene
from reloc.synth.sequence import (
    START_TIMESTAMP,
    _check_out_dir,
    _write_png,
    camera_poses,
    staging_folder,
    synthesize_sequence,
)

STEP_S = 0.2  # path time between consecutive frames (about 6 cm at the path's peak speed)
SEVEN_SCENES_SEQUENCES = {"train": (1, 2), "test": (3,)}
# ScanNet-like cameras: (fx, fy, cx, cy, width, height)
SCANNET_COLOR = (585.0, 585.0, 323.5, 241.5, 648, 484)
SCANNET_DEPTH = (288.0, 289.0, 160.5, 118.5, 320, 240)

_OWN_7SCENES = frozenset({"seq-01", "seq-02", "seq-03", "TrainSplit.txt", "TestSplit.txt"})
_OWN_SCANNET = frozenset({"color", "depth", "pose", "intrinsic"})


@dataclass(frozen=True, eq=False)
class LayoutInfo:
    """What ``synthesize_layout`` wrote: per frame (in path order) the colour image
    (relative to ``out_dir``), its split ("train" / "test" / None) and the exact
    T_world_cam (4x4, metres) it was rendered from (also for frames written without a
    pose)."""

    out_dir: Path
    layout: str
    seed: int
    rgb: tuple[str, ...]
    split: tuple[str | None, ...]
    T_world_cam_4x4: np.ndarray  # (N, 4, 4)
    pose_written: tuple[bool, ...]


def _poses(n_frames: int, seed: int) -> np.ndarray:
    times = START_TIMESTAMP + STEP_S * np.arange(n_frames)
    R, t = camera_poses(times, seed)
    T = np.tile(np.eye(4), (n_frames, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, t
    return T


def _matrix_text(M: np.ndarray, sep: str, fmt: str) -> str:
    return "".join(sep.join(format(v, fmt) for v in row) + "\n" for row in M)


def _render(scene, T_world_cam: np.ndarray, cam: tuple) -> tuple[np.ndarray, np.ndarray]:
    fx, fy, cx, cy, w, h = cam
    return scene.render(T_world_cam[:3, :3], T_world_cam[:3, 3], fx, fy, cx, cy, w, h)


def _depth_units(depth_m: np.ndarray, invalid: int) -> np.ndarray:
    ok = (depth_m > 0) & (depth_m <= FAR_M)
    return np.where(ok, np.rint(depth_m * 1000.0), invalid).astype(np.uint16)


def _seven_scenes(tmp: Path, T: np.ndarray, scene) -> tuple[list[str], list, list[bool]]:
    cam = PRESETS["7scenes"]
    d = cam.depth_camera
    assert d is not None
    color = (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
    depth = (d.fx, d.fy, d.cx, d.cy, d.width, d.height)
    n = len(T)
    n_train = n - n // 4
    counts: dict[int, int] = {}
    rgb, split = [], []
    for i in range(n):
        seq = 3 if i >= n_train else (1 if i < n_train / 2 else 2)
        k = counts.get(seq, 0)
        counts[seq] = k + 1
        folder = tmp / f"seq-{seq:02d}"
        folder.mkdir(exist_ok=True)
        bgr, _ = _render(scene, T[i], color)
        _, depth_m = _render(scene, T[i] @ d.T_color_depth_4x4, depth)  # T_world_depth
        stem = f"frame-{k:06d}"
        _write_png(folder / f"{stem}.color.png", bgr)
        _write_png(folder / f"{stem}.depth.png", _depth_units(depth_m, cam.depth_invalid))
        (folder / f"{stem}.pose.txt").write_text(_matrix_text(T[i], "\t", ".7e"))
        rgb.append(f"seq-{seq:02d}/{stem}.color.png")
        split.append("test" if seq in SEVEN_SCENES_SEQUENCES["test"] else "train")
    for kind, name in (("train", "TrainSplit.txt"), ("test", "TestSplit.txt")):
        (tmp / name).write_text("".join(f"sequence{s}\n" for s in SEVEN_SCENES_SEQUENCES[kind]))
    return rgb, split, [True] * n


def _scannet(tmp: Path, T: np.ndarray, scene) -> tuple[list[str], list, list[bool]]:
    for sub in ("color", "depth", "pose", "intrinsic"):
        (tmp / sub).mkdir()
    for name, (fx, fy, cx, cy, _, _) in (("color", SCANNET_COLOR), ("depth", SCANNET_DEPTH)):
        K = np.array([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float)
        (tmp / "intrinsic" / f"intrinsic_{name}.txt").write_text(_matrix_text(K, " ", ".6f"))
        (tmp / "intrinsic" / f"extrinsic_{name}.txt").write_text(
            _matrix_text(np.eye(4), " ", ".6f"))
    rgb, written = [], []
    for i in range(len(T)):
        bgr, _ = _render(scene, T[i], SCANNET_COLOR)
        _, depth_m = _render(scene, T[i], SCANNET_DEPTH)
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
        if not ok:
            raise SequenceError("cannot encode JPEG", where=tmp / "color" / f"{i}.jpg")
        (tmp / "color" / f"{i}.jpg").write_bytes(buf.tobytes())
        _write_png(tmp / "depth" / f"{i}.png", _depth_units(depth_m, 0))
        lost = i % 9 == 4
        pose = np.full((4, 4), -np.inf) if lost else T[i]
        (tmp / "pose" / f"{i}.txt").write_text(_matrix_text(pose, " ", ".6f"))
        rgb.append(f"color/{i}.jpg")
        written.append(not lost)
    return rgb, [None] * len(T), written


def synthesize_layout(out_dir: str | Path, layout: str = "tum", n_frames: int = 60,
                      seed: int = 0, *, overwrite: bool = False) -> LayoutInfo:
    """Write the synthetic room in ``layout`` ("tum", "7scenes" or "scannet") to
    ``out_dir`` (atomically; an existing folder only with ``overwrite``, and only when it
    holds nothing but such an output). Raises ``SequenceError`` for bad arguments."""
    out_dir = Path(out_dir)
    if layout == "tum":
        info = synthesize_sequence(out_dir, n_frames=n_frames, seed=seed, overwrite=overwrite)
        rel = [str(p.relative_to(out_dir)) for p in info.rgb_paths]
        return LayoutInfo(out_dir, layout, info.seed, tuple(rel), (None,) * len(rel),
                          info.T_world_cam, (True,) * len(rel))
    if layout not in ("7scenes", "scannet"):
        raise SequenceError(f"unknown layout {layout!r}", where="--layout",
                            hint="use tum, 7scenes or scannet")
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) \
            or n_frames < 4:
        raise SequenceError(f"n_frames must be an integer >= 4, got {n_frames!r}",
                            where="n_frames")
    seed = _check_seed(seed)
    _check_out_dir(out_dir, overwrite, _OWN_7SCENES if layout == "7scenes" else _OWN_SCANNET)
    T = _poses(int(n_frames), seed)
    scene = make_scene(seed)
    with staging_folder(out_dir) as tmp:
        write = _seven_scenes if layout == "7scenes" else _scannet
        rgb, split, written = write(tmp, T, scene)
    T.setflags(write=False)
    return LayoutInfo(out_dir, layout, seed, tuple(rgb), tuple(split), T, tuple(written))
