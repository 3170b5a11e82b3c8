"""Each hand-written piece of reloc against the library that does the same job, on real frames.

Maps: fr1_xyz and fr3_teddy (../shared), every 5th frame held out (``reloc.build_map``,
cached in ``--workdir``); queries: the held-out frames. Inputs of the radius search, PnP
and pose refinement are captured by wrapping them while real fr1 queries are localized.
Pieces: (1) the format-3 list scan (numba ``ivf_scan``; without numba what reloc ships) vs
faiss ``IndexBinaryIVF`` over the same lists, and faiss without a copy; (2) ``_BandTable.pairs``
vs ``cKDTree`` (``query_ball_point``, ``sparse_distance_matrix``); (3) ``solve_pnp`` /
``refine_pose`` (numba and numpy where the kernel exists) vs OpenCV (``solvePnPRansac`` +
``solvePnPRefineLM``) and PoseLib; (4) quaternion/matrix conversions vs scipy ``Rotation``;
(5) the "mul64-v1" block checksum vs xxhash and crc32c; (6) end to end: the default, one
piece swapped for its library at a time, and without numba (with and without the
libraries), taking turns in blocks of queries in one process, per stage; plus one-shot
processes (``reloc query``, the API, a bare open). Each identity check is shown failing on
a planted difference.

    python -m benchmarks.bench_libraries [--workdir benchmarks/.cache] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import itertools
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import (
    RESULTS_DIR,
    configure_process,
    median,
    percentile,
    print_table,
    shared_data_dir,
    write_json,
)

CACHE = Path(__file__).resolve().parent / ".cache"
SEQUENCES = {"fr1_xyz": "tum/rgbd_dataset_freiburg1_xyz",
             "fr3_teddy": "tum/rgbd_dataset_freiburg3_teddy"}
HOLDOUT_EVERY = 5
STAGES = ("extract", "retrieve", "match", "verify", "pose")
BLOCK = 5  # queries in a row per variant in the end-to-end runs


# ------------------------------------------------------------------------------ helpers


@contextlib.contextmanager
def patched(obj: Any, name: str, value: Any) -> Iterator[None]:
    """``obj.name`` replaced by ``value`` while inside."""
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


@contextlib.contextmanager
def kernels_mode(mode: str | None) -> Iterator[None]:
    """The compiled kernels off (``mode`` "numpy") or as the process has them (None) while
    inside: through ``kernels.use`` where the library reads the setting once per process,
    and ``$RELOC_KERNELS`` for code that reads it at each call."""
    from reloc.core import kernels

    env = kernels.KERNELS_ENV
    use = getattr(kernels, "use", None)
    setting = getattr(kernels, "_SETTING", [None])
    old_env, old_use = os.environ.get(env), setting[0]
    if mode is not None:
        os.environ[env] = mode
        if use is not None:
            use(mode != "numpy")
    try:
        yield
    finally:
        if old_env is None:
            os.environ.pop(env, None)
        else:
            os.environ[env] = old_env
        if use is not None:
            use(old_use)


@contextlib.contextmanager
def omp_threads(n: int) -> Iterator[None]:
    """faiss' OpenMP thread count in the calling thread while inside."""
    import faiss

    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(int(n))
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)


def _ms(values: list[float]) -> float:
    return round(median(values) * 1e3, 4) if values else float("nan")


def _timed(fn: Callable[..., Any], *args: Any) -> tuple[float, Any]:
    """(seconds, result) of ``fn(*args)``."""
    t = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - t, out


def ensure_map(name: str, workdir: Path) -> Path:
    """The map of ``name`` (``SEQUENCES``), every ``HOLDOUT_EVERY``-th frame held out,
    built once into ``workdir`` (the name says the code that matters for its contents)."""
    import reloc
    from reloc.build.builder import default_jobs
    from reloc.features.orb import OrbConfig
    from reloc.mapfile.mapdb import FORMAT_VERSION
    from reloc.retrieval.index import DEFAULT_INDEX

    orb = OrbConfig()
    tag = hashlib.sha1(json.dumps(orb.to_dict(), sort_keys=True).encode()).hexdigest()[:8]
    path = workdir / (f"libs-{name}-h{HOLDOUT_EVERY}-{DEFAULT_INDEX}-{orb.name}-{tag}"
                      f"-v{FORMAT_VERSION}.h5")
    if not path.is_file():
        t = time.perf_counter()
        rep = reloc.build_map(shared_data_dir() / SEQUENCES[name], path,
                              holdout_every=HOLDOUT_EVERY, jobs=default_jobs())
        print(f"built {name}: {rep.n_mapped} frames in {time.perf_counter() - t:.0f} s")
    return path


