"""Tests of reloc.retrieval.index: flat (exact) and ivf k-NN, serialization, errors, the vote.

Self-contained: synthetic random descriptors only (no map, no data folder).
"""

from __future__ import annotations

import faiss
import numpy as np
import pytest

from reloc.core.errors import MapError
from reloc.retrieval.index import (
    DEFAULT_INDEX,
    INDEX_KINDS,
    MISSING_DISTANCE,
    binary_kmeans,
    build_index,
    frame_votes,
    get_num_threads,
    load_index,
    set_num_threads,
    strongest_per_frame,
    top_frames,
)

POP = np.array([bin(i).count("1") for i in range(256)], np.int32)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) Hamming distances between rows of two uint8 (., 32) arrays."""
    return POP[np.bitwise_xor(a[:, None, :], b[None, :, :])].sum(axis=2)


def flip_bits(x: np.ndarray, n_bits: int, rng: np.random.Generator) -> np.ndarray:
    """Copy of x with n_bits distinct random bits flipped in every row."""
    bits = np.unpackbits(x, axis=1)
    cols = np.argsort(rng.random(bits.shape), axis=1)[:, :n_bits]
    np.put_along_axis(bits, cols, 1 - np.take_along_axis(bits, cols, axis=1), axis=1)
    return np.packbits(bits, axis=1)


def assert_same_up_to_ties(a, b, queries, desc):
    """Two k-NN results with equal distances, the rows of each its true distances, and
    equal row sets below the k-th distance (at the k-th the scan order may choose)."""
    (da, ra), (db, rb) = a, b
    np.testing.assert_array_equal(da, db)
    for d, r in ((da, ra), (db, rb)):
        ok = r >= 0
        np.testing.assert_array_equal(
            POP[np.bitwise_xor(queries[:, None, :], desc[np.maximum(r, 0)])].sum(axis=2)[ok],
            d[ok])
    kth = da[:, -1:]
    for i in range(len(da)):
        below = da[i] < kth[i]
        assert set(ra[i][below]) == set(rb[i][below])


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One faiss thread: these searches are tiny, and spinning OpenMP threads on a busy
    machine (tests run in parallel with other work) can stall a parallel region for
    seconds."""
    before = get_num_threads()
    assert set_num_threads(1) == 1 == get_num_threads()
    yield
    set_num_threads(before)


@pytest.fixture(scope="module")
def clustered():
    """2000 random "points", each seen in 20 frames with <= 6 bit flips, 400 query copies."""
    rng = np.random.default_rng(7)
    n_points, n_frames = 2000, 20
    points = rng.integers(0, 256, (n_points, 32), dtype=np.uint8)
    frames = [flip_bits(points, int(rng.integers(1, 7)), rng) for _ in range(n_frames)]
    desc = np.concatenate(frames)  # frame f holds rows f*n_points:(f+1)*n_points
    offsets = np.arange(n_frames + 1, dtype=np.int64) * n_points
    which = rng.choice(n_points, 400, replace=False)
    queries = flip_bits(points[which], 10, rng)
    return desc, offsets, queries


def test_kinds():
    assert DEFAULT_INDEX == INDEX_KINDS[0] == "ivf"
    assert INDEX_KINDS == ("ivf", "flat")  # "exact" is only the old name of "flat"


def test_flat_equals_brute_force():
    rng = np.random.default_rng(0)
    desc = rng.integers(0, 256, (3000, 32), dtype=np.uint8)
    queries = rng.integers(0, 256, (60, 32), dtype=np.uint8)
    queries[:10] = desc[rng.choice(3000, 10)]  # some exact hits (distance 0)
    k = 7
    dist, rows = build_index("flat", desc).search(queries, k)
    assert dist.dtype == np.int32 and rows.dtype == np.int64 and dist.shape == (60, k)
    full = hamming(queries, desc)
    expected = np.sort(full, axis=1)[:, :k]
    np.testing.assert_array_equal(dist, expected)
    # rows up to ties: each returned row has the returned distance, no row repeats
    np.testing.assert_array_equal(np.take_along_axis(full, rows, 1), dist)
    assert all(len(set(r)) == k for r in rows)
    assert np.all(dist[:10, 0] == 0)


