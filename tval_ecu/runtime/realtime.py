"""Running the ECU in real time: open the bus, run the cycle on the wall clock, stop cleanly.

Used by ``tval-ecu`` and by the bench's ``--realtime`` mode (ECU in a thread). Stopping
is cooperative: ``stop`` is checked before each cycle, so the ECU finishes the cycle it is
in, shuts the bus down and returns its counts.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

from tval_ecu.can.bus import open_bus
from tval_ecu.can.dbc import CanDatabase
from tval_ecu.config import EcuConfig
from tval_ecu.runtime.app import EcuApp, EcuCounters
from tval_ecu.runtime.clock import MonotonicClock
from tval_ecu.runtime.process import prepare_process
from tval_ecu.runtime.scheduler import LoopStats, run_fixed_rate


@dataclass(frozen=True, slots=True)
class EcuRunResult:
    """Counts of a real-time ECU run."""

    loop: LoopStats
    counters: EcuCounters
    rx_fault_count: int
    unknown_frames: int


def run_ecu_realtime(
    db: CanDatabase,
    config: EcuConfig,
    interface: str,
    channel: str,
    stop: threading.Event,
    duration_ns: int | None = None,
    ready: threading.Event | None = None,
    on_ready: Callable[[], None] | None = None,
) -> EcuRunResult:
    """Run the ECU on ``interface``/``channel`` until ``stop`` is set or for ``duration_ns``.

    With ``duration_ns`` the ECU runs ``duration_ns // period`` cycles. ``ready`` (if
    given) is set once the bus is open, the application built and the first deadline
    fixed (after the loop's garbage collection, which takes tens of milliseconds in a
    large process), just before the first cycle: a bench or test that starts the ECU in
    a thread waits on it, as a HIL rig waits for the ECU to boot, so that the ECU's
    start-up time (JIT cache loading, which takes seconds on a slow machine) is not
    counted as missed cycles. ``on_ready`` (if
    given) is called at the same moment: ``tval-ecu`` says it is running only then, so a
    bus that cannot be opened gives its error alone.

    Raises
    ------
    tval_ecu.can.bus.BusOpenError
        The bus cannot be opened.
    """
    prepare_process()  # the process an ECU runs in (idempotent)
    clock = MonotonicClock(config.spin_ns)
    bus = open_bus(interface, channel)
    try:
        app = EcuApp(db, config, bus, clock)
        max_cycles = None if duration_ns is None else duration_ns // config.period_ns

        def should_stop() -> bool:
            return stop.is_set() or (max_cycles is not None and app.counters.cycles >= max_cycles)

        def started(_start_ns: int) -> None:
            if ready is not None:
                ready.set()
            if on_ready is not None:
                on_ready()

        loop = run_fixed_rate(
            clock,
            config.period_ns,
            app.cycle,
            should_stop,
            gc_slack_ns=config.gc_slack_ns,
            on_overrun=lambda s: app.note_overrun(s.overruns),
            on_start=started,
        )
    finally:
        bus.shutdown()
    return EcuRunResult(loop, app.counters, app.monitor.fault_count, app.monitor.unknown_frames)
