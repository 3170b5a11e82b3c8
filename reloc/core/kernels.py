"""Compiled inner loops of ORB extraction, retrieval and verification (numba).

Each kernel has a numpy twin in the module that uses it and gives the same answers
(tested against it): the grid detector's FAST scores (OpenCV's own), spread and
orientation moments give the same features; the vote count the same votes; the
retrieval's list scan the same neighbours as brute force (without the kernel faiss
scans a copy of the lists); the search by projection (projection, visibility and the
two nearest keypoints) and the choice of the best reprojecting match give the same
matches in the same order (their arithmetic is spelled out in the same order; only
``log`` and BLAS may round the last bit differently); the Gauss-Newton pose refinement
agrees to rounding. ``enabled()`` says whether the kernels are used: numba importable,
the process's setting (``use``; by default ``$RELOC_KERNELS`` not ``numpy``, read once)
and the thread not inside ``numpy_twins``. They are compiled on first use and cached on
disk by numba (``cache=True``), and release the GIL; a ``Localizer`` loads them when it
opens its map (``load``), so that no query pays for it.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np

KERNELS_ENV = "RELOC_KERNELS"  # "numpy": never use the compiled kernels


@functools.cache
def _numba() -> Any:
    try:
        import numba
    except ImportError:
        return None
    return numba


_THREAD = threading.local()


_SETTING: list[bool | None] = [None]  # the process's choice; None: from $RELOC_KERNELS


def use(on: bool | None) -> None:
    """Whether this process uses the compiled kernels (None: as ``$RELOC_KERNELS`` says).
    For a program's start: ``reloc query`` of one image turns them off, since loading
    numba costs a one-shot query more than the kernels save it."""
    _SETTING[0] = on
    _resolved.cache_clear()


@functools.cache
def _resolved() -> bool:
    on = _SETTING[0]
    if on is None:
        on = os.environ.get(KERNELS_ENV, "").lower() != "numpy"
    return bool(on) and _numba() is not None


def enabled() -> bool:
    """Whether the compiled kernels are used (numba installed, the process's setting,
    ``use``, and not in this thread ``numpy_twins``)."""
    return not getattr(_THREAD, "numpy", False) and _resolved()


def load() -> bool:
    """Load the kernels now if they are used (whether they are): the module, and every
    compiled version of each kernel that numba's disk cache holds, so that no first call
    pays for loading one (~50 ms in a first query otherwise)."""
    if not enabled():
        return False
    _preload(_compiled())
    return True


@functools.cache
def _preload(module: Any) -> None:
    from numba.core.registry import CPUDispatcher

    for fn in vars(module).values():
        if not isinstance(fn, CPUDispatcher) or fn._cache is None:
            continue
        try:  # numba's cache index: the signatures compiled before for this CPU (private)
            magic = fn.targetctx.codegen().magic_tuple()
            signatures = [key[0] for key in fn._cache._cache_file._load_index()
                          if key[1] == magic]
        except Exception:  # noqa: BLE001 - another numba: the first call loads it instead
            continue
        for sig in signatures:
            with contextlib.suppress(Exception):
                fn.compile(sig)  # loaded from the cache, not compiled


@contextlib.contextmanager
def numpy_twins() -> Iterator[None]:
    """Inside, this thread uses the numpy twins and never imports numba (a build worker
    process, which starts faster without numba and scipy; the same results)."""
    before = getattr(_THREAD, "numpy", False)
    _THREAD.numpy = True
    try:
        yield
    finally:
        _THREAD.numpy = before


@functools.cache
def _compiled() -> Any:
    from reloc.core import _numba_kernels  # compiles (or loads from numba's cache) on first call

    return _numba_kernels


def best_two_projected(X: np.ndarray, dir_m: np.ndarray, level_m: np.ndarray,
                       log_depth_m: np.ndarray, m_desc: np.ndarray, R_cam_world: np.ndarray,
                       t_cam_world: np.ndarray, centre_world: np.ndarray, K: np.ndarray,
                       image_size: tuple[int, int], min_cos: float, n_levels: int,
                       scale_factor: float, radii_px: np.ndarray, table: Any,
                       t_oct: np.ndarray, t_desc: np.ndarray, threads: int = 1
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The search by projection of ``reloc.localization.localmap.ProjectionSearch`` in one pass: per
    map point X (M, 3) (world; mapped from direction dir_m, at level level_m with log
    depth log_depth_m there; descriptor m_desc as 8-byte words), under the pose
    (R_cam_world, t_cam_world; camera centre centre_world), the nearest and second
    nearest target (query keypoint) by Hamming distance among those within
    ``radii_px[pred]`` of its projection at a level within 1 of its predicted level
    pred (ties: first in band order), as (best_j, best_d, second_j, second_d) (M,);
    j = -1 where there is none or the point is not visible (``ProjectionSearch.project``).
    ``table`` is the targets' ``reloc.localization.localmap._BandTable``. With ``threads`` 2, the
    points are split between this thread and a free pool thread (``run_shared``)."""
    from reloc.core.workers import run_shared

    w, h = image_size
    n = len(X)
    out = (np.full(n, -1, np.int64), np.zeros(n, np.int64), np.full(n, -1, np.int64),
           np.zeros(n, np.int64))
    args = (X, dir_m, level_m, log_depth_m, m_desc, R_cam_world, t_cam_world, centre_world,
            float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), float(w),
            float(h), float(min_cos), int(n_levels), float(np.log(scale_factor)), radii_px,
            table.order, table.left, int(table.x0), int(table.y0), float(table.band_px),
            table.x, table.y, t_oct, t_desc)
    run_shared(lambda lo, hi: _compiled().best_two_projected(*args, lo, hi, *out), n,
               parts=threads)
    return out