def test_fewer_than_k_and_empty():
    rng = np.random.default_rng(1)
    desc = rng.integers(0, 256, (3, 32), dtype=np.uint8)
    for kind in INDEX_KINDS:
        idx = build_index(kind, desc)
        dist, rows = idx.search(desc[:2], 5)
        assert np.all(rows[:, 3:] == -1) and np.all(dist[:, 3:] == MISSING_DISTANCE)
        assert np.all(rows[:, :3] >= 0) and np.all(dist[:, 0] == 0)
        d0, r0 = idx.search(np.zeros((0, 32), np.uint8), 4)
        assert d0.shape == r0.shape == (0, 4)
    empty = build_index("flat", np.zeros((0, 32), np.uint8))
    _, rows = empty.search(desc, 2)
    assert np.all(rows == -1)


def test_ivf_recall_on_clustered_data(clustered):
    desc, _, queries = clustered
    exact_d, _ = build_index("flat", desc).search(queries, 8)
    idx = build_index(DEFAULT_INDEX, desc)
    dist, rows = idx.search(queries, 8)
    recall1 = np.mean(dist[:, 0] == exact_d[:, 0])
    assert recall1 >= 0.95, recall1
    # returned distances are true distances of the returned rows
    np.testing.assert_array_equal(
        POP[np.bitwise_xor(queries[:, None, :], desc[rows])].sum(axis=2), dist)
    assert np.all(np.diff(dist, axis=1) >= 0)


def test_two_level_quantizer_recall(clustered):
    desc, _, queries = clustered
    exact_d, _ = build_index("flat", desc).search(queries, 4)
    idx = build_index("ivf", desc, nlist=256, ntop=16)
    assert idx.params["ntop"] == 16 and idx.nprobe_top == 8
    dist, _ = idx.search(queries, 4)
    assert np.mean(dist[:, 0] == exact_d[:, 0]) >= 0.95


@pytest.mark.parametrize("params", [{}, {"nlist": 256, "ntop": 16, "nprobe": 3}])
def test_serialize_round_trip(clustered, params):
    desc, _, queries = clustered
    idx = build_index("ivf", desc, **params)
    blob = idx.serialize()
    assert blob.dtype == np.uint8 and blob.ndim == 1 and blob.size > desc.nbytes
    back = load_index("ivf", blob, idx.params, descriptors=desc)  # faiss' IndexBinaryIVF
    assert back.params["nprobe"] == idx.nprobe == back.nprobe
    assert_same_up_to_ties(idx.search(queries, 6), back.search(queries, 6), queries, desc)
    again = load_index("ivf", None, idx.params, descriptors=desc,
                       arrays={**idx.arrays(), "codes": desc[idx.arrays()["code_rows"]]})
    for a, b in zip(idx.search(queries, 6), again.search(queries, 6), strict=True):
        np.testing.assert_array_equal(a, b)
    back.nprobe = 1  # search-time setting, changeable after loading
    assert back.nprobe == 1


