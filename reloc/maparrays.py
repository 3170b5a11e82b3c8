"""The per-feature arrays of a map of format version 3, as ``reloc.mapdb.read_map`` gives them.

``CheckedArray``: a stored dataset, read-only (a memory map of the file, or read into
memory), whose bytes are split into ``block_bytes`` blocks with a SHA-256 digest each
(stored in the map, and checked when the map is opened). A block is checked against
its digest the first time a read touches it: indexing (``a[rows]``, ``a[lo:hi]``,
``a[rows, cols]``), ``np.asarray(a)`` (all blocks), or ``check_ranges`` (the
retrieval index, before it scans lists). A damaged block raises ``MapError`` naming
the file and the dataset, before any of its values are returned.

``DerivedArray``: rows computed on read from stored ones (depth and camera-frame
points from the world points and the frame's pose; keypoints from their stored
columns; descriptors through the storage order of the index). Indexing takes the
same keys; ``np.asarray`` computes every row.

Both have ``shape``, ``dtype``, ``ndim`` and ``len`` like the arrays they stand for.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from reloc.errors import MapError

DIGEST_BYTES = 32
_CHUNK_ROWS = 1 << 20  # rows per step when a whole derived array is computed


def _rows_of(key: Any, n: int) -> tuple[Any, tuple, bool]:
    """(row selector, the rest of the key, scalar?) of an index key."""
    rest: tuple = ()
    if isinstance(key, tuple):
        key, rest = (key[0], key[1:]) if key else (slice(None), ())
    scalar = isinstance(key, (int, np.integer))
    return key, rest, scalar


class BlockHasher:
    """SHA-256 digests of consecutive ``block_bytes`` blocks of the bytes fed to it."""

    def __init__(self, block_bytes: int):
        self.block = int(block_bytes)
        self._pending = b""
        self._out: list[bytes] = []

    def update(self, arr: np.ndarray) -> None:
        mv = memoryview(np.ascontiguousarray(arr)).cast("B")
        if self._pending:
            need = self.block - len(self._pending)
            self._pending += bytes(mv[:need])
            mv = mv[need:]
            if len(self._pending) < self.block:
                return
            self._out.append(hashlib.sha256(self._pending).digest())
            self._pending = b""
        full = len(mv) // self.block * self.block
        for i in range(0, full, self.block):
            self._out.append(hashlib.sha256(mv[i:i + self.block]).digest())
        self._pending = bytes(mv[full:])

    def digests(self) -> np.ndarray:
        """(blocks, 32) uint8, the last block partial."""
        out = self._out + ([hashlib.sha256(self._pending).digest()] if self._pending else [])
        return np.frombuffer(b"".join(out), np.uint8).reshape(-1, DIGEST_BYTES).copy()


class CheckedArray:
    """A stored dataset whose blocks are checked on first read (see the module docstring).

    array: the dataset (C-contiguous); digests: (ceil(nbytes / block_bytes), 32) uint8;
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
        digests = np.asarray(digests, np.uint8)
        if digests.shape != (n_blocks, DIGEST_BYTES):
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
            for b in np.unique(todo):
                if self._ok[b]:
                    continue
                lo = int(b) * self.block
                got = hashlib.sha256(self._bytes[lo:lo + self.block]).digest()
                if got != self._digests[b].tobytes():
                    raise MapError(f"map file is damaged (block {int(b)} of /{self.name} "
                                   f"fails its checksum)", where=self.path,
                                   hint="rebuild it with reloc build-map")
                self._ok[b] = True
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
