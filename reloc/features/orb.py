"""ORB feature extraction with a frozen, storable configuration.

Keypoints are returned as a float32 array (N, 6) with columns
``x y size angle octave response`` (``KEYPOINT_COLUMNS``); x, y are raw
(distorted) pixel coordinates in OpenCV's convention (0, 0 = centre of the
top-left pixel). Descriptors are (N, 32) uint8 (256-bit rBRIEF).

Two detectors (``OrbConfig.detector``), both with OpenCV's rBRIEF descriptors:

* ``grid`` (default for new maps), ORB-SLAM's extractor: per pyramid level its share of
  ``n_features`` (geometric in the scale, as OpenCV's), FAST corners at
  ``fast_threshold`` and, in 30-pixel cells where there is none, at
  ``min_fast_threshold``; the level's corners are spread over a grid of about as many
  cells as the level's share, taking the strongest corner of every cell first, then
  the second strongest, and so on. Orientation by intensity centroid, descriptors
  from ``cv2.ORB.compute``. Keypoints cover blurred and low-texture images instead of
  clustering on the few strong corners.
* ``opencv``: ``cv2.ORB.detectAndCompute`` (the best ``n_features`` by Harris score);
  maps written before the grid detector existed have it.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import cv2
import numpy as np

from reloc.core import kernels
from reloc.core.workers import background, in_worker_thread

T = TypeVar("T")

KEYPOINT_COLUMNS = ("x", "y", "size", "angle", "octave", "response")
DESCRIPTOR_BYTES = 32
DETECTORS = ("grid", "opencv")
FALLBACK_CELL_PX = 30  # grid: cells where FAST falls back to min_fast_threshold


@dataclass(frozen=True)
class OrbConfig:
    """Parameters of cv2.ORB_create; stored in the map so queries extract the same way."""

    n_features: int = 1000  # maximum keypoints per image (best by score)
    scale_factor: float = 1.2  # pyramid decimation ratio (> 1)
    n_levels: int = 8  # pyramid levels
    edge_threshold: int = 31  # border in pixels where no keypoint is detected (~ patch_size)
    first_level: int = 0  # pyramid level of the source image
    wta_k: int = 2  # points per BRIEF comparison (2 -> Hamming distance)
    score_type: str = "harris"  # "harris" or "fast" keypoint ranking
    patch_size: int = 31  # size of the oriented BRIEF patch
    fast_threshold: int = 20  # FAST intensity threshold
    detector: str = "grid"  # "grid" (ORB-SLAM's spread) or "opencv" (cv2.ORB as is)
    min_fast_threshold: int = 7  # grid: FAST threshold in cells without a corner

    def __post_init__(self) -> None:
        if self.n_features < 1:
            raise ValueError("n_features must be >= 1")
        if not self.scale_factor > 1.0:
            raise ValueError("scale_factor must be > 1")
        if self.n_levels < 1:
            raise ValueError("n_levels must be >= 1")
        if self.score_type not in ("harris", "fast"):
            raise ValueError("score_type must be 'harris' or 'fast'")
        if self.wta_k != 2:
            raise ValueError("only wta_k=2 (Hamming-comparable descriptors) is supported")
        if self.detector not in DETECTORS:
            raise ValueError(f"detector must be one of {', '.join(DETECTORS)}")
        if not 1 <= self.min_fast_threshold <= self.fast_threshold:
            raise ValueError("min_fast_threshold must lie in [1, fast_threshold]")

    @property
    def name(self) -> str:
        """Short tag, e.g. ``orb-n1000-l8-grid``."""
        return f"orb-n{self.n_features}-l{self.n_levels}-{self.detector}"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OrbConfig:
        """The config stored in a map; one stored before ``detector`` existed is
        ``opencv`` (so that queries extract as its frames were)."""
        known = {f.name for f in dataclasses.fields(cls)}
        values = {k: v for k, v in d.items() if k in known}
        values.setdefault("detector", "opencv")
        if values["detector"] == "opencv":
            values.setdefault("min_fast_threshold", min(7, int(values.get("fast_threshold",
                                                                           20))))
        return cls(**values)

    def create(self) -> cv2.ORB:
        return cv2.ORB_create(
            nfeatures=self.n_features,
            scaleFactor=self.scale_factor,
            nlevels=self.n_levels,
            edgeThreshold=self.edge_threshold,
            firstLevel=self.first_level,
            WTA_K=self.wta_k,
            scoreType=cv2.ORB_HARRIS_SCORE if self.score_type == "harris" else cv2.ORB_FAST_SCORE,
            patchSize=self.patch_size,
            fastThreshold=self.fast_threshold,
        )


_local = threading.local()


def _per_thread(key: Any, make: Any) -> Any:
    """An OpenCV detector for ``key``, one per thread (they are not thread-safe)."""
    cache = getattr(_local, "cache", None)
    if cache is None:
        cache = _local.cache = {}
    obj = cache.get(key)
    if obj is None:
        obj = cache[key] = make()
    return obj


def _detector(config: OrbConfig) -> cv2.ORB:
    return _per_thread(config, config.create)


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 grayscale view of a BGR, BGRA or gray image."""
    if image.ndim == 2:
        return image
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def extract(image: np.ndarray, config: OrbConfig | None = None, *,
            threads: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """ORB keypoints and descriptors of an image (gray or BGR, uint8).

    Returns keypoints (N, 6) float32 (``KEYPOINT_COLUMNS``) and descriptors
    (N, 32) uint8; N may be 0. ``threads=2`` runs the ``grid`` detector's finest
    pyramid levels and its coarser ones side by side (OpenCV and most of numpy release
    the GIL): the same features, sooner, for one image at a time on a multi-core
    machine. Other detectors and values of ``threads`` extract in the calling thread.
    """
    config = config or OrbConfig()
    if config.detector == "grid" and threads >= 2 and FINE_LEVELS < config.n_levels:
        kps, desc, _, _ = extract_overlapped(image, config, None)
        return kps, desc
    gray = to_gray(image)
    if config.detector == "grid":
        return _grid_features(gray, config, range(config.n_levels))
    kps, desc = _detector(config).detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 6), np.float32), np.zeros((0, DESCRIPTOR_BYTES), np.uint8)
    return _keypoint_array(kps), np.ascontiguousarray(desc, dtype=np.uint8)


