"""Retrieval index over the map's ORB descriptors, and the per-frame vote.

Every query descriptor is looked up once in an index over *all* map
descriptors (256-bit ORB, Hamming distance); ``frame_votes`` then applies the
ratio test per map frame among its k neighbours and counts, per frame, the
query descriptors that pass. The caller keeps the top-K frames by votes and
matches them in full (``reloc.retrieval.matching``).

Kinds (``INDEX_KINDS``; ``DEFAULT_INDEX`` = ``"ivf"``; named in ``reloc.retrieval.index_kinds``)
--------------------------------------------------------------------------------------
``ivf`` (default)
    An inverted-file index (``IVFIndex``): the descriptors are split into ``nlist`` lists
    around binary k-means centroids (k-majority: Hamming assignment, per-bit
    majority vote); a query scans the ``nprobe`` lists with the nearest
    centroids exactly (full 256-bit Hamming), and only those. The centroid search is
    faiss' (a small index); the lists are scanned in place by
    ``reloc.core.kernels.ivf_scan`` (numba) over the stored layout -- the
    descriptors grouped by list and the row of each -- which a map of format version 3
    keeps memory-mapped (its only copy of the descriptors), so loading reads the
    centroids only. Each query keeps its k nearest by (distance, row). Without the
    kernel, faiss' ``IndexBinaryIVF`` scans a copy of the same lists, made on the first
    search (it finds the same distances, ties at the k-th distance aside); maps of
    format version 2 stored that index as a blob, which still loads.
    Building trains on the sample below, then assigns the descriptors to their lists
    a chunk at a time (4 bytes of list number per descriptor in memory). When ``ntop`` > 0
    the nearest centroids are found through a second, small IVF (``ntop`` lists
    of centroids, ``nprobe_top`` of them scanned): a two-level coarse quantizer
    that keeps the centroid search cheap when ``nlist`` is large. Both levels
    are trained hierarchically on a sample of ``points_per_centroid`` x
    ``nlist`` descriptors: first ``ntop`` centroids, then each top cluster is
    split into a share of the ``nlist`` centroids proportional to its size.

    Parameters (all stored in ``params``): ``nlist`` (default: a power of two
    near N/256, at most 2^17), ``ntop`` (default: 0 = flat coarse quantizer up
    to 1024 lists, else 2^ceil(log2(nlist)/2)), ``nprobe`` (default 3; can be
    changed after loading with ``index.nprobe = 4``), ``nprobe_top`` (8),
    ``nprobe_add`` (4: top lists searched when adding a descriptor; 1 or 2
    builds faster but loses recall: recall@1 at nprobe 4 and 10^6 descriptors
    was 0.87 / 0.93 / 0.94 for 1 / 2 / 4), ``points_per_centroid`` (32),
    ``niter`` (8), ``seed`` (0), and ``per_frame`` (default None = index every
    row). An int ``per_frame`` indexes only that many strongest keypoints (by
    response) of each frame and needs the ``feature_offsets=`` and
    ``response=`` arrays (``rows=`` gives any explicit subset); the index stores
    the original feature rows as its ids and returns those. Storage: in a map of
    format version 3, 8 bytes per descriptor (its row, and where it is stored) beside
    the descriptors themselves, plus the centroids; faiss' blob (version 2) took 40
    (32 code + 8 id) on top of the map's own copy.
``flat`` (stored as ``exact`` by earlier versions, which still loads)
    Exhaustive exact k-NN (``faiss.knn_hamming``, the search of
    ``faiss.IndexBinaryFlat``), run on the map's descriptor array in place,
    without a copy; the baseline. Nothing is stored in the map for it
    (``serialize`` returns an empty blob), and ``load_index`` wraps the map's
    descriptors again.

Search results are ``(distances (M, k) int32, rows (M, k) int64)``, sorted by
distance per query; ``rows`` index the map's feature rows. Where fewer than k
neighbours were found, ``rows`` is -1 and the distance is ``MISSING_DISTANCE``
(257, more than any 256-bit Hamming distance).

Choices and their measurements (``python -m benchmarks.bench_retrieval``; the figures
are in benchmarks/results/retrieval*.json and docs/performance.md): nprobe 3 is the
default trade of recall against time; ``per_frame`` shrinks the index but loses a third
of the exact neighbours; faiss' binary HNSW and multi-hash indexes were measured and
rejected (more memory or slower for the same recall).

Threads
-------
faiss parallelises a search over the query descriptors with OpenMP. By default
it uses every core, and 2 threads roughly halve the time on an idle machine.
``set_num_threads`` applies to the *calling* thread only (OpenMP keeps this
setting per thread). On a busy machine OpenMP's spinning waits are disastrous:
with 2 threads on 2 loaded cores, a 10^7 search took 48-800 ms instead of
12 ms. Two things are therefore done. First, ``OMP_WAIT_POLICY=PASSIVE`` in the
environment before faiss is imported (``reloc.core.process.configure_process``, called
by the CLI and the benchmarks; this module does not set it) makes idle threads
sleep; this costs ~0.25 ms per query when idle and gave 12-14 ms on the busy
machine, and ``use_default_threads`` uses all cores only then. Second, the flat
quantizers search all queries of a call in one batch rather than faiss' 32 per
batch, which keeps the number of barriers small.

faiss 1.16.1 pitfalls avoided here: ``IndexBinaryIVF.use_heap = False`` returns
no neighbours at all, and ``per_invlist_search = True`` corrupts the heap (the
process aborts), so only the default heap search is used. The Python wrapper
keeps alive the faiss objects that an index points to (its coarse
quantizers); indexes read back from a blob own theirs.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import os
from collections.abc import Iterator
from typing import Any

import faiss
import numpy as np

from reloc.core.errors import MapError
from reloc.core.workers import usable_cores
from reloc.retrieval.index_kinds import DEFAULT_INDEX, INDEX_KINDS, canonical_index_kind  # noqa: F401

logger = logging.getLogger(__name__)

DEFAULT_K = 8  # neighbours per query descriptor the relocalizer asks for
DESCRIPTOR_BYTES = 32
DESCRIPTOR_BITS = 8 * DESCRIPTOR_BYTES
MISSING_DISTANCE = DESCRIPTOR_BITS + 1

_IVF_DEFAULTS: dict[str, Any] = {
    "nlist": None,
    "ntop": None,
    "nprobe": 3,
    "nprobe_top": 8,
    "nprobe_add": 4,
    "points_per_centroid": 32,
    "niter": 8,
    "seed": 0,
    "per_frame": None,
}
_MAX_NLIST = 1 << 17
_ADD_CHUNK = 1 << 20
_QUERY_BATCH = 1 << 20


def set_num_threads(n: int | None = None) -> int:
    """Set faiss' OpenMP thread count for the calling thread; None = all usable cores.

    OpenMP keeps the setting per thread: call it in every thread (and process) that
    searches. Returns the count set."""
    n = usable_cores() if n is None else max(1, int(n))
    faiss.omp_set_num_threads(n)
    return n


def get_num_threads() -> int:
    return int(faiss.omp_get_max_threads())


@contextlib.contextmanager
def _single_thread_if(small: bool):
    """One OpenMP thread for small faiss calls: a parallel region costs more than it
    saves there, and on a busy machine every region can wait a scheduler slice."""
    if not small:
        yield
        return
    with threads_here(1):
        yield


# --------------------------------------------------------------------------- helpers


def _flat(codes: np.ndarray) -> Any:
    """IndexBinaryFlat over codes, searching all queries of a call in one batch.

    faiss' default (32 queries per batch) opens two OpenMP parallel regions per 32
    queries. Each region ends in a barrier, and on a busy machine a barrier waits
    for a descheduled thread: on 2 busy cores, a 1000-descriptor query against 10^7
    descriptors took 800 ms instead of 14 ms, and adding 10^6 descriptors took
    minutes."""
    q = faiss.IndexBinaryFlat(DESCRIPTOR_BITS)
    q.query_batch_size = _QUERY_BATCH
    if len(codes):
        q.add(codes)
    return q


def _check_kind(kind: str) -> str:
    kind = canonical_index_kind(kind)
    if kind not in INDEX_KINDS:
        raise ValueError(f"unknown retrieval index kind {kind!r}; valid kinds: "
                         f"{', '.join(INDEX_KINDS)}")
    return kind


def _as_descriptors(x: np.ndarray, what: str) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[1] != DESCRIPTOR_BYTES or x.dtype != np.uint8:
        raise ValueError(f"{what} must be an (N, {DESCRIPTOR_BYTES}) uint8 array, got "
                         f"{x.shape} {x.dtype}")
    return np.ascontiguousarray(x)


def _pow2(x: float) -> int:
    return 1 << max(0, round(math.log2(max(x, 1.0))))


def auto_nlist(n: int) -> int:
    """Default list count for n indexed descriptors: a power of two near n/256 (<= 2^17)."""
    return int(min(_MAX_NLIST, _pow2(n / 256.0)))


def auto_ntop(nlist: int) -> int:
    """Default top-level list count: 0 (flat coarse quantizer) up to 1024 lists, else
    2^ceil(log2(nlist) / 2) (64 for 4096 lists, 256 for 32768, 512 for 131072)."""
    return 0 if nlist <= 1024 else 1 << math.ceil(math.log2(nlist) / 2)


def strongest_per_frame(feature_offsets: np.ndarray, response: np.ndarray, n: int) -> np.ndarray:
    """Rows of the ``n`` strongest keypoints (by response) of every frame, ascending."""
    off = np.asarray(feature_offsets, np.int64)
    resp = np.asarray(response, np.float64)
    if off.ndim != 1 or len(off) < 1 or off[0] != 0 or np.any(np.diff(off) < 0):
        raise ValueError("feature_offsets must be non-decreasing and start at 0")
    if resp.shape != (int(off[-1]),):
        raise ValueError(f"response must have {int(off[-1])} entries, got {resp.shape}")
    if n < 1:
        raise ValueError("per_frame must be >= 1")
    counts = np.diff(off)
    frame = np.repeat(np.arange(len(counts)), counts)
    # sort by (frame, -response, row): rank within the frame is position - frame start
    order = np.lexsort((np.arange(len(resp)), -resp, frame))
    rank = np.arange(len(order)) - np.repeat(off[:-1], counts)
    return np.sort(order[rank < n])


def binary_kmeans(x: np.ndarray, k: int, niter: int = 8, seed: int = 0) -> np.ndarray:
    """k binary centroids (k, 32) uint8 of x (n, 32): Hamming assignment, bitwise majority.

    Starts from k distinct sample points; empty clusters are re-seeded with random
    points. With n <= k the points themselves (padded with repeats) are returned.
    """
    x = _as_descriptors(x, "training descriptors")
    n = len(x)
    rng = np.random.default_rng(seed)
    if n == 0:
        return np.zeros((k, DESCRIPTOR_BYTES), np.uint8)
    if n <= k:
        pad = x[rng.integers(0, n, k - n)]
        return np.ascontiguousarray(np.concatenate([x, pad]))
    cent = x[rng.choice(n, k, replace=False)].copy()
    bits = np.unpackbits(x, axis=1)
    prev = None
    small = n * k < 50_000_000
    for _ in range(niter):
        q = _flat(cent)
        with _single_thread_if(small):
            _, a = q.search(x, 1)
        a = a[:, 0]
        if prev is not None and np.array_equal(a, prev):
            break
        prev = a
        order = np.argsort(a, kind="stable")
        counts = np.bincount(a, minlength=k)
        nz = counts > 0
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])[nz]
        sums = np.add.reduceat(bits[order], starts, axis=0, dtype=np.int32)
        cent[nz] = np.packbits(2 * sums > counts[nz, None], axis=1)
        empty = np.flatnonzero(~nz)
        if len(empty):
            cent[empty] = x[rng.choice(n, len(empty), replace=False)]
    return np.ascontiguousarray(cent)


def _hier_kmeans(x: np.ndarray, ntop: int, nlist: int, niter: int,
                 seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Two-level binary k-means: ``ntop`` centroids, then ``nlist`` split proportionally."""
    rng = np.random.default_rng(seed)
    top_sample = x if len(x) <= 64 * ntop else x[rng.choice(len(x), 64 * ntop, replace=False)]
    top = binary_kmeans(top_sample, ntop, niter, seed)
    _, a = _flat(top).search(x, 1)
    a = a[:, 0]
    counts = np.bincount(a, minlength=ntop)
    share = counts / max(1, counts.sum()) * nlist
    alloc = np.floor(share).astype(np.int64)
    alloc[(alloc == 0) & (counts > 0)] = 1
    diff = nlist - int(alloc.sum())
    if diff > 0:  # largest remainders first
        alloc[np.argsort(-(share - np.floor(share)), kind="stable")[:diff]] += 1
    while diff < 0:  # take back from the biggest allocations
        i = int(np.argmax(alloc))
        take = min(-diff, int(alloc[i]) - 1)
        alloc[i] -= take
        diff += take
    order = np.argsort(a, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(counts)])
    fine = []
    for c in range(ntop):
        if alloc[c] == 0:
            continue
        pts = x[order[bounds[c]:bounds[c + 1]]]
        if len(pts) == 0:  # (only if nlist > number of non-empty clusters)
            pts = top[c:c + 1]
        fine.append(binary_kmeans(pts, int(alloc[c]), niter, seed + 1 + c))
    return top, np.ascontiguousarray(np.concatenate(fine))


