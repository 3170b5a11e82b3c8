"""The HDF5 map file: the only module that imports h5py.

Layout (``FORMAT_VERSION`` 3; versions 1 and 2 still read, 2 still written on request)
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
``/features`` N = offsets[-1] feature rows, contiguous over all mapped frames
    keypoints_xy (N, 2) float32   raw pixel x y
    angle_deg (N,) float32, octave (N,) uint8, response (N,) float32
    size_by_octave (L,) float32   the keypoint size of each octave (ORB's patch size
                                  times the scale); or, when sizes or octaves do not
                                  fit that, keypoints (N, 6) float32 instead of these five
    keypoints_undist (N, 2) float32  undistorted pixel coordinates
    points_world (N, 3) float32   back-projected keypoint in the world frame, NaN rows
                                  where the keypoint has no depth
    descriptors (N, 32) uint8     ORB (rBRIEF), the map's only copy, in storage order:
                                  grouped by the index's inverted lists when the map has
                                  an ivf index, else in row order
    descriptor_row (N,) int32     (ivf) the feature row of each stored descriptor
    descriptor_slot (N,) int32    (ivf) where the descriptor of each row is stored
    (int64 instead of int32 from 2^31 rows.) Not stored, derived on read (``Features``
    has them as before): depth_m (N,) and points_cam (N, 3) float32 -- the world point
    in the frame's camera (z is the depth) -- and keypoints (N, 6) float32
    ``x y size angle octave response``.
``/integrity/<name>`` (blocks,) uint64: a checksum of every 4 KiB block of the bulk
    dataset /features/<name> (attributes of /integrity: ``block_bytes``, ``checksum``
    ``mul64-v1``, ``reloc.mapfile.maparrays.block_checksums``: a multiply-sum of the block's
    64-bit words, which any one flipped bit changes; compiled, several GB/s).
``/index`` (optional) attributes ``kind`` and ``params`` (JSON); for ivf the layout
    (``reloc.retrieval.index.IVFIndex``): centroids (nlist, 32) uint8, top_centroids (ntop, 32)
    uint8 and top_assign (nlist,) int64 (the two-level quantizer; empty for a flat
    one), list_offsets (nlist+1,) int64 -- list l holds stored descriptors
    list_offsets[l]:list_offsets[l+1]. Other kinds: dataset ``blob`` (uint8).
Version 2 stored keypoints (N, 6), descriptors in row order, depth_m, points_cam and
the ivf index as a faiss blob (a second copy of the descriptors with int64 ids);
version 1 lacks the recordings and reads as one.

Files are written atomically: into ``.<name>.partial-<pid>`` in the target's
folder, flushed, then renamed over the target. Readers open read-only without
HDF5 file locking, so any number of queries can share one map.

Integrity seal: the file starts with an HDF5 *user block* (HDF5 and h5py skip it);
``read_map`` checks it before HDF5 sees the file, so a truncated or damaged map is
reported as such -- HDF5 itself can loop forever on some damaged files. Version 3
(4096 bytes, ``RELOC-MAP 2``): ``sha256-outside-bulk``, the SHA-256 of the file
without the bulk datasets of /features (their extents are listed in the seal), the
size of the rest of the file. Opening checks that (the small parts: attributes,
tables, index centroids, the block checksums) and, for maps whose bulk datasets are
below ``EAGER_CHECK_BYTES``, every block; otherwise each block is checked the first
time a read touches it (``reloc.mapfile.maparrays.CheckedArray``: a damaged block is a
``MapError`` naming the file and the dataset, never a value). Versions 1-2 (512
bytes, ``RELOC-MAP 1``): ``sha256-blocks-64MiB``, the SHA-256 of the concatenated
SHA-256 digests of consecutive 64 MiB blocks of the whole rest (one thread per
core), or a plain ``sha256`` of it; both still verified. Maps without a seal (HDF5
signature at byte 0) are read unchecked.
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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from reloc._version import __version__
from reloc.core.camera import Camera
from reloc.core.errors import CameraError, MapError
from reloc.core.workers import usable_cores
from reloc.features.orb import OrbConfig
from reloc.mapfile.maparrays import CHECKSUM, BlockHasher, CheckedArray, DerivedArray

logger = logging.getLogger(__name__)

FORMAT_VERSION = 3
SUPPORTED_VERSIONS = (1, 2, 3)
WRITABLE_VERSIONS = (2, 3)
_STR = h5py.string_dtype(encoding="utf-8")
DESCRIPTOR_BYTES = 32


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
    (``poses``: ``reloc.io.tum.Sequence.poses_source``; ``{"kind": "groundtruth"}`` for maps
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
    """Contiguous per-keypoint arrays of all mapped frames (see the module docstring);
    from a map of format version 3 they are ``reloc.mapfile.maparrays`` checked and derived
    arrays, indexed like numpy arrays (``np.asarray`` gives the whole array)."""

    keypoints: np.ndarray
    keypoints_undist: np.ndarray
    descriptors: np.ndarray
    depth_m: np.ndarray
    points_cam: np.ndarray
    points_world: np.ndarray
    # format 3: the stored keypoint columns {"octave", "angle_deg"} (see octave_angle)
    columns: dict[str, Any] | None = field(default=None, compare=False, repr=False)

    def __len__(self) -> int:
        return len(self.descriptors)

    def octave_angle(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pyramid level (R,) int64 and orientation (R,) float64 degrees of feature rows
        (from the stored columns of a format-3 map, without making whole keypoints)."""
        if self.columns is not None:
            return (np.asarray(self.columns["octave"][rows], np.int64),
                    np.asarray(self.columns["angle_deg"][rows], np.float64))
        kp = self.keypoints[rows]
        return kp[:, 4].astype(np.int64), kp[:, 3].astype(np.float64)

    def count_with_depth(self) -> int:
        """Rows with a 3D point (a finite depth), counted a chunk at a time."""
        pw = self.points_world
        return sum(int(np.isfinite(np.asarray(pw[lo:lo + _WRITE_ROWS])[:, 2]).sum())
                   for lo in range(0, len(pw), _WRITE_ROWS))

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
# the in-memory ``Features`` columns: dtype, and width (None: one value per row)
FEATURE_DTYPES, FEATURE_WIDTHS = _FEATURE_DTYPES, _FEATURE_WIDTH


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
    # the index as arrays (format version 3, ``reloc.retrieval.index.IVFIndex.arrays``): written
    # from centroids, top_centroids, top_assign, list_offsets and code_rows; read with
    # codes (the stored descriptors) and code_rows as checked arrays of the file
    index_arrays: dict[str, Any] | None = None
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
    return (head == b"" or head.startswith(HDF5_SIGNATURE) or head == SEAL_MAGIC
            or head == SEAL_MAGIC_V3)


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
    cores = usable_cores()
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
            if head.startswith(SEAL_MAGIC_V3):
                fh.seek(0)
                _check_seal_v3(path, fh, fh.read(USERBLOCK_SIZE_V3))
                return
            if not head.startswith(SEAL_MAGIC):
                fh.seek(USERBLOCK_SIZE_V3)
                if fh.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE:
                    raise MapError("damaged map header", where=path,
                                   hint="the file is damaged; rebuild it with reloc build-map")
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


