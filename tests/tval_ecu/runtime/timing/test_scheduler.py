import gc

import pytest

from tval_ecu.runtime.clock import MonotonicClock, SimulatedClock
from tval_ecu.runtime.scheduler import FixedRateScheduler, run_fixed_rate

PERIOD = 10_000_000


def test_no_drift_over_a_million_cycles():
    start = 123_456_789
    sched = FixedRateScheduler(PERIOD, start)
    # Each cycle ends 3.3 ms after its deadline (jitter-free work): never an overrun.
    for _ in range(1_000_000):
        assert not sched.complete(sched.deadline_ns + 3_300_000)
    assert sched.deadline_ns == start + 1_000_000 * PERIOD
    assert sched.overruns == 0 and sched.cycles == 1_000_000


def test_overrun_is_counted_and_the_next_cycle_starts_on_the_next_deadline():
    sched = FixedRateScheduler(PERIOD, 0)
    assert not sched.complete(PERIOD)  # ends exactly on the next deadline: in time
    assert sched.deadline_ns == PERIOD
    assert sched.complete(2 * PERIOD + 1)  # cycle 1 ran 1 ns past deadline 2
    assert sched.deadline_ns == 3 * PERIOD  # no burst: deadline 2 is skipped
    assert sched.overruns == 1 and sched.missed_deadlines == 1
    assert sched.complete(3 * PERIOD + 4 * PERIOD + 5)  # a 4-period stall
    assert sched.deadline_ns == 8 * PERIOD
    assert sched.overruns == 2 and sched.missed_deadlines == 1 + 4
    # Back on the original grid: no drift from the overruns.
    for _ in range(10):
        sched.complete(sched.deadline_ns + 1)
    assert sched.deadline_ns == 18 * PERIOD


def test_simulated_clock_loop_calls_body_on_every_deadline_and_counts_overruns():
    clock = SimulatedClock(1_000)
    deadlines: list[int] = []
    durations = {5: 25_000_000, 9: 10_000_001}  # cycle index -> how long it runs

    def body(deadline_ns: int) -> None:
        assert clock.now_ns() == deadline_ns  # the loop woke exactly on time
        clock.advance_ns(durations.get(len(deadlines), 1_000_000))
        deadlines.append(deadline_ns)

    overruns: list[int] = []
    started: list[tuple[int, int]] = []  # (first deadline, cycles run by then)
    stats = run_fixed_rate(
        clock,
        PERIOD,
        body,
        lambda: len(deadlines) >= 20,
        start_ns=1_000,
        on_overrun=lambda s: overruns.append(s.overruns),
        on_start=lambda start_ns: started.append((start_ns, len(deadlines))),
    )
    expected = [1_000 + k * PERIOD for k in range(6)]  # cycles 0..5
    expected += [1_000 + k * PERIOD for k in range(8, 12)]  # cycle 5 ran 2.5 periods
    expected += [1_000 + k * PERIOD for k in range(13, 23)]  # cycle 9 ran 1 ns too long
    assert deadlines == expected
    assert stats.cycles == 20 and stats.overruns == 2 and stats.missed_deadlines == 3
    assert overruns == [1, 2]
    assert started == [(1_000, 0)]
    # The stop was seen at deadline 23, the one after the last cycle's; met and missed
    # deadlines together span the loop's run exactly.
    assert (stats.start_ns, stats.stop_ns) == (1_000, 1_000 + 23 * PERIOD)
    assert stats.cycles + stats.missed_deadlines == (stats.stop_ns - stats.start_ns) // PERIOD
    assert gc.isenabled()  # restored after the loop


def test_simulated_clock_refuses_to_go_back():
    clock = SimulatedClock(10)
    clock.sleep_until_ns(5)
    assert clock.now_ns() == 10
    with pytest.raises(ValueError, match="cannot go back"):
        clock.set_ns(9)


@pytest.mark.parametrize("spin_ns", [0, 300_000, 3_000_000])
def test_monotonic_sleep_never_wakes_early_with_or_without_the_final_spin(spin_ns):
    clock = MonotonicClock(spin_ns)
    for _ in range(20):
        deadline = clock.now_ns() + 1_000_000
        clock.sleep_until_ns(deadline)
        assert clock.now_ns() >= deadline
    clock.sleep_until_ns(clock.now_ns() - 5)  # in the past: returns at once
    with pytest.raises(ValueError, match="spin_ns = -1 must be >= 0"):
        MonotonicClock(-1)


def test_monotonic_loop_keeps_its_rate():
    clock = MonotonicClock()
    starts: list[int] = []
    stats = run_fixed_rate(
        clock, 2_000_000, lambda d: starts.append(clock.now_ns() - d), lambda: len(starts) >= 25
    )
    assert stats.cycles == 25
    assert min(starts) >= 0  # never early
