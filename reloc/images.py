"""Reading colour and depth images with clear errors.

Colour images are read as 8-bit grayscale (ORB works on intensity). Depth
images must be single-channel 16-bit PNGs (TUM: 5000 units per metre, 0 = no
reading); ``depth_to_m`` converts them to float32 metres with NaN for no reading.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np

from reloc.errors import ImageError


def _read_bytes(path: Path) -> np.ndarray:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ImageError("image not found", where=path) from None
    except IsADirectoryError:
        raise ImageError("is a folder, expected an image file", where=path) from None
    except OSError as exc:
        raise ImageError(f"cannot read: {exc.strerror}", where=path) from None
    if not data:
        raise ImageError("empty file (0 bytes)", where=path)
    return np.frombuffer(data, dtype=np.uint8)


def read_gray(path: str | Path, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an image file as uint8 grayscale (H, W).

    expected_size: (width, height) the camera model needs; a mismatch is an error.
    16-bit colour images are scaled to 8 bits.
    """
    path = Path(path)
    buf = _read_bytes(path)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageError("not a readable image (corrupt, truncated or unknown format)", where=path)
    if img.dtype == np.uint16:
        img = (img / 257.0).round().astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageError(f"unsupported pixel type {img.dtype}", where=path)
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code) if img.shape[2] in (3, 4) else img[:, :, 0]
    _check_size(img, expected_size, path)
    return np.ascontiguousarray(img)


def read_color(path: str | Path) -> np.ndarray:
    """Read an image as uint8 BGR (H, W, 3) (for drawing)."""
    path = Path(path)
    img = cv2.imdecode(_read_bytes(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ImageError("not a readable image (corrupt, truncated or unknown format)", where=path)
    return img


def read_depth(path: str | Path, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a 16-bit single-channel depth PNG as uint16 (H, W)."""
    path = Path(path)
    img = cv2.imdecode(_read_bytes(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageError("not a readable depth image (corrupt, truncated or unknown format)",
                         where=path)
    if img.ndim != 2:
        raise ImageError(f"depth image has {img.shape[2]} channels, expected 1", where=path,
                         hint="pass the 16-bit depth PNG, not the colour image")
    if img.dtype != np.uint16:
        raise ImageError(f"depth image is {img.dtype}, expected 16-bit (uint16)", where=path,
                         hint="TUM depth PNGs are 16-bit, 5000 units per metre")
    _check_size(img, expected_size, path)
    return img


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
        raise ImageError(
            f"image is {img.shape[1]}x{img.shape[0]}, the camera model expects {w}x{h}",
            where=path, hint="pass --camera with the model of the camera that took it",
        )
