"""The HDF5 map file: the only module that imports h5py.

Layout (``FORMAT_VERSION`` 2; version 1 lacks the recordings and reads as one)
-----------------------------
Root attributes
    format_version (int), reloc_version (str), created_utc (str, ISO 8601),
    orb_config (JSON of ``OrbConfig``), camera (JSON of ``Camera``: fx fy cx cy
    dist width height depth_scale name; the first recording's), sequence_dir (str,
    absolute), sequence_name (str) (both the first recording's), max_dt_s (float,
    association tolerance), holdout_every (int, 0 = none), holdout_offset (int),
    build (JSON: anything else about the build, e.g. counts of skipped frames),
    recordings (JSON list, one per recording: name, sequence_dir, camera, poses --
    where the poses came from: kind groundtruth|file, path, sha256, n_samples, span_s).
``/camera/K`` (3, 3) float64 and ``/camera/dist`` (5,) float64 (k1 k2 p1 p2 k3)
    the same camera as arrays, for other tools.
``/frames`` the F mapped frames, in sequence order
    index (F,) int64            position of the frame in rgb.txt
    timestamp_s (F,) float64    colour timestamp
    rgb (F,) str, depth (F,) str  paths relative to sequence_dir
    t_world_cam (F, 7) float64  tx ty tz qx qy qz qw (TUM order), camera -> world
    recording (F,) int32        the frame's recording (position in ``recordings``)
    feature_offsets (F+1,) int64  features of frame f are rows offsets[f]:offsets[f+1]
``/heldout`` the H frames left out of the map (the queries of ``reloc evaluate``)
    index, timestamp_s, rgb, depth ('' when none), t_world_cam (NaN rows when no
    ground truth), recording, same dtypes as /frames
``/features`` N = offsets[-1] rows, contiguous over all mapped frames
    keypoints (N, 6) float32    x y size angle octave response (raw pixels)
    keypoints_undist (N, 2) float32  undistorted pixel coordinates
    descriptors (N, 32) uint8   ORB (rBRIEF) descriptors
    depth_m (N,) float32        depth at the raw keypoint pixel, NaN where invalid
    points_cam (N, 3) float32   back-projected point in the camera frame, NaN rows where no depth
    points_world (N, 3) float32 the same point in the world frame
``/index`` (optional) a serialised retrieval index: dataset ``blob`` (uint8)
    with attributes ``kind`` and ``params`` (JSON).

Files are written atomically: into ``.<name>.partial-<pid>`` in the target's
folder, flushed, then renamed over the target. Readers open read-only without
HDF5 file locking, so any number of queries can share one map.

Integrity seal: the file starts with a 512-byte HDF5 *user block* (HDF5 and
h5py skip it) holding ``RELOC-MAP 1``, a checksum and the size of the rest of
the file. ``read_map`` checks both before HDF5 sees the file, so a truncated or
damaged map is reported as such -- HDF5 itself can loop forever on some damaged
files. Maps without the seal (HDF5 signature at byte 0) are read unchecked. The
checksum is ``sha256-blocks-64MiB``: the SHA-256 of the concatenated SHA-256
digests of consecutive 64 MiB blocks, computed by one thread per core (SHA-256
runs at ~1.2 GB/s per core here, so a 12 GB map checks in ~5 s instead of ~11 s).
Maps sealed with a plain ``sha256`` of the whole rest are still checked so.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from reloc._version import __version__
from reloc.camera import Camera
from reloc.errors import CameraError, MapError
from reloc.features import OrbConfig

logger = logging.getLogger(__name__)

FORMAT_VERSION = 2
SUPPORTED_VERSIONS = (1, 2)
_STR = h5py.string_dtype(encoding="utf-8")


@dataclass
class FrameTable:
    """Per-frame columns (see the module docstring)."""

    index: np.ndarray
    timestamp_s: np.ndarray
    rgb: list[str]
    depth: list[str]
    t_world_cam: np.ndarray
    recording: np.ndarray | None = None  # (M,) int32; None = all in recording 0

    def __post_init__(self) -> None:
        if self.recording is None:
            self.recording = np.zeros(len(self.index), np.int32)

    def __len__(self) -> int:
        return len(self.index)

    @classmethod
    def empty(cls) -> FrameTable:
        return cls(np.zeros(0, np.int64), np.zeros(0), [], [], np.zeros((0, 7)))

    @classmethod
    def concatenate(cls, tables: list[FrameTable]) -> FrameTable:
        tables = [t for t in tables if len(t)] or [cls.empty()]
        return cls(
            index=np.concatenate([np.asarray(t.index, np.int64) for t in tables]),
            timestamp_s=np.concatenate([np.asarray(t.timestamp_s, np.float64) for t in tables]),
            rgb=[r for t in tables for r in t.rgb], depth=[d for t in tables for d in t.depth],
            t_world_cam=np.concatenate([np.asarray(t.t_world_cam, np.float64).reshape(-1, 7)
                                        for t in tables]),
            recording=np.concatenate([np.asarray(t.recording, np.int32) for t in tables]))


@dataclass(frozen=True)
class Recording:
    """One recording of a map: its folder, camera and where its poses came from
    (``poses``: ``reloc.tum.Sequence.poses_source``; ``{"kind": "groundtruth"}`` for maps
    of format version 1)."""

    name: str
    sequence_dir: str
    camera: Camera
    poses: dict[str, Any] = field(default_factory=lambda: {"kind": "groundtruth"})

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "sequence_dir": self.sequence_dir,
                "camera": self.camera.to_dict(), "poses": self.poses}


@dataclass
class Features:
    """Contiguous per-keypoint arrays of all mapped frames."""

    keypoints: np.ndarray
    keypoints_undist: np.ndarray
    descriptors: np.ndarray
    depth_m: np.ndarray
    points_cam: np.ndarray
    points_world: np.ndarray

    def __len__(self) -> int:
        return len(self.descriptors)

    @classmethod
    def concatenate(cls, parts: list[Features]) -> Features:
        if not parts:
            return cls(np.zeros((0, 6), np.float32), np.zeros((0, 2), np.float32),
                       np.zeros((0, 32), np.uint8), np.zeros(0, np.float32),
                       np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32))
        return cls(*(np.concatenate([getattr(p, n) for p in parts]) for n in _FEATURE_DTYPES))


_FEATURE_DTYPES = {
    "keypoints": np.float32,
    "keypoints_undist": np.float32,
    "descriptors": np.uint8,
    "depth_m": np.float32,
    "points_cam": np.float32,
    "points_world": np.float32,
}
_FEATURE_WIDTH = {"keypoints": 6, "keypoints_undist": 2, "descriptors": 32, "depth_m": None,
                  "points_cam": 3, "points_world": 3}


@dataclass
class MapData:
    """Everything a map file holds (the per-feature arrays and the index blob are
    read-only memory maps of the file when it comes from ``read_map``)."""

    camera: Camera
    orb_config: OrbConfig
    frames: FrameTable
    feature_offsets: np.ndarray
    features: Features
    heldout: FrameTable = field(default_factory=FrameTable.empty)
    sequence_dir: str = ""
    sequence_name: str = ""
    max_dt_s: float = 0.02
    holdout_every: int = 0
    holdout_offset: int = 0
    build: dict[str, Any] = field(default_factory=dict)
    index_blob: np.ndarray | None = None
    index_kind: str = ""
    index_params: dict[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION
    reloc_version: str = __version__
    created_utc: str = ""
    path: Path | None = None
    recordings: list[Recording] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.recordings:  # one implicit recording (maps of format version 1)
            self.recordings = [Recording(self.sequence_name, self.sequence_dir, self.camera)]

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    def frame_camera(self, f: int) -> Camera:
        """The camera of mapped frame ``f`` (its recording's)."""
        return self.recordings[int(self.frames.recording[f])].camera

    def frame_slice(self, f: int) -> slice:
        return slice(int(self.feature_offsets[f]), int(self.feature_offsets[f + 1]))

    @property
    def feature_frame(self) -> np.ndarray:
        """(N,) int64: the mapped-frame number of every feature row."""
        counts = np.diff(self.feature_offsets)
        return np.repeat(np.arange(len(counts), dtype=np.int64), counts)

    def validate(self) -> None:
        """Check that the arrays fit together; raises MapError."""
        for table_name in ("frames", "heldout"):
            t: FrameTable = getattr(self, table_name)
            index = np.asarray(t.index)
            if index.ndim != 1:
                raise MapError(f"{table_name}/index is {index.shape}, expected one dimension",
                               where=self.path)
            m = len(index)
            stamps = np.asarray(t.timestamp_s)
            poses = np.asarray(t.t_world_cam)
            rec = np.asarray(t.recording)
            if (stamps.shape != (m,) or len(t.rgb) != m or len(t.depth) != m
                    or poses.shape != (m, 7) or rec.shape != (m,)):
                raise MapError(f"{table_name} columns differ in length", where=self.path)
            if m and (rec.dtype.kind not in "iu" or rec.min() < 0
                      or rec.max() >= len(self.recordings)):
                raise MapError(f"{table_name}/recording names a recording the map does not "
                               f"have ({len(self.recordings)})", where=self.path)
        if not np.isfinite(np.asarray(self.frames.t_world_cam, np.float64)).all():
            raise MapError("a mapped frame has a non-finite pose", where=self.path,
                           hint="the map is damaged; rebuild it")
        f = len(self.frames)
        off = np.asarray(self.feature_offsets)
        if (off.shape != (f + 1,) or off.dtype.kind not in "iu" or off[0] != 0
                or np.any(np.diff(off) < 0)):
            raise MapError("feature_offsets do not match the frames", where=self.path)
        n = int(off[-1])
        for name, dtype in _FEATURE_DTYPES.items():
            arr = getattr(self.features, name)
            width = _FEATURE_WIDTH[name]
            shape = (n,) if width is None else (n, width)
            if arr.shape != shape or arr.dtype != dtype:
                raise MapError(
                    f"features/{name} is {arr.shape} {arr.dtype}, expected {shape} "
                    f"{np.dtype(dtype)}", where=self.path)


# ------------------------------------------------------------------------------ write


def partial_path(target: Path) -> Path:
    return target.with_name(f".{target.name}.partial-{os.getpid()}")


def remove_stale_partials(target: str | Path) -> list[Path]:
    """Remove ``.<name>.partial-<pid>`` files left by builds that no longer run."""
    target = Path(target)
    pattern = re.compile(rf"^\.{re.escape(target.name)}\.partial-(\d+)$")
    removed = []
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        return removed
    for entry in folder.iterdir():
        m = pattern.match(entry.name)
        if not m:
            continue
        pid = int(m.group(1))
        if pid != os.getpid() and _pid_alive(pid):
            continue
        with contextlib.suppress(OSError):
            entry.unlink()
            removed.append(entry)
            logger.info("removed leftover partial map %s", entry)
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
SEAL_MAGIC = b"RELOC-MAP 1\n"
USERBLOCK_SIZE = 512
_SEAL_LINE = re.compile(
    rb"^RELOC-MAP 1\n(sha256|sha256-blocks-64MiB) ([0-9a-f]{64})\nsize (\d{1,20})\n\x00*$")
_SEAL_ALGORITHM = "sha256-blocks-64MiB"
_HASH_BLOCK = 64 << 20


def _looks_like_hdf5(path: Path) -> bool:
    """True for an empty file or one starting like a map we write (seal or HDF5)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(SEAL_MAGIC))
    except OSError:
        return False
    return head == b"" or head.startswith(HDF5_SIGNATURE) or head == SEAL_MAGIC


def _sha256_from(fh, offset: int) -> tuple[str, int]:
    """Plain SHA-256 of the file from ``offset`` (the seal of older maps)."""
    digest = hashlib.sha256()
    fh.seek(offset)
    n = 0
    while True:
        chunk = fh.read(1 << 20)
        if not chunk:
            return digest.hexdigest(), n
        digest.update(chunk)
        n += len(chunk)


def _block_digest(fd: int, start: int, stop: int) -> bytes:
    digest = hashlib.sha256()
    pos = start
    while pos < stop:
        chunk = os.pread(fd, min(8 << 20, stop - pos), pos)
        if not chunk:
            break
        digest.update(chunk)  # hashlib releases the GIL for large updates
        pos += len(chunk)
    return digest.digest()


def _block_sha256_from(fh, offset: int) -> tuple[str, int]:
    """``sha256-blocks-64MiB`` of the file from ``offset``, and the size hashed."""
    from concurrent.futures import ThreadPoolExecutor

    fd = fh.fileno()
    end = max(offset, os.fstat(fd).st_size)
    starts = range(offset, end, _HASH_BLOCK)
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    if len(starts) <= 1 or cores <= 1:
        digests = [_block_digest(fd, a, min(a + _HASH_BLOCK, end)) for a in starts]
    else:
        with ThreadPoolExecutor(max_workers=min(cores, 8, len(starts))) as pool:
            digests = list(pool.map(lambda a: _block_digest(fd, a, min(a + _HASH_BLOCK, end)),
                                    starts))
    return hashlib.sha256(b"".join(digests)).hexdigest(), end - offset


def _seal(path: Path) -> None:
    """Write the integrity seal into the user block of a closed map file."""
    with open(path, "r+b") as fh:
        digest, size = _block_sha256_from(fh, USERBLOCK_SIZE)
        header = SEAL_MAGIC + f"{_SEAL_ALGORITHM} {digest}\nsize {size}\n".encode()
        fh.seek(0)
        fh.write(header.ljust(USERBLOCK_SIZE, b"\x00"))
        fh.flush()
        os.fsync(fh.fileno())


def _check_seal(path: Path) -> None:
    """Verify the seal of a map file (if it has one); raises MapError."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(USERBLOCK_SIZE)
            if head.startswith(HDF5_SIGNATURE):
                return  # written before the seal existed: nothing to check
            if not head.startswith(SEAL_MAGIC):
                fh.seek(USERBLOCK_SIZE)
                if fh.read(len(HDF5_SIGNATURE)) != HDF5_SIGNATURE:
                    return  # not a map of ours at all; HDF5 will say so
            m = _SEAL_LINE.match(head)
            if m is None:
                raise MapError("damaged map header", where=path,
                               hint="the file is damaged; rebuild it with reloc build-map")
            hasher = _sha256_from if m.group(1) == b"sha256" else _block_sha256_from
            digest, size = hasher(fh, USERBLOCK_SIZE)
    except OSError as exc:
        raise MapError(f"cannot read map: {exc.strerror or exc}", where=path) from None
    expected = int(m.group(3))
    if size != expected:
        raise MapError(f"truncated map file ({size + USERBLOCK_SIZE} of "
                       f"{expected + USERBLOCK_SIZE} bytes)" if size < expected else
                       f"map file has {size - expected} unexpected extra bytes", where=path,
                       hint="the file is incomplete or damaged; rebuild it with reloc build-map")
    if digest != m.group(2).decode():
        raise MapError("map file is damaged (checksum mismatch)", where=path,
                       hint="rebuild it with reloc build-map")


def check_target(target: str | Path, overwrite: bool) -> Path:
    """Fail early if a map may not be written to ``target``; then remove partial
    files left at ``target`` by builds that were killed."""
    target = Path(target)
    if target.is_dir():
        raise MapError("is a folder, expected a map file path", where=target,
                       hint="give a file name, e.g. -o map.h5")
    if target.exists() or target.is_symlink():
        if not overwrite:
            raise MapError("map already exists", where=target,
                           hint="pass --overwrite to replace it")
        if not target.is_file() or not _looks_like_hdf5(target):
            raise MapError("exists and is not a map file; refusing to replace it", where=target,
                           hint="choose another output path or remove the file yourself")
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.exists():
        raise MapError("output folder does not exist", where=parent,
                       hint="create it first")
    if not parent.is_dir():
        raise MapError("output folder is not a folder", where=parent)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise MapError("output folder is not writable", where=parent)
    remove_stale_partials(target)
    return target


def _write_table(group: h5py.Group, table: FrameTable) -> None:
    group.create_dataset("index", data=np.asarray(table.index, np.int64))
    group.create_dataset("timestamp_s", data=np.asarray(table.timestamp_s, np.float64))
    group.create_dataset("rgb", data=np.asarray(table.rgb, dtype=object), dtype=_STR)
    group.create_dataset("depth", data=np.asarray(table.depth, dtype=object), dtype=_STR)
    group.create_dataset("t_world_cam", data=np.asarray(table.t_world_cam, np.float64))
    group.create_dataset("recording", data=np.asarray(table.recording, np.int32))


def write_map(target: str | Path, data: MapData, overwrite: bool = False) -> Path:
    """Write ``data`` to ``target`` atomically; returns the target path."""
    target = check_target(target, overwrite)
    data.validate()
    remove_stale_partials(target)
    tmp = partial_path(target)
    try:
        with h5py.File(tmp, "w", libver="latest", userblock_size=USERBLOCK_SIZE) as h5:
            a = h5.attrs
            a["format_version"] = FORMAT_VERSION
            a["reloc_version"] = __version__
            a["created_utc"] = data.created_utc or time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                                 time.gmtime())
            a["orb_config"] = json.dumps(data.orb_config.to_dict())
            a["camera"] = json.dumps(data.camera.to_dict())
            a["sequence_dir"] = data.sequence_dir
            a["sequence_name"] = data.sequence_name
            a["max_dt_s"] = float(data.max_dt_s)
            a["holdout_every"] = int(data.holdout_every)
            a["holdout_offset"] = int(data.holdout_offset)
            a["build"] = json.dumps(data.build)
            a["recordings"] = json.dumps([r.to_dict() for r in data.recordings])
            cam = h5.create_group("camera")
            cam.create_dataset("K", data=data.camera.K)
            cam.create_dataset("dist", data=data.camera.dist_coeffs)
            frames = h5.create_group("frames")
            _write_table(frames, data.frames)
            frames.create_dataset("feature_offsets", data=np.asarray(data.feature_offsets,
                                                                     np.int64))
            _write_table(h5.create_group("heldout"), data.heldout)
            feats = h5.create_group("features")
            for name, dtype in _FEATURE_DTYPES.items():
                feats.create_dataset(name, data=np.ascontiguousarray(getattr(data.features, name),
                                                                     dtype=dtype))
            if data.index_blob is not None:
                idx = h5.create_group("index")
                idx.create_dataset("blob", data=np.asarray(data.index_blob, np.uint8))
                idx.attrs["kind"] = data.index_kind
                idx.attrs["params"] = json.dumps(data.index_params)
            h5.flush()
        _seal(tmp)  # also fsyncs
        os.replace(tmp, target)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError):
            raise MapError(f"cannot write map: {exc.strerror or exc}", where=target) from exc
        raise
    return target


