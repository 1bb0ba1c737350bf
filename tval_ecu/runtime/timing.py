"""``tval-ecu timing``: the real ECU cycle on recorded inputs, timed per stage.

The trace (any format :func:`tval_ecu.can.trace.read_trace` reads, with its checks and
bounds, the same reader as ``tval-bench replay``; by default :data:`BUILTIN_TRACE`, the
first 100 s of ``eudc-mixed`` with three surface changes and four active-learning
cycles) has its ECU input frames fed through a python-can virtual bus into an
:class:`~tval_ecu.runtime.app.EcuApp`, cycle by cycle in the trace's own time, by the
replay's feeder (:class:`~tval_ecu.runtime.feed.InputFeeder`: before cycle ``t`` every
input frame stamped before ``t``, and those stamped ``t`` that were logged before the
ECU's first output of ``t``). As the app is deterministic and fed what the bench fed it,
it re-runs the recorded drive (estimator resets, resampling, DCEE and regulation) and the
sample holds those steps. The cycle count, and with it every per-cycle array, is bounded
(:data:`~tval_ecu.runtime.feed.MAX_CYCLES`); the start lateness is kept only in real
time. Each cycle's stage boundaries are
stamped with ``perf_counter_ns`` (:class:`~tval_ecu.runtime.app.StageStamps`):

``drain``, ``decode_monitor``, ``estimator``, ``controller`` (DCEE and regulation),
``arbitration`` (the arbiter, status and estimate messages), ``encode``, ``send``.

By default the cycles run back to back (the CPU time each one needs). With ``realtime``
they run on the fixed-rate scheduler and the wall clock, and the start lateness of every
cycle against its deadline is reported as the scheduler's jitter. The first ``warmup``
cycles are excluded. The garbage collector is frozen and disabled, as in the real-time
runner. Peak RSS is the process's (``getrusage``), so it includes Python and numpy.

What the machine adds. Around each cycle the harness also reads the thread's CPU clock
(``thread_time_ns``): wall time beyond it is time the cycle's thread did not run. A
cycle slow *on* the CPU did more work or ran slower (caches, clock, a host that steals
without the guest accounting it). Repeating the run (``--repeat``) replays the same
inputs through the same deterministic cycle, so the shortest of a cycle's runs is its
own cost; the spread above it is the machine's (:func:`timing_report`).
"""

from __future__ import annotations

import gc
import resource
import time
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from tval_ecu.can.bus import drain
from tval_ecu.can.dbc import CanDatabase
from tval_ecu.can.trace import Trace
from tval_ecu.config import EcuConfig
from tval_ecu.runtime.app import STAGES, EcuApp, StageStamps
from tval_ecu.runtime.clock import MonotonicClock, SimulatedClock
from tval_ecu.runtime.feed import InputFeeder
from tval_ecu.runtime.process import prepare_process
from tval_ecu.runtime.scheduler import run_fixed_rate

#: The built-in trace: ECU input frames of eudc-mixed (seed 1), 0-100 s.
BUILTIN_TRACE = "timing_eudc_mixed_100s.log.gz"
#: Cycles excluded at the start (first filter steps, first calls into numpy).
DEFAULT_WARMUP = 200
#: Wall time off the CPU (ns) past which a cycle counts as preempted in the report.
OFF_CPU_NS = 100_000


class TimingError(ValueError):
    """Timing that cannot be done (options, a trace too short for the warm-up)."""


def builtin_trace_path() -> Path:
    """Path of :data:`BUILTIN_TRACE` inside the installed package."""
    return Path(str(resources.files("tval_ecu") / "data" / BUILTIN_TRACE))


@dataclass(frozen=True, slots=True)
class TimingResult:
    """Per-stage durations (ns) of the measured cycles, and what the run saw."""

    period_ns: int
    particles: int
    stage_ns: npt.NDArray[np.int64]  # (cycles, stages)
    lateness_ns: npt.NDArray[np.int64] | None  # realtime only: start minus deadline
    rss_mb: float
    overruns: int
    active_cycles: int
    resamples: int
    #: Per measured cycle: the thread's CPU time over ``EcuApp.cycle`` and the wall time
    #: over the same call (``thread_time_ns`` and ``perf_counter_ns`` around it).
    cpu_ns: npt.NDArray[np.int64]
    call_wall_ns: npt.NDArray[np.int64]

    @property
    def total_ns(self) -> npt.NDArray[np.int64]:
        """Whole-cycle duration of each measured cycle."""
        result: npt.NDArray[np.int64] = self.stage_ns.sum(axis=1)
        return result

    @property
    def off_cpu_ns(self) -> npt.NDArray[np.int64]:
        """Wall time of each cycle in which its thread did not run (wall minus CPU time)."""
        result: npt.NDArray[np.int64] = np.maximum(self.call_wall_ns - self.cpu_ns, 0)
        return result