SEAL_MAGIC_V3 = b"RELOC-MAP 2\n"
USERBLOCK_SIZE_V3 = 4096
_SEAL_LINE_V3 = re.compile(
    rb"^RELOC-MAP 2\nsha256-outside-bulk ([0-9a-f]{64})\nsize (\d{1,20})\n"
    rb"(bulk(?: \d{1,20}\+\d{1,20})*\n)\x00*$")
# per-block checksums of the bulk datasets (format version 3): 0.2 % of their size; small
# blocks, because a frame's descriptors lie scattered over the index's lists
CHECK_BLOCK_BYTES = 4 << 10
# a map whose bulk datasets are smaller than this has them checked whole when opened
EAGER_CHECK_BYTES = 32 << 20


def _outside_digest(fd: int, start: int, end: int, extents: list[tuple[int, int]],
                    bulk_line: bytes) -> str:
    """SHA-256 of ``bulk_line`` and the bytes [start, end) of the file outside ``extents``
    ((offset, length), sorted, disjoint)."""
    digest = hashlib.sha256(bulk_line)
    pos = start
    for off, length in [*extents, (end, 0)]:
        while pos < off:
            chunk = os.pread(fd, min(8 << 20, off - pos), pos)
            if not chunk:
                return digest.hexdigest()
            digest.update(chunk)
            pos += len(chunk)
        pos = max(pos, off + length)
    return digest.hexdigest()