# ------------------------------------------------------------------------------- read


def _dataset(h5: h5py.File, name: str, path: Path) -> np.ndarray:
    if name not in h5:
        raise MapError(f"dataset /{name} is missing", where=path,
                       hint="the map is incomplete; rebuild it with reloc build-map")
    obj = h5[name]
    if not isinstance(obj, h5py.Dataset):
        raise MapError(f"/{name} is not a dataset", where=path)
    if obj.dtype.kind in ("O", "S"):
        return np.asarray(obj.asstr()[()], dtype=object)
    return obj[()]


def _read_table(h5: h5py.File, group: str, path: Path, version: int) -> FrameTable:
    recording = (np.asarray(_dataset(h5, f"{group}/recording", path), np.int32)
                 if version >= 2 else None)
    return FrameTable(
        index=np.asarray(_dataset(h5, f"{group}/index", path), np.int64),
        timestamp_s=np.asarray(_dataset(h5, f"{group}/timestamp_s", path), np.float64),
        rgb=[str(s) for s in _dataset(h5, f"{group}/rgb", path)],
        depth=[str(s) for s in _dataset(h5, f"{group}/depth", path)],
        t_world_cam=np.asarray(_dataset(h5, f"{group}/t_world_cam", path),
                               np.float64).reshape(-1, 7),
        recording=recording,
    )


