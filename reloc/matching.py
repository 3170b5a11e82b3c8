"""Candidate views and ratio-tested Hamming matches between a query and the map.

Two retrieval modes share one interface (``Retriever.candidates``):

* ``exact`` -- the seed paper's method: every map frame is matched in turn
  (2-NN Hamming per frame, Lowe ratio test), frames are ranked by the number of
  matches that pass. Cost grows linearly with the map.
* ``index`` -- one k-NN search of all query descriptors in a binary index over
  all map descriptors (``reloc.index``), the ratio test applied per map frame
  among the neighbours (``reloc.index.frame_votes``), frames ranked by votes.
  The neighbours found become the matches; no frame is matched again.

A candidate's matches are (query keypoint, map feature row) pairs, at most one
per query keypoint. The optional mutual check keeps a pair only if the query
descriptor is also the nearest query descriptor of that map feature.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np

from reloc.mapdb import MapData

logger = logging.getLogger(__name__)


class RetrievalMode(str, Enum):
    EXACT = "exact"
    INDEX = "index"


@dataclass
class Candidate:
    """A map frame with its ratio-tested matches to the query.

    frame: mapped-frame number (row of ``MapData.frames``); query_idx (P,) int64
    query keypoint indices; map_rows (P,) int64 rows of ``MapData.features``;
    distances (P,) int32 Hamming distances.
    """

    frame: int
    query_idx: np.ndarray
    map_rows: np.ndarray
    distances: np.ndarray

    @property
    def votes(self) -> int:
        return len(self.query_idx)


def _hamming_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances between rows a[i] and b[i] (both (P, 32) uint8)."""
    x = np.bitwise_xor(a, b)
    return np.unpackbits(x, axis=1).sum(axis=1).astype(np.int32)


def mutual_filter(query_desc: np.ndarray, map_desc: np.ndarray, cand: Candidate) -> Candidate:
    """Keep matches whose map descriptor's nearest query descriptor is the matched one."""
    if cand.votes == 0:
        return cand
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    back = bf.match(map_desc[cand.map_rows], query_desc)
    nearest = np.array([m.trainIdx for m in back], dtype=np.int64)
    keep = nearest == cand.query_idx
    return Candidate(cand.frame, cand.query_idx[keep], cand.map_rows[keep], cand.distances[keep])


class Retriever:
    """Ranks map frames for a query and returns the top-K candidates with matches."""

    def __init__(self, data: MapData, mode: RetrievalMode | str = RetrievalMode.INDEX):
        self.data = data
        self.mode = RetrievalMode(mode)
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._index = None
        if self.mode is RetrievalMode.INDEX:
            from reloc.index import DEFAULT_INDEX, build_index, load_index, use_default_threads

            use_default_threads()
            if data.index_blob is not None and data.index_kind:
                self._index = load_index(data.index_kind, data.index_blob, data.index_params,
                                         descriptors=data.features.descriptors)
            else:
                logger.warning("map has no stored index; building a %s index in memory "
                               "(rebuild the map to store one)", DEFAULT_INDEX)
                self._index = build_index(DEFAULT_INDEX, data.features.descriptors)

    def candidates(
        self, query_desc: np.ndarray, *, top_k: int = 5, ratio: float = 0.8,
        max_distance: int = 64, knn: int = 8, mutual: bool = False,
    ) -> list[Candidate]:
        """Top-K candidate frames by ratio-tested votes, best first."""
        if len(query_desc) == 0:
            return []
        if self.mode is RetrievalMode.EXACT:
            cands = self._exact(query_desc, ratio, max_distance)
        else:
            cands = self._indexed(query_desc, ratio, max_distance, knn, top_k)
        cands.sort(key=lambda c: (-c.votes, c.frame))
        cands = [c for c in cands[:top_k] if c.votes > 0]
        if mutual:
            desc = self.data.features.descriptors
            cands = [mutual_filter(query_desc, desc, c) for c in cands]
        return cands

    def _exact(self, query_desc: np.ndarray, ratio: float, max_distance: int) -> list[Candidate]:
        desc = self.data.features.descriptors
        offsets = self.data.feature_offsets
        out = []
        for f in range(self.data.n_frames):
            lo, hi = int(offsets[f]), int(offsets[f + 1])
            if hi - lo < 2:
                continue
            knn = self._bf.knnMatch(query_desc, desc[lo:hi], k=2)
            q_idx, rows, dists = [], [], []
            for pair in knn:
                if len(pair) < 2:
                    continue
                m, n = pair
                if m.distance <= max_distance and m.distance < ratio * n.distance:
                    q_idx.append(m.queryIdx)
                    rows.append(lo + m.trainIdx)
                    dists.append(m.distance)
            out.append(Candidate(f, np.asarray(q_idx, np.int64), np.asarray(rows, np.int64),
                                 np.asarray(dists, np.int32)))
        return out

    def _indexed(self, query_desc: np.ndarray, ratio: float, max_distance: int,
                 knn: int, top_k: int) -> list[Candidate]:
        from reloc.index import frame_votes, top_frames

        assert self._index is not None
        dist, rows = self._index.search(query_desc, knn)
        votes, matches = frame_votes(dist, rows, None, self.data.n_frames, ratio=ratio,
                                     max_distance=max_distance,
                                     feature_offsets=self.data.feature_offsets)
        out = []
        for f in top_frames(votes, top_k):
            lo, hi = np.searchsorted(matches[:, 0], [f, f + 1])  # matches sorted by frame
            q = matches[lo:hi, 1]
            r = matches[lo:hi, 2]
            # the Hamming distance of each pair, looked up in the neighbour lists
            column = (rows[q] == r[:, None]).argmax(axis=1)
            out.append(Candidate(int(f), q.copy(), r.copy(), dist[q, column].astype(np.int32)))
        return out
