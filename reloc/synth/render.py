"""Rendering the synthetic scene: exact per-pixel ray casting, a z-buffer, mip textures.

For every plane the ray through each pixel centre is intersected with the plane
(depth ``z`` in the camera frame, texture coordinates on the plane), the texture is
sampled with ``cv2.remap`` (bilinear, trilinear between levels of a 2x box-filtered
mip pyramid so distant and grazing surfaces do not alias), and the planes are
composited with a z-buffer (nearest wins). Only points with ``z > NEAR_M`` that lie
inside the plane's rectangle are drawn, so planes partially behind the camera are
clipped exactly. Colour and depth come from the same ray, so depth is exactly
registered with colour. There is no noise, blur or distortion.

A texture is a :class:`MipTexture` (see its docstring for the atlas layout), made
by :func:`mip_texture` from a level-0 image of ``TEXELS_PER_M`` texels per metre.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

#: Focal length in pixels (TUM ROS default intrinsics, for 640 pixels width).
FOCAL_PX = 525.0
#: Near and far clip of the renderer, in metres. Depth beyond ``FAR_M`` reads 0.
NEAR_M = 0.1
FAR_M = 10.0

#: Level-0 texture resolution, texels per metre on the plane.
TEXELS_PER_M = 256.0
MIP_LEVELS = 6  # level 0 plus 5 box-filtered halvings
#: Level-0 texture sizes are multiples of this, so every level halves exactly.
MIP_ALIGN = 1 << (MIP_LEVELS - 1)

_ATLAS_PAD = 2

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


@dataclass(frozen=True, eq=False)
class MipTexture:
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


def _make_atlas(levels: list[np.ndarray]) -> MipTexture:
    pad = _ATLAS_PAD
    padded = [cv2.copyMakeBorder(lv, pad, pad, pad, pad, cv2.BORDER_REFLECT) for lv in levels]
    w0 = levels[0].shape[1]
    atlas = np.zeros((padded[0].shape[0], sum(p.shape[1] for p in padded), 3), dtype=np.uint8)
    x = 0  # == 2 w0 (1 - 2^-k) + 2 pad k, since w0 is a multiple of 2^(MIP_LEVELS - 1)
    for p in padded:
        atlas[: p.shape[0], x : x + p.shape[1]] = p
        x += p.shape[1]
    atlas.setflags(write=False)
    return MipTexture(atlas, w0)


def mip_texture(img: np.ndarray) -> MipTexture:
    """The mip atlas of a level-0 texture ``img`` (H, W, 3) uint8, H and W multiples of
    ``MIP_ALIGN``: level ``k`` is the ``2^k x 2^k`` box average of level 0."""
    levels = [img]
    for _ in range(MIP_LEVELS - 1):
        prev = levels[-1]
        levels.append(
            cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA)
        )
    return _make_atlas(levels)


def render_view(
    planes: Sequence[SynthPlane],
    textures: Sequence[MipTexture],
    R_world_cam: np.ndarray,
    t_world_cam: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Colour and depth of textured planes seen from one camera pose.

    See :meth:`reloc.synth.SyntheticScene.render` for the parameters;
    ``textures[i]`` is the texture of ``planes[i]``. Returns ``bgr`` (height, width,
    3) uint8 (black where nothing is rendered) and ``depth_m`` (height, width)
    float64 metres (0 where nothing is rendered).
    """
    R = np.asarray(R_world_cam, dtype=np.float64).reshape(3, 3)
    c = np.asarray(t_world_cam, dtype=np.float64).reshape(3)
    cam = (float(fx), float(fy), float(cx), float(cy), int(width), int(height))
    zbuf = np.full((height, width), np.inf, dtype=np.float32)
    colour = np.zeros((height, width, 3), dtype=np.uint8)
    for plane, texture in zip(planes, textures, strict=True):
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
    texture: MipTexture,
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
    res = TEXELS_PER_M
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
    level_c = np.nan_to_num(level_c, nan=0.0, posinf=MIP_LEVELS - 1.0, neginf=0.0)
    level_c = np.clip(level_c, f32(0.0), f32(MIP_LEVELS - 1))
    hb, wb = valid.shape
    level = level_c[np.arange(hb) // step][:, np.arange(wb) // step]
    l0 = np.floor(level)
    frac = level - l0
    # Level-0 texel coordinates along u and v.
    tx = np.where(valid, a, f32(0.0)) * f32(res)
    ty = np.where(valid, b, f32(0.0)) * f32(res)
    # Trilinear filtering: blend the bilinear samples of levels l0 and l0 + 1,
    # each fetched from the atlas with one remap (see MipTexture for the layout).
    w0, pad = f32(texture.w0), f32(_ATLAS_PAD)
    samples = []
    for lev in (l0, np.minimum(l0 + f32(1.0), f32(MIP_LEVELS - 1))):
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