def _recordings(h5: h5py.File, path: Path, version: int) -> list[Recording]:
    """The recordings of a version-2 map ([] for version 1: one implicit recording)."""
    if version < 2:
        return []
    items = _json_attr(h5, "recordings", path)
    if not isinstance(items, list) or not items:
        raise MapError("root attribute 'recordings' is not a non-empty JSON list", where=path)
    out = []
    for i, d in enumerate(items):
        try:
            out.append(Recording(name=str(d["name"]), sequence_dir=str(d["sequence_dir"]),
                                 camera=Camera.from_dict(d["camera"]), poses=dict(d["poses"])))
        except (CameraError, KeyError, TypeError, ValueError) as exc:
            raise MapError(f"recording {i} is malformed: {exc}", where=path) from None
    return out


def _attr(h5: h5py.File, name: str, path: Path) -> Any:
    if name not in h5.attrs:
        raise MapError(f"root attribute {name!r} is missing", where=path,
                       hint="the map is incomplete; rebuild it with reloc build-map")
    value = h5.attrs[name]
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    if isinstance(value, np.generic):
        value = value.item()
    return value


def _json_attr(h5: h5py.File, name: str, path: Path) -> Any:
    try:
        return json.loads(_attr(h5, name, path))
    except (TypeError, ValueError) as exc:
        raise MapError(f"root attribute {name!r} is not valid JSON: {exc}", where=path) from None