def load_queries(data: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """(image, ground-truth t_world_cam) of every held-out frame of the map."""
    from reloc.io.images import read_gray

    seq = Path(data.sequence_dir)
    return [(read_gray(seq / data.heldout.rgb[i]),
             np.asarray(data.heldout.t_world_cam[i], np.float64))
            for i in range(len(data.heldout))]


def pose_diff(R_a: np.ndarray, t_a: np.ndarray, R_b: np.ndarray, t_b: np.ndarray
              ) -> tuple[float, float]:
    """(camera-centre distance m, rotation angle deg) between two cam_from_world poses."""
    from reloc.core.geometry import rotation_error_deg

    c_a, c_b = -R_a.T @ t_a, -R_b.T @ t_b
    return float(np.linalg.norm(c_a - c_b)), rotation_error_deg(R_a, R_b)


# ----------------------------------------------------------------- 1. the list scan


MISSING = 257


def sort_knn(D: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """k-NN lists sorted by (distance, row) as reloc's scan keeps them; missing (-1) last."""
    d = np.where(ids < 0, MISSING, D).astype(np.int64)
    r = np.where(ids < 0, (1 << 40) - 1, ids).astype(np.int64)
    key = np.sort((d << 40) | r, axis=1)
    d2, r2 = (key >> 40).astype(np.int32), key & ((1 << 40) - 1)
    r2[d2 == MISSING] = -1
    return d2, r2


def faiss_ivf_of(index: Any) -> tuple[Any, float]:
    """faiss ``IndexBinaryIVF`` owning a copy of ``index``'s lists (same centroids, same
    assignment, the feature rows as ids, same nprobe), and the seconds the copy took (what
    opening a map would cost if faiss owned the lists)."""
    import faiss

    from reloc.retrieval import index as ix

    c = index._centroids
    codes, rows = index._layout()
    codes = np.ascontiguousarray(ix._raw(codes), np.uint8)
    ids = np.ascontiguousarray(ix._raw(rows), np.int64)
    offsets = np.asarray(index._offsets, np.int64)
    nlist = len(offsets) - 1
    t = time.perf_counter()
    quantizer, keep = ix._quantizer(c["centroids"], c["top_centroids"], c["top_assign"],
                                    index.nprobe_top or 1)
    ivf = faiss.IndexBinaryIVF(quantizer, 256, nlist)
    ivf.is_trained = True
    assign = np.repeat(np.arange(nlist, dtype=np.int64), np.diff(offsets))
    ivf.add_core(len(ids), faiss.swig_ptr(codes), faiss.swig_ptr(ids), faiss.swig_ptr(assign))
    ivf.nprobe = min(index.nprobe, nlist)
    seconds = time.perf_counter() - t
    ivf.reloc_keep = (quantizer, keep)  # faiss points at them without owning them
    return ivf, seconds


FAISS_IVF: dict[int, Any] = {}  # id(IVFIndex) -> its faiss twin (``faiss_search``)


def faiss_search(self: Any, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Drop-in for ``IVFIndex._search``: faiss scans its copy of the same lists."""
    return sort_knn(*FAISS_IVF[id(self)].search(q, k))


def compare_knn(D_ref: np.ndarray, I_ref: np.ndarray, D: np.ndarray, rows: np.ndarray
                ) -> dict[str, int]:
    """Per descriptor: identical lists; the same distances with other rows only at the
    k-th distance (ties); or different."""
    same_d = (D_ref == D).all(axis=1)
    same_r = (I_ref == rows).all(axis=1)
    ties = same_d & ~same_r & np.all((I_ref == rows) | (D_ref == D_ref[:, -1:]), axis=1)
    ident = same_d & same_r
    return {"descriptors": len(D), "identical": int(ident.sum()),
            "ties_at_kth_only": int(ties.sum()), "different": int((~ident & ~ties).sum())}


def knn_per_list(q: np.ndarray, lists: np.ndarray, codes: np.ndarray, rows: np.ndarray,
                 offsets: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The list scan on faiss without a copy: ``faiss.knn_hamming`` of the queries probing
    each list against that list's codes in place (one call per probed list), merged per
    query by (distance, row)."""
    import faiss

    m, p = lists.shape
    flat = lists.ravel()
    order = np.argsort(flat, kind="stable")
    fl, qo, slot = flat[order], np.repeat(np.arange(m), p)[order], np.tile(np.arange(p), m)[order]
    cut = np.flatnonzero(np.diff(fl)) + 1
    D = np.full((m, p * k), MISSING, np.int64)
    R = np.full((m, p * k), -1, np.int64)
    for a, b in zip(np.concatenate([[0], cut]), np.concatenate([cut, [len(fl)]]), strict=True):
        lo, hi = (int(offsets[fl[a]]), int(offsets[fl[a] + 1])) if fl[a] >= 0 else (0, 0)
        if hi == lo:
            continue
        dd, ii = faiss.knn_hamming(q[qo[a:b]], codes[lo:hi], int(min(k, hi - lo)))
        cols = slot[a:b, None] * k + np.arange(dd.shape[1])
        D[qo[a:b, None], cols] = dd
        R[qo[a:b, None], cols] = np.asarray(rows[lo:hi])[ii]
    d2, r2 = sort_knn(D, R)
    return d2[:, :k], r2[:, :k]


def bench_list_scan(localizer: Any, queries: list, knn: int, rounds: int, n_numpy: int
                    ) -> dict[str, Any]:
    from reloc.core import kernels
    from reloc.retrieval import index as ix

    index = localizer.retriever._index
    ivf, copy_s = faiss_ivf_of(index)
    nprobe = index.nprobe
    descs = [np.ascontiguousarray(localizer.extract(img).descriptors) for img, _ in queries]
    codes, rows = index._layout()
    codes, rows = ix._raw(codes), ix._raw(rows)
    cw = codes.view(np.uint64)
    offsets = index._offsets

    def lists_of(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        with omp_threads(1):
            _, lists = index._index.search(q, nprobe)
        lists = np.asarray(lists, np.int64)
        li = np.where(lists >= 0, lists, 0)
        return (lists, np.where(lists >= 0, offsets[li], 0),
                np.where(lists >= 0, offsets[li + 1], 0))

    pre = [lists_of(q) for q in descs]

    def our_search(q: np.ndarray, threads: int, mode: str | None = None) -> Any:
        with kernels_mode(mode), omp_threads(threads):
            return index.search(q, knn)

    def faiss_full(q: np.ndarray, threads: int) -> Any:
        with omp_threads(threads):
            return ivf.search(q, knn)

    def scan_numba(i: int, threads: int) -> Any:
        q, (_, s, e) = descs[i], pre[i]
        qw = q.view(np.uint64)
        if threads == 1:
            return kernels.ivf_scan(qw, cw, rows, s, e, knn)
        cuts = np.linspace(0, len(q), threads + 1).astype(int)
        parts = list(ix._scan_pool().map(
            lambda ab: kernels.ivf_scan(qw[ab[0]:ab[1]], cw, rows, s[ab[0]:ab[1]],
                                        e[ab[0]:ab[1]], knn),
            zip(cuts[:-1], cuts[1:], strict=True)))
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    no_numba = "faiss copy of the lists"

    def scan_faiss(i: int, threads: int) -> Any:
        with omp_threads(threads):
            return ivf.search_preassigned(descs[i], knn, pre[i][0], None)

    def quantizer(i: int) -> Any:
        return lists_of(descs[i])

    def zero_copy(q: np.ndarray) -> Any:
        with omp_threads(1):
            _, lists = index._index.search(q, nprobe)
            return knn_per_list(q, np.asarray(lists, np.int64), codes, rows, offsets, knn)

    methods: dict[str, tuple[Callable[[int], Any], bool]] = {
        "search: reloc numba, 1 thread": (lambda i: our_search(descs[i], 1), False),
        "search: reloc numba, 2 threads": (lambda i: our_search(descs[i], 2), False),
        f"search: reloc without numba ({no_numba}), 1 thread": (
            lambda i: our_search(descs[i], 1, "numpy"), False),
        "search: faiss IndexBinaryIVF, 1 thread": (lambda i: faiss_full(descs[i], 1), False),
        "search: faiss IndexBinaryIVF, 2 threads": (lambda i: faiss_full(descs[i], 2), False),
        "search: faiss knn_hamming per probed list (no copy), 1 thread": (
            lambda i: zero_copy(descs[i]), False),
        "scan only: reloc numba ivf_scan, 1 thread": (lambda i: scan_numba(i, 1), False),
        "scan only: reloc numba ivf_scan, 2 threads": (lambda i: scan_numba(i, 2), False),
        "scan only: faiss search_preassigned, 1 thread": (lambda i: scan_faiss(i, 1), False),
        "scan only: faiss search_preassigned, 2 threads": (lambda i: scan_faiss(i, 2), False),
        "centroid search (both), 1 thread": (quantizer, False)}
    times: dict[str, list[float]] = {k: [] for k in methods}
    for fn, _ in methods.values():  # warm-up (numba load, caches)
        fn(0)
    for _ in range(rounds):
        for i in range(len(descs)):
            for name, (fn, slow) in methods.items():
                if slow and i >= n_numpy:
                    continue
                times[name].append(_timed(fn, i)[0])

    # identity: every query descriptor's k-NN list, against the numba scan
    acc = {k: {"descriptors": 0, "identical": 0, "ties_at_kth_only": 0, "different": 0}
           for k in (f"reloc without numba ({no_numba})", "faiss search",
                     "faiss search_preassigned", "faiss knn_hamming per list (no copy)",
                     "planted: faiss with nprobe - 1")}
    for i, q in enumerate(descs):
        D0, I0 = our_search(q, 1)
        outs = {"faiss search": sort_knn(*faiss_full(q, 1)),
                "faiss search_preassigned": sort_knn(*scan_faiss(i, 1)),
                "faiss knn_hamming per list (no copy)": zero_copy(q)}
        outs[f"reloc without numba ({no_numba})"] = our_search(q, 1, "numpy")
        ivf.nprobe = max(1, nprobe - 1)
        outs["planted: faiss with nprobe - 1"] = sort_knn(*faiss_full(q, 1))
        ivf.nprobe = min(nprobe, len(offsets) - 1)
        for name, (D, rows_) in outs.items():
            for key, v in compare_knn(D0, I0, np.asarray(D), np.asarray(rows_)).items():
                acc[name][key] += v
    n_desc = int(np.mean([len(d) for d in descs]))
    nd = index.ntotal
    return {
        "map_descriptors": nd, "nlist": len(offsets) - 1, "nprobe": nprobe, "k": knn,
        "queries": len(descs), "numpy_queries": min(n_numpy, len(descs)),
        "descriptors_per_query": n_desc, "ms_per_query": {k: _ms(v) for k, v in times.items()},
        "identity_vs_numba": acc,
        "faiss_owning_lists": {
            "copy_s": round(copy_s, 4), "bytes": nd * 40,
            "s_per_1e8_descriptors_extrapolated": round(copy_s / nd * 1e8, 2),
            "note": "faiss keeps its own ArrayInvertedLists (32 B code + 8 B id per "
                    "descriptor); faiss 1.16's Python API has no zero-copy view "
                    "(MaybeOwnedVector.create_view / a Python InvertedLists subclass "
                    "are not exposed), so scanning the map's memory-mapped lists in place "
                    "needs a C++ InvertedLists"},
    }


# ------------------------------------------------------------ capture on real queries


class Capture:
    """Inputs of the radius search, PnP and pose refinement seen while localizing."""

    def __init__(self) -> None:
        self.pairs: list[dict[str, Any]] = []
        self.pnp: list[dict[str, Any]] = []
        self.refine: list[dict[str, Any]] = []
        self.query, self.gt = -1, None


@contextlib.contextmanager
def capturing(cap: Capture) -> Iterator[None]:
    from reloc.localization import localize as loc_mod
    from reloc.localization import localmap

    pairs0, pnp0, refine0 = localmap._BandTable.pairs, loc_mod.solve_pnp, localmap.refine_pose

    def pairs(table: Any, points: np.ndarray, radius: np.ndarray) -> Any:
        cap.pairs.append({"query": cap.query, "table": table, "points": np.array(points),
                          "radius": np.array(radius)})
        return pairs0(table, points, radius)

    def pnp(points_world: Any, points_px: Any, K: np.ndarray, **kw: Any) -> Any:
        cap.pnp.append({"query": cap.query, "gt": cap.gt, "K": np.array(K), "kw": kw,
                        "X": np.array(points_world, np.float64),
                        "uv": np.array(points_px, np.float64)})
        return pnp0(points_world, points_px, K, **kw)

    def refine(points_world: Any, points_px: Any, K: np.ndarray, R: np.ndarray,
               t: np.ndarray, **kw: Any) -> Any:
        cap.refine.append({"query": cap.query, "gt": cap.gt, "K": np.array(K),
                           "X": np.array(points_world, np.float64),
                           "uv": np.array(points_px, np.float64), "R": np.array(R),
                           "t": np.array(t), "kw": {k: np.array(v) if isinstance(v, np.ndarray)
                                                    else v for k, v in kw.items()}})
        return refine0(points_world, points_px, K, R, t, **kw)

    with (patched(localmap._BandTable, "pairs", pairs), patched(loc_mod, "solve_pnp", pnp),
          patched(localmap, "refine_pose", refine)):
        yield


def capture_inputs(localizer: Any, queries: list) -> Capture:
    """Localize the queries with the numpy twins (so that the radius search runs as its
    own function) while the wrappers record the inputs."""
    from reloc.localization.localize import QueryInput

    cap = Capture()
    with capturing(cap), kernels_mode("numpy"):
        for i, (img, gt) in enumerate(queries):
            cap.query, cap.gt = i, gt
            localizer.localize(QueryInput(img, gt_t_world_cam=gt))
    return cap


# ------------------------------------------------------------- 2. the radius search


def kd_pairs(tree: Any, points: np.ndarray, radius: np.ndarray, workers: int = 1
             ) -> tuple[np.ndarray, np.ndarray]:
    """All (i, j) with |points[i] - target j| <= radius[i] from ``cKDTree.query_ball_point``."""
    if len(points) == 0:
        e = np.zeros(0, np.int64)
        return e, e
    lists = tree.query_ball_point(points, radius, workers=workers, return_sorted=False)
    counts = np.fromiter(map(len, lists), np.int64, len(lists))
    j = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(counts.sum()))
    return np.repeat(np.arange(len(lists)), counts), j


def kd_pairs_sparse(tree: Any, points: np.ndarray, radius: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The same pairs from ``cKDTree.sparse_distance_matrix`` (flat arrays, no Python lists):
    a tree of the points against the targets' tree within the largest radius, then each
    pair kept within its point's radius."""
    from scipy.spatial import cKDTree

    if len(points) == 0:
        e = np.zeros(0, np.int64)
        return e, e
    sm = cKDTree(points).sparse_distance_matrix(tree, float(np.max(radius)),
                                                output_type="ndarray")
    keep = sm["v"] <= radius[sm["i"]]
    return sm["i"][keep].astype(np.int64), sm["j"][keep].astype(np.int64)


def kd_pairs_dropin(table: Any, points: np.ndarray, radius: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Drop-in for ``_BandTable.pairs`` on scipy (``kd_pairs_sparse``, the faster of the two
    scipy ways): the targets' tree built once per table (per query), the pairs put in the
    table's order (sorted by i, then band order) as the caller needs."""
    from scipy.spatial import cKDTree

    e = np.zeros(0, np.int64)
    if len(points) == 0 or len(table.x) == 0:
        return e, e
    kd = table.__dict__.get("_bench_kd")
    if kd is None:
        rank = np.empty(len(table.x), np.int64)
        rank[table.order] = np.arange(len(table.x))
        kd = table.__dict__["_bench_kd"] = (cKDTree(np.column_stack([table.x, table.y])), rank)
    tree, rank = kd
    i, j = kd_pairs_sparse(tree, np.asarray(points, np.float64), np.asarray(radius, np.float64))
    o = np.argsort(i * len(rank) + rank[j], kind="stable")
    return i[o], j[o]


def _pair_keys(i: np.ndarray, j: np.ndarray, n: int) -> np.ndarray:
    return np.sort(np.asarray(i, np.int64) * n + np.asarray(j, np.int64))


def bench_radius(cap: Capture, rounds: int) -> dict[str, Any]:
    from scipy.spatial import cKDTree

    from reloc.localization.localmap import _BandTable

    calls = cap.pairs
    tables = {id(c["table"]): c["table"] for c in calls}
    targets = {k: np.column_stack([t.x, t.y]) for k, t in tables.items()}
    trees = {k: cKDTree(v) for k, v in targets.items()}
    t_build = {"reloc _BandTable": [], "scipy cKDTree": []}
    for _ in range(rounds):
        for tg in targets.values():
            t_build["reloc _BandTable"].append(_timed(_BandTable, tg)[0])
            t_build["scipy cKDTree"].append(_timed(cKDTree, tg)[0])
    methods = {
        "reloc _BandTable.pairs": lambda c: c["table"].pairs(c["points"], c["radius"]),
        "cKDTree.query_ball_point, 1 worker": lambda c: kd_pairs(
            trees[id(c["table"])], c["points"], c["radius"], 1),
        "cKDTree.query_ball_point, 2 workers": lambda c: kd_pairs(
            trees[id(c["table"])], c["points"], c["radius"], 2),
        "cKDTree.sparse_distance_matrix (points' tree)": lambda c: kd_pairs_sparse(
            trees[id(c["table"])], c["points"], c["radius"]),
        "cKDTree drop-in (sparse_distance_matrix, band order)": lambda c: kd_pairs_dropin(
            c["table"], c["points"], c["radius"]),
    }
    times: dict[str, list[float]] = {k: [] for k in methods}
    for _ in range(rounds):
        for c in calls:
            for name, fn in methods.items():
                times[name].append(_timed(fn, c)[0])
    same = {"cKDTree ball_point sets": 0, "cKDTree sparse_distance_matrix sets": 0,
            "cKDTree drop-in sequence": 0,
            "planted: cKDTree at 0.9 x radius": 0}
    pairs_total = 0
    for c in calls:
        n = len(c["table"].x)
        i0, j0 = c["table"].pairs(c["points"], c["radius"])
        pairs_total += len(i0)
        i1, j1 = kd_pairs(trees[id(c["table"])], c["points"], c["radius"])
        same["cKDTree ball_point sets"] += bool(
            np.array_equal(_pair_keys(i0, j0, n), _pair_keys(i1, j1, n)))
        i4, j4 = kd_pairs_sparse(trees[id(c["table"])], c["points"], c["radius"])
        same["cKDTree sparse_distance_matrix sets"] += bool(
            np.array_equal(_pair_keys(i0, j0, n), _pair_keys(i4, j4, n)))
        i2, j2 = kd_pairs_dropin(c["table"], c["points"], c["radius"])
        same["cKDTree drop-in sequence"] += bool(np.array_equal(i0, i2) and np.array_equal(j0, j2))
        i3, j3 = kd_pairs(trees[id(c["table"])], c["points"], 0.9 * c["radius"])
        same["planted: cKDTree at 0.9 x radius"] += bool(
            np.array_equal(_pair_keys(i0, j0, n), _pair_keys(i3, j3, n)))
    n_q = len({c["query"] for c in calls})
    per_call = {k: _ms(v) for k, v in times.items()}
    calls_per_query = len(calls) / max(n_q, 1)
    build = {k: _ms(v) for k, v in t_build.items()}
    per_query = {
        "reloc (table + pairs)": build["reloc _BandTable"]
        + per_call["reloc _BandTable.pairs"] * calls_per_query,
        "scipy (tree + query_ball_point, 1 worker)": build["scipy cKDTree"]
        + per_call["cKDTree.query_ball_point, 1 worker"] * calls_per_query,
        "scipy drop-in (tree + sparse_distance_matrix + band order)": build["scipy cKDTree"]
        + per_call["cKDTree drop-in (sparse_distance_matrix, band order)"] * calls_per_query}
    return {"calls": len(calls), "queries": n_q, "calls_per_query": round(calls_per_query, 2),
            "points_per_call": int(median([len(c["points"]) for c in calls])),
            "targets_per_query": int(median([len(t.x) for t in tables.values()])),
            "pairs_per_call": int(pairs_total / max(len(calls), 1)),
            "build_ms_median": build, "ms_per_call_median": per_call,
            "ms_per_query_estimate": {k: round(v, 4) for k, v in per_query.items()},
            "identical_calls_of": {k: f"{v}/{len(calls)}" for k, v in same.items()},
            "note": "numba replaces the radius search by its fused search-by-projection "
                    "kernel (best_two_projected); _BandTable.pairs runs only without numba"}


# ------------------------------------------------------- 3. PnP and pose refinement


def _pinhole(K: np.ndarray, size: tuple[int, int]) -> dict[str, Any]:
    return {"model": "PINHOLE", "width": int(size[0]), "height": int(size[1]),
            "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]}


def _pnp_result(X: np.ndarray, uv: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                ransac_px: float) -> Any:
    from reloc.core.geometry import PnPResult, reprojection_errors_px

    err = reprojection_errors_px(X, uv, K, R, t)
    inl = np.flatnonzero(err <= ransac_px)
    if len(inl) < 4:
        return None
    return PnPResult(R, t, inl, float(np.sqrt(np.mean(err[inl] ** 2))))


def pnp_poselib(points_world: Any, points_px: Any, K: np.ndarray, *, ransac_px: float = 3.0,
                iterations: int = 300, confidence: float = 0.999, min_points: int = 6,
                size: tuple[int, int] = (640, 480)) -> Any:
    """PoseLib's ``estimate_absolute_pose`` (P3P LO-RANSAC with its own bundle adjustment on
    the inliers), with reloc's threshold, iteration budget and confidence."""
    import poselib

    obj = np.ascontiguousarray(points_world, np.float64).reshape(-1, 3)
    img = np.ascontiguousarray(points_px, np.float64).reshape(-1, 2)
    if len(obj) < max(4, min_points):
        return None
    pose, info = poselib.estimate_absolute_pose(
        img, obj, _pinhole(K, size), {"max_reproj_error": float(ransac_px),
                                      "max_iterations": int(iterations), "min_iterations": 0,
                                      "success_prob": float(confidence)}, {})
    if info["num_inliers"] < 4:
        return None
    return _pnp_result(obj, img, K, np.array(pose.R), np.array(pose.t), ransac_px)


def _refined(X: np.ndarray, uv: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
             sig: np.ndarray, wts: np.ndarray, inl: np.ndarray, chi2: float) -> Any:
    """``RefinedPose`` with the covariance as ``refine_pose`` computes it."""
    from reloc.core import geometry as g

    # (pixel noise only: the libraries take no per-point 2 x 2 weights)
    return g.RefinedPose(R, t, inl, g._covariance(X, uv, sig, None, wts, inl, R, t, K))


def _inliers(X: np.ndarray, uv: np.ndarray, sig: np.ndarray, R: np.ndarray, t: np.ndarray,
             K: np.ndarray, chi2: float) -> np.ndarray:
    from reloc.core.geometry import _pixel_residuals

    _, r = _pixel_residuals(X, uv, R, t, K)
    with np.errstate(invalid="ignore"):
        return (r ** 2).sum(axis=1) / sig ** 2 <= chi2


def refine_opencv(points_world: Any, points_px: Any, K: np.ndarray, R_cam_world: np.ndarray,
                  t_cam_world: np.ndarray, *, sigma_px: Any = 1.0, chi2: float = 5.991,
                  weights: Any = 1.0, rounds: int = 3, iterations: int = 3,
                  point_cov_world: Any = None) -> Any:
    """``refine_pose`` on OpenCV (``point_cov_world`` ignored: no per-point weights):
    ``solvePnPRefineLM`` (plain least squares: no robust
    kernel, no per-point sigma) on the inliers of the current pose (sigma-scaled chi2 test,
    as reloc's), ``rounds`` times or until the inliers settle."""
    import cv2

    X = np.asarray(points_world, np.float64).reshape(-1, 3)
    uv = np.asarray(points_px, np.float64).reshape(-1, 2)
    sig = np.ascontiguousarray(np.broadcast_to(np.asarray(sigma_px, np.float64), (len(X),)))
    wts = np.ascontiguousarray(np.broadcast_to(np.asarray(weights, np.float64), (len(X),)))
    R, t = np.asarray(R_cam_world, np.float64), np.asarray(t_cam_world, np.float64).reshape(3)
    inl = _inliers(X, uv, sig, R, t, K, chi2)
    for _ in range(rounds):
        if inl.sum() < 4:
            break
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[inl], K, None, cv2.Rodrigues(R)[0],
                                          t.reshape(3, 1).copy())
        R, t = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
        new = _inliers(X, uv, sig, R, t, K, chi2)
        settled = np.array_equal(new, inl)
        inl = new
        if settled:
            break
    return _refined(X, uv, K, R, t, sig, wts, inl, chi2)


def refine_poselib(points_world: Any, points_px: Any, K: np.ndarray, R_cam_world: np.ndarray,
                   t_cam_world: np.ndarray, *, sigma_px: Any = 1.0, chi2: float = 5.991,
                   weights: Any = 1.0, rounds: int = 3, iterations: int = 3,
                   size: tuple[int, int] = (640, 480), point_cov_world: Any = None) -> Any:
    """``refine_pose`` on PoseLib (``point_cov_world`` ignored: no per-point weights):
    ``refine_absolute_pose`` with a Huber loss at sqrt(chi2)
    px (robust, but one scale for all points: no per-point sigma), first on all points,
    then on the inliers (reloc's sigma-scaled test), ``rounds`` times or until they settle."""
    import poselib

    X = np.asarray(points_world, np.float64).reshape(-1, 3)
    uv = np.asarray(points_px, np.float64).reshape(-1, 2)
    sig = np.ascontiguousarray(np.broadcast_to(np.asarray(sigma_px, np.float64), (len(X),)))
    wts = np.ascontiguousarray(np.broadcast_to(np.asarray(weights, np.float64), (len(X),)))
    pose = poselib.CameraPose()
    pose.R = np.asarray(R_cam_world, np.float64)
    pose.t = np.asarray(t_cam_world, np.float64).reshape(3)
    cam = _pinhole(K, size)
    opt = {"loss_type": "HUBER", "loss_scale": float(np.sqrt(chi2))}
    use = np.ones(len(X), bool)
    for _ in range(rounds):
        if use.sum() < 4:
            break
        pose, _ = poselib.refine_absolute_pose(uv[use], X[use], pose, cam, opt)
        new = _inliers(X, uv, sig, np.array(pose.R), np.array(pose.t), K, chi2)
        settled = np.array_equal(new, use)
        use = new
        if settled:
            break
    R, t = np.array(pose.R), np.array(pose.t)
    return _refined(X, uv, K, R, t, sig, wts, _inliers(X, uv, sig, R, t, K, chi2), chi2)


def _gt_err(R: np.ndarray, t: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    from reloc.core.geometry import cam_from_world_to_tum, pose_errors

    return pose_errors(cam_from_world_to_tum(R, t), gt)


def _agreement(results: dict[str, list], ref: str, calls: list[dict], n_inl: Callable
               ) -> dict[str, Any]:
    """Per method: pose differences to ``ref`` (where both give one), calls where only one
    gives a pose, inliers, and the error to the query's ground truth."""
    out = {}
    for name, res in results.items():
        dc, dr, dn, te, re = [], [], [], [], []
        only = 0
        for a, b, c in zip(results[ref], res, calls, strict=True):
            if (a is None) != (b is None):
                only += 1
            if b is not None:
                e = _gt_err(b.R_cam_world, b.t_cam_world, c["gt"])
                te.append(e[0])
                re.append(e[1])
            if a is None or b is None:
                continue
            d = pose_diff(a.R_cam_world, a.t_cam_world, b.R_cam_world, b.t_cam_world)
            dc.append(d[0] * 1e3)
            dr.append(d[1])
            dn.append(n_inl(b) - n_inl(a))
        te_a, re_a = np.array(te), np.array(re)
        out[name] = {
            "poses": sum(r is not None for r in res), "pose_where_ref_has_none_or_v_v": only,
            "centre_diff_mm_median": median(dc), "centre_diff_mm_max": max(dc, default=0.0),
            "rot_diff_deg_median": median(dr), "rot_diff_deg_max": max(dr, default=0.0),
            "inliers_minus_ref_median": median(dn), "inliers_minus_ref_mean": float(np.mean(dn))
            if dn else float("nan"),
            "gt_trans_err_m_median": median(te), "gt_rot_err_deg_median": median(re),
            "within_5cm_2deg": int(((te_a < 0.05) & (re_a < 2.0)).sum())}
    return out


def refine_numpy(*a: Any, **kw: Any) -> Any:
    """``refine_pose`` with the compiled kernels off (its numpy loop)."""
    from reloc.core.geometry import refine_pose

    with kernels_mode("numpy"):
        return refine_pose(*a, **kw)


def bench_pose(cap: Capture, size: tuple[int, int], rounds: int) -> dict[str, Any]:
    from reloc.core.geometry import refine_pose, solve_pnp

    pnp_methods = {
        # (reloc's solve_pnp is OpenCV's solvePnPRansac + solvePnPRefineLM already)
        "reloc solve_pnp (cv2 RANSAC + LM)": solve_pnp,
        "PoseLib estimate_absolute_pose": lambda *a, **kw: pnp_poselib(*a, size=size, **kw),
    }
    ref_methods = {
        "reloc refine_pose (Huber, noise model; compiled)": refine_pose,
        "reloc refine_pose (numpy twin)": refine_numpy,
        "OpenCV solvePnPRefineLM rounds": refine_opencv,
        "PoseLib refine_absolute_pose (Huber) rounds": (
            lambda *a, **kw: refine_poselib(*a, size=size, **kw)),
    }
    out: dict[str, Any] = {}
    for label, calls, methods, run, n_inl in (
            ("pnp", cap.pnp, pnp_methods,
             lambda fn, c: fn(c["X"], c["uv"], c["K"], **c["kw"]), lambda r: r.n_inliers),
            ("refine", cap.refine, ref_methods,
             lambda fn, c: fn(c["X"], c["uv"], c["K"], c["R"], c["t"], **c["kw"]),
             lambda r: int(r.inliers.sum()))):
        for fn in methods.values():
            run(fn, calls[0])
        times: dict[str, list[float]] = {k: [] for k in methods}
        results: dict[str, list] = {k: [] for k in methods}
        for rnd in range(rounds):
            for c in calls:
                for name, fn in methods.items():
                    dt, r = _timed(run, fn, c)
                    times[name].append(dt)
                    if rnd == 0:
                        results[name].append(r)
        n_q = len({c["query"] for c in calls})
        ref = next(iter(methods))
        agree = _agreement(results, ref, calls, n_inl)
        out[label] = {
            "calls": len(calls), "queries": n_q, "points_per_call": int(
                median([len(c["X"]) for c in calls])),
            "ms_per_call_median": {k: _ms(v) for k, v in times.items()},
            "ms_per_query": {k: round(float(np.sum(v)) / rounds / max(n_q, 1) * 1e3, 3)
                             for k, v in times.items()},
            "agreement_vs_" + ref: agree}
    return out


# ---------------------------------------------------- 4. quaternions and matrices


def count_calls(localizer: Any, queries: list, targets: dict[str, Any]) -> dict[str, float]:
    """Calls per query of the functions ``targets`` (name -> function), by profiling
    (one thread: the threads of a 2-thread Localizer would not be seen)."""
    import dataclasses

    from reloc.localization.localize import QueryInput

    codes = {fn.__code__: name for name, fn in targets.items()}
    counts = dict.fromkeys(targets, 0)

    def prof(frame: Any, event: str, arg: Any) -> None:
        if event == "call":
            name = codes.get(frame.f_code)
            if name is not None:
                counts[name] += 1

    one = localizer.with_config(dataclasses.replace(localizer.config, threads=1))
    sys.setprofile(prof)
    try:
        for img, gt in queries:
            one.localize(QueryInput(img, gt_t_world_cam=gt))
    finally:
        sys.setprofile(None)
    return {k: v / len(queries) for k, v in counts.items()}


def _quat_cases(rng: np.random.Generator) -> dict[str, np.ndarray]:
    def unit(v: np.ndarray) -> np.ndarray:
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    axes = unit(rng.normal(size=(2000, 3)))
    cases = {"uniform": unit(rng.normal(size=(20000, 4)))}
    for name, angles in (("near 180 deg (pi - 1e-12 .. 1e-3)",
                          np.pi - np.geomspace(1e-12, 1e-3, 2000)),
                         ("exactly 180 deg", np.full(2000, np.pi)),
                         ("near 0 deg (1e-12 .. 1e-3)", np.geomspace(1e-12, 1e-3, 2000))):
        half = angles / 2
        cases[name] = np.column_stack([axes * np.sin(half)[:, None], np.cos(half)])
    return cases


def _qdist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| up to the sign of the quaternion."""
    return np.minimum(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))


def bench_quaternions(calls_per_query: dict[str, float], repeats: int) -> dict[str, Any]:
    from scipy.spatial.transform import Rotation

    from reloc.core import geometry as g

    rng = np.random.default_rng(0)
    acc: dict[str, Any] = {}
    for name, Q in _quat_cases(rng).items():
        Rs = Rotation.from_quat(Q).as_matrix()
        ours_m = g.quats_xyzw_to_matrices(Q)
        ours_m1 = np.stack([g.quat_xyzw_to_matrix(q) for q in Q[:500]])
        ours_q = np.stack([g.matrix_to_quat_xyzw(R) for R in Rs])
        sci_q = Rotation.from_matrix(Rs).as_quat(canonical=True)
        ang_o = g.quat_angles_deg(Q, ours_q)
        ang_s = np.degrees(Rotation.from_quat(Q).inv().__mul__(
            Rotation.from_quat(sci_q)).magnitude())
        acc[name] = {
            "quat->matrix max |ours - scipy|": float(np.abs(ours_m - Rs).max()),
            "quat->matrix single == batch == scipy bitwise": bool(
                np.array_equal(ours_m1, Rs[:500]) and np.array_equal(ours_m, Rs)),
            "matrix->quat max |q - q_true| ours": float(_qdist(ours_q, Q).max()),
            "matrix->quat max |q - q_true| scipy": float(_qdist(sci_q, Q).max()),
            "matrix->quat max |ours - scipy|": float(_qdist(ours_q, sci_q).max()),
            "round-trip angle max deg ours": float(np.nanmax(ang_o)),
            "round-trip angle max deg scipy": float(np.nanmax(ang_s)),
            "w >= 0 ours": bool((ours_q[:, 3] >= 0).all()),
        }
    q1, q2 = _quat_cases(rng)["uniform"][:1000], _quat_cases(rng)["uniform"][1000:2000]
    ref_ang = np.degrees(2 * np.arctan2(np.linalg.norm(
        (Rotation.from_quat(q1).inv() * Rotation.from_quat(q2)).as_quat()[:, :3], axis=1),
        np.abs((Rotation.from_quat(q1).inv() * Rotation.from_quat(q2)).as_quat()[:, 3])))
    acc["angle between quats, max |ours - scipy| deg"] = float(np.abs(
        g.quat_angles_deg(q1, q2) - ref_ang).max())
    q, R = q1[0], Rotation.from_quat(q1[0]).as_matrix()
    Q1000 = q1
    ops = {
        "quat->matrix, one": (lambda: g.quat_xyzw_to_matrix(q),
                              lambda: Rotation.from_quat(q).as_matrix()),
        "quat->matrix, 1000": (lambda: g.quats_xyzw_to_matrices(Q1000),
                               lambda: Rotation.from_quat(Q1000).as_matrix()),
        "matrix->quat, one": (lambda: g.matrix_to_quat_xyzw(R),
                              lambda: Rotation.from_matrix(R).as_quat(canonical=True)),
        "angle between quats, one": (lambda: g.quat_angle_deg(q1[0], q2[0]),
                                     lambda: (Rotation.from_quat(q1[0]).inv()
                                              * Rotation.from_quat(q2[0])).magnitude()),
        "angle between quats, 1000": (lambda: g.quat_angles_deg(q1, q2),
                                      lambda: (Rotation.from_quat(q1).inv()
                                               * Rotation.from_quat(q2)).magnitude()),
    }
    times = {}
    for name, (ours, sci) in ops.items():
        to, ts = [], []
        for _ in range(3):
            ours(), sci()
        for _ in range(repeats):
            to.append(_timed(ours)[0])
            ts.append(_timed(sci)[0])
        times[name] = {"reloc_us": round(median(to) * 1e6, 2),
                       "scipy_us": round(median(ts) * 1e6, 2)}
    one = {"quat_xyzw_to_matrix": "quat->matrix, one",
           "matrix_to_quat_xyzw": "matrix->quat, one", "quat_angle_deg": "angle between quats, one"}
    delta_ms = sum(calls_per_query.get(fn, 0.0) * (times[op]["scipy_us"] - times[op]["reloc_us"])
                   for fn, op in one.items()) / 1e3
    return {"accuracy": acc, "time": times, "calls_per_query": calls_per_query,
            "scipy_minus_reloc_ms_per_query_estimate": round(delta_ms, 4)}


def import_cost_s(modules: list[str], base: list[str], runs: int) -> dict[str, float]:
    """Median wall seconds of a fresh ``python -c 'import base...'`` and of one that also
    imports ``modules`` (taking turns)."""
    def run(mods: list[str]) -> float:
        code = "; ".join(f"import {m}" for m in mods) or "pass"
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True)
        return time.perf_counter() - t

    probe = "; ".join(f"import {m}" for m in base) + "; import sys; print(all(m in " \
        f"sys.modules for m in {modules!r}))"
    already = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True,
                             text=True).stdout.strip() == "True"
    if already:
        return {"already_imported": True, "added_s": 0.0}
    a, b = [], []
    for _ in range(runs):
        a.append(run(base))
        b.append(run(base + modules))
    return {"already_imported": False, "base_s": round(median(a), 4),
            "with_s": round(median(b), 4), "added_s": round(median(b) - median(a), 4)}


# ------------------------------------------------------------------- 5. checksums


def bench_checksums(map_path: Path, repeats: int) -> dict[str, Any]:
    import google_crc32c
    import h5py
    import xxhash

    from reloc.core.kernels import numpy_twins
    from reloc.mapfile import maparrays
    from reloc.mapfile.mapdb import CHECK_BLOCK_BYTES

    block = CHECK_BLOCK_BYTES
    arrays, digests = {}, {}
    with h5py.File(map_path, "r", locking=False) as h5:
        assert h5["integrity"].attrs["checksum"] in (maparrays.CHECKSUM,
                                                       maparrays.CHECKSUM.encode())
        for name in h5["features"]:
            if f"integrity/{name}" in h5 and isinstance(h5[f"features/{name}"], h5py.Dataset):
                arrays[name] = np.ascontiguousarray(h5[f"features/{name}"][()]).reshape(-1).view(
                    np.uint8)
                digests[name] = np.asarray(h5[f"integrity/{name}"][()])

    def mul64(data: np.ndarray) -> np.ndarray:
        return maparrays.block_checksums(data, block, np.arange(-(-data.size // block)))

    def mul64_numpy(data: np.ndarray) -> np.ndarray:
        with numpy_twins():
            return mul64(data)

    def per_block(fn: Callable[[memoryview, int], int]) -> Callable[[np.ndarray], np.ndarray]:
        def run(data: np.ndarray) -> np.ndarray:
            mv = memoryview(data)
            return np.fromiter((fn(mv[o:o + block], o // block)
                                for o in range(0, data.size, block)), np.uint64,
                               -(-data.size // block))
        return run

    methods = {
        "mul64-v1, numba": mul64,
        "mul64-v1, numpy": mul64_numpy,
        "xxh3_64 per block (seed = block)": per_block(
            lambda b, i: xxhash.xxh3_64_intdigest(b, seed=i)),
        "xxh64 per block (seed = block)": per_block(lambda b, i: xxhash.xxh64_intdigest(b, seed=i)),
        "crc32c per block (google-crc32c, " + google_crc32c.implementation + ")": per_block(
            lambda b, i: google_crc32c.extend(i, b)),
    }
    total = sum(a.size for a in arrays.values())
    out: dict[str, Any] = {"bytes": total, "block_bytes": block, "arrays": {
        k: int(v.size) for k, v in arrays.items()}, "methods": {}}
    ours_ok = all(np.array_equal(mul64(a), digests[k]) for k, a in arrays.items())
    twins_ok = all(np.array_equal(mul64_numpy(a), digests[k]) for k, a in arrays.items())
    rng = np.random.default_rng(0)
    scattered = {k: np.sort(rng.choice(-(-a.size // block), min(64, -(-a.size // block)),
                                       replace=False)) for k, a in arrays.items()}
    for name, fn in methods.items():
        for a in arrays.values():
            fn(a)
        ts = []
        for _ in range(repeats):
            ts.append(sum(_timed(fn, a)[0] for a in arrays.values()))
        # a planted flip of one bit in every array is caught by every block checksum
        caught = True
        for a in arrays.values():
            b = a.copy()
            b[int(rng.integers(b.size))] ^= np.uint8(1 << int(rng.integers(8)))
            caught &= not np.array_equal(fn(a), fn(b))
        out["methods"][name] = {"MB_per_s": round(total / median(ts) / 1e6, 1),
                                "ms_all_blocks": round(median(ts) * 1e3, 3),
                                "detects_planted_bit_flip": bool(caught)}
    # a lazily checked block set (64 scattered blocks per array, as a query's lists touch)
    def scattered_mul64() -> None:
        for k, a in arrays.items():
            maparrays.block_checksums(a, block, scattered[k])

    def scattered_xxh3() -> None:
        for k, a in arrays.items():
            mv = memoryview(a)
            [xxhash.xxh3_64_intdigest(mv[b * block:(b + 1) * block], seed=int(b))
             for b in scattered[k]]

    for name, fn in (("mul64-v1, numba", scattered_mul64),
                     ("xxh3_64 per block (seed = block)", scattered_xxh3)):
        fn()
        ts = [_timed(fn)[0] for _ in range(repeats)]
        out["methods"][name]["us_64_scattered_blocks_per_array"] = round(
            median(ts) * 1e6 / len(arrays), 2)
    out["mul64_matches_stored_digests"] = {"numba": ours_ok, "numpy": twins_ok}
    return out


def bench_open(map_path: Path, repeats: int) -> dict[str, Any]:
    """In-process map open (``read_map``: the seal, and every block checked for a small map)
    with the compiled checksum and with the numpy one, taking turns."""
    from reloc.mapfile.mapdb import read_map

    ts: dict[str, list[float]] = {"default": [], "numpy": []}
    for mode in ts:
        with kernels_mode(None if mode == "default" else "numpy"):
            read_map(map_path)
    for _ in range(repeats):
        for mode in ts:
            with kernels_mode(None if mode == "default" else "numpy"):
                ts[mode].append(_timed(read_map, map_path)[0])
    return {k: _ms(v) for k, v in ts.items()}


# ------------------------------------------------------------------- 6. end to end


def projection_search_numpy(search0: Callable) -> Callable:
    """``ProjectionSearch.search`` with the numpy path (and so ``_BandTable.pairs``), numba
    or not elsewhere."""
    from reloc.core.kernels import numpy_twins

    def search(self: Any, *a: Any, **kw: Any) -> Any:
        with numpy_twins():
            return search0(self, *a, **kw)
    return search


@contextlib.contextmanager
def swapped(pieces: tuple[str, ...], size: tuple[int, int]) -> Iterator[None]:
    """The pipeline with the library version of ``pieces`` (``scan``, ``radius``,
    ``opencv``, ``poselib``) patched in."""
    from reloc.localization import localize as loc_mod
    from reloc.localization import localmap
    from reloc.retrieval.index import IVFIndex

    with contextlib.ExitStack() as stack:
        if "scan" in pieces:
            stack.enter_context(patched(IVFIndex, "_search", faiss_search))
        if "radius" in pieces:
            stack.enter_context(patched(localmap._BandTable, "pairs", kd_pairs_dropin))
            stack.enter_context(patched(localmap.ProjectionSearch, "search",
                                        projection_search_numpy(localmap.ProjectionSearch.search)))
        if "opencv" in pieces:
            # (solve_pnp is OpenCV's already: only the refinement is swapped)
            stack.enter_context(patched(localmap, "refine_pose", refine_opencv))
        if "poselib" in pieces:
            stack.enter_context(patched(loc_mod, "solve_pnp", lambda *a, **kw: pnp_poselib(
                *a, size=size, **kw)))
            stack.enter_context(patched(localmap, "refine_pose", lambda *a, **kw: refine_poselib(
                *a, size=size, **kw)))
        yield


VARIANTS: dict[str, tuple[str | None, tuple[str, ...]]] = {
    "default (numba)": (None, ()),
    "numba + faiss scan": (None, ("scan",)),
    "numba + numpy/cKDTree projection search": (None, ("radius",)),
    "numba + OpenCV PnP/refine": (None, ("opencv",)),
    "numba + PoseLib PnP/refine": (None, ("poselib",)),
    "no numba (as shipped)": ("numpy", ()),
    "no numba + faiss scan": ("numpy", ("scan",)),
    "no numba + faiss scan + cKDTree": ("numpy", ("scan", "radius")),
    "no numba + faiss + cKDTree + OpenCV": ("numpy", ("scan", "radius", "opencv")),
}


# whole-query speed-up of reloc's piece over the library: (variant with ours, with the library)
DECISIONS: dict[str, tuple[str, str]] = {
    "list scan: numba ivf_scan over faiss (numba elsewhere)": (
        "default (numba)", "numba + faiss scan"),
    "projection search: numba kernel over numpy + cKDTree": (
        "default (numba)", "numba + numpy/cKDTree projection search"),
    "PnP/refine: reloc's GN over OpenCV (numba elsewhere)": (
        "default (numba)", "numba + OpenCV PnP/refine"),
    "PnP/refine: reloc's GN over PoseLib (numba elsewhere)": (
        "default (numba)", "numba + PoseLib PnP/refine"),
    "no numba: _BandTable over cKDTree": (
        "no numba + faiss scan", "no numba + faiss scan + cKDTree"),
    "no numba: reloc's numpy GN over OpenCV": (
        "no numba + faiss scan + cKDTree", "no numba + faiss + cKDTree + OpenCV"),
    "no numba: one-pass faiss scan over the shipped fallback": (
        "no numba + faiss scan", "no numba (as shipped)"),
    "numba everywhere over the best no-numba path": ("default (numba)", "no numba + faiss scan"),
    "numba everywhere over all libraries, no numba": (
        "default (numba)", "no numba + faiss + cKDTree + OpenCV"),
}


def run_end_to_end(localizer: Any, queries: list, variants: dict, size: tuple[int, int],
                   warmup: int, block: int, n_unique: int) -> dict[str, Any]:
    """Localize ``queries`` (``n_unique`` distinct ones, repeated in passes) with every
    variant, ``block`` queries at a time in turn; times, stages, localized sets and poses
    against the first variant, and errors to the ground truth (distinct queries, paired)."""
    from reloc.localization.localize import QueryInput

    rec: dict[str, list[dict]] = {v: [None] * len(queries) for v in variants}
    for mode, pieces in variants.values():
        with kernels_mode(mode), swapped(pieces, size):
            for img, gt in queries[:warmup]:
                localizer.localize(QueryInput(img, gt_t_world_cam=gt))
    for lo in range(0, len(queries), block):
        for name, (mode, pieces) in variants.items():
            with kernels_mode(mode), swapped(pieces, size):
                for i in range(lo, min(lo + block, len(queries))):
                    img, gt = queries[i]
                    t = time.perf_counter()
                    r = localizer.localize(QueryInput(img, gt_t_world_cam=gt))
                    total = (time.perf_counter() - t) * 1e3
                    rec[name][i] = {"total": total, "stages": dict(r.timings_ms),
                                    "localized": r.localized, "pose": r.t_world_cam,
                                    "gt": r.gt or {}}
    ref = next(iter(variants))
    out = {}
    for name, rs in rec.items():
        tot = [r["total"] for r in rs]
        loc = [r["localized"] for r in rs]
        diffs_m, diffs_deg = [], []
        for a, b in zip(rec[ref], rs, strict=True):
            if a["localized"] and b["localized"]:
                from reloc.core.geometry import pose_errors

                dm, dd = pose_errors(np.asarray(b["pose"]), np.asarray(a["pose"]))
                diffs_m.append(dm)
                diffs_deg.append(dd)
        def err(r: dict) -> tuple[float, float] | None:  # (None: no pose or no ground truth)
            e = (r["gt"].get("trans_err_m", np.nan), r["gt"].get("rot_err_deg", np.nan))
            return e if r["localized"] and np.isfinite(e).all() else None

        first = rs[:n_unique]
        te = [e[0] for e in map(err, first) if e is not None]
        re = [e[1] for e in map(err, first) if e is not None]
        paired = [(eb[0] - ea[0], eb[1] - ea[1])
                  for ea, eb in zip(map(err, rec[ref][:n_unique]), map(err, first), strict=True)
                  if ea is not None and eb is not None]
        dte = np.array([p[0] for p in paired])
        out[name] = {
            "n": len(rs), "localized": int(sum(loc)),
            "median_ms": round(median(tot), 2), "p95_ms": round(percentile(tot, 95), 2),
            "stage_median_ms": {k: round(median([r["stages"].get(k, 0.0) for r in rs]), 2)
                                for k in STAGES},
            "stage_p95_ms": {k: round(percentile([r["stages"].get(k, 0.0) for r in rs], 95), 2)
                             for k in STAGES},
            "same_localized_set_as_default": loc == [r["localized"] for r in rec[ref]],
            "localized_differs_on": int(sum(a != b for a, b in zip(
                loc, [r["localized"] for r in rec[ref]], strict=True))),
            "pose_diff_vs_default_max_mm": round(max(diffs_m, default=0.0) * 1e3, 4),
            "pose_diff_vs_default_max_deg": round(max(diffs_deg, default=0.0), 5),
            "poses_identical_to_default": bool(max(diffs_m, default=0.0) == 0.0
                                               and max(diffs_deg, default=0.0) == 0.0),
            "median_trans_err_m": median(te), "median_rot_err_deg": median(re),
            "paired_vs_default": {
                "queries": len(paired),
                "trans_err_diff_mm_median": round(median(list(dte * 1e3)), 4),
                "trans_err_diff_mm_mean": round(float(dte.mean() * 1e3), 4) if len(dte) else None,
                "rot_err_diff_deg_median": round(median([p[1] for p in paired]), 5),
                "worse_by_over_0.1mm": int((dte > 1e-4).sum()),
                "better_by_over_0.1mm": int((dte < -1e-4).sum())},
        }
    base = out[ref]["median_ms"]
    for r in out.values():
        r["ratio_vs_default"] = round(r["median_ms"] / base, 3)
    return out


def oneshot(map_path: Path, image: Path, runs: int) -> dict[str, Any]:
    """Wall seconds of a new process that queries one image (``reloc query IMAGE --map MAP``,
    and the same through the API) or only opens the map, default and ``RELOC_KERNELS=numpy``,
    taking turns."""
    api = ("from reloc.core.process import configure_process; configure_process(); "
           "from reloc.localization.localize import QueryInput, load_localizer; "
           "from reloc.io.images import read_gray; "
           f"load_localizer({str(map_path)!r}).localize(QueryInput(read_gray({str(image)!r})))")
    cmds = {"reloc query (CLI; one image runs without the kernels since 5b1a3ef)": [
                sys.executable, "-m", "reloc", "query", str(image), "--map", str(map_path)],
            "API: load_localizer + one localize": [sys.executable, "-c", api],
            "open only (read_map)": [sys.executable, "-c",
                                     "from reloc.mapfile.mapdb import read_map; "
                                     f"read_map({str(map_path)!r})"]}
    out: dict[str, Any] = {}
    for label, cmd in cmds.items():
        ts: dict[str, list[float]] = {"default": [], "numpy": []}
        for _ in range(runs):
            for mode in ts:
                env = dict(os.environ)
                env.pop("RELOC_KERNELS", None)
                if mode == "numpy":
                    env["RELOC_KERNELS"] = "numpy"
                t = time.perf_counter()
                subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, check=False)
                ts[mode].append(time.perf_counter() - t)
        out[label] = {k: round(median(v), 3) for k, v in ts.items()}
    return out


# ------------------------------------------------------------------------------ main


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {}
    for pkg in ("numba", "faiss-cpu", "scipy", "opencv-python", "opencv-python-headless",
                "poselib", "xxhash", "google-crc32c"):
        with contextlib.suppress(md.PackageNotFoundError):
            out[pkg] = md.version(pkg)
    return out


def main(argv: list[str] | None = None) -> None:
    configure_process()  # before anything imports faiss
    from reloc.localization.localize import LocalizeConfig, Localizer
    from reloc.mapfile.mapdb import read_map

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=CACHE)
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "libraries.json")
    ap.add_argument("--rounds", type=int, default=2, help="timed passes per micro-benchmark")
    ap.add_argument("--numpy-queries", type=int, default=8,
                    help="queries for the slower no-numba list scans")
    ap.add_argument("--e2e-passes", type=int, default=3,
                    help="passes over the held-out frames per map in the end-to-end run")
    ap.add_argument("--oneshot-runs", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="a few queries, to try the script")
    args = ap.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    maps = {name: ensure_map(name, args.workdir) for name in SEQUENCES}
    data = {name: read_map(p) for name, p in maps.items()}
    locs = {name: Localizer(d, LocalizeConfig()) for name, d in data.items()}
    queries = {name: load_queries(d) for name, d in data.items()}
    if args.quick:
        queries = {k: v[:6] for k, v in queries.items()}
    fr1 = "fr1_xyz"
    cam = locs[fr1].camera
    size = (int(cam.width), int(cam.height))
    knn = locs[fr1].config.knn
    results: dict[str, Any] = {"benchmark": "libraries", "versions": _versions(), "maps": {
        k: {"path": str(p.name), "frames": data[k].n_frames, "features": len(data[k].features),
            "queries": len(queries[k]), "bytes": p.stat().st_size} for k, p in maps.items()}}

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_start:6.0f} s] {msg}", flush=True)

    # warm-up of every path (numba's cache, faiss, OpenCV) before anything is timed
    from reloc.localization.localize import QueryInput
    for mode in (None, "numpy"):
        with kernels_mode(mode):
            locs[fr1].localize(QueryInput(queries[fr1][0][0]))

    log("1. list scan")
    scan = bench_list_scan(locs[fr1], queries[fr1], knn, args.rounds, args.numpy_queries)
    results["list_scan"] = scan
    log("capturing inputs on real fr1 queries (numpy twins)")
    cap = capture_inputs(locs[fr1], queries[fr1])
    log(f"captured {len(cap.pairs)} radius searches, {len(cap.pnp)} PnP, "
        f"{len(cap.refine)} refinements; 2. radius search")
    results["radius_search"] = bench_radius(cap, args.rounds)
    log("3. PnP and refinement")
    results["pose"] = bench_pose(cap, size, args.rounds)
    del cap
    log("4. quaternions")
    from reloc.core import geometry as g
    from reloc.localization import localmap

    counted = count_calls(locs[fr1], queries[fr1][:10], {
        "quat_xyzw_to_matrix": g.quat_xyzw_to_matrix,
        "quats_xyzw_to_matrices": g.quats_xyzw_to_matrices,
        "matrix_to_quat_xyzw": g.matrix_to_quat_xyzw, "quat_angles_deg": g.quat_angles_deg,
        "quat_angle_deg": g.quat_angle_deg, "rotation_angle_deg": g.rotation_angle_deg,
        "optical_axes": localmap.optical_axes})
    results["quaternions"] = bench_quaternions(counted, repeats=200)
    api = ["numpy", "cv2", "h5py", "faiss", "reloc.localization.localize"]
    cli = [*api, "reloc.cli.main", "reloc.localization.runner"]
    results["import_cost"] = {
        f"{mod}, on top of {label}": import_cost_s([mod], base, args.oneshot_runs)
        for mod in ("scipy.spatial.transform", "scipy.spatial", "xxhash", "poselib")
        for label, base in (("the API's query imports", api), ("reloc query's imports", cli))}
    log("5. checksums")
    results["checksums"] = bench_checksums(maps[fr1], repeats=5)
    results["checksums"]["open_ms_in_process"] = bench_open(maps[fr1], repeats=5)

    log("6. end to end")
    for loc in locs.values():  # faiss' copies of the lists, for the variants with its scan
        FAISS_IVF[id(loc.retriever._index)] = faiss_ivf_of(loc.retriever._index)[0]
    e2e = {}
    for name, loc in locs.items():
        qs = queries[name] * args.e2e_passes
        e2e[name] = run_end_to_end(loc, qs, VARIANTS, size, warmup=2, block=BLOCK,
                                   n_unique=len(queries[name]))
        e2e[name]["_queries"] = len(queries[name])
        e2e[name]["_passes"] = args.e2e_passes
        log(f"end to end on {name}: done")
    results["end_to_end"] = e2e
    results["whole_query_speedup_of_ours"] = {
        name: {label: round(e[lib]["median_ms"] / e[ours]["median_ms"], 3)
               for label, (ours, lib) in DECISIONS.items()}
        for name, e in e2e.items()}
    img = Path(data[fr1].sequence_dir) / data[fr1].heldout.rgb[0]
    results["oneshot_s"] = oneshot(maps[fr1], img, args.oneshot_runs)
    results["oneshot_s"]["image"] = str(img.name)
    results["seconds"] = round(time.perf_counter() - t_start, 1)

    report(results)
    write_json(args.out, results)
    print(f"wrote {args.out} in {results['seconds']:.0f} s")


def report(res: dict[str, Any]) -> None:
    s = res["list_scan"]
    print(f"\n1. list scan (fr1: {s['map_descriptors']} descriptors, nlist {s['nlist']}, "
          f"nprobe {s['nprobe']}, k {s['k']}; {s['descriptors_per_query']} descriptors/query)")
    print_table([{"method": k, "ms/query": v} for k, v in s["ms_per_query"].items()],
                ["method", "ms/query"])
    print_table([{"vs numba": k, **v} for k, v in s["identity_vs_numba"].items()],
                ["vs numba", "descriptors", "identical", "ties_at_kth_only", "different"])
    print(f"faiss owning the lists: copy {s['faiss_owning_lists']['copy_s'] * 1e3:.0f} ms "
          f"here, ~{s['faiss_owning_lists']['s_per_1e8_descriptors_extrapolated']:.0f} s for "
          "10^8 descriptors (10^5 frames)")
    r = res["radius_search"]
    print(f"\n2. radius search ({r['calls']} calls from {r['queries']} fr1 queries, "
          f"{r['points_per_call']} points x {r['targets_per_query']} targets per call)")
    print_table([{"method": k, "ms/call": v} for k, v in r["ms_per_call_median"].items()]
                + [{"method": "build: " + k, "ms/call": v}
                   for k, v in r["build_ms_median"].items()], ["method", "ms/call"])
    print("per query:", ", ".join(f"{k} {v:.2f} ms" for k, v in r["ms_per_query_estimate"].items()))
    print("identical:", ", ".join(f"{k} {v}" for k, v in r["identical_calls_of"].items()))
    for label in ("pnp", "refine"):
        p = res["pose"][label]
        ref_key = next(k for k in p if k.startswith("agreement_vs_"))
        print(f"\n3. {label} ({p['calls']} calls, {p['points_per_call']} points; "
              f"{ref_key.removeprefix('agreement_vs_')} as reference)")
        rows = []
        for k, a in p[ref_key].items():
            rows.append({"method": k, "ms/call": p["ms_per_call_median"][k],
                         "ms/query": p["ms_per_query"][k], "poses": a["poses"],
                         "mismatch": a["pose_where_ref_has_none_or_v_v"],
                         "dC mm med": a["centre_diff_mm_median"],
                         "dC mm max": a["centre_diff_mm_max"],
                         "dR deg max": a["rot_diff_deg_max"],
                         "dInl mean": a["inliers_minus_ref_mean"],
                         "GT te m": a["gt_trans_err_m_median"],
                         "ok 5cm2deg": a["within_5cm_2deg"]})
        print_table(rows, list(rows[0]))
    q = res["quaternions"]
    print("\n4. quaternions (us per call)")
    print_table([{"op": k, **v} for k, v in q["time"].items()], ["op", "reloc_us", "scipy_us"])
    for case, a in q["accuracy"].items():
        if isinstance(a, dict):
            print(f"  {case}: " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                                             for k, v in a.items()))
        else:
            print(f"  {case}: {a:.3g}")
    print(f"  calls/query: {q['calls_per_query']}; scipy - reloc per query "
          f"{q['scipy_minus_reloc_ms_per_query_estimate']:.3f} ms")
    c = res["checksums"]
    print(f"\n5. block checksums over the fr1 map's {c['bytes'] / 1e6:.1f} MB of per-feature "
          f"arrays ({c['block_bytes']} B blocks)")
    print_table([{"method": k, **v} for k, v in c["methods"].items()],
                ["method", "MB_per_s", "ms_all_blocks", "us_64_scattered_blocks_per_array",
                 "detects_planted_bit_flip"])
    print(f"  stored digests reproduced: {c['mul64_matches_stored_digests']}; read_map in "
          f"process: {c['open_ms_in_process']} ms")
    for name, e in res["end_to_end"].items():
        print(f"\n6. end to end, {name} ({e['_queries']} queries x {e['_passes']} passes)")
        rows = []
        for v, r in e.items():
            if v.startswith("_"):
                continue
            rows.append({"variant": v, "median": r["median_ms"], "p95": r["p95_ms"],
                         **{k[:3]: r["stage_median_ms"][k] for k in STAGES},
                         "x default": r["ratio_vs_default"], "loc": r["localized"],
                         "same set": r["same_localized_set_as_default"],
                         "max dpose mm": r["pose_diff_vs_default_max_mm"],
                         "te m": r["median_trans_err_m"],
                         "paired dte mm": r["paired_vs_default"]["trans_err_diff_mm_median"]})
        print_table(rows, list(rows[0]))
    print("\nwhole query, median time with the library / with reloc's piece (>= 1.2: keep ours):")
    for label in DECISIONS:
        print(f"  {label}: " + ", ".join(f"{m} {r[label]:.2f}x"
                                         for m, r in res["whole_query_speedup_of_ours"].items()))
    print(f"one-shot process (s): {res['oneshot_s']}")
    print("import cost (s): " + ", ".join(f"{k} +{v['added_s']:.3f}"
                                          for k, v in res["import_cost"].items()))


if __name__ == "__main__":
    main()