def extract_overlapped(image: np.ndarray, config: OrbConfig,
                       then: Callable[[np.ndarray], T] | None
                       ) -> tuple[np.ndarray, np.ndarray, int, list[T]]:
    """``extract(threads=2)`` of a ``grid`` config that also runs ``then(descriptors)``
    on the features as soon as they are computed (e.g. their index search, so that it
    overlaps the rest of the extraction): the coarse levels' in the worker thread that
    extracts them, the fine levels' in chunks of ``THEN_CHUNK`` rows, published level by
    level as the calling thread describes them and taken by it, once it is done
    extracting, and by the worker, once it is done with the coarse half (the fine half
    is the larger one; ``then`` must treat rows independently).

    Returns keypoints, descriptors (as ``extract``: fine levels first), the number of
    fine-level rows (the coarse ones follow) and ``then``'s results in row order (fine
    chunks, then the coarse half; [] without ``then`` or without features)."""
    gray = to_gray(image)
    coarse_levels = range(min(FINE_LEVELS, config.n_levels), config.n_levels)
    fine = _SharedChunks(then)
    # called from a pool thread, ``background`` runs the job at once in this thread:
    # it must not wait for the fine half, which this thread computes afterwards
    help_after = not in_worker_thread()

    pyramid = _DescriptorPyramid(gray, config.scale_factor)

    def coarse() -> tuple[np.ndarray, np.ndarray, list[T]]:
        arr, desc = _grid_features(gray, config, coarse_levels, pyramid=pyramid)
        after = [then(desc)] if then is not None and len(desc) else []
        if help_after:
            fine.work(until_closed=True)
        return arr, desc, after

    job = background(coarse)
    try:
        fine_arr, fine_desc = _grid_features(gray, config, range(coarse_levels.start),
                                             on_level=fine.publish, pyramid=pyramid)
    finally:
        fine.close()
    fine.work()
    arr, desc, after = job.result()
    return (np.concatenate([fine_arr, arr]), np.concatenate([fine_desc, desc]),
            len(fine_arr), fine.results() + after)


