"""Camera streams read one frame at a time (``open_stream``), for ``reloc track``.

A source is one of (``detect_source``):

* ``recording``: a TUM / 7-Scenes / ScanNet folder (``reloc.io.layouts``), in its frame
  order, with its ground truth (a TUM folder without ``groundtruth.txt`` has none).
* ``images``: a folder of images (``IMAGE_SUFFIXES``), ordered by the timestamp in their
  names when every name has one (TUM style, ``reloc.io.names``), else by name and
  stamped at ``fps`` from ``start_s``.
* ``video``: a video file read by OpenCV (``VIDEO_SUFFIXES``), stamped ``start_s + i / fps``
  (the file's frame rate unless ``fps`` is given).
* ``bag``: a ROS 1 bag (``.bag``) or a ROS 2 bag folder (``metadata.yaml``) read by the
  ``rosbags`` package: ``sensor_msgs/Image`` (mono8, rgb8, bgr8, rgba8, bgra8, mono16) or
  ``CompressedImage`` messages of one topic, stamped by their header (by the bag's
  receive time when the header stamp is 0); a depth topic (16UC1 / mono16) is attached to
  the image it is nearest to within ``max_dt_s``.

Frames are yielded as ``StreamFrame`` (uint8 gray image) and never kept: a stream of any
length runs in constant memory. A ground-truth trajectory given for any source poses the
frames by interpolation (``reloc.io.tum.interpolate_poses``, ``max_dt_s``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from reloc.core.errors import FormatError, ImageError, SequenceError
from reloc.io.images import IMAGE_SUFFIXES, decode_gray, read_gray
from reloc.io.names import timestamp_from_name
from reloc.io.tum import (
    DEFAULT_MAX_DT_S,
    Trajectory,
    interpolate_poses,
    read_file_list,
    read_trajectory,
)

logger = logging.getLogger(__name__)

SOURCE_RECORDING, SOURCE_IMAGES, SOURCE_VIDEO, SOURCE_BAG = "recording", "images", "video", "bag"
SOURCES = (SOURCE_RECORDING, SOURCE_IMAGES, SOURCE_VIDEO, SOURCE_BAG)
VIDEO_SUFFIXES = frozenset({".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg"})
DEFAULT_FPS = 30.0
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


@dataclass
class StreamFrame:
    """One frame: ``image`` uint8 gray (H, W), its time, a name for the outputs, the
    depth (uint16, as recorded) when a depth topic is read, the true pose when known."""

    image: np.ndarray
    timestamp_s: float
    name: str
    depth_raw: np.ndarray | None = None
    gt_t_world_cam: np.ndarray | None = None


@dataclass
class FrameStream:
    """A source opened by ``open_stream``: iterate it for its frames (once per iteration,
    read lazily). ``n_frames``: how many, when known without reading them;
    ``groundtruth``: the trajectory the frames are posed from, or None."""

    kind: str
    path: Path
    n_frames: int | None
    groundtruth: Trajectory | None
    _frames: Callable[[], Iterator[StreamFrame]]

    def __iter__(self) -> Iterator[StreamFrame]:
        return self._frames()


def detect_source(path: str | Path) -> str:
    """The kind of a source path (``SOURCES``); raises ``SequenceError`` when it is none."""
    path = Path(path)
    if not path.exists():
        raise SequenceError("source not found", where=path)
    if path.is_file():
        suffix = path.suffix.lower()
        if suffix == ".bag":
            return SOURCE_BAG
        if suffix in VIDEO_SUFFIXES:
            return SOURCE_VIDEO
        raise SequenceError(f"unknown source file type {suffix or '(no suffix)'!r}",
                            where=path, hint="a video (" + ", ".join(sorted(VIDEO_SUFFIXES))
                            + "), a ROS 1 .bag, or a folder")
    if (path / "metadata.yaml").is_file():
        return SOURCE_BAG
    if (path / "rgb.txt").is_file():
        return SOURCE_RECORDING
    from reloc.io.layouts import LAYOUT_TUM, detect_layout

    if detect_layout(path) != LAYOUT_TUM:
        return SOURCE_RECORDING
    return SOURCE_IMAGES


def open_stream(path: str | Path, *, expected_size: tuple[int, int] | None = None,
                topic: str | None = None, depth_topic: str | None = None,
                fps: float | None = None, start_s: float = 0.0,
                groundtruth: str | Path | None = None,
                max_dt_s: float = DEFAULT_MAX_DT_S) -> FrameStream:
    """Open a camera stream (see the module docstring). ``expected_size`` (width,
    height): every frame must have it (``ImageSizeError`` otherwise); ``topic`` /
    ``depth_topic``: bag topics; ``fps`` / ``start_s``: the stamps of frames that carry
    none; ``groundtruth``: a TUM trajectory to pose the frames from (a recording folder
    brings its own). Problems raise ``RelocError`` subclasses naming the file."""
    path = Path(path)
    kind = detect_source(path)
    if kind != SOURCE_BAG and (topic is not None or depth_topic is not None):
        raise SequenceError("--topic and --depth-topic are for ROS bags", where=path)
    if fps is not None and not (fps > 0 and math.isfinite(fps)):
        raise ValueError(f"fps must be a positive number, got {fps}")
    traj = read_trajectory(groundtruth, min_samples=1) if groundtruth is not None else None
    if kind == SOURCE_RECORDING:
        return _recording(path, expected_size, traj, max_dt_s)
    if kind == SOURCE_IMAGES:
        return _image_folder(path, expected_size, traj, fps or DEFAULT_FPS, start_s, max_dt_s)
    if kind == SOURCE_VIDEO:
        return _video(path, expected_size, traj, fps, start_s, max_dt_s)
    return _bag(path, expected_size, traj, topic, depth_topic, max_dt_s)


def _pose_at(traj: Trajectory | None, stamp: float, max_dt_s: float) -> np.ndarray | None:
    if traj is None:
        return None
    poses, valid = interpolate_poses(traj, np.array([stamp]), max_dt_s)
    return poses[0] if valid[0] else None


def _check_size(img: np.ndarray, expected_size: tuple[int, int] | None, where: str) -> None:
    if expected_size is not None and (img.shape[1], img.shape[0]) != tuple(expected_size):
        from reloc.core.errors import ImageSizeError

        raise ImageSizeError(f"frame is {img.shape[1]}x{img.shape[0]}, the camera is "
                             f"{expected_size[0]}x{expected_size[1]}", where=where,
                             hint="pass --camera with the camera of the stream")


# ------------------------------------------------------------------------- folders


def _recording(root: Path, expected_size, traj: Trajectory | None, max_dt_s: float
               ) -> FrameStream:
    from reloc.io.layouts import open_recording

    if (root / "rgb.txt").is_file() and not (root / "groundtruth.txt").is_file():
        stamps, names = read_file_list(root / "rgb.txt")  # a TUM folder without ground truth
        entries = [(float(s), n, None) for s, n in zip(stamps, names, strict=True)]
    else:
        seq = open_recording(root, max_dt_s=max_dt_s)
        entries = [(f.timestamp_s, f.rgb, f.t_world_cam) for f in seq.frames]
        traj = traj or seq.groundtruth

    def frames() -> Iterator[StreamFrame]:
        for stamp, rel, pose in entries:
            img = read_gray(root / rel, expected_size=expected_size)
            gt = pose if pose is not None else _pose_at(traj, stamp, max_dt_s)
            yield StreamFrame(img, stamp, rel, gt_t_world_cam=gt)

    return FrameStream(SOURCE_RECORDING, root, len(entries), traj, frames)


def _image_folder(folder: Path, expected_size, traj: Trajectory | None, fps: float,
                  start_s: float, max_dt_s: float) -> FrameStream:
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES
                   and p.is_file())
    if not paths:
        raise ImageError("folder holds no images", where=folder,
                         hint="a source is a recording folder, an image folder, a video "
                         "or a ROS bag")
    stamps = [timestamp_from_name(p) for p in paths]
    if all(s is not None for s in stamps):
        order = sorted(range(len(paths)), key=lambda i: (stamps[i], paths[i].name))
        entries = [(float(stamps[i]), paths[i]) for i in order]  # type: ignore[arg-type]
    else:
        entries = [(start_s + i / fps, p) for i, p in enumerate(paths)]

    def frames() -> Iterator[StreamFrame]:
        for stamp, p in entries:
            img = read_gray(p, expected_size=expected_size)
            yield StreamFrame(img, stamp, p.name, gt_t_world_cam=_pose_at(traj, stamp,
                                                                          max_dt_s))

    return FrameStream(SOURCE_IMAGES, folder, len(entries), traj, frames)


# --------------------------------------------------------------------------- video


def _video(path: Path, expected_size, traj: Trajectory | None, fps: float | None,
           start_s: float, max_dt_s: float) -> FrameStream:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ImageError("OpenCV cannot open this video", where=path,
                         hint="check the file, or convert it (e.g. to MJPG .avi)")
    rate = fps or cap.get(cv2.CAP_PROP_FPS) or DEFAULT_FPS
    if not (rate > 0 and math.isfinite(rate)):
        rate = DEFAULT_FPS
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    cap.release()

    def frames() -> Iterator[StreamFrame]:
        cap = cv2.VideoCapture(str(path))
        try:
            i = 0
            while True:
                ok, img = cap.read()
                if not ok:
                    break
                gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
                _check_size(gray, expected_size, f"{path}:frame {i}")
                stamp = start_s + i / rate
                yield StreamFrame(np.ascontiguousarray(gray), stamp, f"{path.name}#{i}",
                                  gt_t_world_cam=_pose_at(traj, stamp, max_dt_s))
                i += 1
        finally:
            cap.release()

    return FrameStream(SOURCE_VIDEO, path, count or None, traj, frames)


# ---------------------------------------------------------------------------- bags


def _stamp_s(msg: object, bag_time_ns: int) -> float:
    stamp = getattr(getattr(msg, "header", None), "stamp", None)
    if stamp is not None:
        sec, nsec = int(getattr(stamp, "sec", 0)), int(getattr(stamp, "nanosec", 0))
        if sec or nsec:
            return sec + nsec * 1e-9
    return bag_time_ns * 1e-9


def decode_image_msg(msg: object, msgtype: str, where: str, *, depth: bool = False
                     ) -> np.ndarray:
    """The pixels of a ``sensor_msgs`` Image / CompressedImage message: uint8 gray (H, W),
    or with ``depth`` the uint16 (H, W) depth image. Raises ``ImageError``."""
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray)  # type: ignore[attr-defined]
                         else msg.data, np.uint8)  # type: ignore[attr-defined]
    if msgtype.endswith("CompressedImage"):
        if depth:
            img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
            if img is None or img.dtype != np.uint16 or img.ndim != 2:
                raise ImageError("compressed depth is not a 16-bit PNG", where=where)
            return img
        return decode_gray(data, where=where)
    h, w = int(msg.height), int(msg.width)  # type: ignore[attr-defined]
    step, enc = int(msg.step), str(msg.encoding).lower()  # type: ignore[attr-defined]
    channels = {"mono8": 1, "8uc1": 1, "rgb8": 3, "bgr8": 3, "8uc3": 3, "rgba8": 4,
                "bgra8": 4, "8uc4": 4, "mono16": 1, "16uc1": 1}.get(enc)
    if channels is None:
        raise ImageError(f"unsupported image encoding {msg.encoding!r}", where=where,  # type: ignore[attr-defined]
                         hint="mono8, rgb8, bgr8, rgba8, bgra8, mono16 or 16UC1")
    wide = enc in ("mono16", "16uc1")
    if depth != wide:
        raise ImageError(f"encoding {msg.encoding!r} is not a "  # type: ignore[attr-defined]
                         + ("16-bit depth image" if depth else "colour or gray image"),
                         where=where)
    bpp = channels * (2 if wide else 1)
    if len(data) < h * step or step < w * bpp:
        raise ImageError(f"message holds {len(data)} bytes, {h}x{w} {msg.encoding} needs "  # type: ignore[attr-defined]
                         f"{h * step}", where=where)
    rows = data[:h * step].reshape(h, step)[:, :w * bpp]
    if wide:
        order = ">" if int(getattr(msg, "is_bigendian", 0)) else "<"
        return np.ascontiguousarray(rows).view(f"{order}u2").reshape(h, w).astype(np.uint16)
    img = rows.reshape(h, w, channels) if channels > 1 else rows
    if channels == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY if enc.startswith("rgb")
                           else cv2.COLOR_BGR2GRAY)
    elif channels == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2GRAY if enc.startswith("rgb")
                           else cv2.COLOR_BGRA2GRAY)
    return np.ascontiguousarray(img)


def _bag_reader(path: Path):
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise SequenceError("reading ROS bags needs the rosbags package", where=path,
                            hint="pip install 'reloc[track]'") from None
    try:
        return AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
    except Exception as exc:  # noqa: BLE001 - rosbags' errors name no common base
        raise FormatError(f"not a readable ROS bag ({exc})", where=path) from None


def _bag(path: Path, expected_size, traj: Trajectory | None, topic: str | None,
         depth_topic: str | None, max_dt_s: float) -> FrameStream:
    reader = _bag_reader(path)
    try:
        reader.open()
    except Exception as exc:  # noqa: BLE001
        raise FormatError(f"not a readable ROS bag ({exc})", where=path) from None
    try:
        images = {c.topic: c.msgtype for c in reader.connections if c.msgtype in IMAGE_TYPES}
        if topic is None:
            if len(images) != 1:
                raise SequenceError(f"the bag has {len(images)} image topics; pick one with "
                                    "--topic", where=path,
                                    hint="image topics: " + (", ".join(sorted(images))
                                                             or "none"))
            topic = next(iter(images))
        for name in (topic, depth_topic):
            if name is not None and name not in images:
                raise SequenceError(f"no image topic {name!r} in the bag", where=path,
                                    hint="image topics: " + (", ".join(sorted(images))
                                                             or "none"))
        count = sum(c.msgcount for c in reader.connections if c.topic == topic) or None
    finally:
        reader.close()

    def frames() -> Iterator[StreamFrame]:
        reader = _bag_reader(path)
        with reader:
            wanted = [c for c in reader.connections if c.topic in (topic, depth_topic)]
            pending: StreamFrame | None = None
            depth: tuple[float, np.ndarray] | None = None  # the last depth not yet used
            for i, (conn, t_ns, raw) in enumerate(reader.messages(connections=wanted)):
                where = f"{path}:{conn.topic} message {i}"
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as exc:  # noqa: BLE001
                    raise FormatError(f"cannot decode {conn.msgtype} ({exc})",
                                      where=where) from None
                stamp = _stamp_s(msg, t_ns)
                if conn.topic == depth_topic and depth_topic != topic:
                    d = decode_image_msg(msg, conn.msgtype, where, depth=True)
                    if pending is not None and abs(stamp - pending.timestamp_s) <= max_dt_s:
                        pending.depth_raw = d
                        yield pending
                        pending = None
                    else:
                        depth = (stamp, d)
                    continue
                if pending is not None:
                    yield pending
                img = decode_image_msg(msg, conn.msgtype, where)
                _check_size(img, expected_size, where)
                pending = StreamFrame(img, stamp, f"{stamp:.6f}",
                                      gt_t_world_cam=_pose_at(traj, stamp, max_dt_s))
                if depth is not None and abs(depth[0] - stamp) <= max_dt_s:
                    pending.depth_raw = depth[1]
                    depth = None
                if depth_topic is None or pending.depth_raw is not None:
                    yield pending
                    pending = None
            if pending is not None:
                yield pending

    return FrameStream(SOURCE_BAG, path, count, traj, frames)