def _orb_config(d: Any, path: Path) -> OrbConfig:
    """``OrbConfig`` from the map's JSON, checking types (cv2 would fail much later)."""
    if not isinstance(d, dict):
        raise MapError("root attribute 'orb_config' is not a JSON object", where=path)
    for f in dataclasses.fields(OrbConfig):
        if f.name not in d:
            continue
        value, default = d[f.name], f.default
        ok = (isinstance(value, str) if isinstance(default, str)
              else isinstance(value, int) and not isinstance(value, bool)
              if isinstance(default, int)
              else isinstance(value, (int, float)) and not isinstance(value, bool))
        if not ok:
            raise MapError(f"orb_config.{f.name} has the wrong type: {value!r}", where=path)
    try:
        return OrbConfig.from_dict(d)
    except (TypeError, ValueError) as exc:
        raise MapError(f"bad ORB settings: {exc}", where=path) from None


def _array(h5: h5py.File, name: str, path: Path, mmap: bool) -> np.ndarray:
    """A numeric dataset: a read-only ``np.memmap`` of the file where possible, else read.

    Mapping needs a contiguous (unchunked, unfiltered), allocated dataset of a
    native little-endian dtype -- how ``write_map`` stores every array.
    """
    if mmap and name in h5:
        obj = h5[name]
        if (isinstance(obj, h5py.Dataset) and obj.chunks is None and obj.size > 0
                and obj.dtype.kind in "uif" and obj.dtype.byteorder in "<=|"):
            offset = obj.id.get_offset()
            if offset is not None and offset + obj.nbytes <= path.stat().st_size:
                mapped = np.memmap(path, dtype=obj.dtype, mode="r", offset=offset,
                                   shape=obj.shape)
                return mapped.view(np.ndarray)  # a plain array; the map lives on as its base
    return np.asarray(_dataset(h5, name, path))


