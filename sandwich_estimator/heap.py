"""glibc's heap for a command that reads small bags: thresholds fixed, free memory returned.

``sandwich`` calls :func:`lean` for a command reading bags whose files all stay under
:data:`cli.LEAN_HEAP_BYTES`; the whole-bag readers of :mod:`.bags` call :func:`give_back`
when they return.  Both do nothing where the C library is not glibc (no ``mallopt`` or
``malloc_trim``), and :func:`give_back` does nothing unless :func:`lean` succeeded in this
process.  Figures in doc/limits.md (memory of a successful read of a damaged bag).
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable

#: glibc's ``malloc_trim``, once :func:`lean` has succeeded in this process
_trim: Callable[[int], int] | None = None


def lean() -> bool:
    """Fix glibc's malloc thresholds at their documented defaults (128 KiB), which glibc
    otherwise raises as large blocks are freed: a bag's chunks (≈ 1 MiB each, decompressed)
    then stay mapped only while they are read, instead of leaving 1 MiB holes in the heap;
    and let :func:`give_back` return the heap's free pages.  False where the C library has
    no ``mallopt`` (not glibc)."""
    global _trim
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3          # glibc's <malloc.h>
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    ok = bool(mallopt(m_mmap_threshold, 128 << 10)) and bool(mallopt(m_trim_threshold, 128 << 10))
    if ok:
        trim = getattr(libc, 'malloc_trim', None)
        if trim is not None:
            trim.argtypes = [ctypes.c_size_t]
            _trim = trim
    return ok


def give_back() -> None:
    """Return the heap's free pages to the system (``malloc_trim(0)``), after a read whose
    temporaries (a chunk's index arrays, the rows gathered, their copies) left holes below
    what it keeps; nothing unless :func:`lean` succeeded.  The trim threshold alone gives
    back only free memory at the heap's top."""
    if _trim is not None:
        _trim(0)
