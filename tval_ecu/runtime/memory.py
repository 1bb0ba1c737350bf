"""Keep the C allocator's heap between cycles (glibc ``mallopt``).

numpy allocates its temporary arrays with ``malloc``; at 10,000 particles they are tens of
kilobytes each, a few hundred per cycle. With glibc's defaults the heap's top is handed
back to the kernel whenever more than 128 KiB is free there, so the next cycle's arrays
page-fault the same memory back in. Measured on the built-in trace (``tval-ecu timing``,
10,000 particles): 6.2 ms median cycle with the defaults, 4.2 ms with the heap kept; the
arithmetic is unchanged, so the outputs are identical. :func:`keep_heap` raises the trim
threshold and pads the top of the heap once per process; elsewhere (not glibc) it does
nothing and says so.
"""

from __future__ import annotations

import ctypes
import ctypes.util

#: ``mallopt`` parameters (glibc ``malloc.h``).
M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2

#: Free memory kept at the top of the heap before it is returned (bytes).
TRIM_THRESHOLD_BYTES = 256 * 1024 * 1024
#: Extra memory taken from the kernel whenever the heap grows (bytes).
TOP_PAD_BYTES = 16 * 1024 * 1024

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
    _done = bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)) and bool(
        mallopt(M_TOP_PAD, TOP_PAD_BYTES)
    )
    return _done