# --------------------------------------------------------------------------- indexes


class DescriptorIndex:
    """A k-NN index over the map's descriptor rows (Hamming distance)."""

    kind: str = ""
    params: dict[str, Any]

    def __init__(self, index: Any, params: dict[str, Any], keep: tuple = ()):
        self._index = index
        self._keep = keep  # faiss objects the index points to without owning them
        self.params = params

    @property
    def ntotal(self) -> int:
        """Number of indexed descriptors."""
        return int(self._index.ntotal)

    @property
    def nbytes(self) -> int:
        """Approximate memory held by the index."""
        raise NotImplementedError

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """queries (M, 32) uint8 -> distances (M, k) int32, rows (M, k) int64.

        Sorted by distance per query; rows are map feature rows, -1 (with
        distance ``MISSING_DISTANCE``) where fewer than k neighbours were found.
        """
        q = _as_descriptors(queries, "queries")
        k = int(k)
        if k < 1:
            raise ValueError("k must be >= 1")
        m = len(q)
        if m == 0 or self.ntotal == 0:
            return (np.full((m, k), MISSING_DISTANCE, np.int32), np.full((m, k), -1, np.int64))
        dist, rows = self._search(q, k)
        dist = np.asarray(dist, np.int32)
        rows = np.asarray(rows, np.int64)
        missing = rows < 0
        if missing.any():
            dist[missing] = MISSING_DISTANCE
        return dist, rows

    def _search(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The search of M >= 1 checked queries, k >= 1, in a non-empty index."""
        return self._index.search(q, k)

    def serialize(self) -> np.ndarray:
        """The index as a 1-D uint8 blob for ``load_index``."""
        return np.asarray(faiss.serialize_index_binary(self._index), np.uint8)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} kind={self.kind} ntotal={self.ntotal} params={self.params}>"


class FlatIndex(DescriptorIndex):
    """Exhaustive exact k-NN over the descriptor array itself (no copy).

    Same search as ``faiss.IndexBinaryFlat`` (``faiss.knn_hamming``, heap variant),
    but it reads the map's array in place instead of holding a second copy.
    """

    kind = "flat"

    def __init__(self, descriptors: np.ndarray):
        super().__init__(None, {"n_rows": len(descriptors)})
        self._desc = descriptors

    @classmethod
    def build(cls, descriptors: np.ndarray) -> FlatIndex:
        return cls(descriptors)

    @property
    def ntotal(self) -> int:
        return len(self._desc)

    @property
    def nbytes(self) -> int:
        return 0  # the map's own descriptor array

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q = _as_descriptors(queries, "queries")
        k = int(k)
        if k < 1:
            raise ValueError("k must be >= 1")
        if len(q) == 0 or self.ntotal == 0:
            return (np.full((len(q), k), MISSING_DISTANCE, np.int32),
                    np.full((len(q), k), -1, np.int64))
        dist, rows = faiss.knn_hamming(q, self._desc, k)
        missing = rows < 0
        if missing.any():
            dist[missing] = MISSING_DISTANCE
        return dist, rows

    def serialize(self) -> np.ndarray:
        """Empty: the map's descriptors are the index; ``load_index`` rebuilds it."""
        return np.zeros(0, np.uint8)


class _FaissIVF(DescriptorIndex):
    """An ivf index read back from a faiss blob (maps of format version 1 and 2):
    ``faiss.IndexBinaryIVF`` searching its own inverted lists."""

    kind = "ivf"

    def _inner(self) -> Any:
        if not self.params.get("ntop"):
            return None
        return faiss.downcast_IndexBinary(self._index.quantizer)

    @property
    def nprobe(self) -> int:
        return int(self._index.nprobe)

    @nprobe.setter
    def nprobe(self, value: int) -> None:
        value = int(value)
        if value < 1:
            raise ValueError("nprobe must be >= 1")
        self._index.nprobe = value

    @property
    def nprobe_top(self) -> int:
        inner = self._inner()
        return 0 if inner is None else int(inner.nprobe)

    @nprobe_top.setter
    def nprobe_top(self, value: int) -> None:
        value = int(value)
        if value < 1:
            raise ValueError("nprobe_top must be >= 1")
        inner = self._inner()
        if inner is not None:
            inner.nprobe = value

    @property
    def nbytes(self) -> int:
        p = self.params
        centroids = (int(p["nlist"]) + int(p.get("ntop") or 0)) * (DESCRIPTOR_BYTES + 8)
        return self.ntotal * (DESCRIPTOR_BYTES + 8) + centroids


def _quantizer(fine: np.ndarray, top: np.ndarray | None, fine_top: np.ndarray | None,
               nprobe_top: int) -> tuple[Any, tuple]:
    """The coarse quantizer over ``fine`` (nlist, 32) centroids: flat, or, with ``top``
    (ntop, 32) and ``fine_top`` (nlist,) (the top list of every fine centroid), a small
    IVF of the fine centroids. Returns it and the faiss objects to keep alive."""
    fine = np.ascontiguousarray(fine, np.uint8)
    if top is None or len(top) == 0:
        q = _flat(fine)
        return q, (q,)
    top_q = _flat(np.ascontiguousarray(top, np.uint8))
    quantizer = faiss.IndexBinaryIVF(top_q, DESCRIPTOR_BITS, len(top))
    quantizer.is_trained = True
    fine_top = np.ascontiguousarray(fine_top, np.int64)
    quantizer.add_core(len(fine), faiss.swig_ptr(fine), None, faiss.swig_ptr(fine_top))
    quantizer.nprobe = int(nprobe_top)
    return quantizer, (top_q, quantizer)


_SCAN_MIN_QUERIES = 64  # fewer queries per thread are scanned in the calling thread


@functools.cache
def _scan_pool() -> Any:
    """Threads for the list scan (the kernel releases the GIL), made on first use."""
    from concurrent.futures import ThreadPoolExecutor

    return ThreadPoolExecutor(max_workers=usable_cores(), thread_name_prefix="reloc-ivf-scan")


def _raw(a: Any) -> np.ndarray:
    """The array behind a map's checked array (``reloc.mapfile.mapdb``), or ``a`` itself."""
    return getattr(a, "unchecked", a)


class IVFIndex(DescriptorIndex):
    """Inverted lists around binary k-means centroids, scanned by reloc's own kernel.

    The index is its coarse quantizer (a small faiss index over the centroids) and its
    layout: ``list_offsets`` (nlist+1,) int64, and in list order the ``codes`` (N, 32)
    uint8 and their feature ``code_rows`` (N,) int (ascending within a list). A map of
    format version 3 stores the layout as datasets, the codes as its only copy of the
    descriptors, and the arrays stay memory-mapped: loading reads the centroids only.
    The lists a search probes are checked (``check_ranges`` of a map's checked arrays)
    before they are scanned. The scan keeps the k nearest by (distance, row); faiss'
    ``IndexBinaryIVF`` finds the same lists and distances (it may break ties at the
    k-th distance otherwise; tested).
    """

    kind = "ivf"

    def __init__(self, quantizer: Any, keep: tuple, params: dict[str, Any],
                 list_offsets: np.ndarray, code_rows: Any, codes: Any = None,
                 descriptors: np.ndarray | None = None):
        super().__init__(quantizer, params, keep)
        self._offsets = np.ascontiguousarray(list_offsets, np.int64)
        self._rows = code_rows
        self._codes = codes
        self._descriptors = descriptors  # to gather the codes from (a fresh build)
        self._nprobe = int(params.get("nprobe") or _IVF_DEFAULTS["nprobe"])
        self._faiss: tuple[Any, tuple] | None = None  # (IndexBinaryIVF, what it points to)

    @property
    def ntotal(self) -> int:
        return int(self._offsets[-1])

    @property
    def nprobe(self) -> int:
        return self._nprobe

    @nprobe.setter
    def nprobe(self, value: int) -> None:
        value = int(value)
        if value < 1:
            raise ValueError("nprobe must be >= 1")
        self._nprobe = value

    @property
    def nprobe_top(self) -> int:
        return int(self._index.nprobe) if self.params.get("ntop") else 0

    @nprobe_top.setter
    def nprobe_top(self, value: int) -> None:
        value = int(value)
        if value < 1:
            raise ValueError("nprobe_top must be >= 1")
        if self.params.get("ntop"):
            self._index.nprobe = value

    @property
    def nbytes(self) -> int:
        p = self.params
        centroids = (int(p["nlist"]) + int(p.get("ntop") or 0)) * (DESCRIPTOR_BYTES + 8)
        return self.ntotal * (DESCRIPTOR_BYTES + 4) + 8 * len(self._offsets) + centroids

    def arrays(self) -> dict[str, np.ndarray]:
        """The layout to store: ``centroids`` (nlist, 32) uint8, ``top_centroids``
        (ntop, 32) uint8 and ``top_assign`` (nlist,) int64 (empty without a top level),
        ``list_offsets`` (nlist+1,) int64, ``code_rows`` (N,) int64: the feature row of
        each code in list order (the codes are the map's descriptors of those rows)."""
        return {**self._centroids, "list_offsets": self._offsets,
                "code_rows": np.asarray(_raw(self._rows), np.int64)}

    def _layout(self) -> tuple[Any, Any]:
        if self._codes is None:  # a fresh build: gather the codes once, in list order
            rows = np.asarray(self._rows, np.int64)
            codes = np.empty((len(rows), DESCRIPTOR_BYTES), np.uint8)
            for lo in range(0, len(rows), _ADD_CHUNK):
                codes[lo:lo + _ADD_CHUNK] = self._descriptors[rows[lo:lo + _ADD_CHUNK]]
            self._codes, self._descriptors = codes, None
        return self._codes, self._rows

    def _search(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        m = len(q)
        nlist = len(self._offsets) - 1
        from reloc.core import kernels

        if not kernels.enabled():  # faiss finds the lists and scans a copy of them
            ivf = self._faiss_ivf()
            ivf.nprobe = self.nprobe
            return ivf.search(q, k)
        with _single_thread_if(m * nlist < 50_000_000):
            _, lists = self._index.search(q, min(self.nprobe, nlist))
        lists = np.asarray(lists, np.int64)
        valid = lists >= 0
        li = np.where(valid, lists, 0)
        starts = np.where(valid, self._offsets[li], 0)
        ends = np.where(valid, self._offsets[li + 1], 0)
        codes, rows = self._layout()
        for a in (codes, rows):
            check = getattr(a, "check_ranges", None)
            if check is not None:
                check(starts, ends)
        codes, rows = _raw(codes), _raw(rows)
        qw, cw = q.view(np.uint64), codes.view(np.uint64)
        threads = min(get_num_threads(), m // _SCAN_MIN_QUERIES)
        if threads <= 1:
            return kernels.ivf_scan(qw, cw, rows, starts, ends, k)
        # the kernel releases the GIL: split the queries over threads (faiss' count)
        cuts = np.linspace(0, m, threads + 1).astype(int)
        parts = list(_scan_pool().map(
            lambda ab: kernels.ivf_scan(qw[ab[0]:ab[1]], cw, rows, starts[ab[0]:ab[1]],
                                        ends[ab[0]:ab[1]], k),
            zip(cuts[:-1], cuts[1:], strict=True)))
        return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))

    def serialize(self) -> np.ndarray:
        """The index as a faiss ``IndexBinaryIVF`` blob (as maps of format version 2
        stored it; ``load_index`` reads it back)."""
        ivf = self._faiss_ivf()
        ivf.nprobe = self.nprobe
        return np.asarray(faiss.serialize_index_binary(ivf), np.uint8)

    def _faiss_ivf(self) -> Any:
        """faiss' ``IndexBinaryIVF`` over the same centroids and lists, the codes copied
        into it (checked first), made once: the list scan where the compiled kernel is
        not used, and the blob of format version 2."""
        if self._faiss is None:
            c = self._centroids
            quantizer, keep = _quantizer(c["centroids"], c["top_centroids"], c["top_assign"],
                                         self.nprobe_top or 1)
            ivf = faiss.IndexBinaryIVF(quantizer, DESCRIPTOR_BITS, len(self._offsets) - 1)
            ivf.is_trained = True
            codes, rows = self._layout()
            for a in (codes, rows):
                check = getattr(a, "check_ranges", None)
                if check is not None and self.ntotal:
                    check(np.array([0]), np.array([self.ntotal]))
            codes = np.ascontiguousarray(_raw(codes))
            ids = np.ascontiguousarray(_raw(rows), np.int64)
            assign = np.repeat(np.arange(len(self._offsets) - 1, dtype=np.int64),
                               np.diff(self._offsets))
            if len(ids):
                ivf.add_core(len(ids), faiss.swig_ptr(codes), faiss.swig_ptr(ids),
                             faiss.swig_ptr(assign))
            self._faiss = (ivf, (quantizer, keep))
        return self._faiss[0]

    @classmethod
    def build(cls, descriptors: np.ndarray, rows: np.ndarray | None,
              params: dict[str, Any]) -> IVFIndex:
        """Train on a sample of ``points_per_centroid`` x nlist descriptors, then assign
        the descriptors to lists ``_ADD_CHUNK`` at a time (only the chunk and the list
        numbers, 4 bytes each, are in memory)."""
        n_rows = len(descriptors)
        n = n_rows if rows is None else len(rows)
        seed = int(params["seed"])
        nlist = int(params["nlist"] or auto_nlist(n))
        nlist = max(1, min(nlist, max(1, n)))
        ntop = params["ntop"]
        ntop = auto_ntop(nlist) if ntop is None else int(ntop)
        if ntop < 0:
            raise ValueError("ntop must be >= 0")
        if ntop >= nlist:
            ntop = 0
        nprobe, nprobe_top = int(params["nprobe"]), int(params["nprobe_top"])
        nprobe_add = int(params["nprobe_add"])
        ppc, niter = int(params["points_per_centroid"]), int(params["niter"])
        if min(nprobe, nprobe_top, nprobe_add, ppc, niter) < 1:
            raise ValueError("nprobe, nprobe_top, nprobe_add, points_per_centroid and niter "
                             "must be >= 1")

        def take(sel: np.ndarray | slice) -> np.ndarray:
            return np.ascontiguousarray(descriptors[sel if rows is None else rows[sel]])

        rng = np.random.default_rng(seed)
        n_train = min(n, ppc * nlist)
        sample = take(slice(0, n) if n_train == n
                      else np.sort(rng.choice(n, n_train, replace=False)))
        if ntop:
            top, fine = _hier_kmeans(sample, ntop, nlist, niter, seed)
            _, fine_top = _flat(top).search(fine, 1)
            fine_top = np.ascontiguousarray(fine_top[:, 0], np.int64)
        else:
            fine = binary_kmeans(sample, nlist, niter, seed)
            top, fine_top = np.zeros((0, DESCRIPTOR_BYTES), np.uint8), np.zeros(0, np.int64)
        del sample
        quantizer, keep = _quantizer(fine, top, fine_top, nprobe_add)  # assignment: nprobe_add
        assign = np.empty(n, np.int32)
        for lo in range(0, n, _ADD_CHUNK):
            _, a = quantizer.search(take(slice(lo, min(n, lo + _ADD_CHUNK))), 1)
            assign[lo:lo + _ADD_CHUNK] = a[:, 0]
        if ntop:
            quantizer.nprobe = nprobe_top
        counts = np.bincount(assign[assign >= 0], minlength=nlist).astype(np.int64)
        order = np.argsort(assign, kind="stable")
        order = order[n - int(counts.sum()):]  # (faiss skips a descriptor without a list)
        code_rows = order if rows is None else np.asarray(rows, np.int64)[order]
        del assign, order
        out = {**params, "nlist": nlist, "ntop": ntop, "nprobe": nprobe,
               "nprobe_top": nprobe_top, "nprobe_add": nprobe_add,
               "points_per_centroid": ppc, "niter": niter,
               "seed": seed, "n_rows": n_rows, "ntotal": int(counts.sum())}
        index = cls(quantizer, keep, out, np.concatenate([[0], np.cumsum(counts)]),
                    code_rows, descriptors=descriptors)
        index._centroids = {"centroids": fine, "top_centroids": top, "top_assign": fine_top}
        return index

    @classmethod
    def from_arrays(cls, params: dict[str, Any], arrays: dict[str, Any]) -> IVFIndex:
        """The index of a map of format version 3: ``arrays`` as ``arrays()`` gives them,
        with ``codes`` (N, 32) uint8 (the map's) in place of gathering them."""
        try:
            fine = np.asarray(arrays["centroids"], np.uint8)
            top = np.asarray(arrays["top_centroids"], np.uint8)
            fine_top = np.asarray(arrays["top_assign"], np.int64)
            offsets = np.asarray(arrays["list_offsets"], np.int64)
            codes, code_rows = arrays["codes"], arrays["code_rows"]
        except KeyError as exc:
            raise _damaged(f"no {exc.args[0]} array") from None
        nlist = len(fine)
        if (fine.ndim != 2 or fine.shape[1] != DESCRIPTOR_BYTES or nlist < 1
                or offsets.shape != (nlist + 1,) or offsets[0] != 0
                or np.any(np.diff(offsets) < 0)):
            raise _damaged(f"{nlist} centroids do not fit {len(offsets)} list offsets")
        if top.ndim != 2 or (len(top) and (top.shape[1] != DESCRIPTOR_BYTES
                                           or fine_top.shape != (nlist,)
                                           or fine_top.min() < 0
                                           or fine_top.max() >= len(top))):
            raise _damaged("the top-level quantizer does not fit the centroids")
        n = int(offsets[-1])
        if tuple(codes.shape) != (n, DESCRIPTOR_BYTES) or tuple(code_rows.shape) != (n,):
            raise _damaged(f"{n} indexed descriptors, {codes.shape[0]} codes and "
                           f"{code_rows.shape[0]} rows stored")
        p = {**_IVF_DEFAULTS, **params, "nlist": nlist, "ntop": len(top), "ntotal": n}
        quantizer, keep = _quantizer(fine, top, fine_top,
                                     int(p.get("nprobe_top") or _IVF_DEFAULTS["nprobe_top"]))
        index = cls(quantizer, keep, p, offsets, code_rows, codes=codes)
        index._centroids = {"centroids": fine, "top_centroids": top, "top_assign": fine_top}
        return index



def build_index(kind: str, descriptors: np.ndarray, *, rows: np.ndarray | None = None,
                feature_offsets: np.ndarray | None = None, response: np.ndarray | None = None,
                **params: Any) -> DescriptorIndex:
    """Build a retrieval index of ``kind`` over ``descriptors`` (N, 32) uint8.

    ivf params: see the module docstring. ``per_frame=n`` (ivf) indexes the n
    strongest keypoints per frame and needs ``feature_offsets`` (F+1,) and
    ``response`` (N,) (``keypoints[:, 5]``); ``rows=`` indexes an explicit subset
    of rows instead. Search results are always original feature rows.
    """
    kind = _check_kind(kind)
    desc = _as_descriptors(descriptors, "descriptors")
    if kind == "flat":
        if params or rows is not None:
            raise ValueError("the flat index takes no parameters and indexes every row")
        return FlatIndex.build(desc)
    unknown = set(params) - set(_IVF_DEFAULTS)
    if unknown:
        raise ValueError(f"unknown ivf parameter(s) {', '.join(sorted(unknown))}; valid: "
                         f"{', '.join(_IVF_DEFAULTS)}")
    p = {**_IVF_DEFAULTS, **params}
    if p["per_frame"] is not None:
        if rows is not None:
            raise ValueError("give per_frame or rows, not both")
        if feature_offsets is None or response is None:
            raise ValueError("per_frame needs feature_offsets and response")
        p["per_frame"] = int(p["per_frame"])
        if int(np.asarray(feature_offsets)[-1]) != len(desc):
            raise ValueError("feature_offsets do not match the descriptors")
        rows = strongest_per_frame(feature_offsets, response, p["per_frame"])
    elif rows is not None:
        rows = np.asarray(rows, np.int64).ravel()
        if len(rows) and (rows.min() < 0 or rows.max() >= len(desc)):
            raise ValueError("rows must lie in [0, N)")
        p["per_frame"] = None
        p["subset"] = "rows"
    return IVFIndex.build(desc, rows, p)


def store_index(data: Any, index: DescriptorIndex) -> None:
    """Put ``index`` into a ``reloc.mapfile.mapdb.MapData`` to be written: an ivf index as its
    layout (``index_arrays``), any other as its blob."""
    data.index_kind, data.index_params = index.kind, dict(index.params)
    if isinstance(index, IVFIndex):
        data.index_arrays, data.index_blob = index.arrays(), None
    else:
        data.index_arrays, data.index_blob = None, index.serialize()


def load_map_index(data: Any) -> DescriptorIndex | None:
    """The stored index of a ``reloc.mapfile.mapdb.MapData`` (None when it has none)."""
    if not data.index_kind or (data.index_blob is None and data.index_arrays is None):
        return None
    return load_index(data.index_kind, data.index_blob, data.index_params,
                      descriptors=data.features.descriptors, arrays=data.index_arrays)


def _damaged(detail: str) -> MapError:
    return MapError(f"retrieval index in the map is damaged ({detail})",
                    hint="rebuild the map with reloc build-map, or query with exact retrieval")


def _read_blob(arr: np.ndarray) -> Any:
    """faiss index from a byte array, read in place (``faiss.deserialize_index_binary``
    first copies the whole blob into a C++ vector: 3.8 GB more at 10^8 descriptors)."""
    pos = 0

    def read(n: int) -> bytes:
        nonlocal pos
        chunk = arr[pos:pos + n].tobytes()
        pos += len(chunk)
        return chunk

    return faiss.read_index_binary(faiss.PyCallbackIOReader(read))


def _check_fits(ntotal: int, params: dict[str, Any], descriptors: Any) -> None:
    """Raise MapError unless an index of ``ntotal`` descriptors fits the map's
    ``descriptors`` (only their number is used) and its ``params``."""
    if "ntotal" in params and int(params["ntotal"]) != ntotal:
        raise _damaged(f"{ntotal} descriptors indexed, params say {params['ntotal']}")
    if descriptors is not None:
        n = len(descriptors)
        n_rows = int(params.get("n_rows", n))
        full = params.get("per_frame") is None and "subset" not in params
        if n_rows != n or (full and ntotal != n) or ntotal > n:
            raise MapError(f"retrieval index does not match the map ({ntotal} indexed "
                           f"descriptors, {n} in the map)",
                           hint="rebuild the map with reloc build-map")


def load_index(kind: str, blob: np.ndarray | bytes | None, params: dict[str, Any] | None,
               descriptors: np.ndarray | None = None,
               arrays: dict[str, Any] | None = None) -> DescriptorIndex:
    """An index back from ``serialize()`` output (a faiss blob) and its ``params``, or,
    for ``ivf`` with ``arrays`` (a map of format version 3), from its stored layout
    (``IVFIndex.from_arrays``; the blob is ignored).

    ``flat`` (or its old name ``exact``) is rebuilt from ``descriptors`` (the map's;
    the blob is ignored).
    For ``ivf``, ``descriptors`` (optional) check that the index belongs to this
    map. A blob that does not deserialize, or does not fit, raises ``MapError``;
    an unknown kind ``ValueError``.
    """
    kind = _check_kind(kind)
    params = dict(params or {})
    if kind == "flat":
        if descriptors is None:
            raise ValueError("a flat index is rebuilt from the map's descriptors; pass them")
        return FlatIndex.build(_as_descriptors(descriptors, "descriptors"))
    if arrays is not None:
        index = IVFIndex.from_arrays(params, arrays)
        _check_fits(index.ntotal, params, descriptors)
        return index
    try:
        arr = np.frombuffer(blob, np.uint8) if isinstance(blob, bytes | bytearray) else \
            np.ascontiguousarray(np.asarray([] if blob is None else blob, np.uint8).ravel())
    except (TypeError, ValueError) as exc:
        raise _damaged(f"not a byte array: {exc}") from None
    if arr.size == 0:
        raise _damaged("empty blob")
    try:
        idx = _read_blob(arr)
    except Exception as exc:  # faiss raises RuntimeError; absurd sizes may raise MemoryError
        first = str(exc).strip().splitlines()
        raise _damaged(f"cannot deserialize: {first[0] if first else type(exc).__name__}"
                       ) from None
    if not isinstance(idx, faiss.IndexBinaryIVF) or idx.d != DESCRIPTOR_BITS:
        raise _damaged(f"holds a {type(idx).__name__} of {idx.d} bits, expected an "
                       f"IndexBinaryIVF of {DESCRIPTOR_BITS} bits")
    _check_fits(int(idx.ntotal), params, descriptors)
    inner = faiss.downcast_IndexBinary(idx.quantizer)
    ntop = int(inner.nlist) if isinstance(inner, faiss.IndexBinaryIVF) else 0
    flat = faiss.downcast_IndexBinary(inner.quantizer) if ntop else inner
    if isinstance(flat, faiss.IndexBinaryFlat):  # not serialized: set it again
        flat.query_batch_size = _QUERY_BATCH
    out = _FaissIVF(idx, {**_IVF_DEFAULTS, **params, "nlist": int(idx.nlist), "ntop": ntop,
                          "ntotal": int(idx.ntotal)})
    out.nprobe = int(out.params.get("nprobe") or _IVF_DEFAULTS["nprobe"])
    if ntop:
        out.nprobe_top = int(out.params.get("nprobe_top") or _IVF_DEFAULTS["nprobe_top"])
    return out


# --------------------------------------------------------------------------- votes


def frame_votes(dist: np.ndarray, rows: np.ndarray, feature_frame: np.ndarray | None,
                n_frames: int, ratio: float = 0.8, max_distance: int = 64, *,
                feature_offsets: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame ratio test over k-NN lists and the votes it gives each map frame.

    dist, rows: (M, k) from ``DescriptorIndex.search`` (sorted by distance per
    row; rows -1 are ignored). feature_frame: (N,) map frame of every feature
    row; or None and ``feature_offsets`` (F+1,) (frame f owns rows
    offsets[f]:offsets[f+1]), which finds the frames of the neighbours only, by
    binary search, instead of holding 8 bytes per map feature. For each query
    descriptor i the neighbours are grouped by map frame; in each frame its best
    neighbour (distance d1) *passes* if ``d1 <= max_distance`` and ``d1 < ratio * d2``, where d2 is

    * the second-best neighbour of i in the same frame, when the k-list holds one;
    * otherwise the largest distance in i's list (the k-th when the list is
      full). With exact search that is a lower bound of the frame's true second
      best (which is not among the k), so the test is then stricter than the
      exact per-frame test -- never looser. With approximate search (ivf) the
      list may have missed closer descriptors, so the rule only approximately
      keeps that guarantee. A larger k brings the rule closer to the exact
      per-frame ratio test.

    A query descriptor votes at most once per frame but may vote for several
    frames (the same 3D point is seen by many frames, which is why the ratio
    test is per frame and not over the whole map).

    Returns ``votes`` (n_frames,) int64 -- passing query descriptors per frame --
    and ``matches`` (P, 3) int64 rows ``(frame, query_idx, map_row)`` sorted by
    frame, then query_idx. The matches of frame f are
    ``matches[np.searchsorted(matches[:, 0], f):np.searchsorted(matches[:, 0], f, 'right')]``;
    ``top_frames`` ranks the frames.
    """
    dist = np.asarray(dist)
    rows = np.asarray(rows)
    if dist.shape != rows.shape or dist.ndim != 2:
        raise ValueError(f"dist and rows must be (M, k) arrays of one shape, got {dist.shape} "
                         f"and {rows.shape}")
    m, k = rows.shape
    if m == 0 or k == 0:
        return np.zeros(n_frames, np.int64), np.zeros((0, 3), np.int64)
    valid = rows >= 0
    if not valid.any():
        return np.zeros(n_frames, np.int64), np.zeros((0, 3), np.int64)
    if feature_offsets is not None:
        offsets = np.asarray(feature_offsets, np.int64)
        if rows.max() >= offsets[-1]:
            raise ValueError("rows point past feature_offsets")
        frame = np.searchsorted(offsets, np.maximum(rows, 0), side="right") - 1
    else:
        if feature_frame is None:
            raise ValueError("give feature_frame or feature_offsets")
        feature_frame = np.asarray(feature_frame)
        if rows.max() >= len(feature_frame):
            raise ValueError("rows point past feature_frame")
        frame = feature_frame[rows].astype(np.int64)  # (rows -1 read the last entry: masked)
    if frame.max() >= n_frames or frame.min() < 0:
        raise ValueError("feature_frame holds frames outside [0, n_frames)")
    frame[~valid] = n_frames  # sorts last, never votes
    # Sort each list by (frame, distance, position) with one packed int64 key;
    # lists arrive sorted by distance, so a frame's best neighbour comes first.
    sk = max(1, (k - 1).bit_length())
    sd = 10
    dcl = np.minimum(np.asarray(dist, np.int64), (1 << sd) - 1)
    key = np.sort((frame << (sd + sk)) | (dcl << sk) | np.arange(k), axis=1)
    sframe = key >> (sd + sk)
    sdist = (key >> sk) & ((1 << sd) - 1)
    nvalid = np.count_nonzero(valid, axis=1)
    largest = dcl[np.arange(m), np.maximum(nvalid - 1, 0)]
    same_next = sframe[:, 1:] == sframe[:, :-1]
    d2 = np.empty((m, k), np.int64)
    d2[:, -1] = largest
    np.copyto(d2[:, :-1], np.where(same_next, sdist[:, 1:], largest[:, None]))
    ok = (sdist <= max_distance) & (sdist < ratio * d2) & (sframe < n_frames)
    ok[:, 1:] &= ~same_next  # only a frame's best neighbour may vote
    flat = np.flatnonzero(ok)  # row-major: ascending query index
    f = sframe.ravel()[flat]
    sf = max(1, (m * k).bit_length())
    if int(n_frames).bit_length() + sf <= 62:  # sort by (frame, query) via one key
        key2 = np.sort((f << sf) | flat)
        f, flat = key2 >> sf, key2 & ((1 << sf) - 1)
    else:  # pragma: no cover - astronomically many frames x queries
        order = np.argsort(f, kind="stable")
        f, flat = f[order], flat[order]
    qi = flat // k
    pos = key.ravel()[flat] & ((1 << sk) - 1)
    matches = np.empty((len(f), 3), np.int64)
    matches[:, 0] = f
    matches[:, 1] = qi
    matches[:, 2] = rows.ravel()[qi * k + pos]
    votes = np.bincount(f, minlength=n_frames).astype(np.int64)
    return votes, matches


def frame_vote_counts(dist: np.ndarray, rows: np.ndarray, n_frames: int, ratio: float = 0.8,
                      max_distance: int = 64, *, feature_offsets: np.ndarray) -> np.ndarray:
    """``frame_votes``' votes alone (n_frames,) int64, compiled when ``reloc.core.kernels`` is
    enabled (the same counts; without its match list or the GIL)."""
    from reloc.core import kernels

    dist, rows = np.asarray(dist), np.asarray(rows)
    offsets = np.asarray(feature_offsets, np.int64)
    if (not kernels.enabled() or dist.shape != rows.shape or dist.ndim != 2
            or rows.size == 0 or rows.max() >= offsets[-1]):
        return frame_votes(dist, rows, None, n_frames, ratio, max_distance,
                           feature_offsets=offsets)[0]  # (and its errors)
    return kernels.frame_votes(dist, rows, offsets, n_frames, ratio, max_distance)


def top_frames(votes: np.ndarray, top_k: int, min_votes: int = 1) -> np.ndarray:
    """The ``top_k`` frames with most votes (ties: lower frame first), at least ``min_votes``."""
    votes = np.asarray(votes)
    order = np.lexsort((np.arange(len(votes)), -votes))[:max(0, int(top_k))]
    return order[votes[order] >= min_votes]


FAISS_THREADS_ENV = "RELOC_FAISS_THREADS"


def default_threads() -> int:
    """reloc's faiss thread count: ``$RELOC_FAISS_THREADS`` if set (0 = all usable
    cores). Otherwise all cores when OpenMP waits passively (``OMP_WAIT_POLICY=PASSIVE``
    in the environment, see ``reloc.core.process.configure_process``), else one thread:
    with spinning waits on a 2-core machine under any other load, a 2-thread search of
    one query image was measured at 0.78 s against 0.01 s with one thread. With passive
    waits, 2 threads cut the retrieval of a 1000-frame map from 9.7 to 5.9 ms. Read when
    a map's index is built or loaded (``Retriever`` keeps it), never at import time.
    """
    passive = os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE"
    value = os.environ.get(FAISS_THREADS_ENV, "0" if passive else "1")
    try:
        n = int(value)
    except ValueError:
        n = 1
    return usable_cores() if n <= 0 else n


def use_default_threads() -> int:
    """Set ``default_threads()`` for the calling thread (OpenMP keeps the count per
    thread) and return it."""
    return set_num_threads(default_threads())


@contextlib.contextmanager
def threads_here(n: int) -> Iterator[None]:
    """faiss uses ``n`` threads in the calling thread while inside, as it did after."""
    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(max(1, int(n)))
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)