def percentiles_us(x_ns: npt.NDArray[np.int64]) -> dict[str, float]:
    """Median, p99, p99.9 and max of durations in ns, as microseconds."""
    if x_ns.size == 0:
        raise TimingError("no cycle measured (more warm-up cycles than the trace has?)")
    p50, p99, p999 = np.percentile(x_ns, (50.0, 99.0, 99.9)) / 1e3
    return {
        "p50_us": float(p50),
        "p99_us": float(p99),
        "p999_us": float(p999),
        "max_us": float(np.max(x_ns)) / 1e3,
    }


def run_timing(
    db: CanDatabase,
    config: EcuConfig,
    trace: Trace,
    cycles: int | None = None,
    warmup: int = DEFAULT_WARMUP,
    realtime: bool = False,
) -> TimingResult:
    """Run the ECU on the trace's inputs and stamp every cycle (module docstring).

    Parameters
    ----------
    db, config
        The DBC and the ECU configuration.
    trace
        The checked trace (:func:`tval_ecu.can.trace.read_trace`); its ECU input frames
        drive the cycles (:class:`~tval_ecu.runtime.feed.InputFeeder`).
    cycles
        Cycles measured after the warm-up (default: as many as the trace covers).
    warmup
        Cycles run first and not measured.
    realtime
        Run on the scheduler and the wall clock and measure the start lateness.
    """
    period = config.period_ns
    inputs = InputFeeder(trace, db, period)
    start_ns = inputs.start_ns
    available = inputs.cycles
    total = available if cycles is None else min(available, warmup + cycles)
    if total <= warmup:
        raise TimingError(
            f"the trace covers {available} cycles of {period / 1e6:g} ms: not more than the "
            f"{warmup} warm-up cycles"
        )
    prepare_process()  # the process an ECU runs in (idempotent)
    feeder = can.Bus(interface="virtual", channel="tval-timing", preserve_timestamps=True)
    ecu_bus = can.Bus(interface="virtual", channel="tval-timing", preserve_timestamps=True)
    sim_clock = SimulatedClock(start_ns)
    wall = MonotonicClock(config.spin_ns)
    try:
        app = EcuApp(db, config, ecu_bus, sim_clock)
    except Exception:
        feeder.shutdown()
        ecu_bus.shutdown()
        raise
    stamps = StageStamps(total - warmup)
    lateness = np.zeros(total if realtime else 0, dtype=np.int64)
    cpu_ns = np.zeros(total, dtype=np.int64)
    call_wall_ns = np.zeros(total, dtype=np.int64)
    active = 0
    n = 0  # cycles run

    def one_cycle(deadline_ns: int) -> None:
        nonlocal n, active
        if realtime:  # the start, before the harness feeds this cycle's input frames
            lateness[n] = wall.now_ns() - deadline_ns
        t = inputs.cycle_ns(n)
        for m in inputs.due(t):
            feeder.send(m)
        if n == warmup:
            app.stage_stamps = stamps
        sim_clock.set_ns(t)
        c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
        out = app.cycle(t)
        w1, c1 = time.perf_counter_ns(), time.thread_time_ns()
        cpu_ns[n], call_wall_ns[n] = c1 - c0, w1 - w0
        if out is not None and out.status.blend_weight > 0.0 and n >= warmup:
            active += 1
        drain(feeder, 1_000_000)  # the ECU's own frames: not needed, not kept
        n += 1

    overruns = 0
    try:
        if realtime:
            loop = run_fixed_rate(
                wall,
                period,
                one_cycle,
                lambda: n >= total,
                gc_slack_ns=config.gc_slack_ns,
                on_overrun=lambda s: app.note_overrun(s.overruns),
            )
            overruns = loop.overruns
        else:
            gc_was_enabled = gc.isenabled()
            gc.collect()
            gc.freeze()
            gc.disable()
            try:
                while n < total:
                    one_cycle(0)
            finally:
                gc.unfreeze()
                if gc_was_enabled:
                    gc.enable()
    finally:
        feeder.shutdown()
        ecu_bus.shutdown()
    pf = app.state.estimator
    return TimingResult(
        period_ns=period,
        particles=config.step.estimator.n_particles,
        stage_ns=stamps.stage_ns(),
        lateness_ns=lateness[warmup:] if realtime else None,
        rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        overruns=overruns,
        active_cycles=active,
        resamples=pf.counters.resamples if pf is not None else 0,
        cpu_ns=cpu_ns[warmup:],
        call_wall_ns=call_wall_ns[warmup:],
    )


