"""Synthetic, noise-free RGB-D sequences in exact TUM RGB-D layout.

The scene
---------
A textured room, built from planar rectangles (all distances in metres). The
*world* frame is z-up: the floor is the plane ``z = 0``, the camera looks
roughly along world ``+y``.

* floor ``x in [-1.8, 1.8], y in [-1.0, 3.6], z = 0``;
* back wall ``y = 3.6`` and two side walls ``x = -1.8`` / ``x = 1.8``, 2.6 m high
  (no ceiling, no wall behind the camera; where a view passes over the top of
  the walls nothing is rendered: black colour, depth 0);
* two boxes standing on the floor (1.6-2.7 m in front of the start position)
  and a hanging panel about 0.7 m in front of the back wall, so the scene has
  several depth layers and occlusions. Their positions are jittered per seed.

Every rectangle carries its own procedural texture, drawn with a
``numpy.random.default_rng`` stream derived from the seed: a smooth colour
gradient, then thousands of random filled rectangles, rotated quads, triangles,
star polygons, circles, ellipses, thick lines, checker fragments and random
text (``cv2.putText``) of random colours at three scales (2-40 cm). The
textures are rich in strong, non-repetitive corners, so ORB (FAST threshold 20)
finds well over 1000 keypoints per frame with unambiguous descriptors.

Rendering is exact per-pixel ray casting: for every plane the ray through each
pixel centre is intersected with the plane (depth ``z`` in the camera frame,
texture coordinates on the plane), the texture is sampled with ``cv2.remap``
(bilinear, trilinear between levels of a 2x box-filtered mip pyramid so distant
and grazing surfaces do not alias), and the planes are composited with a
z-buffer (nearest wins). Only points with ``z > 0.1`` m that lie inside the
plane's rectangle are drawn, so planes partially behind the camera are clipped
exactly. Colour and depth come from the same ray, so depth is exactly
registered with colour. There is no noise, blur or distortion.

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

import logging
import math
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from reloc.errors import CameraError, RelocError, SequenceError
from reloc.fsutil import swap_into_place
from reloc.geometry import matrix_to_quat_xyzw

__all__ = [
    "DEPTH_FACTOR",
    "FRAME_RATE_HZ",
    "GT_RATE_HZ",
    "START_TIMESTAMP",
    "SynthInfo",
    "SynthPlane",
    "SyntheticScene",
    "camera_poses",
    "make_scene",
    "scene_planes",
    "synthesize_sequence",
    "synthetic_corners_world",
]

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
#: Focal length in pixels (TUM ROS default intrinsics, for 640 pixels width).
FOCAL_PX = 525.0
#: Near and far clip of the renderer, in metres. Depth beyond ``FAR_M`` reads 0.
NEAR_M = 0.1
FAR_M = 10.0

_TEXELS_PER_M = 256.0
_MIP_LEVELS = 6  # level 0 plus 5 box-filtered halvings
_MIP_ALIGN = 1 << (_MIP_LEVELS - 1)

# Room extent (world frame, z up), metres.
_X0, _X1 = -1.8, 1.8
_Y0, _Y1 = -1.0, 3.6
_WALL_H = 2.6

# Names this module writes into a sequence folder; ``overwrite`` only ever
# replaces a folder holding nothing else.
_OWN_ENTRIES = frozenset({"rgb", "depth", "rgb.txt", "depth.txt", "groundtruth.txt", "camera.yaml"})


# --------------------------------------------------------------------------
# Scene geometry
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SynthPlane:
    """One textured rectangle of the synthetic scene (world frame, metres).

    The rectangle is ``{origin_world + a * axis_u_world + b * axis_v_world :
    0 <= a <= size_m[0], 0 <= b <= size_m[1]}``. Seen from its front side,
    ``axis_u_world`` points right and ``axis_v_world`` points down in the
    texture image.

    Attributes
    ----------
    name : str
        E.g. ``"floor"``, ``"wall_back"``, ``"box1_front"``.
    origin_world : numpy.ndarray, shape (3,), metres
        Corner of the rectangle at texture coordinates (0, 0).
    axis_u_world, axis_v_world : numpy.ndarray, shape (3,)
        Orthonormal in-plane directions.
    normal_world : numpy.ndarray, shape (3,)
        Unit normal pointing to the visible (front) side.
    size_m : tuple of float
        Extent ``(along u, along v)`` in metres.
    """

    name: str
    origin_world: np.ndarray
    axis_u_world: np.ndarray
    axis_v_world: np.ndarray
    normal_world: np.ndarray
    size_m: tuple[float, float]

    @property
    def corners_world(self) -> np.ndarray:
        """The 4 corners, shape (4, 3), metres, in texture order (0,0), (w,0), (w,h), (0,h)."""
        su, sv = self.size_m
        o, u, v = self.origin_world, self.axis_u_world, self.axis_v_world
        return np.stack([o, o + su * u, o + su * u + sv * v, o + sv * v])

    def signed_distance(self, points_world: np.ndarray) -> np.ndarray:
        """Signed distance of points to the infinite plane.

        Parameters
        ----------
        points_world : numpy.ndarray, shape (N, 3) or (3,), metres

        Returns
        -------
        numpy.ndarray, shape (N,) or (), metres, positive on the front side.
        """
        p = np.asarray(points_world, dtype=np.float64)
        return (p - self.origin_world) @ self.normal_world

    def plane_coords(self, points_world: np.ndarray) -> np.ndarray:
        """In-plane coordinates ``(a, b)`` of points, shape (N, 2), metres."""
        d = np.asarray(points_world, dtype=np.float64) - self.origin_world
        return np.stack([d @ self.axis_u_world, d @ self.axis_v_world], axis=-1)

    def contains(self, points_world: np.ndarray, tol_m: float = 1e-3) -> np.ndarray:
        """Whether points lie on the rectangle within ``tol_m``, shape (N,) bool."""
        ab = self.plane_coords(points_world)
        su, sv = self.size_m
        inside = (
            (ab[..., 0] >= -tol_m)
            & (ab[..., 0] <= su + tol_m)
            & (ab[..., 1] >= -tol_m)
            & (ab[..., 1] <= sv + tol_m)
        )
        return inside & (np.abs(self.signed_distance(points_world)) <= tol_m)


def _plane(name: str, origin, u, v, n, size) -> SynthPlane:
    arrs = [np.asarray(x, dtype=np.float64) for x in (origin, u, v, n)]
    for a in arrs:
        a.setflags(write=False)
    return SynthPlane(name, arrs[0], arrs[1], arrs[2], arrs[3], (float(size[0]), float(size[1])))


def _box_planes(name: str, x0: float, x1: float, y0: float, y1: float, h: float) -> list:
    """The 5 visible faces of a box standing on the floor (no bottom)."""
    ex, ey, ez = np.eye(3)
    return [
        _plane(f"{name}_front", (x0, y0, h), ex, -ez, -ey, (x1 - x0, h)),
        _plane(f"{name}_back", (x1, y1, h), -ex, -ez, ey, (x1 - x0, h)),
        _plane(f"{name}_left", (x0, y1, h), -ey, -ez, -ex, (y1 - y0, h)),
        _plane(f"{name}_right", (x1, y0, h), ey, -ez, ex, (y1 - y0, h)),
        _plane(f"{name}_top", (x0, y1, h), ex, -ey, ez, (x1 - x0, y1 - y0)),
    ]


def _streams(seed: int) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """Independent generators for geometry, textures and camera path."""
    children = np.random.SeedSequence(seed).spawn(3)
    return tuple(np.random.default_rng(c) for c in children)  # type: ignore[return-value]


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise RelocError(f"seed must be a non-negative integer, got {seed!r}", where="seed")
    return int(seed)


def scene_planes(seed: int = 0) -> tuple[SynthPlane, ...]:
    """The planes of the synthetic room for ``seed`` (geometry only, cheap).

    Parameters
    ----------
    seed : int
        Same seed as given to :func:`synthesize_sequence`.

    Returns
    -------
    tuple of SynthPlane
        Floor, 3 walls, 2 boxes (5 faces each) and one panel.
    """
    rng_geom, _, _ = _streams(_check_seed(seed))
    ex, ey, ez = np.eye(3)
    w, d = _X1 - _X0, _Y1 - _Y0
    planes = [
        _plane("floor", (_X0, _Y1, 0.0), ex, -ey, ez, (w, d)),
        _plane("wall_back", (_X0, _Y1, _WALL_H), ex, -ez, -ey, (w, _WALL_H)),
        _plane("wall_left", (_X0, _Y0, _WALL_H), ey, -ez, ex, (d, _WALL_H)),
        _plane("wall_right", (_X1, _Y1, _WALL_H), -ey, -ez, -ex, (d, _WALL_H)),
    ]
    # Box 1: left, low; box 2: right, taller and closer; a panel hanging in front
    # of the back wall. Per item: centre x, centre y (front edge y for the panel),
    # size x, size y (height for the panel), height (top z for the panel).
    lo = np.array(
        [[-1.1, 2.2, 0.5, 0.4, 0.5], [0.6, 1.8, 0.45, 0.4, 0.8], [-0.4, 2.8, 0.7, 0.6, 1.8]]
    )
    hi = np.array(
        [[-0.7, 2.5, 0.7, 0.6, 0.8], [1.0, 2.1, 0.6, 0.5, 1.1], [0.0, 3.0, 0.9, 0.8, 2.0]]
    )
    (bx, by, bsx, bsy, bh) = (lo + (hi - lo) * rng_geom.random(lo.shape)).T
    for i, name in enumerate(("box1", "box2")):
        x0, x1 = bx[i] - bsx[i] / 2, bx[i] + bsx[i] / 2
        y0, y1 = by[i] - bsy[i] / 2, by[i] + bsy[i] / 2
        planes += _box_planes(name, x0, x1, y0, y1, bh[i])
    planes.append(_plane("panel", (bx[2], by[2], bh[2]), ex, -ez, -ey, (bsx[2], bsy[2])))
    return tuple(planes)


def synthetic_corners_world(seed: int = 0) -> np.ndarray:
    """Corners of all scene rectangles, shape (P, 4, 3), metres, world frame.

    Same order as :func:`scene_planes`.
    """
    return np.stack([p.corners_world for p in scene_planes(seed)])


# --------------------------------------------------------------------------
# Textures
# --------------------------------------------------------------------------

_ALPHABET = "ABCDEFGHJKLMNPQRSTUVWXYZ0123456789#%&@?"
_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
)
_N_KINDS = 9
_N_PARAMS = 12


def _poly(img: np.ndarray, pts: list, col: tuple) -> None:
    """Fill a polygon given as [(x, y), ...] in texels, with sub-texel precision."""
    arr = np.round(np.asarray(pts) * 16.0).astype(np.int32)
    cv2.fillPoly(img, [arr], col, cv2.LINE_AA, shift=4)


def _draw_shape(img: np.ndarray, kind: int, s: float, p: list, col: tuple, col2: tuple) -> None:
    """Draw one shape of about ``s`` texels; ``p`` holds uniforms in [0, 1)."""
    h, w = img.shape[:2]
    cx, cy = (1.2 * p[0] - 0.1) * w, (1.2 * p[1] - 0.1) * h
    aa = cv2.LINE_AA
    tau = 2.0 * math.pi
    if kind == 0:  # axis-aligned rectangle
        rw, rh = s * (0.4 + 0.6 * p[2]), s * (0.4 + 0.6 * p[3])
        cv2.rectangle(img, (int(cx), int(cy)), (int(cx + rw), int(cy + rh)), col, -1)
    elif kind in (1, 2):  # irregular quad or triangle
        nv = 4 if kind == 1 else 3
        a0 = tau * p[2]
        pts = []
        for i in range(nv):
            ang = a0 + i * tau / nv + 0.7 * (p[3 + i] - 0.5)
            rad = 0.5 * s * (0.6 + 0.4 * p[7 + i])
            pts.append((cx + rad * math.cos(ang), cy + rad * math.sin(ang)))
        _poly(img, pts, col)
    elif kind == 3:  # star polygon
        nv = 5 + int(4 * p[2])
        a0, inner = tau * p[3], 0.3 + 0.3 * p[4]
        pts = []
        for i in range(2 * nv):
            rad = 0.5 * s * (1.0 if i % 2 == 0 else inner)
            ang = a0 + i * math.pi / nv
            pts.append((cx + rad * math.cos(ang), cy + rad * math.sin(ang)))
        _poly(img, pts, col)
    elif kind == 4:  # disc or ring
        r = max(1, int(0.5 * s * (0.4 + 0.6 * p[2])))
        thick = -1 if p[3] < 0.6 else max(1, r // 3)
        cv2.circle(img, (int(cx), int(cy)), r, col, thick, aa)
    elif kind == 5:  # ellipse sector
        axes = (max(1, int(0.5 * s)), max(1, int(0.5 * s * (0.3 + 0.5 * p[2]))))
        cv2.ellipse(
            img, (int(cx), int(cy)), axes, 360.0 * p[3], 0.0, 200.0 + 160.0 * p[4], col, -1, aa
        )
    elif kind == 6:  # thick line
        ang = math.pi * p[2]
        dx, dy = 0.7 * s * math.cos(ang), 0.7 * s * math.sin(ang)
        thick = max(1, int(s * (0.06 + 0.12 * p[3])))
        cv2.line(img, (int(cx - dx), int(cy - dy)), (int(cx + dx), int(cy + dy)), col, thick, aa)
    elif kind == 7:  # rotated checker fragment
        n_i, n_j = 2 + int(3 * p[2]), 2 + int(3 * p[3])
        cell = s / max(n_i, n_j)
        ang = 0.5 * math.pi * p[4]
        ca, sa = math.cos(ang) * cell, math.sin(ang) * cell
        for i in range(n_i):
            for j in range(n_j):
                quad = ((i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1))
                pts = [(cx + qi * ca - qj * sa, cy + qi * sa + qj * ca) for qi, qj in quad]
                _poly(img, pts, col if (i + j) % 2 == 0 else col2)
    else:  # random text
        n = 2 + int(4 * p[2])
        text = "".join(_ALPHABET[int(p[3 + i] * len(_ALPHABET))] for i in range(n))
        font = _FONTS[int(p[9] * len(_FONTS))]
        scale = max(0.3, s / 30.0 * (0.6 + 0.6 * p[10]))
        thick = max(1, int(round(scale * (1.0 + 1.5 * p[11]))))
        cv2.putText(img, text, (int(cx - 0.5 * s), int(cy)), font, scale, col, thick, aa)


_ATLAS_PAD = 2


@dataclass(frozen=True, eq=False)
class _MipTexture:
    """A texture and its mip levels packed side by side into one atlas image.

    Level ``k`` (``2^-k`` of the level-0 size, ``w0`` texels wide) is padded by
    ``_ATLAS_PAD`` reflected texels on each side, so bilinear sampling never
    bleeds between levels, and starts at atlas column ``2 w0 (1 - 2^-k) + 2
    _ATLAS_PAD k``. Level-0 texel coordinate ``tx`` (texel ``j`` covers ``[j, j +
    1)``) is atlas column ``tx 2^-k - 0.5 + _ATLAS_PAD + start_k`` (likewise rows,
    all levels start at row 0).
    """

    atlas: np.ndarray  # (h0 + 2 pad, ~2 w0 + 2 pad levels, 3) uint8
    w0: int


def _make_atlas(levels: list[np.ndarray]) -> _MipTexture:
    pad = _ATLAS_PAD
    padded = [cv2.copyMakeBorder(lv, pad, pad, pad, pad, cv2.BORDER_REFLECT) for lv in levels]
    w0 = levels[0].shape[1]
    atlas = np.zeros((padded[0].shape[0], sum(p.shape[1] for p in padded), 3), dtype=np.uint8)
    x = 0  # == 2 w0 (1 - 2^-k) + 2 pad k, since w0 is a multiple of 2^(_MIP_LEVELS - 1)
    for p in padded:
        atlas[: p.shape[0], x : x + p.shape[1]] = p
        x += p.shape[1]
    atlas.setflags(write=False)
    return _MipTexture(atlas, w0)


def _make_texture(rng: np.random.Generator, size_m: tuple[float, float]) -> _MipTexture:
    """Procedural texture of a rectangle of ``size_m`` metres, as a mip atlas.

    Level 0 has ``_TEXELS_PER_M`` texels per metre: texel ``(i, j)`` covers plane
    coordinates ``[j, j + 1) x [i, i + 1)`` / ``_TEXELS_PER_M``. Level ``k`` is the
    ``2^k x 2^k`` box average of level 0.
    """
    su, sv = size_m
    res = _TEXELS_PER_M
    w = int(math.ceil(su * res / _MIP_ALIGN)) * _MIP_ALIGN
    h = int(math.ceil(sv * res / _MIP_ALIGN)) * _MIP_ALIGN
    # Smooth colour background, about one colour cell per 0.8 m.
    gw, gh = max(2, int(math.ceil(su / 0.8)) + 1), max(2, int(math.ceil(sv / 0.8)) + 1)
    low = rng.uniform(40, 215, size=(gh, gw, 3)).astype(np.float32)
    img = np.clip(cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)
    area = (w * h) / res**2
    # Shapes per square metre and size range (metres) of three scales.
    scales = ((10.0, 0.15, 0.40), (70.0, 0.05, 0.15), (260.0, 0.02, 0.05))
    counts = [max(1, int(round(density * area))) for density, _, _ in scales]
    scale_of = np.concatenate([np.full(c, i) for i, c in enumerate(counts)])
    # Large shapes first (background), then medium and small ones interleaved.
    scale_of = np.concatenate([scale_of[: counts[0]], rng.permutation(scale_of[counts[0] :])])
    n = len(scale_of)
    lo = np.array([sc[1] for sc in scales])[scale_of]
    hi = np.array([sc[2] for sc in scales])[scale_of]
    sizes = (lo + (hi - lo) * rng.random(n)) * res
    kinds = rng.integers(0, _N_KINDS, size=n)
    params = rng.random((n, _N_PARAMS)).tolist()
    cols = rng.integers(0, 256, size=(n, 6)).tolist()
    for i in range(n):
        c = cols[i]
        _draw_shape(img, int(kinds[i]), float(sizes[i]), params[i], tuple(c[:3]), tuple(c[3:]))
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    levels = [img]
    for _ in range(_MIP_LEVELS - 1):
        prev = levels[-1]
        levels.append(
            cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA)
        )
    return _make_atlas(levels)


# --------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------


class SyntheticScene:
    """The textured room of one seed, able to render any camera pose.

    Use :func:`make_scene` to build one.

    Attributes
    ----------
    seed : int
    planes : tuple of SynthPlane
    """

    def __init__(self, seed: int, planes: Sequence[SynthPlane], textures: Sequence[_MipTexture]):
        self.seed = seed
        self.planes = tuple(planes)
        self._textures = list(textures)

    def render(
        self,
        R_world_cam: np.ndarray,
        t_world_cam: np.ndarray,
        fx: float = FOCAL_PX,
        fy: float = FOCAL_PX,
        cx: float = 319.5,
        cy: float = 239.5,
        width: int = 640,
        height: int = 480,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render colour and depth seen from one camera pose.

        Parameters
        ----------
        R_world_cam : numpy.ndarray, shape (3, 3)
            Rotation camera -> world (OpenCV camera axes: x right, y down, z forward).
        t_world_cam : numpy.ndarray, shape (3,), metres
            Camera centre in world coordinates.
        fx, fy, cx, cy : float, pixels
            Pinhole intrinsics; pixel ``(u, v)`` has its centre at integer coordinates.
        width, height : int, pixels

        Returns
        -------
        bgr : numpy.ndarray, shape (height, width, 3), uint8
            Colour; black where nothing is rendered.
        depth_m : numpy.ndarray, shape (height, width), float64, metres
            z in the camera frame of the nearest surface through each pixel
            centre, 0 where nothing is rendered.
        """
        R = np.asarray(R_world_cam, dtype=np.float64).reshape(3, 3)
        c = np.asarray(t_world_cam, dtype=np.float64).reshape(3)
        cam = (float(fx), float(fy), float(cx), float(cy), int(width), int(height))
        zbuf = np.full((height, width), np.inf, dtype=np.float32)
        colour = np.zeros((height, width, 3), dtype=np.uint8)
        for plane, texture in zip(self.planes, self._textures, strict=True):
            _render_plane(plane, texture, R, c, cam, zbuf, colour)
        depth_m = np.where(np.isfinite(zbuf), zbuf, 0.0).astype(np.float64)
        return colour, depth_m


