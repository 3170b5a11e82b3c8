"""The HDF5 map file: the only module that imports h5py.

Layout (``FORMAT_VERSION`` 1)
-----------------------------
Root attributes
    format_version (int), reloc_version (str), created_utc (str, ISO 8601),
    orb_config (JSON of ``OrbConfig``), camera (JSON of ``Camera``: fx fy cx cy
    dist width height depth_scale name), sequence_dir (str, absolute),
    sequence_name (str), max_dt_s (float, association tolerance),
    holdout_every (int, 0 = none), holdout_offset (int), build (JSON: anything
    else about the build, e.g. counts of skipped frames).
``/camera/K`` (3, 3) float64 and ``/camera/dist`` (5,) float64 (k1 k2 p1 p2 k3)
    the same camera as arrays, for other tools.
``/frames`` the F mapped frames, in sequence order
    index (F,) int64            position of the frame in rgb.txt
    timestamp_s (F,) float64    colour timestamp
    rgb (F,) str, depth (F,) str  paths relative to sequence_dir
    t_world_cam (F, 7) float64  tx ty tz qx qy qz qw (TUM order), camera -> world
    feature_offsets (F+1,) int64  features of frame f are rows offsets[f]:offsets[f+1]
``/heldout`` the H frames left out of the map (the queries of ``reloc evaluate``)
    index, timestamp_s, rgb, depth ('' when none), t_world_cam (NaN rows when no
    ground truth), same dtypes as /frames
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
"""

from __future__ import annotations

import contextlib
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

FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)
_STR = h5py.string_dtype(encoding="utf-8")


@dataclass
class FrameTable:
    """Per-frame columns (see the module docstring)."""

    index: np.ndarray
    timestamp_s: np.ndarray
    rgb: list[str]
    depth: list[str]
    t_world_cam: np.ndarray

    def __len__(self) -> int:
        return len(self.index)

    @classmethod
    def empty(cls) -> FrameTable:
        return cls(np.zeros(0, np.int64), np.zeros(0), [], [], np.zeros((0, 7)))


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
    """Everything a map file holds, in memory."""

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

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    def frame_slice(self, f: int) -> slice:
        return slice(int(self.feature_offsets[f]), int(self.feature_offsets[f + 1]))

    @property
    def feature_frame(self) -> np.ndarray:
        """(N,) int64: the mapped-frame number of every feature row."""
        counts = np.diff(self.feature_offsets)
        return np.repeat(np.arange(len(counts), dtype=np.int64), counts)

    def validate(self) -> None:
        """Check that the arrays fit together; raises MapError."""
        f = len(self.frames)
        off = self.feature_offsets
        if off.shape != (f + 1,) or (f + 1 and off[0] != 0) or np.any(np.diff(off) < 0):
            raise MapError("feature_offsets do not match the frames", where=self.path)
        n = int(off[-1]) if len(off) else 0
        for name, dtype in _FEATURE_DTYPES.items():
            arr = getattr(self.features, name)
            width = _FEATURE_WIDTH[name]
            shape = (n,) if width is None else (n, width)
            if arr.shape != shape or arr.dtype != dtype:
                raise MapError(
                    f"features/{name} is {arr.shape} {arr.dtype}, expected {shape} "
                    f"{np.dtype(dtype)}", where=self.path)
        for table_name in ("frames", "heldout"):
            t: FrameTable = getattr(self, table_name)
            m = len(t.index)
            if (t.timestamp_s.shape != (m,) or len(t.rgb) != m or len(t.depth) != m
                    or t.t_world_cam.shape != (m, 7)):
                raise MapError(f"{table_name} columns differ in length", where=self.path)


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


