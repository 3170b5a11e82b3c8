"""The per-feature arrays of a map of format version 3, as ``mapdb.read_map`` gives them.

``CheckedArray``: a stored dataset, read-only (a memory map of the file, or read into
memory), whose bytes are split into ``block_bytes`` blocks with a 64-bit checksum each
(``block_checksums``; the table is stored in the map and checked when it is opened). A
block is checked against its checksum the first time a read touches it: indexing
(``a[rows]``, ``a[lo:hi]``, ``a[rows, cols]``), ``np.asarray(a)`` (all blocks), or
``check_ranges`` (the retrieval index, before it scans lists). A damaged block raises
``MapError`` naming the file and the dataset, before any of its values are returned.

``DerivedArray``: rows computed on read from stored ones (depth and camera-frame
points from the world points and the frame's pose; keypoints from their stored
columns; descriptors through the storage order of the index). Indexing takes the
same keys; ``np.asarray`` computes every row.

Both have ``shape``, ``dtype``, ``ndim`` and ``len`` like the arrays they stand for.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from reloc.core.errors import MapError

CHECKSUM = "mul64-v1"  # the name of the block checksum below, stored in the map
_CHUNK_ROWS = 1 << 20  # rows per step when a whole derived array is computed
_PHI, _MIX = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xBF58476D1CE4E5B9)


@functools.cache
def _constants(words: int) -> tuple[np.ndarray, np.ndarray]:
    """The keys k_i and odd multipliers m_i of a block of ``words`` 64-bit words."""
    rng = np.random.default_rng(0x5EED)
    keys = rng.integers(0, 2**63, words, dtype=np.uint64) * np.uint64(2)
    mults = rng.integers(0, 2**63, words, dtype=np.uint64) * np.uint64(2) + np.uint64(1)
    return keys, mults


def _sums_numpy(words: np.ndarray, pos: np.ndarray, ids: np.ndarray, keys: np.ndarray,
                mults: np.ndarray) -> np.ndarray:
    """Twin of ``reloc.core.kernels.block_checksums``: the checksum of the block of words
    starting at word pos[t] * W, numbered ids[t]."""
    w = len(keys)
    out = np.empty(len(pos), np.uint64)
    with np.errstate(over="ignore"):
        for lo in range(0, len(pos), 256):
            x = words[pos[lo:lo + 256, None] * w + np.arange(w)]
            h = (ids[lo:lo + 256].astype(np.uint64) + np.uint64(1)) * _PHI
            h = h + ((x ^ keys) * mults).sum(axis=1, dtype=np.uint64)
            h ^= h >> np.uint64(29)
            h *= _MIX
            h ^= h >> np.uint64(32)
            out[lo:lo + 256] = h
    return out


def block_checksums(data: np.ndarray, block_bytes: int, blocks: np.ndarray,
                    first: int = 0) -> np.ndarray:
    """(B,) uint64 checksums of the ``block_bytes`` blocks ``blocks`` of the bytes
    ``data`` (1-D uint8; the last block zero-padded), numbered from ``first``: h =
    (id + 1) * phi + sum_i (w_i xor k_i) * m_i over the block's 64-bit words w_i (m_i
    odd, so any one flipped bit changes it), then splitmix64's finalizer. Not a
    cryptographic digest: it catches damage, not forgery. Compiled by ``reloc.core.kernels``
    when numba is there (~GB/s), else numpy."""
    from reloc.core import kernels

    w = block_bytes // 8
    keys, mults = _constants(w)
    blocks = np.asarray(blocks, np.int64)
    n_full = data.size // block_bytes
    sums = kernels.block_checksums if kernels.enabled() else _sums_numpy
    out = np.empty(len(blocks), np.uint64)
    full = blocks < n_full
    if full.any():
        words = data[:n_full * block_bytes].view(np.uint64)
        out[full] = sums(words, blocks[full], blocks[full] + first, keys, mults)
    if not full.all():  # the partial last block, zero-padded
        tail = np.zeros(block_bytes, np.uint8)
        tail[:data.size - n_full * block_bytes] = data[n_full * block_bytes:]
        out[~full] = sums(tail.view(np.uint64), np.zeros(1, np.int64),
                          np.array([n_full + first], np.int64), keys, mults)[0]
    return out


def _rows_of(key: Any, n: int) -> tuple[Any, tuple, bool]:
    """(row selector, the rest of the key, scalar?) of an index key."""
    rest: tuple = ()
    if isinstance(key, tuple):
        key, rest = (key[0], key[1:]) if key else (slice(None), ())
    scalar = isinstance(key, (int, np.integer))
    return key, rest, scalar


class BlockHasher:
    """Checksums (``block_checksums``) of consecutive ``block_bytes`` blocks of the bytes
    fed to it, in order."""

    def __init__(self, block_bytes: int):
        self.block = int(block_bytes)
        self._pending = np.zeros(0, np.uint8)
        self._out: list[np.ndarray] = []
        self._n = 0  # blocks done

    def update(self, arr: np.ndarray) -> None:
        data = np.ascontiguousarray(arr).reshape(-1).view(np.uint8)
        if self._pending.size:
            data = np.concatenate([self._pending, data])
        n_full = data.size // self.block
        if n_full:
            self._out.append(block_checksums(data[:n_full * self.block], self.block,
                                             np.arange(n_full), first=self._n))
            self._n += n_full
        self._pending = data[n_full * self.block:].copy()

    def digests(self) -> np.ndarray:
        """(blocks,) uint64, the last block partial."""
        out = list(self._out)
        if self._pending.size:
            out.append(block_checksums(self._pending, self.block, np.zeros(1, np.int64),
                                       first=self._n))
        return np.concatenate(out) if out else np.zeros(0, np.uint64)


class CheckedArray:
    """A stored dataset whose blocks are checked on first read (see the module docstring).

    array: the dataset (C-contiguous); digests: (ceil(nbytes / block_bytes),) uint64
    ``block_checksums``;
    name: its path in the file and path: the file, for the error message.
    """

    def __init__(self, array: np.ndarray, digests: np.ndarray, block_bytes: int, name: str,
                 path: Path | None):
        self.unchecked = array  # the values without any check (the retrieval kernel's view)
        self.shape, self.dtype, self.ndim = array.shape, array.dtype, array.ndim
        self.name, self.path, self.block = name, path, int(block_bytes)
        self._bytes = array.reshape(-1).view(np.uint8)
        self._row_bytes = array.itemsize * int(np.prod(array.shape[1:], dtype=np.int64))
        n_blocks = -(-self._bytes.size // self.block)
        if digests.dtype != np.uint64 or digests.shape != (n_blocks,):
            raise MapError(f"integrity table of /{name} has {digests.shape[0]} digests for "
                           f"{n_blocks} blocks", where=path,
                           hint="the map is damaged; rebuild it with reloc build-map")
        self._digests = digests
        self._ok = np.zeros(n_blocks, bool)
        self._all_ok = n_blocks == 0
        self._lock = threading.Lock()
        # unchecked blocks before block b (n_blocks+1,), for range look-ups; None: stale
        self._unchecked_before: np.ndarray | None = None

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def size(self) -> int:
        return self.unchecked.size

    @property
    def nbytes(self) -> int:
        return self.unchecked.nbytes

    def _check_blocks(self, blocks: np.ndarray) -> None:
        seen = self._ok[blocks]
        if seen.all():  # the common case once a map is warm: no sort, no copy
            return
        todo = blocks[~seen]
        with self._lock:
            todo = np.unique(todo)
            bad = block_checksums(self._bytes, self.block, todo) != self._digests[todo]
            if bad.any():
                raise MapError(f"map file is damaged (block {int(todo[bad][0])} of "
                               f"/{self.name} fails its checksum)", where=self.path,
                               hint="rebuild it with reloc build-map")
            self._ok[todo] = True
            self._all_ok = bool(self._ok.all())
            self._unchecked_before = None

    def check_all(self) -> None:
        if not self._all_ok:
            self._check_blocks(np.arange(len(self._ok)))

    def check_ranges(self, starts: np.ndarray, ends: np.ndarray) -> None:
        """Check the blocks of the rows [starts, ends) (arrays of one shape)."""
        if self._all_ok:
            return
        s = np.asarray(starts, np.int64).ravel()
        e = np.asarray(ends, np.int64).ravel()
        keep = e > s
        s, e = s[keep], e[keep]
        if len(s) == 0:
            return
        b0 = s * self._row_bytes // self.block
        b1 = (e * self._row_bytes - 1) // self.block
        before = self._unchecked_before
        if before is None:
            before = np.concatenate([[0], np.cumsum(~self._ok, dtype=np.int64)])
            self._unchecked_before = before
        if not np.any(before[b1 + 1] - before[b0]):  # every block already checked
            return
        counts = b1 - b0 + 1
        first = np.repeat(b0 - np.cumsum(counts) + counts, counts)
        self._check_blocks(first + np.arange(int(counts.sum())))

    def _check_rows(self, rows: np.ndarray) -> None:
        if self._all_ok or rows.size == 0:
            return
        r = rows.ravel().astype(np.int64, copy=False)
        if r.min() < 0:
            r = r % len(self)
        first = r * self._row_bytes
        self._check_blocks(first // self.block)
        if self.block % self._row_bytes:  # a row may end in the next block
            first += self._row_bytes - 1
            self._check_blocks(first // self.block)

    def __getitem__(self, key: Any) -> Any:
        sel, _, scalar = _rows_of(key, len(self))
        n = len(self)
        if isinstance(sel, slice):
            start, stop, _ = sel.indices(n)
            if stop > start:
                self.check_ranges(np.array([start]), np.array([stop]))
        elif scalar:
            self._check_rows(np.array([int(sel)]))
        elif sel is Ellipsis or sel is None:
            self.check_all()
        else:
            sel_arr = np.asarray(sel)
            self._check_rows(np.flatnonzero(sel_arr) if sel_arr.dtype == bool else sel_arr)
        return self.unchecked[key]

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        self.check_all()
        return self.unchecked if dtype is None else self.unchecked.astype(dtype)

    def __repr__(self) -> str:
        return f"<CheckedArray /{self.name} {self.shape} {self.dtype}>"


class DerivedArray:
    """Rows computed on read: ``fn(rows (R,) int64) -> (R, *tail)`` of ``dtype``."""

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray], n: int, tail: tuple[int, ...],
                 dtype: Any):
        self._fn = fn
        self.shape = (int(n), *tail)
        self.dtype = np.dtype(dtype)
        self.ndim = len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    def rows(self, rows: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows, np.int64)
        out = np.asarray(self._fn(rows.ravel()), self.dtype)
        return out.reshape(rows.shape + self.shape[1:])

    def __getitem__(self, key: Any) -> Any:
        sel, rest, scalar = _rows_of(key, len(self))
        n = len(self)
        if isinstance(sel, slice):
            rows = np.arange(*sel.indices(n), dtype=np.int64)
        elif scalar:
            i = int(sel)
            if not -n <= i < n:
                raise IndexError(f"index {i} is out of bounds for {n} rows")
            rows = np.array(i % n, np.int64)
        elif sel is Ellipsis:
            rows = np.arange(n, dtype=np.int64)
        else:
            sel_arr = np.asarray(sel)
            rows = np.flatnonzero(sel_arr) if sel_arr.dtype == bool else sel_arr.astype(np.int64)
            if rows.size and (rows.max() >= n or rows.min() < -n):
                raise IndexError(f"row index out of bounds for {n} rows")
            rows = rows % max(n, 1)
        out = self.rows(rows)
        if rest:
            out = out[(slice(None),) * rows.ndim + rest]
        return out

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        n = len(self)
        out = np.empty(self.shape, self.dtype)
        for lo in range(0, n, _CHUNK_ROWS):
            out[lo:lo + _CHUNK_ROWS] = self.rows(np.arange(lo, min(n, lo + _CHUNK_ROWS)))
        return out if dtype is None else out.astype(dtype)

    def __repr__(self) -> str:
        return f"<DerivedArray {self.shape} {self.dtype}>"
