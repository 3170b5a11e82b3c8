"""Candidate views and ratio-tested Hamming matches between a query and the map.

Two retrieval modes rank the map frames (``Retriever.rank``):

* ``exact`` -- every map frame is matched in full, in turn (the seed paper's
  method, vectorised: one 2-NN Hamming search per frame, ``faiss.knn_hamming``),
  and frames are ranked by the number of matches that pass the ratio test. Cost
  grows linearly with the map (~1-2 ms per frame of 1000 features).
* ``index`` -- one k-NN search of all query descriptors in a binary index over
  all map descriptors (``reloc.retrieval.index``); the ratio test is applied per map frame
  among the neighbours (``reloc.retrieval.index.frame_votes``) and frames are ranked by
  those votes. The top frames are then matched in full like ``exact``
  (``Retriever.match``), so both modes verify the same kind of matches.

A candidate's matches (``match_frame``) are (query keypoint, map feature row)
pairs, at most one per query keypoint: the nearest of the frame's descriptors
when it is closer than ``ratio`` times the second nearest and within
``max_distance``. The optional mutual check keeps a pair only if the query
descriptor is also the nearest query descriptor of that map feature.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import Enum

import numpy as np

from reloc.mapfile.mapdb import MapData

logger = logging.getLogger(__name__)


class RetrievalMode(str, Enum):
    EXACT = "exact"
    INDEX = "index"


@dataclass
class Candidate:
    """A map frame with its retrieval votes and (once matched) its matches.

    frame: mapped-frame number (row of ``MapData.frames``); votes: retrieval score
    (ratio-tested matches, exact or through the index); query_idx (P,) int64 query
    keypoint indices; map_rows (P,) int64 rows of ``MapData.features``; distances
    (P,) int32 Hamming distances. ``matched`` is False until ``Retriever.match``.
    """

    frame: int
    votes: int
    query_idx: np.ndarray
    map_rows: np.ndarray
    distances: np.ndarray
    matched: bool = True

    @property
    def n_matches(self) -> int:
        return len(self.query_idx)

    def subset(self, keep: np.ndarray) -> Candidate:
        return Candidate(self.frame, self.votes, self.query_idx[keep], self.map_rows[keep],
                         self.distances[keep], self.matched)


_EMPTY = np.zeros(0, np.int64)

if hasattr(np, "bitwise_count"):  # numpy >= 2.0
    def _popcount_rows(x: np.ndarray) -> np.ndarray:
        if x.shape[-1] % 8 == 0 and x.flags.c_contiguous:  # 8 bytes per count
            x = x.view(np.uint64)
        return np.bitwise_count(x).sum(axis=-1, dtype=np.int32)
else:  # pragma: no cover - numpy 1.x
    _POPCOUNT8 = np.array([bin(i).count("1") for i in range(256)], np.int32)

    def _popcount_rows(x: np.ndarray) -> np.ndarray:
        return _POPCOUNT8[x].sum(axis=-1, dtype=np.int32)


def hamming_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances (...,) int32 between descriptor rows a[...] and b[...] (..., 32) uint8."""
    return _popcount_rows(np.bitwise_xor(a, b))


