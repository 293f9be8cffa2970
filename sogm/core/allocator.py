"""Process-wide memory allocator settings for repeated tensor work on the CPU."""

from __future__ import annotations

import ctypes
import ctypes.util

# glibc malloc: blocks up to this size come from the heap, and up to _TRIM_BYTES of freed heap stay mapped
_MMAP_MAX_BYTES, _TRIM_BYTES = 32 << 20, 256 << 20


def retain_freed_memory() -> bool:
    """Let glibc keep freed memory mapped for reuse (process-wide, inherited by forked DataLoader workers; True
    where it took effect).

    Why: the geometry and the networks allocate and free tensors of a few MB per call (candidate pairs, kernel
    distances, grids). By default glibc maps each such block fresh and unmaps it on free, so every prediction
    touched ~5.5k new pages and every conv-layer neighbour search ~20k (each a page fault plus zeroing); with
    the heap kept it is ~100-250. The cost: up to 256 MB of freed memory stays with the process. Off glibc
    (macOS, Windows) nothing changes."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's malloc.h
    return bool(mallopt(m_trim_threshold, _TRIM_BYTES)) and bool(mallopt(m_mmap_threshold, _MMAP_MAX_BYTES))
