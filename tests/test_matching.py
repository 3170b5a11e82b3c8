"""Ratio-tested matching and retrieval: the vectorised exact search against OpenCV's
per-frame matcher (what ``--retrieval exact`` did before), on real map descriptors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from reloc.io.images import read_gray
from reloc.mapfile.mapdb import read_map
from reloc.retrieval.matching import Retriever, hamming_distances, match_frame, ratio_matches


def _bf_ratio(query, train, ratio, max_distance):
    """The old exact matcher: BFMatcher knnMatch k=2 per frame, Lowe's test."""
    out = []
    for pair in cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(query, train, k=2):
        if len(pair) < 2:
            continue
        m, n = pair
        if m.distance <= max_distance and m.distance < ratio * n.distance:
            out.append((m.queryIdx, m.trainIdx, int(m.distance)))
    return np.array(out, np.int64).reshape(-1, 3)


@pytest.fixture(scope="module")
def fr1_query(fr1_map, fr1_dir):
    data = read_map(fr1_map)
    from reloc.features.orb import extract

    img = read_gray(fr1_dir / data.heldout.rgb[3])
    _, desc = extract(img, data.orb_config)
    return data, desc


@pytest.mark.parametrize("ratio,max_distance", [(0.8, 64), (0.9, 100), (0.6, 40)])
def test_ratio_matches_equal_opencv_per_frame(fr1_query, ratio, max_distance):
    data, desc = fr1_query
    n_checked = 0
    for f in (0, 7, data.n_frames // 2, data.n_frames - 1):
        train = data.features.descriptors[data.frame_slice(f)]
        q, t, d = ratio_matches(desc, train, ratio, max_distance)
        ref = _bf_ratio(desc, train, ratio, max_distance)
        np.testing.assert_array_equal(np.stack([q, t, d], axis=1), ref)
        n_checked += len(ref)
    assert n_checked > 100


def test_exact_retrieval_ranks_as_the_per_frame_loop(fr1_query):
    """Same frames, same order, same matches as matching every frame with OpenCV."""
    data, desc = fr1_query
    cands = Retriever(data, "exact").rank(desc, top_k=8, ratio=0.8, max_distance=64)
    ref = []
    for f in range(data.n_frames):
        m = _bf_ratio(desc, data.features.descriptors[data.frame_slice(f)], 0.8, 64)
        ref.append((-len(m), f, m))
    ref.sort(key=lambda r: (r[0], r[1]))
    assert [c.frame for c in cands] == [f for _, f, _ in ref[:8]]
    for c, (neg, f, m) in zip(cands, ref, strict=False):
        assert c.votes == -neg == c.n_matches
        np.testing.assert_array_equal(c.query_idx, m[:, 0])
        np.testing.assert_array_equal(c.map_rows, m[:, 1] + data.frame_slice(f).start)


def test_index_candidates_are_matched_in_full(fr1_query):
    """The index only picks the frames; their matches are the exact per-frame ones."""
    data, desc = fr1_query
    retr = Retriever(data, "index")
    cands = retr.rank(desc, top_k=5)
    assert cands and all(not c.matched for c in cands)
    for c in cands:
        full = retr.match(desc, c)
        ref = match_frame(desc, data, c.frame)
        np.testing.assert_array_equal(full.query_idx, ref.query_idx)
        np.testing.assert_array_equal(full.map_rows, ref.map_rows)
        assert full.votes == c.votes and full.n_matches >= 0.5 * c.votes


def test_mutual_keeps_only_mutual_nearest(fr1_query):
    data, desc = fr1_query
    f = data.n_frames // 3
    train = data.features.descriptors[data.frame_slice(f)]
    m = match_frame(desc, data, f, mutual=True)
    plain = match_frame(desc, data, f)
    assert 0 < m.n_matches <= plain.n_matches
    back = cv2.BFMatcher(cv2.NORM_HAMMING).match(train, desc)
    nearest_query = {b.queryIdx: b.trainIdx for b in back}
    for q, r in zip(m.query_idx, m.map_rows - data.frame_slice(f).start, strict=True):
        assert nearest_query[int(r)] == q


def test_hamming_distances_against_bit_count():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    ref = [bin(int.from_bytes((x ^ y).tobytes(), "big")).count("1")
           for x, y in zip(a, b, strict=True)]
    assert hamming_distances(a, b).tolist() == ref
    assert ratio_matches(a, b[:1], 0.8, 64)[0].size == 0  # one train row: no ratio test


def test_search_with_its_own_thread_count_restores_the_callers(fr1_map):
    """A query's half-pyramid searches use one faiss thread; the calling thread's own
    setting (what later searches and matches use) is left as it was."""
    import faiss

    from reloc.localization.localize import load_localizer

    loc = load_localizer(fr1_map)
    desc = loc.data.features.descriptors[:300]
    faiss.omp_set_num_threads(2)
    d1, r1 = loc.retriever.search(desc, 4, threads=1)
    assert faiss.omp_get_max_threads() == 2
    d2, r2 = loc.retriever.search(desc, 4)
    assert np.array_equal(d1, d2) and np.array_equal(r1, r2)
    assert (r1[:, 0] == np.arange(300)).mean() > 0.95  # each map descriptor finds itself