def read_map(path: str | Path, load_index: bool = True, mmap: bool = True) -> MapData:
    """Read a map; raises MapError for anything wrong with it.

    With ``mmap`` (the default) the per-feature arrays and the index blob are
    read-only memory maps of the file: loading costs the integrity check and
    the small tables, the arrays are paged in as they are used (a query of an
    index map touches the few frames it verifies), and processes sharing a map
    share its pages. The file must then not be truncated or rewritten in place
    while mapped (``write_map`` replaces files by renaming, which is safe).
    """
    path = Path(path)
    if not path.exists():
        raise MapError("map file not found", where=path, hint="build one with reloc build-map")
    if path.is_dir():
        raise MapError("is a folder, expected a map file", where=path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(SEAL_MAGIC))
    except OSError as exc:
        raise MapError(f"cannot read map: {exc.strerror or exc}", where=path) from None
    if not head:
        raise MapError("empty file (0 bytes), not a map", where=path,
                       hint="build one with reloc build-map")
    _check_seal(path)
    try:
        h5 = h5py.File(path, "r", locking=False)
    except (OSError, ValueError) as exc:
        what = ("truncated or damaged HDF5 file"
                if head == SEAL_MAGIC or head.startswith(HDF5_SIGNATURE)
                else "not an HDF5 map file")
        raise MapError(what, where=path, hint="build one with reloc build-map") from exc
    try:
        with h5:
            if "format_version" not in h5.attrs:
                raise MapError("not a reloc map (no format_version attribute)", where=path,
                               hint="build one with reloc build-map")
            version = _attr(h5, "format_version", path)
            if not isinstance(version, int) or version not in SUPPORTED_VERSIONS:
                newer = isinstance(version, int) and version > FORMAT_VERSION
                raise MapError(
                    f"map format_version {version!r} is not supported; this reloc "
                    f"{__version__} reads version(s) {', '.join(map(str, SUPPORTED_VERSIONS))}",
                    where=path,
                    hint="upgrade reloc" if newer else "rebuild the map with reloc build-map",
                )
            try:
                cam_dict = _json_attr(h5, "camera", path)
                if not isinstance(cam_dict, dict):
                    raise TypeError("not a JSON object")
                camera = Camera.from_dict(cam_dict)
            except (CameraError, TypeError, ValueError) as exc:
                raise MapError(f"bad camera settings: {exc}", where=path) from None
            orb = _orb_config(_json_attr(h5, "orb_config", path), path)
            frames = _read_table(h5, "frames", path, version)
            offsets = np.asarray(_dataset(h5, "frames/feature_offsets", path), np.int64)
            feats = Features(**{
                name: _array(h5, f"features/{name}", path, mmap)
                for name in _FEATURE_DTYPES
            })
            heldout = _read_table(h5, "heldout", path, version)
            blob = None
            kind, params = "", {}
            if load_index and "index" in h5:
                blob = _array(h5, "index/blob", path, mmap)
                kind = str(h5["index"].attrs.get("kind", ""))
                params = json.loads(h5["index"].attrs.get("params", "{}"))
                if not isinstance(params, dict):
                    raise MapError("index params are not a JSON object", where=path)
            data = MapData(
                camera=camera, orb_config=orb, frames=frames, feature_offsets=offsets,
                features=feats, heldout=heldout,
                sequence_dir=str(_attr(h5, "sequence_dir", path)),
                sequence_name=str(_attr(h5, "sequence_name", path)),
                max_dt_s=float(_attr(h5, "max_dt_s", path)),
                holdout_every=int(_attr(h5, "holdout_every", path)),
                holdout_offset=int(_attr(h5, "holdout_offset", path)),
                build=_json_attr(h5, "build", path),
                index_blob=blob, index_kind=kind, index_params=params,
                format_version=version, reloc_version=str(_attr(h5, "reloc_version", path)),
                created_utc=str(_attr(h5, "created_utc", path)), path=path,
                recordings=_recordings(h5, path, version),
            )
    except MapError:
        raise
    except (OSError, KeyError, ValueError, TypeError, AttributeError, IndexError,
            RuntimeError) as exc:
        raise MapError(f"cannot read map: {' '.join(str(exc).split())}", where=path,
                       hint="the file may be truncated or damaged; rebuild it") from None
    try:
        data.validate()
    except MapError:
        raise
    except (TypeError, ValueError, IndexError) as exc:
        raise MapError(f"map arrays do not fit together: {exc}", where=path,
                       hint="the file may be damaged; rebuild it") from None
    if data.n_frames == 0:
        raise MapError("map has no frames", where=path,
                       hint="rebuild it from a sequence with depth and ground truth")
    return data


