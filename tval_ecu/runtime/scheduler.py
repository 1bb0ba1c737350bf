"""Fixed-rate scheduling on absolute deadlines, with overrun counting and no catch-up.

Deadline k is ``start_ns + k * period_ns`` exactly, so the loop cannot drift. A cycle that
ends after the next deadline is an overrun: it is counted, the deadlines it ran past are
counted as missed, and the next cycle starts at the first deadline after the cycle's end
(no burst of late cycles to catch up).

The loop keeps the garbage collector out of the cycle: objects alive at start-up are
frozen, automatic collection is off while it runs, and a young-generation collection runs
only in the slack after a cycle when at least ``gc_slack_ns`` remain before the deadline.
"""

from __future__ import annotations

import gc
from collections.abc import Callable
from dataclasses import dataclass

from tval_ecu.runtime.clock import Clock


class FixedRateScheduler:
    """Absolute deadlines ``start_ns + k * period_ns``; see the module docstring."""

    def __init__(self, period_ns: int, start_ns: int) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns = {period_ns} must be > 0")
        self.period_ns = period_ns
        self.start_ns = start_ns
        self.deadline_ns = start_ns
        self.cycles = 0
        self.overruns = 0
        self.missed_deadlines = 0

    def complete(self, end_ns: int) -> bool:
        """Record that the current cycle ended at ``end_ns``; True if it overran.

        Sets :attr:`deadline_ns` to the next cycle's start.
        """
        self.cycles += 1
        nxt = self.deadline_ns + self.period_ns
        if end_ns <= nxt:
            self.deadline_ns = nxt
            return False
        k = (end_ns - self.start_ns) // self.period_ns + 1
        following = self.start_ns + k * self.period_ns
        self.overruns += 1
        self.missed_deadlines += (following - nxt) // self.period_ns
        self.deadline_ns = following
        return True


@dataclass(frozen=True, slots=True)
class LoopStats:
    """What a fixed-rate loop did."""

    cycles: int
    overruns: int
    missed_deadlines: int
    gc_runs: int
    start_ns: int  # the first deadline
    stop_ns: int  # the clock when the stop was seen (before the cycle it would have run)


def run_fixed_rate(
    clock: Clock,
    period_ns: int,
    body: Callable[[int], object],
    should_stop: Callable[[], bool],
    *,
    start_ns: int | None = None,
    gc_slack_ns: int = 2_000_000,
    on_overrun: Callable[[FixedRateScheduler], None] | None = None,
    on_start: Callable[[int], None] | None = None,
) -> LoopStats:
    """Call ``body(deadline_ns)`` once per period until ``should_stop()``.

    Parameters
    ----------
    clock
        Wall or simulated clock.
    period_ns
        Cycle period (ns).
    body
        One cycle; gets the cycle's deadline (its nominal start time).
    should_stop
        Checked at each deadline, before the cycle runs.
    start_ns
        First deadline (default: now, after the GC has been prepared).
    gc_slack_ns
        Minimum slack before the next deadline for a young-generation GC run.
    on_overrun
        Called after a cycle that overran (the scheduler has the counts).
    on_start
        Called with the first deadline once the GC is prepared, before the first cycle:
        whoever waits for the loop to run (a bench's clock) starts after that deadline.
    """
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    gc_runs = 0
    sched = FixedRateScheduler(period_ns, clock.now_ns() if start_ns is None else start_ns)
    try:
        if on_start is not None:
            on_start(sched.start_ns)
        while True:
            clock.sleep_until_ns(sched.deadline_ns)
            if should_stop():
                stop_ns = clock.now_ns()
                break
            body(sched.deadline_ns)
            if sched.complete(clock.now_ns()) and on_overrun is not None:
                on_overrun(sched)
            if sched.deadline_ns - clock.now_ns() >= gc_slack_ns:
                gc.collect(0)
                gc_runs += 1
    finally:
        gc.unfreeze()
        if gc_was_enabled:
            gc.enable()
    return LoopStats(
        sched.cycles, sched.overruns, sched.missed_deadlines, gc_runs, sched.start_ns, stop_ns
    )