def ratio_matches(query_desc: np.ndarray, train_desc: np.ndarray, ratio: float,
                  max_distance: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lowe-ratio matches of every query descriptor among ``train_desc`` (2-NN, Hamming).

    A query descriptor matches its nearest train descriptor (distance d1) when
    ``d1 <= max_distance`` and ``d1 < ratio * d2`` (d2: the second nearest); with
    fewer than two train descriptors nothing matches. Returns (query_idx,
    train_idx, distance) arrays, ascending in query_idx. The same decisions as
    OpenCV's ``BFMatcher(NORM_HAMMING).knnMatch(k=2)`` followed by the test.
    """
    import faiss

    if len(query_desc) == 0 or len(train_desc) < 2:
        return _EMPTY, _EMPTY, np.zeros(0, np.int32)
    dist, idx = faiss.knn_hamming(np.ascontiguousarray(query_desc),
                                  np.ascontiguousarray(train_desc), 2)
    d1, d2 = dist[:, 0], dist[:, 1]
    ok = (d1 <= max_distance) & (d1 < ratio * d2)
    q = np.flatnonzero(ok)
    return q.astype(np.int64), idx[q, 0].astype(np.int64), d1[q].astype(np.int32)


def nearest_query(query_desc: np.ndarray, map_desc: np.ndarray) -> np.ndarray:
    """For each map descriptor the index (M,) of its nearest query descriptor."""
    import faiss

    if len(map_desc) == 0:
        return _EMPTY
    _, idx = faiss.knn_hamming(np.ascontiguousarray(map_desc),
                               np.ascontiguousarray(query_desc), 1)
    return idx[:, 0].astype(np.int64)


def match_frame(query_desc: np.ndarray, data: MapData, frame: int, *, ratio: float = 0.8,
                max_distance: int = 64, mutual: bool = False, votes: int | None = None
                ) -> Candidate:
    """The ratio-tested matches of the query to one map frame (all its descriptors)."""
    sl = data.frame_slice(frame)
    desc = data.features.descriptors[sl]
    q, t, d = ratio_matches(query_desc, desc, ratio, max_distance)
    if mutual and len(q):
        keep = nearest_query(query_desc, desc[t]) == q
        q, t, d = q[keep], t[keep], d[keep]
    rows = t + sl.start
    return Candidate(int(frame), len(q) if votes is None else int(votes), q, rows, d)


class Retriever:
    """Ranks map frames for a query and matches the candidates in full."""

    def __init__(self, data: MapData, mode: RetrievalMode | str = RetrievalMode.INDEX):
        self.data = data
        self.mode = RetrievalMode(mode)
        self._index = None
        self.faiss_threads = 1
        if self.mode is RetrievalMode.INDEX:
            from reloc.retrieval.index import (
                DEFAULT_INDEX,
                build_index,
                default_threads,
                load_map_index,
            )

            self.faiss_threads = default_threads()  # read once; set in each searching thread
            self._index = load_map_index(data)
            if self._index is None:
                logger.warning("map has no stored index; building a %s index in memory "
                               "(rebuild the map to store one)", DEFAULT_INDEX)
                self._index = build_index(DEFAULT_INDEX, data.features.descriptors)

    def search(self, query_desc: np.ndarray, knn: int, *, threads: int | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """``index`` mode: the ``knn`` nearest map descriptors of each query descriptor,
        (distances (M, knn), map rows (M, knn)). ``threads``: faiss threads for this call
        (None: ``faiss_threads``), set in the calling thread and restored after it."""
        assert self._index is not None, "search needs index retrieval"
        from reloc.retrieval.index import threads_here

        with threads_here(self.faiss_threads if threads is None else threads):
            return self._index.search(query_desc, knn)

    def rank(self, query_desc: np.ndarray, *, top_k: int = 5, ratio: float = 0.8,
             max_distance: int = 64, knn: int = 8, mutual: bool = False,
             votes: np.ndarray | None = None) -> list[Candidate]:
        """The ``top_k`` frames with most votes (ties: lower frame first), best first,
        frames without a vote left out. ``exact`` candidates come matched (their votes
        are their matches); ``index`` candidates are matched by ``match``. ``votes``
        (index mode): ``self.votes(self.search(query_desc, knn), ...)`` when it is
        already known (e.g. added up over chunks of the descriptors)."""
        if len(query_desc) == 0:
            return []
        if self.mode is RetrievalMode.EXACT:
            cands = [match_frame(query_desc, self.data, f, ratio=ratio,
                                 max_distance=max_distance)
                     for f in range(self.data.n_frames)]
            cands.sort(key=lambda c: (-c.votes, c.frame))
            cands = [c for c in cands[:top_k] if c.votes > 0]
            if mutual:
                cands = [self.match(query_desc, c, ratio=ratio, max_distance=max_distance,
                                    mutual=True) for c in cands]
            return cands
        from reloc.retrieval.index import top_frames

        if votes is None:
            votes = self.votes(self.search(query_desc, knn), ratio=ratio,
                               max_distance=max_distance)
        return [Candidate(int(f), int(votes[f]), _EMPTY, _EMPTY, np.zeros(0, np.int32),
                          matched=False) for f in top_frames(votes, top_k)]

    def votes(self, knn_lists: tuple[np.ndarray, np.ndarray], *, ratio: float = 0.8,
              max_distance: int = 64) -> np.ndarray:
        """Votes (n_frames,) int64 of the query descriptors whose k-NN lists (distances,
        map rows) (M, k) are given (``reloc.retrieval.index.frame_votes``)."""
        from reloc.retrieval.index import frame_vote_counts

        dist, rows = knn_lists
        return frame_vote_counts(dist, rows, self.data.n_frames, ratio=ratio,
                                 max_distance=max_distance,
                                 feature_offsets=self.data.feature_offsets)

    def match(self, query_desc: np.ndarray, cand: Candidate, *, ratio: float = 0.8,
              max_distance: int = 64, mutual: bool = False) -> Candidate:
        """``cand`` with its full ratio-tested matches (as exact retrieval finds them)."""
        if cand.matched and not mutual:
            return cand
        return match_frame(query_desc, self.data, cand.frame, ratio=ratio,
                           max_distance=max_distance, mutual=mutual, votes=cand.votes)
