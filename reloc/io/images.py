"""Reading colour and depth images with clear errors.

Colour images are read as 8-bit grayscale (ORB works on intensity). Depth
images must be single-channel 16-bit PNGs (TUM: 5000 units per metre, 0 = no
reading); ``depth_to_m`` converts them to float32 metres with NaN for no reading.
``read_registered_depth`` reads one as its camera registers it to the colour image.
``IMAGE_SUFFIXES`` are the file suffixes taken as images when a folder is listed.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import tempfile
import threading
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from reloc.core.errors import ImageError, ImageSizeError

if TYPE_CHECKING:
    from reloc.core.camera import Camera

logger = logging.getLogger(__name__)

#: File name suffixes (lower case) taken as images when a folder is listed.
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm"})


def read_image_bytes(path: str | Path) -> bytes:
    """The bytes of an image file, with ``ImageError`` for a missing, unreadable or empty
    file (what ``reloc query --server`` sends)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ImageError("image not found", where=path) from None
    except IsADirectoryError:
        raise ImageError("is a folder, expected an image file", where=path) from None
    except (OSError, ValueError) as exc:  # ValueError: NUL in the path
        raise ImageError(f"cannot read: {getattr(exc, 'strerror', None) or exc}",
                         where=path) from None
    if not data:
        raise ImageError("empty file (0 bytes)", where=path)
    return data


def _read_bytes(path: Path) -> np.ndarray:
    return np.frombuffer(read_image_bytes(path), dtype=np.uint8)


MAX_PIXELS = 1 << 26  # 67 Mpx: far beyond any camera here; guards against decompression bombs
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_size(buf: np.ndarray) -> tuple[int, int] | None:
    """(width, height) from a PNG header, None if ``buf`` is not a PNG."""
    head = buf[:24].tobytes()
    if len(head) < 24 or not head.startswith(_PNG_SIGNATURE) or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


# What libpng / libjpeg / libtiff / OpenCV print on stderr (file descriptor 2) while decoding
_DECODER_LINE = re.compile(r"^(libpng|libjpeg|libtiff|Corrupt JPEG|Premature end of JPEG|"
                           r"Invalid (JPEG|SOS)|Bogus|TIFF|\[ ?WARN|\[ ?ERROR|JPEG )")
_fd2_lock = threading.Lock()


@contextlib.contextmanager
def _decoder_messages() -> Iterator[list[str]]:
    """Collect what C decoders print on file descriptor 2 instead of letting it reach
    the terminal (the CLI promises one line per error). Anything else written to fd 2
    meanwhile (another thread) is passed on afterwards."""
    lines: list[str] = []
    with _fd2_lock:  # dup(2) inside the lock: another thread may have fd 2 redirected
        try:
            tmp = tempfile.TemporaryFile()
        except OSError:  # no temporary space: let the messages through
            yield lines
            return
        try:
            saved = os.dup(2)
        except OSError:  # no stderr at all
            tmp.close()
            yield lines
            return
        with tmp:
            try:
                os.dup2(tmp.fileno(), 2)
                yield lines
            finally:
                os.dup2(saved, 2)
                os.close(saved)
                tmp.seek(0)
                other = []
                for line in tmp.read().decode("utf-8", "replace").splitlines(keepends=True):
                    (lines if _DECODER_LINE.match(line) else other).append(line)
                lines[:] = [" ".join(ln.split()) for ln in lines if ln.strip()]
                if other:
                    with contextlib.suppress(OSError):
                        os.write(2, "".join(other).encode())


def _decode(buf: np.ndarray, flags: int, path: Path, what: str = "image") -> np.ndarray:
    """cv2.imdecode with every failure turned into ImageError (decoder messages included)."""
    size = _png_size(buf)
    if size is not None and size[0] * size[1] > MAX_PIXELS:
        raise ImageError(f"PNG header claims {size[0]}x{size[1]} pixels, too large "
                         f"(at most {MAX_PIXELS} pixels)", where=path)
    failure = None
    with _decoder_messages() as messages:
        try:
            img = cv2.imdecode(buf, flags)
        except cv2.error as exc:
            img, failure = None, " ".join(str(exc).split())[-160:]
    if img is None or img.size == 0:
        detail = failure or "; ".join(messages)[:160] or "corrupt, truncated or unknown format"
        raise ImageError(f"not a readable {what} ({detail})", where=path)
    for msg in messages:
        logger.warning("%s: %s", path, msg)
    return img


def _buffer(path: Path, data: bytes | None) -> np.ndarray:
    """The bytes of an image file: ``data`` when given (read elsewhere), else the file's."""
    if data is None:
        return _read_bytes(path)
    if not data:
        raise ImageError("empty file (0 bytes)", where=path)
    return np.frombuffer(data, dtype=np.uint8)


def read_gray(path: str | Path, expected_size: tuple[int, int] | None = None,
              data: bytes | None = None) -> np.ndarray:
    """Read an image file as uint8 grayscale (H, W).

    expected_size: (width, height) the camera model needs; a mismatch is an error
    (``ImageSizeError``). 16-bit colour images are scaled to 8 bits. data: the file's
    bytes, read elsewhere (``path`` then only names it in errors).
    """
    path = Path(path)
    return decode_gray(_buffer(path, data), expected_size, where=path)