def _bulk_extents(path: Path) -> list[tuple[int, int]]:
    """(file offset, bytes) of the contiguous datasets in /features, sorted."""
    out = []
    with h5py.File(path, "r", locking=False) as h5:
        for name in h5.get("features", {}):
            obj = h5[f"features/{name}"]
            if isinstance(obj, h5py.Dataset) and obj.chunks is None and obj.nbytes > 0:
                offset = obj.id.get_offset()
                if offset is not None:
                    out.append((int(offset), int(obj.nbytes)))
    return sorted(out)


def _seal_v3(path: Path) -> None:
    """The seal of format version 3: SHA-256 of everything but the bulk datasets (which
    carry per-block digests in /integrity), so opening checks only the small parts."""
    extents = _bulk_extents(path)
    bulk_line = ("bulk" + "".join(f" {o}+{n}" for o, n in extents) + "\n").encode()
    with open(path, "r+b") as fh:
        end = os.fstat(fh.fileno()).st_size
        digest = _outside_digest(fh.fileno(), USERBLOCK_SIZE_V3, end, extents, bulk_line)
        header = (SEAL_MAGIC_V3 + f"sha256-outside-bulk {digest}\nsize "
                  f"{end - USERBLOCK_SIZE_V3}\n".encode() + bulk_line)
        if len(header) > USERBLOCK_SIZE_V3:
            raise MapError("too many datasets for the integrity seal", where=path)
        fh.seek(0)
        fh.write(header.ljust(USERBLOCK_SIZE_V3, b"\x00"))
        fh.flush()
        os.fsync(fh.fileno())


def _check_seal_v3(path: Path, fh, head: bytes) -> None:
    m = _SEAL_LINE_V3.match(head)
    if m is None:
        raise MapError("damaged map header", where=path,
                       hint="the file is damaged; rebuild it with reloc build-map")
    bulk_line = m.group(3)
    extents = [tuple(int(v) for v in item.split(b"+")) for item in bulk_line.split()[1:]]
    expected = int(m.group(2))
    end = os.fstat(fh.fileno()).st_size
    size = end - USERBLOCK_SIZE_V3
    if size != expected:
        raise MapError(f"truncated map file ({end} of {expected + USERBLOCK_SIZE_V3} bytes)"
                       if size < expected else
                       f"map file has {size - expected} unexpected extra bytes", where=path,
                       hint="the file is incomplete or damaged; rebuild it with reloc build-map")
    pos = USERBLOCK_SIZE_V3
    for off, length in extents:
        if off < pos or off + length > end:
            raise MapError("damaged map header (bulk extents)", where=path,
                           hint="the file is damaged; rebuild it with reloc build-map")
        pos = off + length
    if _outside_digest(fh.fileno(), USERBLOCK_SIZE_V3, end, extents, bulk_line) != \
            m.group(1).decode():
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


def _write_attrs(h5: h5py.File, data: MapData, version: int) -> None:
    a = h5.attrs
    a["format_version"] = version
    a["reloc_version"] = __version__
    a["created_utc"] = data.created_utc or time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    a["orb_config"] = json.dumps(data.orb_config.to_dict())
    a["camera"] = json.dumps(data.camera.to_dict())
    a["sequence_dir"] = data.sequence_dir
    a["sequence_name"] = data.sequence_name
    a["max_dt_s"] = float(data.max_dt_s)
    a["holdout_every"] = int(data.holdout_every)
    a["holdout_offset"] = int(data.holdout_offset)
    a["build"] = json.dumps(data.build)
    a["recordings"] = json.dumps([r.to_dict() for r in data.recordings])


