"""Clocks: the monotonic wall clock and a simulated clock, both in integer nanoseconds."""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """What the runtime needs from a clock."""

    def now_ns(self) -> int:
        """Current time (ns)."""
        ...

    def sleep_until_ns(self, t_ns: int) -> None:
        """Return at or after ``t_ns`` (at once if it has passed)."""
        ...


class MonotonicClock:
    """``time.monotonic_ns`` with a sleep to an absolute time.

    Parameters
    ----------
    spin_ns
        The last ``spin_ns`` before a wake-up time are waited for by polling the clock
        instead of sleeping. The kernel's sleep wakes up late by its timer slack and the
        scheduler's latency (on the ECU's VM: 140 us in the median, 420 us at p99 for a
        5 ms sleep); a short busy wait at the end takes that out (0.3 us and 55-80 us with
        0.5-1 ms of spinning) at the cost of the spun time's CPU.
    """

    def __init__(self, spin_ns: int = 0) -> None:
        if spin_ns < 0:
            raise ValueError(f"spin_ns = {spin_ns} must be >= 0")
        self.spin_ns = spin_ns

    def now_ns(self) -> int:
        """Monotonic time (ns)."""
        return time.monotonic_ns()

    def sleep_until_ns(self, t_ns: int) -> None:
        """Sleep until ``t_ns`` on the monotonic clock (re-checked after each wake-up).

        Sleeps until ``t_ns - spin_ns``, then polls the clock until ``t_ns``.
        """
        while True:
            remaining = t_ns - self.spin_ns - time.monotonic_ns()
            if remaining <= 0:
                break
            time.sleep(remaining / 1e9)
        while time.monotonic_ns() < t_ns:
            pass


class SimulatedClock:
    """A clock that moves only when told to; sleeping jumps to the wake-up time."""

    def __init__(self, start_ns: int = 0) -> None:
        self._now_ns = start_ns

    def now_ns(self) -> int:
        """Simulated time (ns)."""
        return self._now_ns

    def advance_ns(self, dt_ns: int) -> None:
        """Move time forward by ``dt_ns`` (>= 0)."""
        if dt_ns < 0:
            raise ValueError(f"a clock cannot go back ({dt_ns} ns)")
        self._now_ns += dt_ns

    def set_ns(self, t_ns: int) -> None:
        """Move time forward to ``t_ns``."""
        self.advance_ns(t_ns - self._now_ns)

    def sleep_until_ns(self, t_ns: int) -> None:
        """Jump to ``t_ns`` if it is in the future."""
        if t_ns > self._now_ns:
            self._now_ns = t_ns