def map_summary(path: str | Path) -> dict[str, Any]:
    """A JSON-ready description of a map (for ``reloc info``)."""
    return data_summary(read_map(path, load_index=True), path)


def data_summary(data: MapData, path: str | Path) -> dict[str, Any]:
    """``map_summary`` of a map read from ``path``."""
    counts = np.diff(data.feature_offsets)
    return {
        "path": str(path),
        "format_version": data.format_version,
        "reloc_version": data.reloc_version,
        "created_utc": data.created_utc,
        "sequence_name": data.sequence_name,
        "sequence_dir": data.sequence_dir,
        "max_dt_s": data.max_dt_s,
        "n_frames": data.n_frames,
        "n_heldout": len(data.heldout),
        "holdout_every": data.holdout_every,
        "holdout_offset": data.holdout_offset,
        "n_features": int(counts.sum()),
        "n_features_with_depth": int(np.isfinite(data.features.depth_m).sum()),
        "features_per_frame": {"min": int(counts.min()), "mean": float(counts.mean()),
                               "max": int(counts.max())},
        "orb_config": data.orb_config.name,
        "camera": data.camera.to_dict(),
        "index_kind": data.index_kind,
        "size_bytes": Path(path).stat().st_size,
        "build": data.build,
        "recordings": [
            {**r.to_dict(), "n_frames": int((data.frames.recording == i).sum()),
             "n_heldout": int((data.heldout.recording == i).sum())}
            for i, r in enumerate(data.recordings)],
    }