def _write_features_v2(h5: h5py.File, data: MapData) -> None:
    feats = h5.create_group("features")
    for name, dtype in _FEATURE_DTYPES.items():
        feats.create_dataset(name, data=np.ascontiguousarray(getattr(data.features, name),
                                                             dtype=dtype))
    if data.index_blob is not None:
        _write_index_attrs(h5, data).create_dataset(
            "blob", data=np.asarray(data.index_blob, np.uint8))


def _write_index_attrs(h5: h5py.File, data: MapData) -> h5py.Group:
    idx = h5.create_group("index")
    idx.attrs["kind"] = data.index_kind
    idx.attrs["params"] = json.dumps(data.index_params)
    return idx


_WRITE_ROWS = 1 << 20  # rows per step when writing a bulk dataset
_INDEX_ARRAYS = {"centroids": np.uint8, "top_centroids": np.uint8, "top_assign": np.int64,
                 "list_offsets": np.int64}


def _compact_keypoints(kp: Any) -> np.ndarray | None:
    """The keypoint size of every octave (L,) float32 when the octaves are integers in
    [0, 255] and every keypoint's size is its octave's (ORB's); else None."""
    table: np.ndarray | None = None
    for lo in range(0, len(kp), _WRITE_ROWS):
        chunk = np.asarray(kp[lo:lo + _WRITE_ROWS], np.float32)
        octave = chunk[:, 4]
        if not (np.all(octave == np.round(octave)) and np.all((octave >= 0) & (octave < 256))):
            return None
        o = octave.astype(np.int64)
        n_levels = int(o.max()) + 1 if len(o) else 0
        if table is None or len(table) < n_levels:
            grown = np.full(n_levels, np.nan, np.float32)
            if table is not None:
                grown[:len(table)] = table
            table = grown
        first = np.unique(o, return_index=True)
        fresh = np.isnan(table[first[0]])
        table[first[0][fresh]] = chunk[first[1][fresh], 2]
        if not np.array_equal(table[o], chunk[:, 2]):
            return None
    return np.zeros(0, np.float32) if table is None else np.nan_to_num(table)


def _row_dtype(n: int) -> Any:
    return np.int32 if n < 2**31 else np.int64


def _write_features_v3(h5: h5py.File, data: MapData) -> None:
    """The bulk datasets, ``_WRITE_ROWS`` rows at a time, and their block digests."""
    f = data.features
    n = len(f)
    feats = h5.create_group("features")
    integrity = h5.create_group("integrity")
    integrity.attrs["block_bytes"] = CHECK_BLOCK_BYTES
    integrity.attrs["checksum"] = CHECKSUM

    def bulk(name: str, dtype: Any, width: int | None,
             rows: Callable[[int, int], np.ndarray]) -> None:
        shape = (n,) if width is None else (n, width)
        ds = feats.create_dataset(name, shape=shape, dtype=dtype)
        hasher = BlockHasher(CHECK_BLOCK_BYTES)
        for lo in range(0, n, _WRITE_ROWS):
            hi = min(n, lo + _WRITE_ROWS)
            chunk = np.ascontiguousarray(rows(lo, hi), dtype=dtype).reshape((hi - lo,)
                                                                              + shape[1:])
            ds[lo:hi] = chunk
            hasher.update(chunk)
        integrity.create_dataset(name, data=hasher.digests())

    kp = f.keypoints
    sizes = _compact_keypoints(kp)
    if sizes is None:
        bulk("keypoints", np.float32, 6, lambda a, b: kp[a:b])
    else:
        feats.create_dataset("size_by_octave", data=sizes)
        bulk("keypoints_xy", np.float32, 2, lambda a, b: np.asarray(kp[a:b])[:, :2])
        bulk("angle_deg", np.float32, None, lambda a, b: np.asarray(kp[a:b])[:, 3])
        bulk("octave", np.uint8, None, lambda a, b: np.asarray(kp[a:b])[:, 4])
        bulk("response", np.float32, None, lambda a, b: np.asarray(kp[a:b])[:, 5])
    bulk("keypoints_undist", np.float32, 2, lambda a, b: f.keypoints_undist[a:b])
    bulk("points_world", np.float32, 3, lambda a, b: f.points_world[a:b])
    desc = f.descriptors
    arrays = data.index_arrays
    if arrays is not None and "code_rows" in arrays:
        order = np.asarray(arrays["code_rows"], np.int64)
        if len(order) < n:  # rows outside the index follow, in row order
            rest = np.ones(n, bool)
            rest[order] = False
            order = np.concatenate([order, np.flatnonzero(rest)])
        rd = _row_dtype(n)
        slot = np.empty(n, rd)
        slot[order] = np.arange(n, dtype=rd)
        bulk("descriptors", np.uint8, DESCRIPTOR_BYTES, lambda a, b: desc[order[a:b]])
        bulk("descriptor_row", rd, None, lambda a, b: order[a:b])
        bulk("descriptor_slot", rd, None, lambda a, b: slot[a:b])
        del slot
        idx = _write_index_attrs(h5, data)
        for name, dtype in _INDEX_ARRAYS.items():
            idx.create_dataset(name, data=np.asarray(arrays[name], dtype))
    else:
        bulk("descriptors", np.uint8, DESCRIPTOR_BYTES, lambda a, b: desc[a:b])
        if data.index_blob is not None:
            _write_index_attrs(h5, data).create_dataset(
                "blob", data=np.asarray(data.index_blob, np.uint8))


