"""Building a map from a TUM RGB-D sequence (``reloc build-map``).

For every colour frame with a depth frame and a ground-truth pose: ORB on the
raw image, keypoints undistorted with the camera model, depth read at the raw
keypoint pixel (where TUM registers depth), back-projected to ``points_cam``
and moved into the world with ``t_world_cam``. Frames with ``index % every ==
offset`` are held out: recorded in the map but not mapped.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from reloc.camera import Camera, resolve_camera
from reloc.features import OrbConfig, extract
from reloc.images import read_depth, read_gray, sample_depth_m
from reloc.mapdb import Features, FrameTable, MapData, check_target, write_map
from reloc.tum import DEFAULT_MAX_DT_S, Frame, load_sequence

logger = logging.getLogger(__name__)


@dataclass
class BuildReport:
    """What a build did; ``skipped`` counts mapped-role frames left out, by reason."""

    path: Path
    n_frames: int
    n_mapped: int
    n_heldout: int
    skipped: dict[str, int]
    mean_features: float
    mean_features_with_depth: float
    size_bytes: int
    seconds: float
    camera: str
    orb: str
    index_kind: str = ""
    timings_s: dict[str, float] = field(default_factory=dict)


def frame_features(
    root: Path, frame: Frame, camera: Camera, orb: OrbConfig
) -> Features:
    """ORB features, undistorted keypoints, depths and 3D points of one frame."""
    assert frame.depth is not None and frame.t_world_cam is not None
    size = (camera.width, camera.height)
    gray = read_gray(root / frame.rgb, expected_size=size)
    depth_raw = read_depth(root / frame.depth, expected_size=size)
    keypoints, descriptors = extract(gray, orb)
    undist = camera.undistort_points(keypoints[:, :2]).astype(np.float32)
    depth_m = sample_depth_m(depth_raw, keypoints[:, :2], camera.depth_scale)
    points_cam = camera.backproject(undist, depth_m).astype(np.float32)
    rot = Rotation.from_quat(frame.t_world_cam[3:7])
    points_world = (rot.apply(points_cam.astype(np.float64)) + frame.t_world_cam[:3])
    return Features(
        keypoints=keypoints,
        keypoints_undist=undist,
        descriptors=descriptors,
        depth_m=depth_m.astype(np.float32),
        points_cam=points_cam,
        points_world=points_world.astype(np.float32),
    )


def _worker_init(parent_pid: int | None = None) -> None:
    # Ctrl-C reaches every process of the terminal's process group; only the parent
    # handles it (and stops the workers), so the workers print no tracebacks
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cv2.setNumThreads(1)
    if parent_pid is not None:
        threading.Thread(target=_exit_with_parent, args=(parent_pid,), daemon=True).start()


def _exit_with_parent(parent_pid: int) -> None:
    """A worker whose parent died (SIGKILL) would wait for work forever: exit instead."""
    import os

    while os.getppid() == parent_pid:
        time.sleep(0.5)
    os._exit(1)


def _worker_chunk(tasks: list[tuple[Path, Frame, Camera, OrbConfig]]) -> list[Features]:
    return [frame_features(*t) for t in tasks]


@contextlib.contextmanager
def _workers_ignore_sigint() -> Iterator[None]:
    """While worker processes start: they inherit SIGINT ignored, so a Ctrl-C during
    their start-up (before ``_worker_init``) cannot kill them with a traceback. SIGINT
    is blocked meanwhile, so one that arrives is delivered to us afterwards."""
    try:
        old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    except (AttributeError, ValueError, OSError):
        old_mask = None
    try:
        old_handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except (ValueError, OSError):  # not the main thread
        old_handler = None
    try:
        yield
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGINT, old_handler)
        if old_mask is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop at once (Ctrl-C, or a worker's error): terminate the workers instead of
    waiting for the queued frames. Futures are not cancelled first -- Python 3.11's
    pool then fails with InvalidStateError in its manager thread."""
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        with contextlib.suppress(Exception):
            proc.terminate()
    with contextlib.suppress(Exception):
        pool.shutdown(wait=True)


