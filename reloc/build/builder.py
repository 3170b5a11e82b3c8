"""Building a map from recordings (``reloc build-map``): TUM, 7-Scenes or ScanNet folders.
For every colour frame with a depth frame and a pose (ground truth, or a given
trajectory file): ORB on the raw image, keypoints undistorted with the camera
model, depth read at the raw keypoint pixel (where TUM registers depth; other
depth is registered first, ``Camera.register_depth``),
back-projected to ``points_cam`` and moved into the world with ``t_world_cam``.
Frames with ``index % every == offset``, and a folder's test split, are held out:
recorded in the map but not mapped. Several recordings go into one map (one world
frame: each recording's poses as given, each with its own camera); ``append_to`` adds
recordings to an existing map without extracting its frames again.

With ``jobs > 1`` spawned worker processes (started before the folders are read)
run the same per-frame code, ``reloc.features.frames.frame_arrays``: the map does not
depend on the number of jobs. Every frame's arrays go to unnamed temporary files in
the output's folder as they arrive (``_Spool``), mapped back for the index (trained on
a sample, filled a chunk at a time) and the writer (a chunk at a time), so the build
never holds the map's features in memory.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from reloc.core.camera import Camera, resolve_camera
from reloc.core.errors import MapError, SequenceError
from reloc.core.workers import usable_cores
from reloc.features.frames import (
    FrameArrays,
    FrameSpec,
    frame_arrays,
    ready,
    run_chunk,
    worker_init,
)
from reloc.features.orb import OrbConfig
from reloc.io.layouts import count_frames, open_recording
from reloc.io.tum import DEFAULT_MAX_DT_S, Frame, Sequence, pose_coverage
from reloc.mapfile.mapdb import (
    FEATURE_DTYPES,
    FEATURE_WIDTHS,
    Features,
    FrameTable,
    MapData,
    Recording,
    check_target,
    read_map,
    write_map,
)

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
    # one entry per recording added by this build: name, poses (source), n_frames,
    # n_mapped, n_heldout, skipped (by reason)
    recordings: list[dict] = field(default_factory=list)
    n_recordings_kept: int = 0  # recordings of the map appended to
    # peak resident memory in bytes: "client" (this process), "workers" (Dask worker
    # address -> bytes; empty without a scheduler)
    peak_rss_bytes: dict[str, Any] = field(default_factory=dict)
    # ``reloc.build.posecheck.PoseCheck.to_dict`` of the recordings added (empty: not run)
    pose_check: dict[str, Any] = field(default_factory=dict)


def frame_spec(frame: Frame) -> FrameSpec:
    """The plain values a worker needs of a mappable frame (depth and pose present)."""
    assert frame.depth is not None and frame.t_world_cam is not None
    return FrameSpec(frame.rgb, frame.depth, np.asarray(frame.t_world_cam, np.float64))


def frame_features(
    root: Path, frame: Frame, camera: Camera, orb: OrbConfig
) -> Features:
    """ORB features, undistorted keypoints, depths and 3D points of one frame."""
    return Features(*frame_arrays(root, frame_spec(frame), camera, orb))


@dataclass(frozen=True)
class FrameSelection:
    """Which frames of a sequence are mapped; every other frame is held out (recorded
    in the map as a query of ``reloc evaluate``, not mapped).

    range_s: (start, end) in seconds from the first colour frame, end exclusive,
    either side None for open; stride: map every N-th frame of those in the range that
    have depth and a pose, counted from the first of them, so that a frame that cannot be
    mapped costs no keyframe; holdout_every / holdout_offset: of those, frames with
    ``index % every == offset`` are held out too (0 = none).
    """

    range_s: tuple[float | None, float | None] = (None, None)
    stride: int = 1
    holdout_every: int = 0
    holdout_offset: int = 0

    def __post_init__(self) -> None:
        start, end = self.range_s
        for v in (start, end):
            if v is not None and not np.isfinite(v):
                raise ValueError("range bounds must be finite seconds")
        if start is not None and end is not None and not start < end:
            raise ValueError(f"range start {start} must lie before its end {end}")
        if self.stride < 1:
            raise ValueError("stride must be >= 1")
        if self.holdout_every < 0 or (self.holdout_every and
                                      not 0 <= self.holdout_offset < self.holdout_every):
            raise ValueError("holdout_offset must lie in [0, holdout_every)")

    @property
    def is_default(self) -> bool:
        return self == FrameSelection(holdout_every=self.holdout_every,
                                      holdout_offset=self.holdout_offset)

    def mapped_roles(self, frames: list[Frame],
                     usable: list[bool] | None = None) -> list[bool]:
        """Per frame: True when it is to be mapped (if it has depth and a pose). usable:
        per frame, whether it has both (default: all); with a stride, only usable frames
        count, and an unusable one is never taken (with stride 1 it is, to be reported
        as skipped)."""
        if not frames:
            return []
        usable = [True] * len(frames) if usable is None else usable
        t0 = frames[0].timestamp_s
        start, end = self.range_s
        out = []
        n_counted = 0
        for fr, ok in zip(frames, usable, strict=True):
            rel = fr.timestamp_s - t0
            inside = (start is None or rel >= start - 1e-6) and (end is None or rel < end - 1e-6)
            counts = inside and (ok or self.stride == 1)
            take = counts and n_counted % self.stride == 0
            n_counted += counts
            if self.holdout_every and fr.index % self.holdout_every == self.holdout_offset:
                take = False
            out.append(take)
        return out

    def to_dict(self) -> dict:
        return {"range_s": list(self.range_s), "stride": self.stride,
                "holdout_every": self.holdout_every, "holdout_offset": self.holdout_offset}


def parse_range(text: str) -> tuple[float | None, float | None]:
    """``"START:END"`` in seconds (either side may be empty) -> (start, end)."""
    parts = text.split(":")
    if len(parts) != 2:
        raise ValueError(f"{text!r} is not START:END (seconds from the first frame, "
                         "e.g. 0:15, :15 or 15:)")
    out = []
    for p in parts:
        p = p.strip()
        if not p:
            out.append(None)
            continue
        try:
            v = float(p)
        except ValueError:
            raise ValueError(f"{p!r} in {text!r} is not a number of seconds") from None
        if not np.isfinite(v):
            raise ValueError(f"{p!r} in {text!r} is not a finite number of seconds")
        out.append(v)
    start, end = out
    if start is not None and end is not None and not start < end:
        raise ValueError(f"the start of {text!r} must lie before its end")
    return start, end

# Most frames per worker task: a task costs ~1 ms of hand-over (a frame of fr1 ~25 ms)
_MAX_CHUNK_FRAMES = 8
# Set in the environment of the worker processes (unless already set): a worker is
# single-threaded, and OpenBLAS starting its thread pool would add ~0.07 s to the
# start-up of each worker (numpy import)
_WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@contextlib.contextmanager
def _workers_ignore_sigint() -> Iterator[None]:
    """While worker processes start: they inherit SIGINT ignored, so a Ctrl-C during
    their start-up (before ``worker_init``) cannot kill them with a traceback. SIGINT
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