def decode_gray(data: bytes | np.ndarray, expected_size: tuple[int, int] | None = None,
                where: str | Path = "") -> np.ndarray:
    """An encoded image (PNG, JPEG, ... bytes) as uint8 grayscale (H, W), as ``read_gray``
    reads a file; ``where`` names it in errors."""
    if not len(data):
        raise ImageError("empty image (0 bytes)", where=where or None)
    path = Path(where) if where else Path("<image>")
    buf = data if isinstance(data, np.ndarray) else np.frombuffer(data, dtype=np.uint8)
    img = _decode(buf, cv2.IMREAD_UNCHANGED, path)
    if img.dtype == np.uint16:
        img = (img / 257.0).round().astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageError(f"unsupported pixel type {img.dtype}", where=path,
                         hint="pass an 8- or 16-bit colour or grayscale image")
    if img.ndim == 3:
        if img.shape[2] in (3, 4):
            code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
            img = cv2.cvtColor(img, code)
        else:
            img = img[:, :, 0]
    elif img.ndim != 2:
        raise ImageError(f"unsupported image shape {img.shape}", where=path)
    _check_size(img, expected_size, path)
    return np.ascontiguousarray(img)


def read_color(path: str | Path) -> np.ndarray:
    """Read an image as uint8 BGR (H, W, 3) (for drawing)."""
    path = Path(path)
    return _decode(_read_bytes(path), cv2.IMREAD_COLOR, path)


def read_depth(path: str | Path, expected_size: tuple[int, int] | None = None,
               data: bytes | None = None) -> np.ndarray:
    """Read a 16-bit single-channel depth PNG as uint16 (H, W) (``data``: as for
    ``read_gray``)."""
    path = Path(path)
    img = _decode(_buffer(path, data), cv2.IMREAD_UNCHANGED, path, what="depth image")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim != 2:
        raise ImageError(f"depth image has {img.shape[2]} channels, expected 1", where=path,
                         hint="pass the 16-bit depth PNG, not the colour image")
    if img.dtype != np.uint16:
        raise ImageError(f"depth image is {img.dtype}, expected 16-bit (uint16)", where=path,
                         hint="TUM depth PNGs are 16-bit, 5000 units per metre")
    _check_size(img, expected_size, path)
    return img


def read_registered_depth(path: str | Path, camera: Camera, data: bytes | None = None
                          ) -> np.ndarray:
    """Read a depth image of ``camera`` (checked against its ``depth_size``) and return it
    registered to the raw colour image: uint16 (height, width), 0 = no reading
    (``Camera.register_depth``; ``data``: as for ``read_gray``)."""
    return camera.register_depth(read_depth(path, expected_size=camera.depth_size, data=data))


def depth_to_m(depth_raw: np.ndarray, depth_scale: float) -> np.ndarray:
    """uint16 depth (any shape) -> float32 metres, NaN where the value is 0."""
    depth_m = depth_raw.astype(np.float32) / np.float32(depth_scale)
    depth_m[depth_raw == 0] = np.nan
    return depth_m


def sample_depth_m(
    depth_raw: np.ndarray, points_px: np.ndarray, depth_scale: float, max_rel_spread: float = 0.05
) -> np.ndarray:
    """Depth in metres at raw pixel positions (N, 2), NaN where unusable.

    The value is read at the nearest pixel. It is rejected (NaN) when it is 0,
    outside the image, or when the 3x3 neighbourhood spans a depth edge (its
    valid values differ by more than ``max_rel_spread`` of the centre depth):
    corners at an occlusion boundary would otherwise get the background's depth.
    """
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    h, w = depth_raw.shape
    col = np.rint(pts[:, 0]).astype(np.int64)
    row = np.rint(pts[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.full(len(pts), np.nan, dtype=np.float32)
    if not inside.any():
        return out
    padded = np.pad(depth_raw, 1, mode="constant").astype(np.float32)
    padded[padded == 0] = np.nan
    r, c = row[inside] + 1, col[inside] + 1
    windows = np.stack([padded[r + dr, c + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)], axis=1)
    centre = windows[:, 4]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows
        spread = np.nanmax(windows, axis=1) - np.nanmin(windows, axis=1)
    good = np.isfinite(centre) & (spread <= max_rel_spread * centre)
    values = np.where(good, centre / np.float32(depth_scale), np.nan)
    out[np.flatnonzero(inside)] = values
    return out


def _check_size(img: np.ndarray, expected_size: tuple[int, int] | None, path: Path) -> None:
    if expected_size is None:
        return
    w, h = expected_size
    if img.shape[1] != w or img.shape[0] != h:
        raise ImageSizeError(
            f"image is {img.shape[1]}x{img.shape[0]}, the camera model expects {w}x{h}",
            where=path, hint="pass --camera with the model of the camera that took it",
        )