THEN_CHUNK = 96  # extract_overlapped: rows of the fine half per ``then`` call


class _SharedChunks:
    """``then`` over chunks of the rows of the pyramid levels published one by one, by
    whichever threads call ``work``; the results in row order (finest level first)."""

    def __init__(self, then: Callable[[np.ndarray], Any] | None):
        self.then = then
        self._cond = threading.Condition()
        self._todo: list[tuple[int, int, np.ndarray]] = []  # (level, chunk, rows)
        self._taken = 0
        self._closed = False
        self._out: dict[tuple[int, int], Any] = {}

    def publish(self, level: int, rows: np.ndarray) -> None:
        if self.then is None or not len(rows):
            return
        with self._cond:
            self._todo += [(level, i, rows[lo:lo + THEN_CHUNK])
                           for i, lo in enumerate(range(0, len(rows), THEN_CHUNK))]
            self._cond.notify_all()

    def close(self) -> None:
        """No more levels (also when extracting failed): waiting workers return."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def work(self, until_closed: bool = False) -> None:
        """Take chunks until none is left (``until_closed``: and none will come)."""
        while True:
            with self._cond:
                while until_closed and self._taken == len(self._todo) and not self._closed:
                    self._cond.wait()
                if self._taken == len(self._todo):
                    return
                level, i, rows = self._todo[self._taken]
                self._taken += 1
            assert self.then is not None
            self._out[level, i] = self.then(rows)

    def results(self) -> list[Any]:
        """The chunks' results in row order (every chunk is done: its taker finished)."""
        return [self._out[key] for key in sorted(self._out)]


def _keypoint_array(kps: Any) -> np.ndarray:
    """(N, 6) float32 ``KEYPOINT_COLUMNS`` of cv2.KeyPoint objects."""
    return np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.octave, k.response) for k in kps],
                    dtype=np.float32).reshape(-1, 6)


FINE_LEVELS = 3  # threads=2: levels 0..FINE_LEVELS-1 in the calling thread, the coarser
# ones in a worker


class _DescriptorPyramid:
    """The images ``cv2.ORB`` computes its descriptors on: each level resized from the
    one before (``INTER_LINEAR_EXACT``, sizes rounded as ORB does), built as far as asked.
    (The grid detector finds its corners on levels resized from the source itself, as
    it always has; describing each level alone on these images gives the very
    descriptors of one ``cv2.ORB.compute`` over all levels, tested.)"""

    def __init__(self, gray: np.ndarray, scale_factor: float):
        self._levels = [gray]
        self._scale_factor = scale_factor
        self._lock = threading.Lock()  # (shared by the two halves of extract_overlapped)

    def level(self, lev: int) -> np.ndarray:
        h0, w0 = self._levels[0].shape[:2]
        with self._lock:
            while len(self._levels) <= lev:
                s = np.float32(1.0) / np.float32(self._scale_factor ** len(self._levels))
                size = (int(np.rint(np.float32(w0) * s)), int(np.rint(np.float32(h0) * s)))
                self._levels.append(cv2.resize(self._levels[-1], size,
                                               interpolation=cv2.INTER_LINEAR_EXACT))
            return self._levels[lev]


def _describer(config: OrbConfig) -> cv2.ORB:
    """A one-level ORB with the config's patch, for the descriptors of one level."""
    return _per_thread(("one level", config), lambda: dataclasses.replace(
        config, n_levels=1, first_level=0).create())