@contextlib.contextmanager
def _worker_environment() -> Iterator[None]:
    """While worker processes start: ``_WORKER_ENV`` in the environment they inherit
    (the variables a user set are kept); our own environment is restored afterwards."""
    added = [k for k in _WORKER_ENV if k not in os.environ]
    for k in added:
        os.environ[k] = _WORKER_ENV[k]
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


def _start_pool(jobs: int) -> ProcessPoolExecutor:
    """``jobs`` worker processes, started now (they take ~0.2 s each to import cv2 and
    numpy; the caller reads the sequence meanwhile)."""
    # spawn, not fork: forking a process whose OpenCV thread pool has run deadlocks
    ctx = multiprocessing.get_context("spawn")
    with _workers_ignore_sigint(), _worker_environment():
        pool = ProcessPoolExecutor(max_workers=jobs, initializer=worker_init,
                                   initargs=(multiprocessing.current_process().pid,),
                                   mp_context=ctx)
        try:
            # the pool spawns a process per submitted task (up to max_workers)
            for _ in range(jobs):
                pool.submit(ready)
        except BaseException:
            _stop_pool(pool)
            raise
    return pool


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop soon (Ctrl-C, SIGTERM, or a worker's error): the queued chunks are cancelled,
    the running ones (at most ``_MAX_CHUNK_FRAMES`` frames, a fraction of a second) end
    and the workers exit. (Terminating them instead could kill one while it sends its
    result; the pool's manager thread then waits for ever for the rest of the message,
    and the process hangs on its way out.)"""
    with contextlib.suppress(Exception):
        pool.shutdown(wait=True, cancel_futures=True)


def _run(
    groups: list[tuple[Path, Camera, list[FrameSpec]]], orb: OrbConfig,
    pool: ProcessPoolExecutor | None, workers: int,
    progress: Callable[[Iterable], Iterable] | None,
    consume: Callable[[Iterable[FrameArrays]], Any] = list,
) -> Any:
    """``consume`` of the ``frame_arrays`` of every frame of every (root, camera, specs)
    group, in order, as they come: in this process without a pool, else in the pool's
    workers (told to exit on return, stopped at once on an error; the caller joins them
    with ``pool.shutdown(wait=True)``)."""
    wrap = progress or (lambda it: it)
    if pool is None:
        flat = [(root, cam, spec) for root, cam, specs in groups for spec in specs]
        return consume(frame_arrays(root, spec, cam, orb) for root, cam, spec in wrap(flat))
    try:
        with _workers_ignore_sigint():  # a submit may start a worker
            futures = [pool.submit(run_chunk, root, cam, orb, specs[a:b])
                       for root, cam, specs in groups
                       for a, b in _chunks(len(specs), workers)]

        def results() -> Iterator[FrameArrays]:
            for fut in futures:
                yield from fut.result()

        out = consume(wrap(results()))
    except BaseException:
        _stop_pool(pool)
        raise
    # the workers exit (~0.03 s) while the caller writes the map; it joins them after
    pool.shutdown(wait=False)
    return out


def _chunks(n: int, jobs: int) -> list[tuple[int, int]]:
    """[start, stop) of the worker tasks of ``n`` frames: up to ``_MAX_CHUNK_FRAMES``
    frames each while many remain, shrinking to 1 towards the end (guided scheduling:
    few hand-overs, and the workers finish together)."""
    out = []
    start = 0
    while start < n:
        size = max(1, min(_MAX_CHUNK_FRAMES, (n - start) // (4 * jobs)))
        out.append((start, start + size))
        start += size
    return out


def default_jobs() -> int:
    """Extraction processes of a build by default: one per usable core."""
    return usable_cores()


@dataclass
class _Recorded:
    """One recording read for a build: its frames split into mapped and held out."""

    seq: Sequence
    camera: Camera
    mapped: list[Frame]
    heldout: list[Frame]
    skipped: dict[str, int]


def _split(seq: Sequence, selection: FrameSelection) -> tuple[list[Frame], list[Frame],
                                                              dict[str, int]]:
    """Mapped and held-out frames of a sequence, and the mapped-role frames skipped by
    reason (no depth; no pose: no ground truth, or outside / in a gap of a poses file,
    or the layout's ``Sequence.no_pose_reason``). Test-split frames are held out."""
    from_file = seq.poses_source.get("kind") == "file"
    stamps = np.array([f.timestamp_s for f in seq.frames])
    valid = np.array([f.t_world_cam is not None for f in seq.frames])
    why = (pose_coverage(seq.groundtruth, stamps, valid, seq.max_dt_s) if from_file
           else ["no_groundtruth" if not v else "" for v in valid])
    mapped: list[Frame] = []
    heldout: list[Frame] = []
    skipped = ({"no_depth": 0, "no_pose_outside_trajectory": 0, "no_pose_trajectory_gap": 0}
               if from_file else {"no_depth": 0, "no_groundtruth": 0})
    usable = [f.t_world_cam is not None and f.depth is not None and f.split != "test"
              for f in seq.frames]
    for fr, take, reason in zip(seq.frames, selection.mapped_roles(seq.frames, usable), why,
                                strict=True):
        if not take or fr.split == "test":
            heldout.append(fr)
        elif fr.t_world_cam is None:
            key = seq.no_pose_reason.get(fr.index) or (f"no_pose_{reason}" if from_file
                                                       else reason)
            skipped[key] = skipped.get(key, 0) + 1
        elif fr.depth is None:
            skipped["no_depth"] += 1
        else:
            mapped.append(fr)
    return mapped, heldout, skipped


def _table(frames: list[Frame], recording: int) -> FrameTable:
    return FrameTable(
        index=np.array([f.index for f in frames], np.int64),
        timestamp_s=np.array([f.timestamp_s for f in frames], np.float64),
        rgb=[f.rgb for f in frames],
        depth=[f.depth or "" for f in frames],
        t_world_cam=np.array(
            [f.t_world_cam if f.t_world_cam is not None else np.full(7, np.nan)
             for f in frames], np.float64).reshape(-1, 7),
        recording=np.full(len(frames), recording, np.int32),
    )


def _check_append(old: MapData, orb: OrbConfig | None, roots: list[Path], path: Path
                  ) -> OrbConfig:
    """The ORB settings of a build appending to ``old`` (the map's; given ones must equal
    them); raises MapError for a mismatch or a recording already in the map."""
    if orb is not None and orb != old.orb_config:
        raise MapError(f"ORB settings {orb.name} differ from the map's {old.orb_config.name}",
                       where=path, hint="append with the map's settings (omit the ORB "
                       "options), or build a new map")
    have = {str(Path(r.sequence_dir).resolve()) for r in old.recordings if r.sequence_dir}
    for root in roots:
        if str(root.resolve()) in have:
            raise MapError(f"recording {root} is already in the map", where=path)
    return old.orb_config


class _Spool:
    """The per-feature arrays of a build, appended frame by frame to unnamed temporary
    files in the output's folder (``tempfile.TemporaryFile``: gone when closed or when
    the process dies) instead of held in memory; ``features()`` maps them back
    (``reloc.mapfile.mapdb.Features`` of read-only memory maps)."""

    def __init__(self, target: Path):
        import tempfile

        folder = target.parent if str(target.parent) else Path(".")
        self._files = {name: tempfile.TemporaryFile(dir=folder) for name in FEATURE_DTYPES}
        self.counts: list[int] = []  # features per frame appended by ``extend``
        self.n_with_depth = 0
        self.n_rows = 0

    def _write(self, rows: Features | FrameArrays) -> None:
        for name, dtype in FEATURE_DTYPES.items():
            self._files[name].write(np.ascontiguousarray(getattr(rows, name), dtype).data)
        self.n_rows += len(rows.descriptors)

    def copy_from(self, features: Features) -> None:
        """Append the rows of an existing map's features, a chunk at a time."""
        step = 1 << 20
        for lo in range(0, len(features), step):
            self._write(Features(*(np.asarray(getattr(features, n)[lo:lo + step])
                                   for n in FEATURE_DTYPES)))

    def extend(self, frames: Iterable[FrameArrays]) -> _Spool:
        for fa in frames:
            self._write(fa)
            self.counts.append(len(fa.descriptors))
            self.n_with_depth += int(np.isfinite(fa.depth_m).sum())
        return self

    def features(self) -> Features:
        n = self.n_rows
        arrays = {}
        for name, dtype in FEATURE_DTYPES.items():
            width = FEATURE_WIDTHS[name]
            shape = (n,) if width is None else (n, width)
            fh = self._files[name]
            fh.flush()
            arrays[name] = (np.memmap(fh, dtype, "r", shape=shape).view(np.ndarray)
                            if n else np.zeros(shape, dtype))
        return Features(**arrays)

    def remove(self) -> None:
        """Close the files (their space is freed once no map of them is left)."""
        for fh in self._files.values():
            fh.close()


def build_map(
    sequence_dir: str | Path | list[str | Path],
    output: str | Path | None,
    *,
    camera: str | Camera | None = None,
    orb: OrbConfig | None = None,
    holdout_every: int = 0,
    holdout_offset: int = 0,
    range_s: tuple[float | None, float | None] = (None, None),
    stride: int = 1,
    max_dt_s: float = DEFAULT_MAX_DT_S,
    overwrite: bool = False,
    jobs: int | None = None,
    index: str | None = None,
    progress: Callable[[Iterable], Iterable] | None = None,
    poses: str | Path | list[str | Path | None] | None = None,
    append_to: str | Path | None = None,
    scheduler: Any = None,
    send_images: bool = False,
    pose_check: str = "refuse",
) -> BuildReport:
    """Build a map of ``sequence_dir`` (one folder or a list: one recording each) and
    write it atomically to ``output``.

    holdout_every / holdout_offset: frames with ``index % every == offset`` are
    held out (0 = none). range_s / stride: map only the frames in a time range
    (seconds from the first colour frame, end exclusive) and of those every N-th;
    the frames left out are held out as well (``FrameSelection``; each applies to
    every recording). index: retrieval index stored in the map (a kind of
    ``reloc.retrieval.index.INDEX_KINDS``, "none", or None for
    ``reloc.retrieval.index.DEFAULT_INDEX``).
    poses: a pose file per recording (a list aligned with the folders, None for the
    layout's own poses; a single path for a single folder) to pose its frames: a TUM
    trajectory or a names list (``reloc.io.posefiles``), any layout.
    camera: the camera of every recording (default: each folder's own).
    append_to: an existing map the recordings are added to (its frames are kept as
    they are, the index is rebuilt over all); ``output`` None writes it in place.
    orb: None = ``OrbConfig()``, or the map's settings when appending (given settings
    must equal them). jobs: processes extracting features (None = one per usable core, as
    ``reloc build-map``; 1 = this one; the map is the same). scheduler: extract on a
    Dask cluster instead (``reloc.distributed.cluster.connect``: an address, ``local:N``
    or a Client; ``jobs`` is then ignored), the
    workers reading the images from the same paths, or, with ``send_images``, getting
    their bytes from this process. progress: optional wrapper of the frame iterator.
    pose_check: check that the added recordings' poses, camera and depths agree
    (``reloc.build.posecheck``) and "refuse" to write a map that fails
    (``PoseCheckError``), or "warn" (log it and write), or "off".
    Returns a ``BuildReport``; raises a ``RelocError`` before writing anything.
    """
    if pose_check not in POSE_CHECK_MODES:
        raise ValueError(f"pose_check must be one of {POSE_CHECK_MODES}")
    t0 = time.perf_counter()
    roots = [Path(p) for p in (sequence_dir if isinstance(sequence_dir, (list, tuple))
                               else [sequence_dir])]
    if not roots:
        raise ValueError("no sequence folder given")
    if poses is None or isinstance(poses, (str, Path)):
        if poses is not None and len(roots) != 1:
            raise ValueError("give one poses file per sequence folder (a list)")
        pose_files = [poses] * len(roots) if poses is None else [poses]
    else:
        pose_files = list(poses)
        if len(pose_files) != len(roots):
            raise ValueError(f"{len(pose_files)} poses files for {len(roots)} sequence folders")
    resolved = [str(r.resolve()) for r in roots]
    if len(set(resolved)) != len(resolved):
        raise SequenceError("a sequence folder is given twice",
                            where=next(r for r in roots if resolved.count(str(r.resolve())) > 1))
    old: MapData | None = None
    if append_to is not None:
        append_to = Path(append_to)
        old = read_map(append_to, load_index=False)
        orb = _check_append(old, orb, roots, append_to)
        if output is None or Path(output) == append_to:
            output, overwrite = append_to, True
    if output is None:
        raise ValueError("output is required unless appending")
    orb = orb or OrbConfig()
    jobs = default_jobs() if jobs is None else jobs
    selection = FrameSelection(range_s=tuple(range_s), stride=stride,  # type: ignore[arg-type]
                               holdout_every=holdout_every, holdout_offset=holdout_offset)
    target = check_target(output, overwrite)
    # start the workers first: they start up while this process reads the sequence
    early = min(jobs, sum(count_frames(r) for r in roots)) if scheduler is None else 0
    pool = _start_pool(early) if early > 1 else None
    worker_peaks: dict[str, int] = {}
    spool: _Spool | None = None
    try:
        recs: list[_Recorded] = []
        for root, pose_file in zip(roots, pose_files, strict=True):
            seq = open_recording(root, max_dt_s=max_dt_s, poses=pose_file)
            mapped, heldout, skipped = _split(seq, selection)
            if not mapped:
                raise SequenceError(
                    "no frame can be mapped (each needs depth and a pose, and not held out"
                    + ("" if selection.is_default else ", in --range and on --stride") + ")",
                    where=seq.root,
                )
            recs.append(_Recorded(seq, resolve_camera(camera, seq.root, seq.camera), mapped,
                                  heldout, skipped))
            if seq.poses_source.get("kind") == "file":
                logger.info("%s: posed from %s; %d frames without a pose skipped (%d outside "
                            "the trajectory, %d in gaps between its samples, %d not in the "
                            "file)", seq.root, pose_file,
                            sum(v for k, v in skipped.items() if k.startswith("no_pose_")),
                            skipped["no_pose_outside_trajectory"],
                            skipped["no_pose_trajectory_gap"],
                            skipped.get("no_pose_not_in_file", 0))
        n_mapped = sum(len(r.mapped) for r in recs)
        if n_mapped < 2 and pool is not None:  # not worth a worker
            _stop_pool(pool)
            pool = None
        t_read = time.perf_counter()
        groups = [(r.seq.root, r.camera, [frame_spec(fr) for fr in r.mapped]) for r in recs]
        spool = _Spool(target)  # the features go to disk as they come
        if old is not None:
            spool.copy_from(old.features)
        if scheduler is None:
            _run(groups, orb, pool, early, progress, consume=spool.extend)
        else:
            from reloc.distributed import cluster as distributed

            with distributed.connect(scheduler) as client:
                jobs = distributed.n_workers(client)
                distributed.extract(groups, orb, client, send_images=send_images,
                                    progress=progress, chunks=_chunks, consume=spool.extend)
                worker_peaks = distributed.worker_peak_rss(client)
    except BaseException:
        if pool is not None:
            _stop_pool(pool)
        if spool is not None:
            spool.remove()
        raise
    t_extract = time.perf_counter()
    try:
        data = _assemble(old, recs, spool, orb, max_dt_s, holdout_every, holdout_offset,
                         jobs, selection)
        features = data.features
        check = _check_poses(data, old, recs, target, pose_check)
        t_check = time.perf_counter()
        if index is None:
            from reloc.retrieval.index import DEFAULT_INDEX as index
        if index != "none":
            from reloc.retrieval.index import build_index, store_index, use_default_threads

            use_default_threads()
            idx = build_index(index, features.descriptors)
            store_index(data, idx)
            del idx
        t_index = time.perf_counter()
        write_map(target, data, overwrite=overwrite)
        t_end = time.perf_counter()
    finally:
        spool.remove()
        if pool is not None:  # the workers have exited meanwhile
            pool.shutdown(wait=True)
    n_feat = np.array(spool.counts)
    valid = spool.n_with_depth
    skipped_all: dict[str, int] = {}
    for r in recs:
        for k, v in r.skipped.items():
            skipped_all[k] = skipped_all.get(k, 0) + v
    report = BuildReport(
        path=target, n_frames=sum(len(r.seq.frames) for r in recs), n_mapped=n_mapped,
        n_heldout=sum(len(r.heldout) for r in recs),
        skipped=skipped_all, mean_features=float(n_feat.mean()),
        mean_features_with_depth=float(valid / n_mapped),
        size_bytes=target.stat().st_size, seconds=t_end - t0,
        camera=", ".join(dict.fromkeys(r.camera.name for r in recs)), orb=orb.name,
        index_kind=data.index_kind or "none",
        timings_s={"read": t_read - t0, "extract": t_extract - t_read,
                   "pose_check": t_check - t_extract, "index": t_index - t_check,
                   "write": t_end - t_index},
        recordings=[_recording_report(r) for r in recs],
        n_recordings_kept=0 if old is None else len(old.recordings),
        peak_rss_bytes={"client": _peak_rss_bytes(), "workers": worker_peaks},
        pose_check={} if check is None else check.to_dict(),
    )
    logger.info("built %s: %d frames mapped, %d held out in %.1f s", target, report.n_mapped,
                report.n_heldout, report.seconds)
    return report


POSE_CHECK_MODES = ("refuse", "warn", "off")


def _check_poses(data: MapData, old: MapData | None, recs: list[_Recorded], target: Path,
                 mode: str) -> Any:
    """The pose check of the recordings a build adds (None when ``mode`` is "off"),
    stored in the map's build information; raises ``PoseCheckError`` when one fails
    and ``mode`` is "refuse"."""
    if mode == "off":
        return None
    from reloc.build.posecheck import check_poses

    first = 0 if old is None else len(old.recordings)
    check = check_poses(data, recordings=list(range(first, len(data.recordings))))
    info = data.build["appended"][-1] if old is not None else data.build
    info["pose_check"] = check.to_dict()
    if check.passed:
        return check
    bad = check.failures()[0]
    rec = recs[bad.index - first]
    poses = rec.seq.poses_source
    where = poses.get("path") if poses.get("kind") == "file" else rec.seq.root
    if mode == "refuse":
        check.raise_if_failed(where=where, hint="map not written; fix the input, or pass "
                              "--ignore-pose-check to write it anyway")
    logger.warning("%s: %s (written anyway)", where, check.message())
    return check


def _peak_rss_bytes() -> int:
    from reloc.distributed.cluster import peak_rss_bytes  # its module imports the query side

    return peak_rss_bytes()


def _recording_report(r: _Recorded) -> dict:
    return {"name": r.seq.name, "sequence_dir": str(r.seq.root.resolve()),
            "poses": r.seq.poses_source, "n_frames": len(r.seq.frames),
            "n_mapped": len(r.mapped), "n_heldout": len(r.heldout), "skipped": r.skipped}


def _assemble(old: MapData | None, recs: list[_Recorded], spool: _Spool,
              orb: OrbConfig, max_dt_s: float, holdout_every: int, holdout_offset: int,
              jobs: int, selection: FrameSelection) -> MapData:
    """The ``MapData`` of the new recordings' frames (after those of ``old``, if any),
    their features those of ``spool`` (which holds ``old``'s first)."""
    first = len(old.recordings) if old is not None else 0
    frames = [old.frames] if old is not None else []
    heldout = [old.heldout] if old is not None else []
    counts = [np.diff(old.feature_offsets)] if old is not None else []
    for i, r in enumerate(recs):
        frames.append(_table(r.mapped, first + i))
        heldout.append(_table(r.heldout, first + i))
    counts.append(np.array(spool.counts, np.int64))
    offsets = np.concatenate([[0], np.cumsum(np.concatenate(counts))]).astype(np.int64)
    recordings = (list(old.recordings) if old is not None else []) + [
        Recording(r.seq.name, str(r.seq.root.resolve()), r.camera, r.seq.poses_source)
        for r in recs]
    build_info = {
        "n_frames": sum(len(r.seq.frames) for r in recs),
        "skipped": {k: sum(r.skipped.get(k, 0) for r in recs)
                    for k in dict.fromkeys(k for r in recs for k in r.skipped)},
        "dropped": recs[0].seq.dropped, "jobs": jobs, "selection": selection.to_dict(),
        "recordings": [_recording_report(r) for r in recs],
    }
    if old is not None:
        build_info = {**old.build, "appended": [*old.build.get("appended", []), build_info]}
    return MapData(
        camera=recordings[0].camera, orb_config=orb, frames=FrameTable.concatenate(frames),
        feature_offsets=offsets, features=spool.features(),
        heldout=FrameTable.concatenate(heldout),
        sequence_dir=recordings[0].sequence_dir, sequence_name=recordings[0].name,
        max_dt_s=old.max_dt_s if old is not None else max_dt_s,
        holdout_every=old.holdout_every if old is not None else holdout_every,
        holdout_offset=old.holdout_offset if old is not None else holdout_offset,
        build=build_info, recordings=recordings,
    )


def build_shards(
    sequence_dirs: list[str | Path],
    out_dir: str | Path,
    *,
    overwrite: bool = False,
    scheduler: Any = None,
    poses: list[str | Path | None] | None = None,
    progress: Callable[[Iterable], Iterable] | None = None,
    **kwargs: Any,
) -> list[BuildReport]:
    """One map per recording (``NAME.h5``, NAME the folder's name) into the folder
    ``out_dir``, a map set (``reloc.localization.mapset``). The other options are ``build_map``'s.

    With a scheduler the recordings are built at once, one client thread each sharing
    the cluster; without, one after the other. Each shard is written atomically into a
    hidden sibling folder, which replaces ``out_dir`` when every shard is complete
    (``reloc.core.fsutil.swap_into_place``), so ``out_dir`` never holds part of a set.
    """
    import shutil
    import tempfile
    from concurrent.futures import ThreadPoolExecutor

    from reloc.core.fsutil import swap_into_place

    roots = [Path(p) for p in sequence_dirs]
    names = [r.resolve().name for r in roots]
    if len(set(names)) != len(names):
        raise SequenceError("two recordings have the same folder name (a shard's name)",
                            where=next(r for r, n in zip(roots, names, strict=True)
                                       if names.count(n) > 1))
    pose_files = list(poses) if poses is not None else [None] * len(roots)
    if len(pose_files) != len(roots):
        raise ValueError(f"{len(pose_files)} poses files for {len(roots)} sequence folders")
    out_dir = Path(out_dir)
    if out_dir.exists() and not (overwrite and out_dir.is_dir()):
        raise MapError("exists" if out_dir.is_dir() else "exists and is not a folder",
                       where=out_dir, hint="pass --overwrite to replace a map set folder")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-", dir=out_dir.parent))
    try:
        def one(i: int, client: Any, wrap: Callable | None) -> BuildReport:
            return build_map(roots[i], tmp / f"{names[i]}.h5", scheduler=client,
                             poses=pose_files[i], progress=wrap, **kwargs)

        if scheduler is None:
            reports = [one(i, None, progress) for i in range(len(roots))]
        else:
            from reloc.distributed import cluster as distributed

            with distributed.connect(scheduler) as client, \
                    ThreadPoolExecutor(max_workers=len(roots)) as pool:
                futures = [pool.submit(one, i, client, None) for i in range(len(roots))]
                reports = [f.result() for f in futures]
        swap_into_place(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for r in reports:
        r.path = out_dir / r.path.name
    return reports
