"""
Give freed heap memory back to the operating system while a traverse streams.

Streaming a traverse allocates and frees tens of MB per frame batch (activations, counts) from
several threads (onnxruntime, torch, numba); glibc keeps such freed blocks in per-thread arenas,
so the resident size drifted up by up to ~2 MB per frame and varied from run to run (900 frames
of ``vdna-pr-map``: 1.3 to 2.6 GB peak) although the live data grow by one descriptor per
window. ``malloc_trim`` after each batch of windows returns those blocks (1.30 and 1.34 GB in
two runs). Elsewhere than glibc it is a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util

try:
    _trim = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6').malloc_trim
    _trim.argtypes = [ctypes.c_size_t]
except (OSError, AttributeError):  # not glibc: nothing to trim
    _trim = None


def release_free_memory() -> None:
    """Return the heap's free blocks to the operating system (glibc ``malloc_trim``)."""
    if _trim is not None:
        _trim(0)
