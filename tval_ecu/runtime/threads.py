"""numpy's BLAS on one thread, so that the ECU's outputs do not depend on the machine's cores.

OpenBLAS (numpy's wheels) runs a dot product of more than 10,000 elements on several
threads, one per core by default, and adds their partial sums; the result depends on
how many threads there are. The filter's weighted means over the particles are such dot
products once N exceeds 10,000: a 4 s bench run at 20,000 particles sent different
bytes with one BLAS thread and with two (``OPENBLAS_NUM_THREADS``), so a trace recorded
on a 2-core machine would not replay on a 4-core one. On one thread the sums no longer
depend on the core count (they still depend on the BLAS build and the kernel it picks
for the CPU). The cycle is budgeted for one core anyway, and a BLAS call no longer wakes
a second one: the filter's weighted covariance at 10,000 particles (as it was computed
then, over the whole cloud), which BLAS splits too (with the same result), took
113-118 us on one thread against 141-163 us on two.

:func:`single_threaded_blas` sets this once per process, with ``threadpoolctl``, which
finds the BLAS libraries loaded and calls their own thread setting.
"""

from __future__ import annotations

from threadpoolctl import threadpool_info, threadpool_limits

_done: bool | None = None


def single_threaded_blas() -> bool:
    """Limit every BLAS library loaded in this process to one thread (module docstring).

    Returns True if at least one BLAS library was found and now runs on one thread.
    """
    global _done
    if _done is None:
        threadpool_limits(limits=1, user_api="blas")
        blas = [i for i in threadpool_info() if i.get("user_api") == "blas"]
        _done = bool(blas) and all(i.get("num_threads") == 1 for i in blas)
    return _done
