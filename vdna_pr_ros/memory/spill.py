"""
Window descriptors kept on disk while a map is built, and passes over them that stay small.

A map of 20,000 windows of the all-neuron quantile code is 3 GB of descriptors. Map building
streams them into a scratch file (:class:`DiskRows`: plain appends, so the kernel's page cache
holds them, not this process) and reads them back as a read-only ``np.memmap``. Every later
pass over the whole array (the finite check, normalisation statistics, the checksum, the save)
goes a chunk at a time and hands each chunk's pages back (:func:`release_pages`): file-backed
pages a process has touched count in its resident size until it drops them. ``torch.save``
touches a record's bytes (its CRC) just before writing them, so a map file written through
:class:`ReleasingWriter` with its descriptors in chunk-sized tensors never has more than one
chunk resident.
"""

from __future__ import annotations

import mmap
from pathlib import Path
from typing import BinaryIO, Iterator

import numpy as np

#: Rows per chunk of a pass over spilled descriptors (~64 MB of 37,376-float rows).
CHUNK_BYTES = 64 << 20


class DiskRows:
    """Float32 rows of width ``dim`` appended to a file; :meth:`array` maps them back."""

    def __init__(self, path: Path) -> None:
        """Create (truncate) the spool file ``path``."""
        self.path = Path(path)
        self._file: BinaryIO | None = open(self.path, 'wb')
        self.n, self.dim = 0, None

    def add(self, rows: np.ndarray) -> None:
        """Append (n, dim) rows."""
        rows = np.ascontiguousarray(rows, np.float32).reshape(len(rows), -1)
        if self.dim is None:
            self.dim = rows.shape[1]
        self._file.write(memoryview(rows).cast('B'))
        self.n += len(rows)

    def array(self) -> np.ndarray:
        """Close the file and return its rows as a read-only memory map."""
        if self._file is not None:
            self._file.close()
            self._file = None
        if not self.n:
            return np.zeros((0, self.dim or 0), np.float32)
        return np.memmap(self.path, np.float32, 'r', shape=(self.n, self.dim))


def _mapping(arr: np.ndarray) -> tuple[mmap.mmap, int] | None:
    """Return the mmap under ``arr`` (a memmap or a view of one) and ``arr``'s offset in it."""
    base = arr
    while base is not None and not isinstance(getattr(base, '_mmap', None), mmap.mmap):
        base = getattr(base, 'base', None)
    if base is None:
        return None
    mapped = base._mmap
    return mapped, arr.ctypes.data - _address(mapped)


def _address(mapped: mmap.mmap) -> int:
    # the address of the mapping's first byte, through a zero-copy buffer view
    return np.frombuffer(mapped, np.uint8, count=1).ctypes.data


def _drop(mapped: mmap.mmap, lo: int, hi: int) -> None:
    """Drop bytes ``[lo, hi)`` of a mapping from this process (page-aligned, clipped)."""
    lo -= lo % mmap.PAGESIZE
    hi = min(hi, len(mapped))
    if hi > lo:
        mapped.madvise(mmap.MADV_DONTNEED, lo, hi - lo)


def release_pages(arr: np.ndarray, start_row: int = 0, stop_row: int | None = None) -> None:
    """Drop rows ``start_row:stop_row`` of a memory-mapped ``arr`` from memory (else no-op)."""
    found = _mapping(arr)
    if found is None or arr.ndim == 0 or not arr.size:
        return
    mapped, offset = found
    row = arr.strides[0]
    stop_row = arr.shape[0] if stop_row is None else min(stop_row, arr.shape[0])
    _drop(mapped, offset + start_row * row, offset + stop_row * row)


def _step(arr: np.ndarray, chunk_bytes: int | None) -> int:
    """Rows per chunk of about ``chunk_bytes`` (default :data:`CHUNK_BYTES`)."""
    return max(1, (chunk_bytes or CHUNK_BYTES) // max(1, arr.strides[0] if arr.ndim else 1))


def row_chunks(arr: np.ndarray, chunk_bytes: int | None = None,
               rows: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(start, rows)`` chunks (``rows`` each, else ~``chunk_bytes``); mapped ones drop."""
    step = rows or _step(arr, chunk_bytes)
    for start in range(0, arr.shape[0], step):
        yield start, arr[start:start + step]
        release_pages(arr, start, start + step)


def chunked_rows(arr: np.ndarray, chunk_bytes: int | None = None) -> list[np.ndarray]:
    """``arr`` as consecutive row views of at most ``chunk_bytes`` each (for a map file)."""
    step = _step(arr, chunk_bytes)
    return [arr[i:i + step] for i in range(0, arr.shape[0], step)] or [arr]


def is_mapped(arr: np.ndarray) -> bool:
    """Whether ``arr`` lies in a memory map (e.g. spilled descriptors)."""
    return _mapping(arr) is not None


class MappedPages:
    """The memory maps under some arrays; :meth:`release` drops a byte range lying in one."""

    def __init__(self, arrays: list[np.ndarray]) -> None:
        """Find the maps of ``arrays`` (arrays that are not mapped are ignored)."""
        self._maps = []
        for arr in arrays:
            found = _mapping(arr)
            if found is not None:
                self._maps.append((found[0], _address(found[0])))

    def release(self, addr: int, nbytes: int) -> None:
        """Drop the pages of ``[addr, addr + nbytes)`` if they belong to one of the maps."""
        for mapped, base in self._maps:
            if base <= addr < base + len(mapped):
                _drop(mapped, addr - base, addr - base + nbytes)
                return

    def release_array(self, arr: np.ndarray) -> None:
        """Drop the pages of ``arr`` (a view into one of the maps, or any other array)."""
        if self._maps and arr.size:
            self.release(arr.ctypes.data, arr.nbytes)


class ReleasingWriter:
    """A binary file for ``torch.save`` that drops each written buffer's mapped pages."""

    def __init__(self, file: BinaryIO, pages: MappedPages) -> None:
        """Write to ``file``, releasing buffers that lie in ``pages``' maps."""
        self.file, self.pages = file, pages

    def write(self, data) -> int:
        """Write ``data``; torch.save hands each record's bytes in place, so drop them after."""
        view = memoryview(data).cast('B')
        written = self.file.write(view)
        if view.nbytes:
            self.pages.release(np.frombuffer(view, np.uint8, count=1).ctypes.data, view.nbytes)
        return written

    def flush(self) -> None:
        """Flush the file."""
        self.file.flush()