def _grid_features(gray: np.ndarray, config: OrbConfig, levels: range,
                   on_level: Callable[[int, np.ndarray], None] | None = None,
                   pyramid: _DescriptorPyramid | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The ``grid`` keypoints (N, 6) of ``levels`` (finest first) and their descriptors
    (N, 32), described level by level on ``pyramid`` (default: a new one of gray);
    ``on_level(level, descriptors)`` is called as each level's are ready (coarse to
    fine)."""
    pyramid = pyramid or _DescriptorPyramid(gray, config.scale_factor)
    rows: list[np.ndarray] = []
    descs: list[np.ndarray] = []
    for lev, pts, arr in _grid_levels(gray, config, levels):
        kps = cv2.KeyPoint_convert(pts, float(config.patch_size), 0.0, 0)
        for k, a in zip(kps, arr[:, 3].tolist(), strict=True):
            k.angle = a
        out, desc = _describer(config).compute(pyramid.level(lev), kps)
        if desc is None or len(out) == 0:
            continue
        if len(out) != len(arr):  # (compute drops none inside the border; if it ever does)
            kept = {(k.pt[0], k.pt[1]) for k in out}
            arr = arr[[(float(x), float(y)) in kept for x, y in pts.tolist()]]
        desc = np.ascontiguousarray(desc, dtype=np.uint8)
        if on_level is not None:
            on_level(lev, desc)
        rows[:0], descs[:0] = [arr], [desc]
    if not rows:
        return np.zeros((0, 6), np.float32), np.zeros((0, DESCRIPTOR_BYTES), np.uint8)
    return np.concatenate(rows), np.concatenate(descs)


def level_shares(config: OrbConfig) -> np.ndarray:
    """Features wanted per pyramid level (n_levels,) int: geometric in the scale, like
    OpenCV's ORB and ORB-SLAM, the rest on the top level."""
    f = 1.0 / config.scale_factor
    n = config.n_features
    first = n * (1 - f) / (1 - f ** config.n_levels) if f != 1 else n / config.n_levels
    shares = np.round(first * f ** np.arange(config.n_levels)).astype(np.int64)
    shares[-1] = max(0, n - int(shares[:-1].sum()))
    return shares


def _fast(level: np.ndarray, threshold: int) -> tuple[np.ndarray, np.ndarray]:
    """FAST corners (x, y) (K, 2) float32 and scores (K,) of a level image."""
    kps = _fast_detector(threshold).detect(level, None)
    if not kps:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    pts = np.asarray(cv2.KeyPoint_convert(kps), np.float32).reshape(-1, 2)
    if kernels.enabled():  # the same scores, from the image (no Python object per corner)
        return pts, kernels.fast_scores(level, pts)
    return pts, np.array([k.response for k in kps], np.float32)


def _fast_detector(threshold: int) -> cv2.FastFeatureDetector:
    return _per_thread(("fast", threshold),
                       lambda: cv2.FastFeatureDetector_create(threshold, True))


def _spread(pts: np.ndarray, score: np.ndarray, n: int, width: int, height: int) -> np.ndarray:
    """Indices of ``n`` corners spread over the image: the strongest of every cell of a
    grid of about ``n`` cells first, then the second strongest of every cell, ...
    (scores are FAST's, integers in [0, 255]; ties by position)."""
    if len(pts) <= n:
        return np.arange(len(pts))
    cell = max(4.0, float(np.sqrt(width * height / max(n, 1))))
    nx, ny = int(np.ceil(width / cell)), int(np.ceil(height / cell))
    if kernels.enabled():
        return kernels.spread_pick(pts, score, n, cell, nx, ny)
    cid = (np.minimum((pts[:, 1] / cell).astype(np.int64), ny - 1) * nx
           + np.minimum((pts[:, 0] / cell).astype(np.int64), nx - 1))
    weak = 255 - np.clip(score, 0, 255).astype(np.int64)
    order = np.argsort(cid * 256 + weak, kind="stable")
    counts = np.bincount(cid[order])
    starts = np.cumsum(counts) - counts
    rank = np.arange(len(order)) - starts[cid[order]]
    pick = order[np.argsort(rank * 256 + weak[order], kind="stable")[:n]]
    return np.sort(pick)