def best_reprojecting(q_idx: np.ndarray, points_world: np.ndarray, points_px: np.ndarray,
                      R_cam_world: np.ndarray, t_cam_world: np.ndarray, K: np.ndarray
                      ) -> np.ndarray:
    """Of matches of query keypoints q_idx (P,) to world points (P, 3): per query
    keypoint the match (its position in the P) whose point reprojects closest to the
    keypoint's undistorted pixel ``points_px[q]`` (ties: the first; behind the camera
    counts as +inf), in query keypoint order (``reloc.localization.localmap.best_reprojecting``)."""
    return _compiled().best_reprojecting(
        np.ascontiguousarray(q_idx, np.int64), np.ascontiguousarray(points_world),
        np.ascontiguousarray(points_px, np.float64), np.asarray(R_cam_world, np.float64),
        np.asarray(t_cam_world, np.float64).reshape(3), float(K[0, 0]), float(K[1, 1]),
        float(K[0, 2]), float(K[1, 2]), len(points_px))


def ivf_scan(q: np.ndarray, codes: np.ndarray, rows: np.ndarray, starts: np.ndarray,
             ends: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest codes of each query among codes[starts[i, p]:ends[i, p]] over p, by
    Hamming distance, ties by the lower row: q (M, W) and codes (N, W) uint64 words,
    rows (N,) the feature row of each code, starts / ends (M, P) int64. Returns
    (distances (M, k) int32, rows (M, k) int64), sorted by (distance, row); -1 rows
    (distance 257) where fewer than k were scanned. Oracle: brute force in test_index."""
    m = len(q)
    out_d = np.full((m, k), 257, np.int32)
    out_r = np.full((m, k), -1, np.int64)
    _compiled().ivf_scan(q, codes, rows, starts, ends, int(k), out_d, out_r)
    return out_d, out_r


def block_checksums(words: np.ndarray, pos: np.ndarray, ids: np.ndarray, keys: np.ndarray,
                    mults: np.ndarray) -> np.ndarray:
    """``reloc.mapfile.maparrays`` block checksums (twin: its ``_sums_numpy``): of the blocks of
    W = len(keys) words starting at words[pos[t] * W], numbered ids[t]; words (n * W,)
    uint64, pos / ids (B,) int64, keys / mults (W,) uint64 -> (B,) uint64."""
    out = np.empty(len(pos), np.uint64)
    _compiled().block_checksums(words, np.ascontiguousarray(pos, np.int64),
                                np.ascontiguousarray(ids, np.int64), keys, mults, out)
    return out


def fast_scores(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """OpenCV's FAST score (``cv2.KeyPoint.response``) of corners pts (N, 2) (integer
    positions as float, at least 3 pixels inside the uint8 image img): the largest, over
    the arcs of 9 contiguous pixels of the 16-pixel circle, of the smallest difference
    to the centre on one side, minus 1. (N,) float32. Twin: the detector's own scores
    (``reloc.features.orb._fast``)."""
    xy = np.asarray(pts, np.int64).reshape(-1, 2)
    out = np.empty(len(xy), np.int64)
    _compiled().fast_scores(img, np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]),
                            out)
    return out.astype(np.float32)


def spread_pick(pts: np.ndarray, score: np.ndarray, n: int, cell: float, nx: int, ny: int
                ) -> np.ndarray:
    """``reloc.features.orb._spread``'s choice (its numpy twin) for more than n corners pts
    (M, 2) float32 with scores (M,) float32, on a grid of ny x nx cells of ``cell``
    pixels: the sorted indices of the n chosen."""
    return _compiled().spread_pick(
        np.ascontiguousarray(pts[:, 0], np.float32), np.ascontiguousarray(pts[:, 1], np.float32),
        np.ascontiguousarray(score, np.float32), int(n), np.float32(cell), int(nx), int(ny))


def ic_moments(level: np.ndarray, pts: np.ndarray, umax: np.ndarray) -> np.ndarray:
    """The intensity-centroid moments (m10, m01) (N, 2) float32 (integers, exact) of
    corners pts (N, 2) of the uint8 image ``level`` over the disc whose row at offset v
    spans u in [-umax[v + r], umax[v + r]] (``reloc.features.orb._ic_angles``, whose numpy
    twin sums them by a product)."""
    out = np.empty((len(pts), 2), np.float32)
    _compiled().ic_moments(level, np.ascontiguousarray(pts[:, 0], np.float32),
                           np.ascontiguousarray(pts[:, 1], np.float32),
                           np.ascontiguousarray(umax, np.int64), out)
    return out


def frame_votes(dist: np.ndarray, rows: np.ndarray, offsets: np.ndarray, n_frames: int,
                ratio: float, max_distance: int) -> np.ndarray:
    """The votes (n_frames,) int64 of ``reloc.retrieval.index.frame_votes`` (its numpy twin) for
    k-NN lists dist / rows (M, k) (rows -1: none) over frames owning the rows
    offsets[f]:offsets[f+1]."""
    votes = np.zeros(int(n_frames), np.int64)
    _compiled().frame_votes(np.ascontiguousarray(dist), np.ascontiguousarray(rows, np.int64),
                            np.ascontiguousarray(offsets, np.int64), int(n_frames),
                            float(ratio), int(max_distance), votes)
    return votes


def refine_pose(X: np.ndarray, uv: np.ndarray, sig: np.ndarray, wts: np.ndarray,
                point_cov: np.ndarray | None, R_cam_world: np.ndarray, t_cam_world: np.ndarray,
                K: np.ndarray, chi2: float, rounds: int, iterations: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """``reloc.core.geometry.refine_pose`` (its numpy twin) in one call: points X (N, 3)
    world, undistorted pixels uv (N, 2), sigmas and weights (N,), map point covariances
    (N, 3, 3) or None. Returns (R_cam_world, t_cam_world, inliers (N,) bool, the
    information matrix (6, 6) of the inliers' whitened residuals, their weighted sum of
    squared whitened residuals)."""
    n = len(X)
    inl = np.empty(n, np.bool_)
    info = np.empty((6, 6))
    has = point_cov is not None
    pcov = np.ascontiguousarray(point_cov, np.float64) if has else np.zeros((1, 3, 3))
    R, t, rss = _compiled().refine_pose(
        np.ascontiguousarray(X, np.float64), np.ascontiguousarray(uv, np.float64),
        np.ascontiguousarray(sig, np.float64), np.ascontiguousarray(wts, np.float64), pcov,
        has, np.ascontiguousarray(R_cam_world, np.float64),
        np.ascontiguousarray(t_cam_world, np.float64).reshape(3), float(K[0, 0]),
        float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), float(chi2), int(rounds),
        int(iterations), inl, info)
    return R, t, inl, info, float(rss)
