"""Keep the C allocator's heap between cycles (glibc ``mallopt``).

numpy allocates its arrays with ``malloc``; at 10,000 particles a cycle allocates a few
hundred temporaries of tens of kilobytes and the estimator's new state (a 560 KB
cloud, ``tval_ecu.core.estimator.filter.FilterState``). With glibc's defaults the heap's
top is handed back to the kernel whenever more than 128 KiB is free there, and a block
of 128 KiB or more is mapped from the kernel on its own and unmapped when freed, so
every cycle would page-fault the same memory back in (and the kernel zero it first).
:func:`keep_heap` raises the trim threshold, pads the top of the heap and raises the
size from which a block is mapped on its own to 32 MiB (setting any of these turns off
glibc's own adjustment of that size), once per process; elsewhere (not glibc) it does
nothing and says so. The arithmetic is unchanged, so the outputs are identical.
"""

from __future__ import annotations

import ctypes
import ctypes.util

#: ``mallopt`` parameters (glibc ``malloc.h``).
M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2
M_MMAP_THRESHOLD = -3

#: Free memory kept at the top of the heap before it is returned (bytes).
TRIM_THRESHOLD_BYTES = 256 * 1024 * 1024
#: Extra memory taken from the kernel whenever the heap grows (bytes).
TOP_PAD_BYTES = 16 * 1024 * 1024
#: Blocks from this size up are mapped on their own (glibc's largest automatic value).
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024

_done: bool | None = None


def keep_heap() -> bool:
    """Tell glibc to keep freed heap memory (module docstring); True if it took effect."""
    global _done
    if _done is not None:
        return _done
    _done = False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    _done = all(
        bool(mallopt(option, value))
        for option, value in (
            (M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES),
            (M_TOP_PAD, TOP_PAD_BYTES),
            (M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES),
        )
    )
    return _done
