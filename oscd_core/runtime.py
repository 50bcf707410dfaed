"""Process-level settings that make the CPU path fast.

glibc's allocator serves every large block with a fresh mmap and returns it on free,
so each big tensor of a rasterisation pass page-faults afresh (ARCHITECTURE.md). The
same effect as MALLOC_MMAP_MAX_=0 / MALLOC_TRIM_THRESHOLD_ is set at run time with
mallopt: large blocks stay in the heap and are reused. A second thread would get its own
arena, whose 64 MB heaps glibc unmaps as soon as they are empty whatever the trim
threshold, so the pipelined online loop's worker page-faulted its render buffers afresh
every frame (≈ 45 ms of kernel time per frame at 320×240): one arena for all threads
(as MALLOC_ARENA_MAX=1) keeps them in the reused heap too. The CLI calls this at start-up,
before any thread allocates. The price: freed memory stays resident, so code that frees
a large block for good (a long round's spilled view) hands the heap's free pages back
with `release_free_memory`.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
M_ARENA_MAX = -8
_tuned = False
_libc = None


def _glibc():
    global _libc
    if _libc is None:
        name = ctypes.util.find_library("c")
        try:
            _libc = ctypes.CDLL(name) if name else False
        except OSError:
            _libc = False
    return _libc


def tune_allocator() -> bool:
    """Keep large blocks in the glibc heap, one arena for all threads (no-op elsewhere or
    when OSCD_ALLOCATOR=glibc)."""
    global _tuned
    if _tuned or os.environ.get("OSCD_ALLOCATOR", "tuned") == "glibc":
        return _tuned
    libc = _glibc()
    if not libc:
        return False
    try:
        ok = (libc.mallopt(M_MMAP_MAX, 0) == 1 and libc.mallopt(M_TRIM_THRESHOLD, 2 ** 31 - 1) == 1
              and libc.mallopt(M_ARENA_MAX, 1) == 1)
    except (OSError, AttributeError):  # not glibc
        return False
    _tuned = bool(ok)
    log.debug("allocator tuned: %s", _tuned)
    return _tuned


def release_free_memory() -> bool:
    """Return the free pages of the heap to the OS (glibc's malloc_trim(0); False where
    there is none). Under `tune_allocator` (or MALLOC_TRIM_THRESHOLD_) nothing freed is
    ever returned otherwise."""
    libc = _glibc()
    if not libc:
        return False
    try:
        libc.malloc_trim(0)
    except AttributeError:  # not glibc
        return False
    return True