def write_map(target: str | Path, data: MapData, overwrite: bool = False,
              format_version: int = FORMAT_VERSION) -> Path:
    """Write ``data`` to ``target`` atomically; returns the target path.

    format_version 3 (the default) or 2 (what reloc wrote before: readable by older
    versions; the index only as ``index_blob``)."""
    if format_version not in WRITABLE_VERSIONS:
        raise ValueError(f"format_version must be one of {WRITABLE_VERSIONS}")
    target = check_target(target, overwrite)
    data.validate()
    if format_version == 2 and data.index_arrays is not None:
        raise ValueError("format version 2 stores an index only as index_blob")
    remove_stale_partials(target)
    tmp = partial_path(target)
    userblock = USERBLOCK_SIZE if format_version == 2 else USERBLOCK_SIZE_V3
    try:
        with h5py.File(tmp, "w", libver="latest", userblock_size=userblock) as h5:
            _write_attrs(h5, data, format_version)
            cam = h5.create_group("camera")
            cam.create_dataset("K", data=data.camera.K)
            cam.create_dataset("dist", data=data.camera.dist_coeffs)
            frames = h5.create_group("frames")
            _write_table(frames, data.frames)
            frames.create_dataset("feature_offsets", data=np.asarray(data.feature_offsets,
                                                                     np.int64))
            _write_table(h5.create_group("heldout"), data.heldout)
            if format_version == 2:
                _write_features_v2(h5, data)
            else:
                _write_features_v3(h5, data)
            h5.flush()
        if format_version == 2:
            _seal(tmp)  # also fsyncs
        else:
            _seal_v3(tmp)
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


_V3_FEATURES = {  # stored per-feature datasets of format version 3: dtype, width
    "keypoints_xy": (np.float32, 2), "angle_deg": (np.float32, None),
    "octave": (np.uint8, None), "response": (np.float32, None),
    "keypoints": (np.float32, 6), "keypoints_undist": (np.float32, 2),
    "points_world": (np.float32, 3), "descriptors": (np.uint8, DESCRIPTOR_BYTES),
    "descriptor_row": (None, None), "descriptor_slot": (None, None),
}


def _checked(h5: h5py.File, name: str, path: Path, mmap: bool, n: int,
             block: int) -> CheckedArray:
    """/features/<name> as a CheckedArray with its /integrity digests; checks its
    dtype and shape (n rows)."""
    arr = _array(h5, f"features/{name}", path, mmap)
    dtype, width = _V3_FEATURES[name]
    shape = (n,) if width is None else (n, width)
    ok_dtype = arr.dtype.kind in "iu" if dtype is None else arr.dtype == dtype
    if arr.shape != shape or not ok_dtype:
        raise MapError(f"features/{name} is {arr.shape} {arr.dtype}, expected {shape} "
                       f"{'int' if dtype is None else np.dtype(dtype)}", where=path)
    return CheckedArray(np.ascontiguousarray(arr), _array(h5, f"integrity/{name}", path, mmap),
                        block, f"features/{name}", path)