_CIRCLE: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _circle(radius: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets (u, v) int64 of the pixels of a disc and its flat index mask."""
    if radius not in _CIRCLE:
        v, u = np.mgrid[-radius:radius + 1, -radius:radius + 1]
        inside = u * u + v * v <= radius * radius + radius  # OpenCV's umax disc
        _CIRCLE[radius] = (u[inside].astype(np.int64), v[inside].astype(np.int64),
                           np.flatnonzero(inside.ravel()))
    return _CIRCLE[radius]


@functools.cache
def _disc_rows(radius: int) -> np.ndarray:
    """Half-widths (2 radius + 1,) of the rows of ``_circle``'s disc, top to bottom."""
    u, v, _ = _circle(radius)
    return np.array([int(u[v == row].max()) for row in range(-radius, radius + 1)], np.int64)


def _ic_angles(level: np.ndarray, pts: np.ndarray, radius: int) -> np.ndarray:
    """Orientation (degrees, [0, 360)) of corners by the intensity centroid of a disc
    (OpenCV's ICAngle); the corners must lie ``radius`` pixels inside the image."""
    u, v, flat = _circle(radius)
    if kernels.enabled():
        m = kernels.ic_moments(level, pts, _disc_rows(radius))
    else:
        # (corners lie at least ``radius`` pixels inside the level: no padding needed)
        windows = np.lib.stride_tricks.sliding_window_view(level, (2 * radius + 1,) * 2)
        xi = np.rint(pts[:, 0]).astype(np.int64) - radius
        yi = np.rint(pts[:, 1]).astype(np.int64) - radius
        patches = windows[yi, xi].reshape(len(pts), -1)[:, flat].astype(np.float32)
        m = patches @ np.stack([u, v], axis=1).astype(np.float32)
    # (the moments are integers, exact in float32 whichever way they are summed)
    return np.mod(np.degrees(np.arctan2(m[:, 1], m[:, 0])), 360.0)


def _level_corners(inner: np.ndarray, config: OrbConfig, strong_first: bool
                   ) -> tuple[np.ndarray, np.ndarray, float]:
    """FAST corners of one level (inside its border) with the fallback: a 30-pixel cell
    that has a corner at ``fast_threshold`` keeps only those, the others keep their
    corners at ``min_fast_threshold``. Returns points, scores and the fraction of cells
    without a strong corner.

    Two ways to the same corners (FAST's score is the largest threshold at which a
    corner is still detected): one pass at the weak threshold, or (``strong_first``,
    cheaper on richly textured images) a pass at the strong threshold and weak passes
    over the runs of empty cells only."""
    c = FALLBACK_CELL_PX
    ny, nx = -(-inner.shape[0] // c), -(-inner.shape[1] // c)
    weak_t, strong_t = config.min_fast_threshold, config.fast_threshold
    if weak_t >= strong_t:
        pts, score = _fast(inner, strong_t)
        return pts, score, 0.0
    found = np.zeros((ny, nx), bool)
    if strong_first:
        pts, score = _fast(inner, strong_t)
        found[(pts[:, 1] // c).astype(np.int64), (pts[:, 0] // c).astype(np.int64)] = True
        parts = [(pts, score)]
        for cy in np.flatnonzero(~found.all(axis=1)):
            edges = np.diff(np.concatenate([[1], found[cy].astype(np.int8), [1]]))
            for cx0, cx1 in zip(np.flatnonzero(edges == -1), np.flatnonzero(edges == 1),
                                strict=True):
                ya, xa = max(cy * c - 3, 0), max(cx0 * c - 3, 0)
                p, sc = _fast(inner[ya:(cy + 1) * c + 3, xa:cx1 * c + 3], weak_t)
                p += np.array([xa, ya], np.float32)
                inside = ((p[:, 1] >= cy * c) & (p[:, 1] < (cy + 1) * c)
                          & (p[:, 0] >= cx0 * c) & (p[:, 0] < cx1 * c))
                parts.append((p[inside], sc[inside]))
        pts = np.concatenate([p for p, _ in parts])
        score = np.concatenate([sc for _, sc in parts])
        return pts, score, float(1.0 - found.mean())
    pts, score = _fast(inner, weak_t)
    if len(pts) == 0:
        return pts, score, 1.0
    cy = (pts[:, 1] // c).astype(np.int64)
    cx = (pts[:, 0] // c).astype(np.int64)
    strong = score >= strong_t
    found[cy[strong], cx[strong]] = True
    keep = strong | ~found[cy, cx]
    return pts[keep], score[keep], float(1.0 - found.mean())


STRONG_FIRST_HOLES = 0.1  # a coarser level with fewer empty cells: strong pass first


def _grid_levels(gray: np.ndarray, config: OrbConfig, levels: range | None = None
                 ) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """The ``grid`` detector's keypoints of ``levels`` (default all), level by level,
    coarse to fine: (level, corners (n, 2) float32 in the level's pixels, (n, 6)
    ``KEYPOINT_COLUMNS`` in level-0 pixels, octave = level). Each level chooses its FAST
    strategy by how many cells of the coarser level had no strong corner (the texture
    is alike across scales; the strategy changes the cost, not the corners)."""
    h0, w0 = gray.shape[:2]
    border = max(config.edge_threshold, config.patch_size // 2 + 1)
    shares = level_shares(config)
    holes = 1.0
    for lev in reversed(range(config.n_levels) if levels is None else levels):
        scale = config.scale_factor ** lev
        level = gray
        if lev > 0:
            size = (int(round(w0 / scale)), int(round(h0 / scale)))
            level = cv2.resize(gray, size, interpolation=cv2.INTER_LINEAR)
        h, w = level.shape[:2]
        if w <= 2 * border or h <= 2 * border or shares[lev] == 0:
            continue
        # FAST where the descriptor patch fits (3 more pixels for FAST's own circle)
        x0, y0 = border - 3, border - 3
        pts, score, holes = _level_corners(level[y0:h - y0, x0:w - x0], config,
                                           strong_first=holes <= STRONG_FIRST_HOLES)
        pts = pts + np.float32(x0)
        keep = ((pts[:, 0] >= border) & (pts[:, 0] < w - border)
                & (pts[:, 1] >= border) & (pts[:, 1] < h - border))
        pts, score = pts[keep], score[keep]
        if len(pts) == 0:
            continue
        pick = _spread(pts, score, int(shares[lev]), w, h)
        pts, score = pts[pick], score[pick]
        angles = _ic_angles(level, pts, config.patch_size // 2)
        n = len(pts)
        yield lev, pts, np.column_stack([pts * np.float32(scale),
                                         np.full(n, config.patch_size * scale), angles,
                                         np.full(n, lev), score]).astype(np.float32)


def _grid_keypoints(gray: np.ndarray, config: OrbConfig, levels: range | None = None
                    ) -> tuple[list[cv2.KeyPoint], np.ndarray]:
    """``_grid_levels`` finest level first, as cv2.KeyPoint objects (level-0 pixels, as
    ``cv2.ORB.compute`` over all levels takes them) and as (N, 6) ``KEYPOINT_COLUMNS``."""
    parts = [arr for _, _, arr in _grid_levels(gray, config, levels)][::-1]
    arr = np.concatenate(parts) if parts else np.zeros((0, 6), np.float32)
    kps = [cv2.KeyPoint(float(x), float(y), float(size), float(angle), float(response),
                        int(octave)) for x, y, size, angle, octave, response in arr.tolist()]
    return kps, arr