def test_flat_round_trip(clustered):
    desc, _, queries = clustered
    idx = build_index("flat", desc)
    assert idx.kind == "flat"
    back = load_index("flat", idx.serialize(), idx.params, descriptors=desc)
    for a, b in zip(idx.search(queries, 3), back.search(queries, 3), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        load_index("flat", idx.serialize(), idx.params)  # nothing to rebuild from


def test_old_kind_name_exact_loads_as_flat(clustered):
    desc, _, queries = clustered
    idx = build_index("flat", desc)
    # maps written before the rename store kind "exact"
    old = load_index("exact", idx.serialize(), idx.params, descriptors=desc)
    assert old.kind == "flat"
    for a, b in zip(idx.search(queries, 3), old.search(queries, 3), strict=True):
        np.testing.assert_array_equal(a, b)
    assert build_index("exact", desc).kind == "flat"


def test_per_frame_subset_returns_original_rows(clustered):
    desc, offsets, queries = clustered
    rng = np.random.default_rng(3)
    response = rng.random(len(desc)).astype(np.float32)
    keep = strongest_per_frame(offsets, response, 500)
    assert len(keep) == 20 * 500
    for f in (0, 7, 19):
        lo, hi = offsets[f], offsets[f + 1]
        expect = lo + np.sort(np.argsort(-response[lo:hi])[:500])
        np.testing.assert_array_equal(keep[(keep >= lo) & (keep < hi)], expect)
    idx = build_index("ivf", desc, per_frame=500, feature_offsets=offsets, response=response)
    assert idx.ntotal == 10000 and idx.params["per_frame"] == 500
    dist, rows = idx.search(queries, 5)
    assert np.isin(rows[rows >= 0], keep).all()
    np.testing.assert_array_equal(
        POP[np.bitwise_xor(queries[:, None, :], desc[rows])].sum(axis=2), dist)
    back = load_index("ivf", idx.serialize(), idx.params, descriptors=desc)
    assert_same_up_to_ties(back.search(queries, 5), (dist, rows), queries, desc)
    with pytest.raises(ValueError):
        build_index("ivf", desc, per_frame=10)  # needs offsets and responses


def test_bad_kind_and_params():
    desc = np.zeros((10, 32), np.uint8)
    with pytest.raises(ValueError, match="ivf, flat"):
        build_index("hnsw-nope", desc)
    with pytest.raises(ValueError, match="valid kinds"):
        load_index("bogus", np.zeros(4, np.uint8), {})
    with pytest.raises(ValueError, match="unknown ivf parameter"):
        build_index("ivf", desc, nprobes=3)
    with pytest.raises(ValueError):
        build_index("ivf", np.zeros((10, 16), np.uint8))
    with pytest.raises(ValueError):
        build_index("flat", desc).search(np.zeros((2, 32), np.float32), 1)


def test_damaged_blob_raises_map_error(clustered):
    desc, _, _ = clustered
    idx = build_index("ivf", desc[:5000])
    blob = idx.serialize()
    rng = np.random.default_rng(5)
    flat = faiss.IndexBinaryFlat(256)
    flat.add(desc[:10])
    wrong_type = np.asarray(faiss.serialize_index_binary(flat), np.uint8)
    for bad in (rng.integers(0, 256, 4096, dtype=np.uint8), blob[: len(blob) // 2],
                np.zeros(0, np.uint8), wrong_type, None):
        with pytest.raises(MapError, match="retrieval index in the map is damaged"):
            load_index("ivf", bad, idx.params)
    with pytest.raises(MapError, match="does not match"):
        load_index("ivf", blob, idx.params, descriptors=desc)  # another map's rows


def test_binary_kmeans_separates_clusters():
    rng = np.random.default_rng(2)
    centres = rng.integers(0, 256, (4, 32), dtype=np.uint8)
    x = np.concatenate([flip_bits(np.repeat(c[None], 50, 0), 5, rng) for c in centres])
    cent = binary_kmeans(x, 4, seed=1)
    # every true centre is recovered almost exactly by some centroid
    assert hamming(centres, cent).min(axis=1).max() <= 3


# ------------------------------------------------------------------------- frame_votes


def _example():
    # map rows 0..7 in frames            0  0  0  1  1  2  2  3
    feature_frame = np.array([0, 0, 0, 1, 1, 2, 2, 3])
    dist = np.array([
        [10, 12, 20, 30],  # q0: f0 10 vs same-frame 20 -> pass; f1 12, no 2nd -> 30: pass;
        #                        f2 30 vs 30 -> fail
        [5, 6, 40, 70],  # q1: f1 5 vs same-frame 6 -> fail; f0 40 vs k-th 70 -> pass;
        #                      f2 70 > max_distance
        [40, 60, MISSING_DISTANCE, MISSING_DISTANCE],  # q2: f3 40 vs largest valid 60: pass;
        #                                                f0 60 vs 60: fail
        [65, 90, 100, 110],  # q3: f0 65 passes the ratio (65 < 88) but not max_distance 64
    ])
    rows = np.array([
        [0, 3, 1, 5],
        [3, 4, 0, 6],
        [7, 1, -1, -1],
        [2, 5, 6, 7],
    ])
    return dist, rows, feature_frame


def test_frame_votes_hand_made_example():
    dist, rows, ff = _example()
    votes, matches = frame_votes(dist, rows, ff, n_frames=5)
    np.testing.assert_array_equal(votes, [2, 1, 0, 1, 0])
    np.testing.assert_array_equal(matches, [[0, 0, 0], [0, 1, 0], [1, 0, 3], [3, 2, 7]])
    assert matches.dtype == np.int64
    # a looser max_distance lets q3's frame-0 match through
    votes, matches = frame_votes(dist, rows, ff, n_frames=5, max_distance=70)
    np.testing.assert_array_equal(votes, [3, 1, 0, 1, 0])
    np.testing.assert_array_equal(matches[matches[:, 0] == 0, 1:], [[0, 0], [1, 0], [3, 2]])
    # a looser ratio passes q1 in frame 1 (5 < 0.9 * 6) and q0 in frame 2 stays out (30 < 27?)
    votes, _ = frame_votes(dist, rows, ff, n_frames=5, ratio=0.9)
    np.testing.assert_array_equal(votes, [2, 2, 0, 1, 0])
    np.testing.assert_array_equal(top_frames(votes, 2), [0, 1])
    np.testing.assert_array_equal(top_frames(votes, 10), [0, 1, 3])  # zero votes dropped
    assert not (matches[:, 0] == 4).any()


def test_compiled_vote_counts_equal_frame_votes(kernel_mode):
    """The compiled vote count (``frame_vote_counts``) equals ``frame_votes``' votes on
    the hand-made lists, on random lists with ties, repeated frames and missing
    neighbours, and for other ratios and distances; without numba it is frame_votes."""
    from reloc.core import kernels
    from reloc.retrieval.index import frame_vote_counts

    assert kernels.enabled(), "numba is part of the test extra"
    dist, rows, ff = _example()
    offsets = np.searchsorted(ff, np.arange(6))  # frame f owns rows offsets[f]:offsets[f+1]
    rng = np.random.default_rng(3)
    m, k, n_frames = 3000, 8, 40
    offsets_r = np.concatenate([[0], np.cumsum(rng.integers(1, 30, n_frames))])
    rows_r = rng.integers(0, offsets_r[-1], (m, k))
    dist_r = np.sort(rng.integers(20, 90, (m, k)), axis=1)  # many ties
    cut = rng.integers(0, k + 1, m)  # missing neighbours at the end of some lists
    miss = np.arange(k)[None, :] >= cut[:, None]
    rows_r[miss], dist_r[miss] = -1, MISSING_DISTANCE
    for d, r, off, nf in ((dist, rows, offsets, 5), (dist_r, rows_r, offsets_r, n_frames)):
        for ratio, max_d in ((0.8, 64), (0.9, 70), (1.0, 256)):
            ref, _ = frame_votes(d, r, None, nf, ratio, max_d, feature_offsets=off)
            got = frame_vote_counts(d, r, nf, ratio, max_d, feature_offsets=off)
            np.testing.assert_array_equal(got, ref)
            assert ref.sum() > 0
    kernel_mode("numpy")
    np.testing.assert_array_equal(frame_vote_counts(dist, rows, 5, feature_offsets=offsets),
                                  [2, 1, 0, 1, 0])


def _clustered_map(rng, n_frames=30, per_frame=60, n_queries=200):
    """Map frames of noisy copies of query descriptors (so that real matches exist), the
    rest random; returns query descriptors, map descriptors and frame of each map row."""
    queries = rng.integers(0, 256, (n_queries, 32), dtype=np.uint8)
    rows, frame = [], []
    for f in range(n_frames):
        src = queries[rng.choice(n_queries, per_frame // 2, replace=False)]
        flips = np.packbits(rng.random((len(src), 256)) < rng.uniform(0.02, 0.3), axis=1)
        noise = rng.integers(0, 256, (per_frame - len(src), 32), dtype=np.uint8)
        rows.append(np.concatenate([src ^ flips, noise]))
        frame += [f] * per_frame
    return queries, np.ascontiguousarray(np.concatenate(rows)), np.array(frame)


def _exact_per_frame_votes(queries, desc, frame, n_frames, ratio, max_distance):
    """Reference: OpenCV's 2-NN per frame and Lowe's test (what exact retrieval does)."""
    import cv2

    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    out = {}
    for f in range(n_frames):
        sel = np.flatnonzero(frame == f)
        for pair in bf.knnMatch(queries, desc[sel], k=2):
            m, n = pair
            if m.distance <= max_distance and m.distance < ratio * n.distance:
                out[(f, m.queryIdx)] = int(sel[m.trainIdx])
    return out


def test_frame_votes_with_every_neighbour_equals_the_exact_per_frame_test():
    """With the whole map in each k-NN list the per-frame rule is exactly Lowe's test in
    every frame; with k = 8 it only ever drops matches (the k-th distance is a lower bound
    of a frame's missing second best), never adds one."""
    rng = np.random.default_rng(11)
    n_frames = 30
    queries, desc, frame = _clustered_map(rng, n_frames)
    ref = _exact_per_frame_votes(queries, desc, frame, n_frames, 0.8, 64)
    assert len(ref) > 500  # the map has real matches in many frames
    flat = build_index("flat", desc)
    dist, rows = flat.search(queries, len(desc))
    votes, matches = frame_votes(dist, rows, frame, n_frames, ratio=0.8, max_distance=64)
    got = {(int(f), int(q)): int(r) for f, q, r in matches}
    assert set(got) == set(ref)
    # the matched row is a nearest one of its frame (ties may pick another equal row)
    d = lambda q, r: int(np.unpackbits(queries[q] ^ desc[r]).sum())  # noqa: E731
    assert all(d(q, got[(f, q)]) == d(q, r) for (f, q), r in ref.items())
    np.testing.assert_array_equal(votes, np.bincount([f for f, _ in ref], minlength=n_frames))
    dist8, rows8 = flat.search(queries, 8)
    v8, m8 = frame_votes(dist8, rows8, frame, n_frames, ratio=0.8, max_distance=64)
    assert {(int(f), int(q)) for f, q, _ in m8} <= set(ref)
    assert (v8 <= votes).all() and v8.sum() > 0
    # the same from feature_offsets (frames found by binary search), with every odd
    # frame empty: frame f becomes 2f
    offsets = np.repeat(np.searchsorted(frame, np.arange(n_frames + 1)), 2)[1:]
    v2, m2 = frame_votes(dist8, rows8, None, 2 * n_frames, ratio=0.8, max_distance=64,
                         feature_offsets=offsets)
    np.testing.assert_array_equal(v2[::2], v8)
    assert not v2[1::2].any()
    np.testing.assert_array_equal(m2[:, 0], 2 * m8[:, 0])
    np.testing.assert_array_equal(m2[:, 1:], m8[:, 1:])


def test_frame_votes_edge_cases():
    ff = np.array([0, 1])
    v, mt = frame_votes(np.zeros((0, 3), np.int32), np.zeros((0, 3), np.int64), ff, 2)
    assert v.tolist() == [0, 0] and mt.shape == (0, 3)
    v, mt = frame_votes(np.full((2, 2), MISSING_DISTANCE), np.full((2, 2), -1), ff, 2)
    assert v.tolist() == [0, 0] and mt.shape == (0, 3)
    with pytest.raises(ValueError):
        frame_votes(np.zeros((1, 2)), np.zeros((1, 3), np.int64), ff, 2)
    with pytest.raises(ValueError):
        frame_votes(np.zeros((1, 1)), np.array([[5]]), ff, 2)
    with pytest.raises(ValueError, match="past feature_offsets"):
        frame_votes(np.zeros((1, 1)), np.array([[5]]), None, 2, feature_offsets=[0, 1, 2])
    with pytest.raises(ValueError, match="feature_frame or feature_offsets"):
        frame_votes(np.zeros((1, 1)), np.array([[1]]), None, 2)


def test_ivf_scan_kernel_equals_brute_force_and_faiss(clustered, kernel_mode):
    """The compiled scan gives the k nearest of the probed lists by (distance, row), as
    brute force over those lists does, on one thread or two; without the kernel faiss'
    IndexBinaryIVF scans a copy of the same lists: the same distances, and the same rows
    but for ties at the k-th distance, which it breaks its own way."""
    from reloc.core import kernels

    assert kernels.enabled(), "numba is part of the test extra"
    desc, _, queries = clustered
    idx = build_index("ivf", desc, nlist=64, nprobe=2)
    got = idx.search(queries, 8)
    set_num_threads(2)  # the queries split over two scanning threads
    try:
        for a, b in zip(idx.search(queries, 8), got, strict=True):
            np.testing.assert_array_equal(a, b)
    finally:
        set_num_threads(1)
    a = idx.arrays()
    off, code_rows = a["list_offsets"], a["code_rows"]
    _, lists = idx._index.search(queries, 2)
    for i in range(0, len(queries), 37):
        cand = np.concatenate([code_rows[off[li]:off[li + 1]] for li in lists[i]])
        d = hamming(queries[i:i + 1], desc[cand])[0]
        best = np.lexsort((cand, d))[:8]
        np.testing.assert_array_equal(got[0][i], d[best])
        np.testing.assert_array_equal(got[1][i], cand[best])
    kernel_mode("numpy")
    fa_dist, fa_rows = idx.search(queries, 8)
    np.testing.assert_array_equal(fa_dist, got[0])
    below = got[0] < got[0][:, -1:]  # not tied with the k-th
    for i in range(len(queries)):
        assert set(fa_rows[i][below[i]]) == set(got[1][i][below[i]])
    assert (fa_rows != got[1]).any(axis=1).sum() < len(queries) // 2