def _features_v3(h5: h5py.File, path: Path, mmap: bool, poses: np.ndarray,
                 offsets: np.ndarray, load_index: bool) -> tuple[Features, dict | None]:
    """The features of a map of format version 3 (checked arrays, and rows derived from
    them), and its index arrays when it stores an ivf layout."""
    from reloc.core.geometry import quats_xyzw_to_matrices

    n = int(offsets[-1])
    block = int(_attr_of(h5, "integrity", "block_bytes", path))
    if block < 8 or block % 8:
        raise MapError(f"integrity block size {block} is not a positive multiple of 8",
                       where=path)
    checksum = _attr_of(h5, "integrity", "checksum", path)
    if (checksum.decode() if isinstance(checksum, bytes) else str(checksum)) != CHECKSUM:
        raise MapError(f"unknown block checksum {checksum!r} (this reloc knows {CHECKSUM})",
                       where=path, hint="upgrade reloc")
    names = [k for k in _V3_FEATURES if f"features/{k}" in h5]
    compact = "keypoints" not in names
    needed = ["keypoints_undist", "points_world", "descriptors"] + (
        ["keypoints_xy", "angle_deg", "octave", "response"] if compact else ["keypoints"])
    for k in needed:
        if k not in names:
            raise MapError(f"dataset /features/{k} is missing", where=path,
                           hint="the map is incomplete; rebuild it with reloc build-map")
    stored = {k: _checked(h5, k, path, mmap, n, block) for k in names}
    if not mmap or sum(a.nbytes for a in stored.values()) < EAGER_CHECK_BYTES:
        for a in stored.values():
            a.check_all()
    pw = stored["points_world"]
    poses = np.asarray(poses, np.float64)
    rotations: list[np.ndarray] = []  # R_world_cam (F, 3, 3) of every frame, made once
    centres = np.ascontiguousarray(poses[:, :3])

    def offset_from_camera(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The frame of each row (R,) and its world point minus the frame's camera centre
        (R, 3) float64."""
        if not rotations:
            R = quats_xyzw_to_matrices(poses[:, 3:7])
            rotations.extend([R, np.ascontiguousarray(R[:, :, 2])])  # and the optical axes
        frame = np.searchsorted(offsets, rows, side="right") - 1
        return frame, np.asarray(pw[rows], np.float64) - centres[frame]

    def points_cam(rows: np.ndarray) -> np.ndarray:
        frame, d = offset_from_camera(rows)
        return np.einsum("nji,nj->ni", rotations[0][frame], d).astype(np.float32)

    def depth_m(rows: np.ndarray) -> np.ndarray:
        frame, d = offset_from_camera(rows)
        axis = rotations[1][frame]
        return (d[:, 0] * axis[:, 0] + d[:, 1] * axis[:, 1]
                + d[:, 2] * axis[:, 2]).astype(np.float32)

    if compact:
        sizes = np.asarray(_dataset(h5, "features/size_by_octave", path), np.float32)
        xy, ang, octv, resp = (stored[k] for k in ("keypoints_xy", "angle_deg", "octave",
                                                   "response"))
        if len(sizes) == 0 and n:
            raise MapError("features/size_by_octave is empty", where=path)

        def keypoints(rows: np.ndarray) -> np.ndarray:
            o = np.asarray(octv[rows])
            if o.size and int(o.max()) >= len(sizes):
                raise MapError("features/octave names an octave without a size", where=path,
                               hint="the map is damaged; rebuild it")
            return np.column_stack([xy[rows], sizes[o], ang[rows], o.astype(np.float32),
                                    resp[rows]]).astype(np.float32)

        kp: Any = DerivedArray(keypoints, n, (6,), np.float32)
    else:
        kp = stored["keypoints"]
    codes = stored["descriptors"]
    if "descriptor_slot" in stored:
        slot = stored["descriptor_slot"]
        desc: Any = DerivedArray(lambda rows: codes[np.asarray(slot[rows], np.int64)], n,
                                 (DESCRIPTOR_BYTES,), np.uint8)
    else:
        desc = codes
    feats = Features(
        keypoints=kp, keypoints_undist=stored["keypoints_undist"], descriptors=desc,
        depth_m=DerivedArray(depth_m, n, (), np.float32),
        points_cam=DerivedArray(points_cam, n, (3,), np.float32), points_world=pw,
        columns={"octave": stored["octave"], "angle_deg": stored["angle_deg"]} if compact
        else None)
    arrays = None
    if load_index and "index/list_offsets" in h5:
        if "descriptor_row" not in stored:
            raise MapError("dataset /features/descriptor_row is missing", where=path,
                           hint="the map is incomplete; rebuild it with reloc build-map")
        arrays = {k: np.asarray(_dataset(h5, f"index/{k}", path)) for k in _INDEX_ARRAYS}
        arrays.update(codes=codes, code_rows=stored["descriptor_row"])
    return feats, arrays


def _attr_of(h5: h5py.File, group: str, name: str, path: Path) -> Any:
    if group not in h5 or name not in h5[group].attrs:
        raise MapError(f"attribute {name!r} of /{group} is missing", where=path,
                       hint="the map is incomplete; rebuild it with reloc build-map")
    value = h5[group].attrs[name]
    return value.item() if isinstance(value, np.generic) else value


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
            arrays = None
            if version >= 3:  # the derived rows need frames and offsets that fit
                if np.asarray(frames.index).ndim != 1:
                    raise MapError(f"frames/index is {np.asarray(frames.index).shape}, "
                                   "expected one dimension", where=path)
                if len(frames) == 0:
                    raise MapError("map has no frames", where=path,
                                   hint="rebuild it from a sequence with depth and ground "
                                   "truth")
                if (offsets.shape != (len(frames) + 1,) or offsets[0] != 0
                        or np.any(np.diff(offsets) < 0)):
                    raise MapError("feature_offsets do not match the frames", where=path)
                feats, arrays = _features_v3(h5, path, mmap, frames.t_world_cam, offsets,
                                             load_index)
            else:
                feats = Features(**{
                    name: _array(h5, f"features/{name}", path, mmap)
                    for name in _FEATURE_DTYPES
                })
            heldout = _read_table(h5, "heldout", path, version)
            blob = None
            kind, params = "", {}
            if load_index and "index" in h5:
                if arrays is None:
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
                index_blob=blob, index_arrays=arrays, index_kind=kind, index_params=params,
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
    """A JSON-ready description of a map file (``reloc info --json``; ``describe_map``)."""
    return describe_map(read_map(path, load_index=True), path)


def describe_map(data: MapData, path: str | Path) -> dict[str, Any]:
    """A JSON-ready description of a loaded map read from ``path`` (``reloc info --json``,
    ``reloc serve``'s ``GET /v1/map``)."""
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
        "n_features_with_depth": data.features.count_with_depth(),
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

def map_info(data: MapData) -> dict[str, Any]:
    """A short JSON-ready description of the map (for summary.json)."""
    counts = np.diff(data.feature_offsets)
    return {
        "path": None if data.path is None else str(Path(data.path).resolve()),
        "sequence_name": data.sequence_name,
        "sequence_dir": data.sequence_dir,
        "n_frames": data.n_frames,
        "n_heldout": len(data.heldout),
        "holdout_every": data.holdout_every,
        "holdout_offset": data.holdout_offset,
        "n_features": int(counts.sum()),
        "orb_config": data.orb_config.name,
        "camera": data.camera.name,
        "recordings": [{"name": r.name, "camera": r.camera.name, "poses": r.poses.get("kind")}
                       for r in data.recordings],
        "index_kind": data.index_kind or None,
        "format_version": data.format_version,
        "reloc_version": data.reloc_version,
        "created_utc": data.created_utc,
    }

