"""Open-loop replay of a logged CAN trace through the ECU, with a bit-exact check.

The trace is read by the ECU package's reader (:func:`tval_ecu.can.trace.read_trace`,
the same one ``tval-ecu timing`` uses: formats, checks and bounds are described there).
Its ECU input frames (those the DBC lists ``TVAL_ECU`` as a receiver of) are fed at their
logged times on a simulated clock by :class:`tval_ecu.runtime.feed.InputFeeder`: the ECU
cycles at its period from the first frame's time, and a frame stamped t reaches the cycle
at t if it was logged before the ECU's first output of t (that is how a lock-step run
ordered them), otherwise the next cycle. The ECU's output frames are recorded, and with
``check`` compared with the ECU output frames in the log: identical (ID, data, time to
the microsecond) or a report of the first divergence, signal by signal.

The ECU configuration (seed and particles included) comes from ``LOG.ecu.json``, which
the bench writes next to every log of an internal-ECU run, so a replay needs no flags;
the summary says which configuration was used (``ecu_config``). A replay stopped by
``stop`` (Ctrl-C in ``tval-bench replay``) ends at a cycle boundary with what it
replayed so far, marked ``interrupted``; a check then covers the logged ECU frames up to
the last cycle run. Frames are kept compactly (:class:`~tval_ecu.can.trace.FrameTable`),
the replayed outputs too. :func:`replay_realtime` instead plays the inputs onto a real
bus at their recorded pace, for an ECU running elsewhere.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from sim_bench.buslog import FrameLog
from tval_ecu.can.bus import data_frame, drain, open_bus
from tval_ecu.can.dbc import CanDatabase, FrameError
from tval_ecu.can.trace import FrameTable, FrameTableBuilder, Trace, TraceError, timestamp_ns
from tval_ecu.config import EcuConfig, EcuConfigError, config_from_dict, config_to_dict
from tval_ecu.runtime.app import ECU_NODE, EcuApp
from tval_ecu.runtime.clock import MonotonicClock, SimulatedClock
from tval_ecu.runtime.feed import InputFeeder, input_positions
from tval_ecu.runtime.process import prepare_process
from tval_ecu.version import version_info

NS_PER_S = 1_000_000_000


def side_file(log_path: Path) -> Path:
    """Where the ECU configuration of a log is kept: ``LOG.ecu.json``."""
    return log_path.with_name(log_path.name + ".ecu.json")


def write_side_file(log_path: Path, config: EcuConfig) -> Path:
    """Record the ECU configuration of a run next to its log."""
    path = side_file(log_path)
    record = {**config_to_dict(config), "tval_version": version_info()}
    path.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    return path


def read_side_file(log_path: Path) -> EcuConfig | None:
    """The ECU configuration recorded with a log, or None if there is none."""
    path = side_file(log_path)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, RecursionError, json.JSONDecodeError) as exc:
        raise TraceError(f"{path}: not a readable ECU configuration record: {exc}") from exc
    try:
        return config_from_dict(data, str(path))
    except EcuConfigError as exc:
        raise TraceError(str(exc)) from exc


@dataclass(frozen=True, slots=True)
class ReplayResult:
    """What a replay produced and, with a check, how it compared."""

    outputs: FrameTable
    summary: dict[str, Any]
    divergence: str | None


def _trace_summary(trace: Trace) -> dict[str, Any]:
    """What the reader kept and left out, for ``summary.json``."""
    return {
        "trace": str(trace.path),
        "frames_read": trace.frames_read,
        "foreign_frames": trace.foreign,
        "dlc_mismatch_frames": trace.dlc_mismatch,
        "skipped_lines": trace.skipped_lines,
        "skipped_line_numbers": list(trace.skipped_line_numbers),
        "sorted": trace.sorted_frames,
    }


def replay(
    trace: Trace,
    db: CanDatabase,
    config: EcuConfig,
    check: bool = False,
    channel: str = "tval-replay",
    config_source: str = "given",
    stop: threading.Event | None = None,
) -> ReplayResult:
    """Feed the trace's ECU inputs to a fresh ECU in simulated time (module docstring).

    Parameters
    ----------
    trace
        The checked trace.
    db
        Compiled DBC.
    config
        ECU configuration (from the log's side file, normally).
    check
        Compare the replayed outputs with the ECU outputs in the trace.
    channel
        Virtual-bus channel used inside the replay.
    config_source
        Where ``config`` came from, for the summary (``ecu_config``).
    stop
        When set, the replay ends at the next cycle boundary (``interrupted``).

    The process is prepared for the ECU first
    (:func:`~tval_ecu.runtime.process.prepare_process`).
    """
    prepare_process()
    feeder = InputFeeder(trace, db, config.period_ns)
    frames = trace.frames
    width = frames.payload.shape[1]
    outputs = FrameTableBuilder(width)
    bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    ecu_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    interrupted = False
    try:
        app = EcuApp(db, config, ecu_bus, SimulatedClock(feeder.start_ns))
        clock = app.clock
        assert isinstance(clock, SimulatedClock)
        for n in range(feeder.cycles):
            if stop is not None and stop.is_set():
                interrupted = True
                break
            t = feeder.cycle_ns(n)
            for m in feeder.due(t):
                bus.send(m)
            clock.set_ns(t)
            app.cycle(t)
            got, _ = drain(bus, 1_000_000)
            for m in got:
                outputs.append(m, timestamp_ns(m.timestamp))
    finally:
        bus.shutdown()
        ecu_bus.shutdown()
    replayed = outputs.build()
    cycles = app.counters.cycles
    logged_out = frames.take(feeder.output_positions)
    summary: dict[str, Any] = {
        **_trace_summary(trace),
        "input_frames_fed": feeder.fed,
        "ecu_cycles": cycles,
        "output_frames": len(replayed),
        "logged_output_frames": len(logged_out),
        "particles": config.step.estimator.n_particles,
        "seed": config.step.estimator_seed,
        "ecu_config": config_source,
        "interrupted": interrupted,
    }
    if interrupted:
        last_ns = feeder.cycle_ns(cycles - 1) if cycles else feeder.start_ns - 1
        summary["replayed_until_s"] = last_ns / NS_PER_S if cycles else None
        within = np.flatnonzero(logged_out.t_ns <= last_ns)
        logged_out = logged_out.take(within)
        summary["logged_output_frames_compared"] = len(logged_out)
    divergence = None
    if check:
        divergence, differing = _compare(logged_out, replayed, db)
        summary["identical"] = divergence is None
        summary["differing_frames"] = differing
        summary["first_divergence"] = divergence
    return ReplayResult(replayed, summary, divergence)


def _us(t_ns: np.ndarray[Any, np.dtype[np.int64]]) -> np.ndarray[Any, np.dtype[np.int64]]:
    """Times in whole microseconds, rounded half up."""
    result: np.ndarray[Any, np.dtype[np.int64]] = (t_ns + 500) // 1000
    return result


def _compare(logged: FrameTable, replayed: FrameTable, db: CanDatabase) -> tuple[str | None, int]:
    """First divergence (time, message, signal, logged vs replayed) and the count.

    Frames are compared in order by ID, data and time to the microsecond.
    """
    n = min(len(logged), len(replayed))
    same = (
        (_us(logged.t_ns[:n]) == _us(replayed.t_ns[:n]))
        & (logged.can_id[:n] == replayed.can_id[:n])
        & (logged.length[:n] == replayed.length[:n])
        & np.all(logged.payload[:n] == replayed.payload[:n], axis=1)
    )
    bad = np.flatnonzero(~same)
    differing = abs(len(logged) - len(replayed)) + int(bad.size)
    if bad.size == 0:
        if len(logged) != len(replayed):
            return f"{len(logged)} ECU frames logged, {len(replayed)} replayed", differing
        return None, differing
    i = int(bad[0])
    a, b = logged.message(i), replayed.message(i)
    if (
        a.arbitration_id != b.arbitration_id
        or _us(logged.t_ns[i : i + 1])[0] != _us(replayed.t_ns[i : i + 1])[0]
    ):
        first = (
            f"t = {a.timestamp:.6f} s: logged {db.by_id[a.arbitration_id].spec.name}, "
            f"replayed {db.by_id[b.arbitration_id].spec.name} at {b.timestamp:.6f} s"
        )
        return first, differing
    codec = db.by_id[a.arbitration_id]
    try:
        sa, _ = codec.decode(a.data)
        sb, _ = codec.decode(b.data)
        signal = next((name for name in sa if sa[name] != sb[name]), None)
    except FrameError:
        signal = None
    if signal is None:
        first = (
            f"t = {a.timestamp:.6f} s, {codec.spec.name}: bytes {a.data.hex()} logged, "
            f"{b.data.hex()} replayed"
        )
    else:
        first = (
            f"t = {a.timestamp:.6f} s, {codec.spec.name}.{signal}: logged {sa[signal]!r}, "
            f"replayed {sb[signal]!r}"
        )
    return first, differing


def write_outputs(path: Path, outputs: Iterable[can.Message]) -> int:
    """Write frames (the replayed ECU frames) to a log (format from the suffix)."""
    with FrameLog(path) as log:
        for m in outputs:
            log.write(m)
        return log.frames


def write_reference(
    path: Path, trace: Trace, outputs: FrameTable, config: EcuConfig, db: CanDatabase
) -> int:
    """A new reference trace: the trace with its ECU frames replaced by the replayed ones.

    The replayed frames of time t take the place of the logged ECU frames of time t, so
    the order the ECU saw its inputs in is kept; the configuration goes to the side file.
    Written as it is merged (nothing but the two tables is held).
    """
    ecu_out = db.ids_sent_by(ECU_NODE)
    frames = trace.frames
    out_t = outputs.t_ns
    # The replayed frames grouped by time: group g is out_t[bounds[g]:bounds[g + 1]].
    starts: list[int] = []
    if len(outputs):
        starts = np.flatnonzero(np.r_[True, out_t[1:] != out_t[:-1]]).tolist()
    bounds = [*starts, len(outputs)]
    g = 0

    with FrameLog(path) as log:

        def emit_group() -> None:
            nonlocal g
            for j in range(bounds[g], bounds[g + 1]):
                log.write(outputs.message(j))
            g += 1

        is_out = np.isin(frames.can_id, sorted(ecu_out))
        for i in range(len(frames)):
            t = int(frames.t_ns[i])
            while g < len(bounds) - 1 and int(out_t[bounds[g]]) < t:
                emit_group()
            if is_out[i]:
                if g < len(bounds) - 1 and int(out_t[bounds[g]]) == t:
                    emit_group()
                continue
            log.write(frames.message(i))
        while g < len(bounds) - 1:
            emit_group()
        count = log.frames
    write_side_file(path, config)
    return count


def replay_realtime(
    trace: Trace,
    db: CanDatabase,
    interface: str,
    channel: str,
    settle_s: float = 0.2,
    stop: threading.Event | None = None,
) -> ReplayResult:
    """Play the trace's ECU input frames onto a bus at their recorded pace.

    An ECU on that bus (``tval-ecu --interface I --channel C``) answers; every frame the
    ECU sends is recorded with the bus's receive time. Real time is not bit-exact, so
    there is no check here; compare the recorded outputs by their content instead. When
    ``stop`` is set, playing ends (``interrupted``) with what was recorded so far.
    """
    ecu_out = db.ids_sent_by(ECU_NODE)
    frames = trace.frames
    inputs = input_positions(trace, db)
    clock = MonotonicClock()
    bus = open_bus(interface, channel, preserve_timestamps=False)
    recorded = FrameTableBuilder(frames.payload.shape[1])
    late = sent = 0
    interrupted = False

    def record(got: list[can.Message]) -> None:
        for g in got:
            if g.arbitration_id in ecu_out:
                recorded.append(g, timestamp_ns(g.timestamp))

    try:
        start_wall = clock.now_ns()
        start_log = int(frames.t_ns[inputs[0]])
        for pos in map(int, inputs):
            if stop is not None and stop.is_set():
                interrupted = True
                break
            due = start_wall + (int(frames.t_ns[pos]) - start_log)
            while (now := clock.now_ns()) < due:
                record(drain(bus, 10_000)[0])
                time.sleep(min((due - now) / 1e9, 0.001))
            if clock.now_ns() > due + 1_000_000:
                late += 1
            bus.send(data_frame(int(frames.can_id[pos]), frames.data(pos), clock.now_ns()))
            sent += 1
        end = clock.now_ns() + round(settle_s * NS_PER_S)
        while clock.now_ns() < end:
            record(drain(bus, 10_000)[0])
            time.sleep(0.001)
    finally:
        bus.shutdown()
    table = recorded.build()
    summary: dict[str, Any] = {
        **_trace_summary(trace),
        "timing": "realtime",
        "interface": interface,
        "channel": channel,
        "input_frames_sent": sent,
        "input_frames_late_over_1ms": late,
        "output_frames": len(table),
        "interrupted": interrupted,
    }
    return ReplayResult(table, summary, None)