def timing_report(results: TimingResult | Sequence[TimingResult]) -> dict[str, Any]:
    """The JSON report of one timing run, or of several runs of the same trace.

    Keys: ``period_us``, ``particles``, ``cycles`` (per run), ``total``, ``stages`` (each
    timing with ``p50_us``, ``p99_us``, ``p999_us``, ``max_us`` and its shares of the
    period, over the cycles of every run) and ``rss_mb``; ``cpu`` (the cycle thread's CPU
    time per cycle), ``off_cpu`` (wall minus CPU time: the cycle's thread was not running,
    preempted by another thread or, on a VM, by the host where the guest accounts steal
    time) and ``off_cpu_cycles`` (cycles with more than :data:`OFF_CPU_NS` of it);
    ``repeat`` and ``runs`` (each run's ``total``); with more than one run also
    ``min_over_runs``: the timing of each cycle's shortest run. The runs replay the same
    inputs through the same deterministic cycle, so each cycle does the same work in
    each, and the shortest is its cost without the machine's interference (as timeit's
    best of several). In real-time mode also ``jitter`` and ``overruns``.
    """
    runs = [results] if isinstance(results, TimingResult) else list(results)
    if not runs:
        raise TimingError("no timing run to report")
    first = runs[0]
    if any(r.stage_ns.shape != first.stage_ns.shape for r in runs):
        raise TimingError("the runs to pool measured different numbers of cycles")
    period_us = first.period_ns / 1e3

    def entry(x_ns: npt.NDArray[np.int64]) -> dict[str, float]:
        stats = percentiles_us(x_ns)
        stats["share_of_period_p50"] = stats["p50_us"] / period_us
        stats["share_of_period_p999"] = stats["p999_us"] / period_us
        return stats

    stage_ns = np.concatenate([r.stage_ns for r in runs])
    totals = [r.total_ns for r in runs]
    off_cpu = np.concatenate([r.off_cpu_ns for r in runs])
    report: dict[str, Any] = {
        "period_us": period_us,
        "particles": first.particles,
        "cycles": int(first.stage_ns.shape[0]),
        "total": entry(np.concatenate(totals)),
        "stages": {name: entry(stage_ns[:, i]) for i, name in enumerate(STAGES)},
        "cpu": entry(np.concatenate([r.cpu_ns for r in runs])),
        "off_cpu": percentiles_us(off_cpu),
        "off_cpu_cycles": int(np.count_nonzero(off_cpu > OFF_CPU_NS)),
        "repeat": len(runs),
        "runs": [percentiles_us(t) for t in totals],
        "rss_mb": max(r.rss_mb for r in runs),
        "active_learning_cycles": first.active_cycles,
        "resamples": first.resamples,
        "mode": "realtime" if first.lateness_ns is not None else "back_to_back",
    }
    if len(runs) > 1:
        report["min_over_runs"] = entry(np.min(totals, axis=0))
    lateness = [r.lateness_ns for r in runs if r.lateness_ns is not None]
    if lateness:
        report["jitter"] = percentiles_us(np.abs(np.concatenate(lateness)))
        report["overruns"] = sum(r.overruns for r in runs)
    return report


def format_report(report: dict[str, Any]) -> str:
    """The report as a table for a terminal."""
    lines = [
        f"{report['cycles']} cycles of {report['period_us']:g} us, {report['particles']} "
        f"particles ({report['mode']}); {report['active_learning_cycles']} with TVAL acting, "
        f"{report['resamples']} resamplings in the whole run",
        f"{'stage':<16}{'p50 us':>10}{'p99 us':>10}{'p99.9 us':>10}{'max us':>10}"
        f"{'p99.9/period':>14}",
    ]
    rows = [*report["stages"].items(), ("total", report["total"])]
    if "min_over_runs" in report:
        rows.append(("min over runs", report["min_over_runs"]))
    rows.append(("cpu (thread)", report["cpu"]))
    rows.append(("off cpu", {**report["off_cpu"], "share_of_period_p999": None}))
    if "jitter" in report:
        rows.append(("jitter (start)", {**report["jitter"], "share_of_period_p999": None}))
    for name, s in rows:
        share = s.get("share_of_period_p999")
        lines.append(
            f"{name:<16}{s['p50_us']:>10.1f}{s['p99_us']:>10.1f}{s['p999_us']:>10.1f}"
            f"{s['max_us']:>10.1f}" + ("" if share is None else f"{100 * share:>13.1f}%")
        )
    lines.append(f"{report['off_cpu_cycles']} cycles more than {OFF_CPU_NS // 1000} us off the CPU")
    if "overruns" in report:
        lines.append(f"{report['overruns']} overruns (cycles past their period)")
    if report["repeat"] > 1:
        lines.append(
            f"{report['repeat']} runs, total p99.9 / max (us): "
            + ", ".join(f"{r['p999_us']:.0f} / {r['max_us']:.0f}" for r in report["runs"])
        )
    lines.append(f"peak RSS {report['rss_mb']:.1f} MB")
    return "\n".join(lines)
