"""The process-wide settings an ECU relies on, made once by the program that runs it.

Two settings of the ECU's cycle belong to the process, not to any object in it:

- the C heap kept between cycles (:func:`~tval_ecu.runtime.memory.keep_heap`), so that
  the cycle's temporaries do not page-fault the same memory back in every cycle;
- numpy's BLAS on one thread (:func:`~tval_ecu.runtime.threads.single_threaded_blas`),
  without which the outputs at more than 10,000 particles depend on the machine's cores.

The programs call :func:`prepare_process` before they build an
:class:`~tval_ecu.runtime.app.EcuApp`: ``tval-ecu`` (its real-time run and ``timing``),
the runners that build one (:func:`~tval_ecu.runtime.realtime.run_ecu_realtime`,
:func:`~tval_ecu.runtime.timing.run_timing`), the bench wherever it builds one
(:class:`sim_bench.bus_link.BusLink` for ``tval-bench run`` and the campaign's workers,
:func:`sim_bench.replay.replay`), and the tests. Later calls change nothing.
:class:`~tval_ecu.runtime.app.EcuApp` itself sets nothing outside itself; it only
checks that the process was prepared (:func:`check_prepared`).

The kernels' vector width is a process setting too, but it cannot wait for this call:
numba fixes it when the first kernel is declared, which is at the import of
:mod:`tval_ecu.jit` (see :func:`tval_ecu.jit.prefer_wide_vectors`).
"""

from __future__ import annotations

from dataclasses import dataclass

from tval_ecu.runtime.memory import keep_heap
from tval_ecu.runtime.threads import single_threaded_blas


@dataclass(frozen=True, slots=True)
class ProcessSetup:
    """What :func:`prepare_process` achieved (each False where the platform lacks it)."""

    heap_kept: bool
    """glibc keeps the freed heap (elsewhere there is no such setting)."""
    blas_single_threaded: bool
    """Every BLAS library loaded runs on one thread."""


class ProcessNotPreparedError(RuntimeError):
    """An ECU was built in a process that :func:`prepare_process` has not prepared."""


_setup: ProcessSetup | None = None


def prepare_process() -> ProcessSetup:
    """Make the process-wide settings of the ECU's cycle (module docstring), once.

    Later calls return the first one's result and change nothing.
    """
    global _setup
    if _setup is None:
        _setup = ProcessSetup(heap_kept=keep_heap(), blas_single_threaded=single_threaded_blas())
    return _setup


def check_prepared() -> ProcessSetup:
    """The settings :func:`prepare_process` made.

    Raises
    ------
    ProcessNotPreparedError
        :func:`prepare_process` has not run in this process.
    """
    if _setup is None:
        raise ProcessNotPreparedError(
            "the ECU runs in a prepared process: call "
            "tval_ecu.runtime.process.prepare_process() once where the program starts"
        )
    return _setup