def _run(
    tasks: list[tuple[Path, Frame, Camera, OrbConfig]], jobs: int,
    progress: Callable[[Iterable], Iterable] | None,
) -> list[Features]:
    wrap = progress or (lambda it: it)
    if jobs <= 1 or len(tasks) < 2:
        return [frame_features(*t) for t in wrap(tasks)]
    jobs = min(jobs, len(tasks))
    chunk = max(1, min(16, len(tasks) // (4 * jobs)))
    # spawn, not fork: forking a process whose OpenCV thread pool has run deadlocks
    ctx = multiprocessing.get_context("spawn")
    with _workers_ignore_sigint():
        pool = ProcessPoolExecutor(max_workers=jobs, initializer=_worker_init,
                                   initargs=(multiprocessing.current_process().pid,),
                                   mp_context=ctx)
        try:
            futures = [pool.submit(_worker_chunk, tasks[i:i + chunk])
                       for i in range(0, len(tasks), chunk)]
        except BaseException:
            _stop_pool(pool)
            raise

    def results() -> Iterator[Features]:
        for fut in futures:
            yield from fut.result()

    try:
        out = list(wrap(results()))
    except BaseException:
        _stop_pool(pool)
        raise
    pool.shutdown(wait=True)
    return out


def default_jobs() -> int:
    import os

    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def build_map(
    sequence_dir: str | Path,
    output: str | Path,
    *,
    camera: str | Camera | None = None,
    orb: OrbConfig | None = None,
    holdout_every: int = 0,
    holdout_offset: int = 0,
    max_dt_s: float = DEFAULT_MAX_DT_S,
    overwrite: bool = False,
    jobs: int = 1,
    index: str | None = None,
    progress: Callable[[Iterable], Iterable] | None = None,
) -> BuildReport:
    """Build a map of ``sequence_dir`` and write it atomically to ``output``.

    holdout_every / holdout_offset: frames with ``index % every == offset`` are
    held out (0 = none). index: retrieval index stored in the map (a kind of
    ``reloc.index.INDEX_KINDS``, "none", or None for ``reloc.index.DEFAULT_INDEX``).
    progress: optional wrapper of the frame
    iterator (e.g. tqdm). Returns a ``BuildReport``.
    """
    t0 = time.perf_counter()
    orb = orb or OrbConfig()
    if holdout_every < 0 or (holdout_every and not 0 <= holdout_offset < holdout_every):
        raise ValueError("holdout_offset must lie in [0, holdout_every)")
    target = check_target(output, overwrite)
    seq = load_sequence(sequence_dir, max_dt_s=max_dt_s)
    cam = resolve_camera(camera, seq.root)
    mapped: list[Frame] = []
    heldout: list[Frame] = []
    skipped = {"no_depth": 0, "no_groundtruth": 0}
    for fr in seq.frames:
        if holdout_every and fr.index % holdout_every == holdout_offset:
            heldout.append(fr)
        elif fr.t_world_cam is None:
            skipped["no_groundtruth"] += 1
        elif fr.depth is None:
            skipped["no_depth"] += 1
        else:
            mapped.append(fr)
    if not mapped:
        from reloc.errors import SequenceError

        raise SequenceError(
            "no frame can be mapped (each needs depth and ground truth, and not held out)",
            where=seq.root,
        )
    t_read = time.perf_counter()
    parts = _run([(seq.root, fr, cam, orb) for fr in mapped], jobs, progress)
    t_extract = time.perf_counter()
    features = Features.concatenate(parts)
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in parts])]).astype(np.int64)

    def table(frames: list[Frame]) -> FrameTable:
        return FrameTable(
            index=np.array([f.index for f in frames], np.int64),
            timestamp_s=np.array([f.timestamp_s for f in frames], np.float64),
            rgb=[f.rgb for f in frames],
            depth=[f.depth or "" for f in frames],
            t_world_cam=np.array(
                [f.t_world_cam if f.t_world_cam is not None else np.full(7, np.nan)
                 for f in frames], np.float64).reshape(-1, 7),
        )

    data = MapData(
        camera=cam, orb_config=orb, frames=table(mapped), feature_offsets=offsets,
        features=features, heldout=table(heldout),
        sequence_dir=str(seq.root.resolve()), sequence_name=seq.name, max_dt_s=max_dt_s,
        holdout_every=holdout_every, holdout_offset=holdout_offset,
        build={"n_frames": len(seq.frames), "skipped": skipped, "dropped": seq.dropped,
               "jobs": jobs},
    )
    if index is None:
        from reloc.index import DEFAULT_INDEX as index
    if index != "none":
        from reloc.index import build_index, use_default_threads

        use_default_threads()
        idx = build_index(index, features.descriptors)
        data.index_blob, data.index_kind, data.index_params = idx.serialize(), idx.kind, idx.params
    t_index = time.perf_counter()
    write_map(target, data, overwrite=overwrite)
    t_end = time.perf_counter()
    n_feat = np.diff(offsets)
    valid = np.isfinite(features.depth_m)
    report = BuildReport(
        path=target, n_frames=len(seq.frames), n_mapped=len(mapped), n_heldout=len(heldout),
        skipped=skipped, mean_features=float(n_feat.mean()),
        mean_features_with_depth=float(valid.sum() / len(mapped)),
        size_bytes=target.stat().st_size, seconds=t_end - t0, camera=cam.name, orb=orb.name,
        index_kind=data.index_kind or "none",
        timings_s={"read": t_read - t0, "extract": t_extract - t_read,
                   "index": t_index - t_extract, "write": t_end - t_index},
    )
    logger.info("built %s: %d frames mapped, %d held out in %.1f s", target, report.n_mapped,
                report.n_heldout, report.seconds)
    return report
