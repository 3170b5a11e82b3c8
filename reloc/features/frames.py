"""Per-frame work of ``reloc build-map``, importable cheaply by a worker process.

``build-map --jobs N`` spawns N worker processes; each imports this module (and the
modules its tasks unpickle). It therefore imports only what one frame needs -- cv2,
numpy, ``reloc.core.camera``, ``reloc.features.orb``, ``reloc.io.images`` -- and neither scipy
nor h5py (``reloc.build`` pulls in both through ``reloc.io.tum`` and ``reloc.mapfile``,
which costs a worker ~0.5 s of start-up) nor numba (which imports scipy; a task
extracts with the numpy twins of ``reloc.core.kernels``, which give the same features).
Tasks and results are plain values and numpy arrays for the same reason. ``--jobs 1``
runs the same ``frame_arrays``, so the map does not depend on the number of jobs.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from reloc.core import kernels
from reloc.core.camera import Camera
from reloc.core.geometry import camera_to_world
from reloc.features.orb import OrbConfig, extract
from reloc.io.images import read_gray, read_registered_depth, sample_depth_m


class FrameArrays(NamedTuple):
    """The features of one frame (N keypoints); fields in ``mapdb.Features`` order."""

    keypoints: np.ndarray  # (N, 6) float32, features.KEYPOINT_COLUMNS, raw pixels
    keypoints_undist: np.ndarray  # (N, 2) float32, undistorted pixels
    descriptors: np.ndarray  # (N, 32) uint8
    depth_m: np.ndarray  # (N,) float32 metres, NaN = no usable depth
    points_cam: np.ndarray  # (N, 3) float32 metres, camera frame
    points_world: np.ndarray  # (N, 3) float32 metres, world frame


class FrameSpec(NamedTuple):
    """What a worker needs of one ``tum.Frame`` (which would import scipy to unpickle)."""

    rgb: str  # colour image, relative to the sequence folder
    depth: str  # depth image, relative to the sequence folder
    t_world_cam: np.ndarray  # (7,) float64: tx ty tz qx qy qz qw (TUM order)


def frame_arrays(
    root: Path, spec: FrameSpec, camera: Camera, orb: OrbConfig,
    blobs: tuple[bytes, bytes] | None = None,
) -> FrameArrays:
    """ORB features, undistorted keypoints, depths and 3D points of one frame.

    blobs: the bytes of its colour and depth files, read elsewhere (else read from
    ``root``). Raises ``reloc.core.errors.ImageError`` for an unreadable image or one that
    does not fit the camera.
    """
    size = (camera.width, camera.height)
    rgb_bytes, depth_bytes = blobs if blobs is not None else (None, None)
    gray = read_gray(root / spec.rgb, expected_size=size, data=rgb_bytes)
    depth_raw = read_registered_depth(root / spec.depth, camera, data=depth_bytes)
    keypoints, descriptors = extract(gray, orb)
    undist = camera.undistort_points(keypoints[:, :2]).astype(np.float32)
    depth_m = sample_depth_m(depth_raw, keypoints[:, :2], camera.depth_scale)
    points_cam = camera.backproject(undist, depth_m).astype(np.float32)
    points_world = camera_to_world(points_cam, spec.t_world_cam)
    return FrameArrays(
        keypoints=keypoints,
        keypoints_undist=undist,
        descriptors=descriptors,
        depth_m=depth_m.astype(np.float32),
        points_cam=points_cam,
        points_world=points_world.astype(np.float32),
    )


def run_chunk(
    root: Path, camera: Camera, orb: OrbConfig, specs: list[FrameSpec],
    blobs: list[tuple[bytes, bytes]] | None = None,
) -> list[FrameArrays]:
    """``frame_arrays`` of consecutive frames (one task of a worker process), with the
    numpy twins of the compiled kernels (the same features; numba is not imported)."""
    with kernels.numpy_twins():
        return [frame_arrays(root, spec, camera, orb, None if blobs is None else blobs[i])
                for i, spec in enumerate(specs)]


def ready() -> int:
    """A no-op task: returns the worker's pid once it has started."""
    return os.getpid()


def worker_init(parent_pid: int | None = None) -> None:
    """Initializer of a worker process: SIGINT ignored, OpenCV single-threaded, and
    exit when ``parent_pid`` is no longer the parent."""
    # Ctrl-C reaches every process of the terminal's process group; only the parent
    # handles it (and stops the workers), so the workers print no tracebacks
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cv2.setNumThreads(1)
    if parent_pid is not None:
        threading.Thread(target=exit_with_parent, args=(parent_pid,), daemon=True).start()


def exit_with_parent(parent_pid: int) -> None:
    """A worker whose parent died (SIGKILL) would wait for work forever: exit instead."""
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    os._exit(1)