def check_target(target: str | Path, overwrite: bool) -> Path:
    """Fail early if a map may not be written to ``target``."""
    target = Path(target)
    if target.exists() and not overwrite:
        raise MapError("map already exists", where=target,
                       hint="pass --overwrite to replace it")
    if target.is_dir():
        raise MapError("is a folder, expected a map file path", where=target)
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        raise MapError("output folder does not exist", where=parent)
    if not os.access(parent, os.W_OK):
        raise MapError("output folder is not writable", where=parent)
    return target


def _write_table(group: h5py.Group, table: FrameTable) -> None:
    group.create_dataset("index", data=np.asarray(table.index, np.int64))
    group.create_dataset("timestamp_s", data=np.asarray(table.timestamp_s, np.float64))
    group.create_dataset("rgb", data=np.asarray(table.rgb, dtype=object), dtype=_STR)
    group.create_dataset("depth", data=np.asarray(table.depth, dtype=object), dtype=_STR)
    group.create_dataset("t_world_cam", data=np.asarray(table.t_world_cam, np.float64))


def write_map(target: str | Path, data: MapData, overwrite: bool = False) -> Path:
    """Write ``data`` to ``target`` atomically; returns the target path."""
    target = check_target(target, overwrite)
    data.validate()
    remove_stale_partials(target)
    tmp = partial_path(target)
    try:
        with h5py.File(tmp, "w", libver="latest") as h5:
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
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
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


def _read_table(h5: h5py.File, group: str, path: Path) -> FrameTable:
    return FrameTable(
        index=np.asarray(_dataset(h5, f"{group}/index", path), np.int64),
        timestamp_s=np.asarray(_dataset(h5, f"{group}/timestamp_s", path), np.float64),
        rgb=[str(s) for s in _dataset(h5, f"{group}/rgb", path)],
        depth=[str(s) for s in _dataset(h5, f"{group}/depth", path)],
        t_world_cam=np.asarray(_dataset(h5, f"{group}/t_world_cam", path),
                               np.float64).reshape(-1, 7),
    )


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


def read_map(path: str | Path, load_index: bool = True) -> MapData:
    """Read a whole map into memory; raises MapError for anything wrong with it."""
    path = Path(path)
    if not path.exists():
        raise MapError("map file not found", where=path, hint="build one with reloc build-map")
    if path.is_dir():
        raise MapError("is a folder, expected a map file", where=path)
    try:
        h5 = h5py.File(path, "r", locking=False)
    except OSError as exc:
        if path.stat().st_size == 0:
            raise MapError("empty file (0 bytes), not a map", where=path) from None
        raise MapError("not an HDF5 map file (or truncated)", where=path,
                       hint="build one with reloc build-map") from exc
    try:
        with h5:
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
                camera = Camera.from_dict(_json_attr(h5, "camera", path))
                orb = OrbConfig.from_dict(_json_attr(h5, "orb_config", path))
            except (CameraError, TypeError, ValueError) as exc:
                raise MapError(f"bad camera or ORB settings: {exc}", where=path) from None
            frames = _read_table(h5, "frames", path)
            offsets = np.asarray(_dataset(h5, "frames/feature_offsets", path), np.int64)
            feats = Features(**{
                name: np.asarray(_dataset(h5, f"features/{name}", path))
                for name in _FEATURE_DTYPES
            })
            heldout = _read_table(h5, "heldout", path)
            blob = None
            kind, params = "", {}
            if load_index and "index" in h5:
                blob = _dataset(h5, "index/blob", path)
                kind = str(h5["index"].attrs.get("kind", ""))
                params = json.loads(h5["index"].attrs.get("params", "{}"))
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
            )
    except MapError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise MapError(f"cannot read map: {exc}", where=path,
                       hint="the file may be truncated or damaged; rebuild it") from None
    data.validate()
    if data.n_frames == 0:
        raise MapError("map has no frames", where=path,
                       hint="rebuild it from a sequence with depth and ground truth")
    return data


def map_summary(path: str | Path) -> dict[str, Any]:
    """A JSON-ready description of a map (for ``reloc info``)."""
    data = read_map(path, load_index=True)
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
    }