def _clip_near(points_cam: np.ndarray, near: float) -> np.ndarray:
    """Clip a convex polygon (K, 3) in camera coordinates to ``z >= near``."""
    out = []
    k = len(points_cam)
    for i in range(k):
        p, q = points_cam[i], points_cam[(i + 1) % k]
        p_in, q_in = p[2] >= near, q[2] >= near
        if p_in:
            out.append(p)
        if p_in != q_in:
            s = (near - p[2]) / (q[2] - p[2])
            out.append(p + s * (q - p))
    return np.array(out).reshape(-1, 3)


def _render_plane(
    plane: SynthPlane,
    texture: _MipTexture,
    R: np.ndarray,
    c: np.ndarray,
    cam: tuple,
    zbuf: np.ndarray,
    colour: np.ndarray,
) -> None:
    """Ray-cast one textured rectangle into ``zbuf`` / ``colour`` (in place)."""
    fx, fy, cx, cy, width, height = cam
    n, o = plane.normal_world, plane.origin_world
    h_n = float(n @ (o - c))  # < 0 when the camera is on the front side
    if h_n >= -1e-9:
        return  # back face, or camera in the plane
    # Pixel bounding box of the rectangle clipped to z >= near.
    poly = _clip_near((plane.corners_world - c) @ R, NEAR_M)
    if len(poly) < 3:
        return
    u = fx * poly[:, 0] / poly[:, 2] + cx
    v = fy * poly[:, 1] / poly[:, 2] + cy
    c0, c1 = max(0, int(np.floor(u.min()))), min(width, int(np.ceil(u.max())) + 1)
    r0, r1 = max(0, int(np.floor(v.min()))), min(height, int(np.ceil(v.max())) + 1)
    if c0 >= c1 or r0 >= r1:
        return
    f32 = np.float32
    xs = ((np.arange(c0, c1, dtype=np.float64) - cx) / fx).astype(f32)[None, :]
    ys = ((np.arange(r0, r1, dtype=np.float64) - cy) / fy).astype(f32)[:, None]
    # Ray through a pixel centre: d_world = R @ (xs, ys, 1). Dot products of d
    # with fixed world vectors are linear in (xs, ys); the ray parameter of the
    # hit equals its depth z because d has camera z = 1.
    m, mu, mv = R.T @ n, R.T @ plane.axis_u_world, R.T @ plane.axis_v_world
    co = c - o
    cu, cv_ = float(co @ plane.axis_u_world), float(co @ plane.axis_v_world)
    denom = f32(m[0]) * xs + f32(m[1]) * ys + f32(m[2])  # n . d
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_d = f32(1.0) / denom
        z = f32(h_n) * inv_d
        a = f32(cu) + z * (f32(mu[0]) * xs + f32(mu[1]) * ys + f32(mu[2]))
        b = f32(cv_) + z * (f32(mv[0]) * xs + f32(mv[1]) * ys + f32(mv[2]))
    sl = (slice(r0, r1), slice(c0, c1))
    su, sv = plane.size_m
    valid = (z > NEAR_M) & (z < zbuf[sl]) & (a >= 0) & (a <= su) & (b >= 0) & (b <= sv)
    if not valid.any():
        return
    res = _TEXELS_PER_M
    # Texture footprint of one pixel. The hit point is P = z r with r = (xs, ys, 1)
    # and z = h / D, D = m . r, so dP/dxs = z (e_x - r m0 / D) (a vector in the
    # plane, whose length is metres on the plane per unit of xs), and
    # |dP/dxs|^2 = z^2 (1 - 2 xs m0 / D + |r|^2 m0^2 / D^2); likewise for ys.
    # The mip level varies slowly: evaluate it on a grid of every 4th pixel.
    step = 4
    xs_c, ys_c = xs[:, ::step], ys[::step, :]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_dc = f32(1.0) / (f32(m[0]) * xs_c + f32(m[1]) * ys_c + f32(m[2]))
        z_c = f32(h_n) * inv_dc
        r2 = xs_c * xs_c + ys_c * ys_c + f32(1.0)
        t0, t1 = f32(m[0]) * inv_dc, f32(m[1]) * inv_dc
        qx = (f32(1.0) - f32(2.0) * xs_c * t0 + r2 * t0 * t0) * f32((res / fx) ** 2)
        qy = (f32(1.0) - f32(2.0) * ys_c * t1 + r2 * t1 * t1) * f32((res / fy) ** 2)
        rho2 = z_c * z_c * np.maximum(qx, qy)  # (texels per pixel)^2, worst direction
        level_c = f32(0.5) * np.log2(rho2)
    level_c = np.nan_to_num(level_c, nan=0.0, posinf=_MIP_LEVELS - 1.0, neginf=0.0)
    level_c = np.clip(level_c, f32(0.0), f32(_MIP_LEVELS - 1))
    hb, wb = valid.shape
    level = level_c[np.arange(hb) // step][:, np.arange(wb) // step]
    l0 = np.floor(level)
    frac = level - l0
    # Level-0 texel coordinates along u and v.
    tx = np.where(valid, a, f32(0.0)) * f32(res)
    ty = np.where(valid, b, f32(0.0)) * f32(res)
    # Trilinear filtering: blend the bilinear samples of levels l0 and l0 + 1,
    # each fetched from the atlas with one remap (see _MipTexture for the layout).
    w0, pad = f32(texture.w0), f32(_ATLAS_PAD)
    samples = []
    for lev in (l0, np.minimum(l0 + f32(1.0), f32(_MIP_LEVELS - 1))):
        scale = np.exp2(-lev)
        map_x = tx * scale + (
            f32(2.0) * w0 * (f32(1.0) - scale) + f32(2.0) * pad * lev + (pad - f32(0.5))
        )
        map_y = ty * scale + (pad - f32(0.5))
        samples.append(
            cv2.remap(texture.atlas, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        )
    sample = cv2.blendLinear(samples[0], samples[1], f32(1.0) - frac, frac)
    np.copyto(zbuf[sl], z, where=valid)
    np.copyto(colour[sl], sample, where=valid[..., None])


def make_scene(seed: int = 0) -> SyntheticScene:
    """Build the textured room of ``seed`` (takes about a second).

    Parameters
    ----------
    seed : int
        Non-negative; the same seed gives the same geometry and textures.
    """
    seed = _check_seed(seed)
    planes = scene_planes(seed)
    _, rng_tex, _ = _streams(seed)
    textures = [_make_texture(rng_tex, p.size_m) for p in planes]
    return SyntheticScene(seed, planes, textures)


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


def _check_out_dir(out_dir: Path, overwrite: bool) -> None:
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
    foreign = sorted(entries - _OWN_ENTRIES)
    if foreign:
        raise SequenceError(
            f"refusing to overwrite a folder that holds other files ({', '.join(foreign[:5])})",
            where=out_dir,
            hint="choose an empty or new folder",
        )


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

    parent = out_dir.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".partial", dir=parent))
    except OSError as exc:
        raise SequenceError(f"cannot create folder: {exc.strerror or exc}", where=parent) from exc
    try:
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

        # Checked above: out_dir is absent, empty, or (overwrite) a previous sequence.
        swap_into_place(tmp, out_dir)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise SequenceError(f"cannot write sequence: {exc}", where=out_dir) from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise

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
