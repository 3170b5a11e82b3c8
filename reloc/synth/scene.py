"""The synthetic scene: a textured room built from planar rectangles.

All distances in metres. The *world* frame is z-up: the floor is the plane ``z = 0``,
the camera looks roughly along world ``+y``.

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
:class:`SyntheticScene` renders the room with :mod:`reloc.synth.render`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from reloc.core.errors import RelocError
from reloc.synth.render import (
    FOCAL_PX,
    MIP_ALIGN,
    TEXELS_PER_M,
    MipTexture,
    SynthPlane,
    mip_texture,
    render_view,
)

# Room extent (world frame, z up), metres.
_X0, _X1 = -1.8, 1.8
_Y0, _Y1 = -1.0, 3.6
_WALL_H = 2.6


# --------------------------------------------------------------------------
# Scene geometry
# --------------------------------------------------------------------------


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


def _make_texture(rng: np.random.Generator, size_m: tuple[float, float]) -> MipTexture:
    """Procedural texture of a rectangle of ``size_m`` metres, as a mip atlas.

    Level 0 has ``TEXELS_PER_M`` texels per metre: texel ``(i, j)`` covers plane
    coordinates ``[j, j + 1) x [i, i + 1)`` / ``TEXELS_PER_M``. Level ``k`` is the
    ``2^k x 2^k`` box average of level 0.
    """
    su, sv = size_m
    res = TEXELS_PER_M
    w = int(math.ceil(su * res / MIP_ALIGN)) * MIP_ALIGN
    h = int(math.ceil(sv * res / MIP_ALIGN)) * MIP_ALIGN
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
    return mip_texture(img)


# --------------------------------------------------------------------------
# The scene: planes and their textures
# --------------------------------------------------------------------------


class SyntheticScene:
    """The textured room of one seed, able to render any camera pose.

    Use :func:`make_scene` to build one.

    Attributes
    ----------
    seed : int
    planes : tuple of SynthPlane
    """

    def __init__(self, seed: int, planes: Sequence[SynthPlane], textures: Sequence[MipTexture]):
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
        return render_view(self.planes, self._textures, R_world_cam, t_world_cam,
                           fx, fy, cx, cy, width, height)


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
