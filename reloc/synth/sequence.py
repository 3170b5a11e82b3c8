"""Writing a synthetic, noise-free RGB-D sequence in exact TUM RGB-D layout.

The camera path
---------------
Position = start point ``(0, 0, 1.3)`` plus, on each axis, a sum of two sines
(periods about 6-14 s, amplitudes about 0.3 / 0.2 / 0.12 m in x / y / z, peak
speed about 0.3 m/s); orientation = a yaw sweep of about +-12 deg, a pitch of
-10 deg +- 5 deg (looking slightly down) and a small roll. Amplitudes,
frequencies and phases are drawn from the seed. Like TUM ``fr1_xyz``,
consecutive frames overlap almost entirely and frames far apart still see the
same surfaces, at 1.4-4.5 m range.

Layout and conventions
----------------------
``out_dir`` receives exactly what a TUM RGB-D sequence folder holds::

    rgb/<timestamp>.png      8-bit BGR colour, width x height (640 x 480)
    depth/<timestamp>.png    uint16 depth, DEPTH_FACTOR = 5000 units per metre,
                             0 = no reading (nothing rendered or z > far clip)
    rgb.txt, depth.txt       "# color images" / "# depth maps" headers, then
                             "%.6f rgb/%.6f.png" rows
    groundtruth.txt          "# timestamp tx ty tz qx qy qz qw" rows at 100 Hz,
                             covering the frames with 0.5 s margin on each side
    camera.yaml              OpenCV / ORB-SLAM style intrinsics (no distortion)

Colour frames are at 30 Hz from timestamp ``1000000000.000000``; each depth
frame is stamped 4 ms after its colour frame but rendered from the colour
frame's pose (registered). Ground-truth poses are camera-to-world
(``T_world_cam``): ``t_world_cam`` is the camera centre in world coordinates and
``(qx, qy, qz, qw)`` is the unit quaternion of ``R_world_cam`` with ``qw >= 0``.
The camera frame is OpenCV's (x right, y down, z forward). Translations are
written with 6 decimals and quaternions with 7, so interpolating the 100 Hz
samples at a frame timestamp reproduces the rendering pose to a few micrometres.

The output is deterministic: the same arguments give byte-identical files.
Files are written into a hidden temporary sibling folder that is renamed to
``out_dir`` only when complete, so a crash never leaves something that looks
like a complete sequence.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from reloc.core.errors import CameraError, SequenceError
from reloc.core.fsutil import swap_into_place
from reloc.core.geometry import matrix_to_quat_xyzw
from reloc.synth.render import FAR_M, FOCAL_PX, SynthPlane
from reloc.synth.scene import _check_seed, _streams, make_scene

logger = logging.getLogger(__name__)

#: Depth PNG units per metre (TUM convention).
DEPTH_FACTOR = 5000.0
#: Colour frame rate.
FRAME_RATE_HZ = 30.0
#: Ground-truth sample rate.
GT_RATE_HZ = 100.0
#: Timestamp of the first colour frame, in seconds.
START_TIMESTAMP = 1_000_000_000.0
#: Depth frames are stamped this long after their colour frame, in seconds.
DEPTH_TIME_OFFSET_S = 0.004
#: Ground truth covers the frames with this margin on both ends, in seconds.
GT_MARGIN_S = 0.5

# Names this module writes into a sequence folder; ``overwrite`` only ever
# replaces a folder holding nothing else.
_OWN_ENTRIES = frozenset({"rgb", "depth", "rgb.txt", "depth.txt", "groundtruth.txt", "camera.yaml"})


# --------------------------------------------------------------------------
# Camera path
# --------------------------------------------------------------------------


def camera_poses(timestamps_s: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world poses of the synthetic path at given times.

    Parameters
    ----------
    timestamps_s : numpy.ndarray, shape (N,), seconds
        Absolute timestamps (the path time is ``timestamps_s - START_TIMESTAMP``).
    seed : int

    Returns
    -------
    R_world_cam : numpy.ndarray, shape (N, 3, 3)
        Rotation camera -> world, OpenCV camera axes.
    t_world_cam : numpy.ndarray, shape (N, 3), metres
        Camera centre in world coordinates.
    """
    _, _, rng = _streams(_check_seed(seed))
    s = np.atleast_1d(np.asarray(timestamps_s, dtype=np.float64)) - START_TIMESTAMP

    def sines(amp: float) -> np.ndarray:
        f = rng.uniform(1 / 14, 1 / 6, size=2)  # Hz
        phase = rng.uniform(0, 2 * np.pi, size=2)
        amps = amp * np.array([rng.uniform(0.8, 1.2), rng.uniform(0.15, 0.35)])
        return amps[0] * np.sin(2 * np.pi * f[0] * s + phase[0]) + amps[1] * np.sin(
            2 * np.pi * 2.3 * f[1] * s + phase[1]
        )

    t_world_cam = np.stack([0.0 + sines(0.30), 0.0 + sines(0.20), 1.3 + sines(0.12)], axis=1)
    yaw = np.deg2rad(sines(12.0))
    pitch = np.deg2rad(-10.0 + sines(5.0))
    roll = np.deg2rad(sines(2.0))
    # Base orientation: camera z -> world +y, camera x -> world +x, camera y -> world -z.
    R0 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    Rz_world = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    # Intrinsic "XZ": R_cam = Rx(pitch) @ Rz(roll), both about camera axes.
    R_cam = Rotation.from_euler("XZ", np.stack([pitch, roll], axis=1)).as_matrix()
    R_world_cam = Rz_world @ R0 @ R_cam
    return R_world_cam, t_world_cam


# --------------------------------------------------------------------------
# Sequence writer
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SynthInfo:
    """What :func:`synthesize_sequence` wrote.

    Attributes
    ----------
    out_dir : pathlib.Path
        The sequence folder.
    n_frames, seed, width, height : int
    fx, fy, cx, cy : float
        Pinhole intrinsics used for rendering, pixels (no distortion).
    depth_factor : float
        Depth PNG units per metre (5000).
    rgb_timestamps, depth_timestamps : tuple of float, seconds
        As written (parsed back from their ``%.6f`` strings).
    R_world_cam : numpy.ndarray, shape (n_frames, 3, 3)
        Exact rendering rotation of each frame (camera -> world).
    t_world_cam : numpy.ndarray, shape (n_frames, 3), metres
        Exact rendering camera centre of each frame.
    planes : tuple of SynthPlane
        Scene geometry, world frame.
    """

    out_dir: Path
    n_frames: int
    seed: int
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_factor: float
    rgb_timestamps: tuple[float, ...]
    depth_timestamps: tuple[float, ...]
    R_world_cam: np.ndarray
    t_world_cam: np.ndarray
    planes: tuple[SynthPlane, ...]

    @property
    def K(self) -> np.ndarray:
        """Camera matrix, shape (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def rgb_paths(self) -> list[Path]:
        """Colour image files, in frame order."""
        return [self.out_dir / "rgb" / f"{t:.6f}.png" for t in self.rgb_timestamps]

    @property
    def depth_paths(self) -> list[Path]:
        """Depth image files, in frame order."""
        return [self.out_dir / "depth" / f"{t:.6f}.png" for t in self.depth_timestamps]

    @property
    def T_world_cam(self) -> np.ndarray:
        """Exact 4x4 camera-to-world poses, shape (n_frames, 4, 4)."""
        T = np.tile(np.eye(4), (self.n_frames, 1, 1))
        T[:, :3, :3] = self.R_world_cam
        T[:, :3, 3] = self.t_world_cam
        return T


def _camera_yaml(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> str:
    return (
        "%YAML:1.0\n"
        f"Camera.fx: {fx:.1f}\n"
        f"Camera.fy: {fy:.1f}\n"
        f"Camera.cx: {cx:.1f}\n"
        f"Camera.cy: {cy:.1f}\n"
        "Camera.k1: 0.0\n"
        "Camera.k2: 0.0\n"
        "Camera.p1: 0.0\n"
        "Camera.p2: 0.0\n"
        "Camera.k3: 0.0\n"
        f"Camera.width: {width}\n"
        f"Camera.height: {height}\n"
        f"DepthMapFactor: {DEPTH_FACTOR:.1f}\n"
    )


def _write_png(path: Path, image: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise SequenceError("cannot encode PNG", where=path)
    path.write_bytes(buf.tobytes())


def _check_out_dir(out_dir: Path, overwrite: bool, own: frozenset[str] = _OWN_ENTRIES) -> None:
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise SequenceError("exists and is not a folder", where=out_dir)
    entries = {p.name for p in out_dir.iterdir()}
    if not entries:
        return
    if not overwrite:
        raise SequenceError(
            "folder exists and is not empty",
            where=out_dir,
            hint="pass overwrite=True to replace it",
        )
    foreign = sorted(entries - own)
    if foreign:
        raise SequenceError(
            f"refusing to overwrite a folder that holds other files ({', '.join(foreign[:5])})",
            where=out_dir,
            hint="choose an empty or new folder",
        )


@contextlib.contextmanager
def staging_folder(out_dir: Path) -> Iterator[Path]:
    """A hidden temporary sibling of ``out_dir`` to fill; renamed to ``out_dir`` when the
    block ends normally (``swap_into_place``; the caller checked ``out_dir`` before),
    deleted otherwise. Write failures raise ``SequenceError``."""
    parent = out_dir.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".partial", dir=parent))
        # mkdtemp makes the folder 0700; the sequence gets the umask's permissions instead
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o777 & ~umask)
    except OSError as exc:
        raise SequenceError(f"cannot create folder: {exc.strerror or exc}", where=parent) from exc
    try:
        yield tmp
        swap_into_place(tmp, out_dir)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise SequenceError(f"cannot write sequence: {exc}", where=out_dir) from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def synthesize_sequence(
    out_dir: str | Path,
    n_frames: int = 60,
    seed: int = 0,
    *,
    width: int = 640,
    height: int = 480,
    overwrite: bool = False,
) -> SynthInfo:
    """Write a synthetic noise-free RGB-D sequence in TUM RGB-D layout.

    Parameters
    ----------
    out_dir : str or pathlib.Path
        Sequence folder to create. Must not exist or be empty, unless
        ``overwrite`` is true (then a previous sequence folder is replaced; a
        folder holding files other than a sequence's is never deleted).
    n_frames : int
        Number of colour/depth frame pairs, >= 1 (30 Hz).
    seed : int
        Non-negative; selects scene jitter, textures and camera path.
    width, height : int, pixels
        Image size; ``fx = fy = 525``, ``cx = (width - 1) / 2``,
        ``cy = (height - 1) / 2``.
    overwrite : bool
        Replace an existing non-empty sequence folder.

    Returns
    -------
    SynthInfo
        Intrinsics, timestamps, exact poses and scene planes.

    Raises
    ------
    SequenceError
        Bad ``n_frames`` or ``out_dir``, or writing fails.
    CameraError
        Bad ``width`` / ``height``.
    RelocError
        Bad ``seed``.
    """
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 1:
        raise SequenceError(f"n_frames must be an integer >= 1, got {n_frames!r}", where="n_frames")
    n_frames = int(n_frames)
    seed = _check_seed(seed)
    for name, value in (("width", width), ("height", height)):
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, np.integer))
            or not (16 <= value <= 8192)
        ):
            raise CameraError(f"{name} must be an integer in [16, 8192], got {value!r}", where=name)
    width, height = int(width), int(height)
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, overwrite)

    t_start = time.perf_counter()
    fx = fy = FOCAL_PX
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0

    rgb_names = [f"{START_TIMESTAMP + i / FRAME_RATE_HZ:.6f}" for i in range(n_frames)]
    depth_names = [
        f"{START_TIMESTAMP + i / FRAME_RATE_HZ + DEPTH_TIME_OFFSET_S:.6f}" for i in range(n_frames)
    ]
    rgb_ts = np.array([float(s) for s in rgb_names])
    depth_ts = np.array([float(s) for s in depth_names])
    R_world_cam, t_world_cam = camera_poses(rgb_ts, seed)

    # Ground truth: 100 Hz on a grid of whole centiseconds around the frames.
    k0 = math.floor((rgb_ts[0] - GT_MARGIN_S) * GT_RATE_HZ)
    k1 = math.ceil((rgb_ts[-1] + DEPTH_TIME_OFFSET_S + GT_MARGIN_S) * GT_RATE_HZ)
    gt_names = [f"{k / GT_RATE_HZ:.4f}" for k in range(k0, k1 + 1)]
    gt_ts = np.array([float(s) for s in gt_names])
    R_gt, t_gt = camera_poses(gt_ts, seed)
    q_gt = np.stack([matrix_to_quat_xyzw(R) for R in R_gt])  # w >= 0

    scene = make_scene(seed)

    with staging_folder(out_dir) as tmp:
        (tmp / "rgb").mkdir()
        (tmp / "depth").mkdir()
        for i in range(n_frames):
            bgr, depth_m = scene.render(
                R_world_cam[i], t_world_cam[i], fx, fy, cx, cy, width, height
            )
            depth_units = np.where(
                (depth_m > 0) & (depth_m <= FAR_M), np.rint(depth_m * DEPTH_FACTOR), 0
            ).astype(np.uint16)
            _write_png(tmp / "rgb" / f"{rgb_names[i]}.png", bgr)
            _write_png(tmp / "depth" / f"{depth_names[i]}.png", depth_units)

        (tmp / "camera.yaml").write_text(_camera_yaml(fx, fy, cx, cy, width, height))
        gt_lines = [
            "# ground truth trajectory\n",
            "# file: 'synthetic'\n",
            "# timestamp tx ty tz qx qy qz qw\n",
        ]
        gt_lines += [
            f"{name} {t[0]:.6f} {t[1]:.6f} {t[2]:.6f} {q[0]:.7f} {q[1]:.7f} {q[2]:.7f} {q[3]:.7f}\n"
            for name, t, q in zip(gt_names, t_gt, q_gt, strict=True)
        ]
        (tmp / "groundtruth.txt").write_text("".join(gt_lines))
        # The lists last: a folder with rgb.txt was written completely.
        for kind, header, names in (
            ("depth", "# depth maps\n", depth_names),
            ("rgb", "# color images\n", rgb_names),
        ):
            lines = [header, "# file: 'synthetic'\n", "# timestamp filename\n"]
            lines += [f"{n} {kind}/{n}.png\n" for n in names]
            (tmp / f"{kind}.txt").write_text("".join(lines))

    logger.debug(
        "synthesized %d frames (seed %d) into %s in %.2f s",
        n_frames,
        seed,
        out_dir,
        time.perf_counter() - t_start,
    )
    for a in (R_world_cam, t_world_cam):
        a.setflags(write=False)
    return SynthInfo(
        out_dir=out_dir,
        n_frames=n_frames,
        seed=seed,
        width=width,
        height=height,
        fx=fx,
        fy=fy,
        cx=cx,
        cy=cy,
        depth_factor=DEPTH_FACTOR,
        rgb_timestamps=tuple(float(t) for t in rgb_ts),
        depth_timestamps=tuple(float(t) for t in depth_ts),
        R_world_cam=R_world_cam,
        t_world_cam=t_world_cam,
        planes=scene.planes,
    )
