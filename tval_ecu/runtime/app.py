"""The ECU application: one cycle is drain, decode and monitor, step, encode, send.

:class:`EcuApp` owns the I/O around the pure :func:`~tval_ecu.core.step.ecu_step`:

1. drain the frames received since the last cycle (never blocking, at most
   ``max_rx_frames``; the rest wait for the next cycle and the backlog is counted);
2. check each frame whole (DLC, CRC, counter, ranges) and update the receive monitor,
   then apply the timeouts at the cycle's time;
3. run the step on typed inputs;
4. encode the outputs that are due this cycle (every DBC cycle time is a whole number of
   base periods; a message is due when the cycle index is a multiple of it), alive
   counter and CRC last, and send them.

Time enters as the cycle's deadline ``t_ns`` (the scheduler's, or the bench's simulated
clock in lock-step). The app's clock measures the step time reported on ``TVAL_DIAG``;
on a simulated clock that is simulated time (0), so lock-step runs stay byte-identical.
The wall-clock cost of each part (bus I/O, codec and monitor, step) is measured
separately with ``perf_counter_ns`` for the benchmark; it never reaches the bus.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from tval_ecu.can import frames
from tval_ecu.can.bus import drain, feed
from tval_ecu.can.dbc import CanDatabase, EncodeError, SignalValue
from tval_ecu.can.monitor import MessageMonitor, ReceiveMonitor
from tval_ecu.can.transmitter import Transmitter
from tval_ecu.config import EcuConfig
from tval_ecu.core.messages import EcuInputs, EcuOutputs, Received, RuntimeHealth, RxStatus
from tval_ecu.core.step import EcuState, ecu_step, warm_up_kernels
from tval_ecu.runtime.clock import Clock
from tval_ecu.runtime.process import check_prepared

#: DBC node name of the ECU.
ECU_NODE = "TVAL_ECU"

_TX: tuple[tuple[str, Callable[[EcuOutputs], dict[str, SignalValue]]], ...] = (
    ("TVAL_TORQUE_CMD", lambda o: frames.torque_cmd_signals(o.torque_cmd)),
    ("TVAL_STATUS", lambda o: frames.status_signals(o.status)),
    ("TVAL_ESTIMATE", lambda o: frames.estimate_signals(o.estimate)),
    ("TVAL_SAFETY", lambda o: frames.safety_signals(o.safety)),
    ("TVAL_DIAG", lambda o: frames.diag_signals(o.diag)),
    ("TVAL_DIAG_EST", lambda o: frames.diag_est_signals(o.diag_est)),
    ("TVAL_LEARNING", lambda o: frames.learning_signals(o.learning)),
    ("TVAL_BOUNDS", lambda o: frames.bounds_signals(o.bounds)),
    ("TVAL_DIAG_BELIEF", lambda o: frames.diag_belief_signals(o.diag_belief)),
)


#: Stages of a cycle, in order, as ``tval-ecu timing`` reports them.
STAGES = (
    "drain",
    "decode_monitor",
    "estimator",
    "controller",
    "arbitration",
    "encode",
    "send",
)


class StageStamps:
    """Wall-clock stamps (``perf_counter_ns``) of each cycle's stage boundaries.

    Row ``k`` holds ``len(STAGES) + 1`` stamps of the ``k``-th cycle recorded; the stage
    times are their differences. Preallocated: recording allocates nothing per cycle.
    When the cycles outnumber ``capacity`` the last row is overwritten.
    """

    def __init__(self, capacity: int) -> None:
        self.stamps = np.zeros((max(1, capacity), len(STAGES) + 1), dtype=np.int64)
        self.count = 0
        self._col = 0

    def mark(self) -> None:
        """Stamp the next boundary of the current cycle (called by the step's probe)."""
        self.stamps[min(self.count, len(self.stamps) - 1), self._col] = time.perf_counter_ns()
        self._col += 1

    def set(self, col: int, t_ns: int) -> None:
        """Record boundary ``col`` of the current cycle as ``t_ns``."""
        self.stamps[min(self.count, len(self.stamps) - 1), col] = t_ns
        self._col = col + 1

    def end_cycle(self) -> None:
        """Close the current cycle's row."""
        self.count += 1
        self._col = 0

    def stage_ns(self) -> npt.NDArray[np.int64]:
        """(cycles, stages) durations of the recorded cycles."""
        rows = self.stamps[: min(self.count, len(self.stamps))]
        result: npt.NDArray[np.int64] = np.diff(rows, axis=1)
        return result


class EcuSetupError(ValueError):
    """The DBC and the ECU configuration do not fit together."""


def check_torque_limits(db: CanDatabase, config: EcuConfig) -> None:
    """Refuse vehicle torque limits that ``TVAL_TORQUE_CMD`` cannot carry.

    The step clamps every wheel torque to [-max_brake_torque_nm, max_drive_torque_nm];
    each ``TORQUE_*`` signal's DBC range must hold that interval, or commands near the
    limits could not be encoded and would never reach the motors.
    """
    vehicle = config.step.vehicle
    lo, hi = -vehicle.max_brake_torque_nm, vehicle.max_drive_torque_nm
    for s in db["TVAL_TORQUE_CMD"].spec.data_signals:
        if s.name.startswith("TORQUE_") and not (s.minimum <= lo and hi <= s.maximum):
            raise EcuSetupError(
                f"{config.source}: vehicle torque limits [-{vehicle.max_brake_torque_nm:g}, "
                f"{vehicle.max_drive_torque_nm:g}] N m (max_brake_torque_nm, "
                f"max_drive_torque_nm) exceed TVAL_TORQUE_CMD.{s.name}'s DBC range "
                f"[{s.minimum:g}, {s.maximum:g}] N m in {db.path}"
            )


@dataclass(slots=True)
class EcuCounters:
    """Counts since start."""

    cycles: int = 0
    frames_received: int = 0
    frames_sent: int = 0
    send_errors: int = 0
    encode_errors: int = 0
    step_errors: int = 0
    rx_backlog_cycles: int = 0
    codec_wall_ns: int = 0
    bus_io_wall_ns: int = 0
    step_wall_ns: int = 0
    cycle_wall_ns_max: int = 0


@dataclass(frozen=True, slots=True)
class _Tx:
    transmitter: Transmitter
    every: int
    signals: Callable[[EcuOutputs], dict[str, SignalValue]]


class EcuApp:
    """The ECU on a bus.

    Parameters
    ----------
    db
        Compiled DBC.
    config
        ECU configuration.
    bus
        Bus to receive from and send on (python-can).
    clock
        Clock that measures the step time (simulated in lock-step).

    Raises
    ------
    tval_ecu.runtime.process.ProcessNotPreparedError
        The process was not prepared (:func:`~tval_ecu.runtime.process.prepare_process`).
    EcuSetupError
        The DBC and the configuration do not fit together.
    """

    def __init__(self, db: CanDatabase, config: EcuConfig, bus: can.BusABC, clock: Clock) -> None:
        check_prepared()  # heap and BLAS settings: the entry point's (runtime.process)
        check_torque_limits(db, config)
        warm_up_kernels(config.step.vehicle)  # no cycle compiles or loads a kernel
        self.db = db
        self.config = config
        self.bus = bus
        self.clock = clock
        self.monitor = ReceiveMonitor(db, ECU_NODE, config.monitor)
        period = config.period_ns
        txs = []
        for name, fn in _TX:
            codec = db[name]
            if ECU_NODE not in codec.spec.senders:
                raise EcuSetupError(f"{name} is not sent by {ECU_NODE} in {db.path}")
            if codec.spec.cycle_ns % period:
                raise EcuSetupError(
                    f"{name}: cycle time {codec.spec.cycle_ns} ns is not a multiple of the "
                    f"ECU period {period} ns"
                )
            txs.append(_Tx(Transmitter(codec), codec.spec.cycle_ns // period, fn))
        self._tx = tuple(txs)
        self._rx: dict[str, MessageMonitor] = {}
        for name in frames.ECU_RX_DECODERS:
            if name not in self.monitor.by_name:
                raise EcuSetupError(f"{name} does not list {ECU_NODE} as a receiver in {db.path}")
            self._rx[name] = self.monitor.by_name[name]
        #: The step's parameters: the configuration's, with the published figures' ranges
        #: from this DBC.
        self.params = dataclasses.replace(config.step, ranges=frames.published_ranges(db))
        self.state = EcuState.initial(self.params)
        self.counters = EcuCounters()
        self.overrun_count = 0
        self._overrun_last = False
        self._tx_error_last = False
        self._step_time_us = 0
        #: Set to record every cycle's stage boundaries (``tval-ecu timing``).
        self.stage_stamps: StageStamps | None = None

    def note_overrun(self, total: int) -> None:
        """Tell the app that the scheduler counted an overrun (``total`` so far)."""
        self.overrun_count = total
        self._overrun_last = True

    def _received(self, name: str) -> Received[Any]:
        mon = self._rx[name]
        try:
            message = mon.decoded(frames.ECU_RX_DECODERS[name])
        except ValueError:
            # An intact frame whose needed signal is SNA (a dead wheel-speed sensor):
            # not usable, flagged as such; the step falls back as for any invalid input.
            return Received(None, RxStatus.SIGNAL_NOT_AVAILABLE, mon.fresh, mon.steps)
        return Received(message, mon.status, mon.fresh, mon.steps)

    def cycle(self, t_ns: int) -> EcuOutputs | None:
        """Run one cycle at time ``t_ns`` (module docstring).

        Returns
        -------
        EcuOutputs or None
            What the step computed, or None if it raised (then nothing was sent).
        """
        start_ns = self.clock.now_ns()
        w0 = time.perf_counter_ns()
        rx, backlog = drain(self.bus, self.config.max_rx_frames)
        wd = time.perf_counter_ns()
        c = self.counters
        c.frames_received += len(rx)
        c.rx_backlog_cycles += backlog
        for msg in rx:
            feed(self.monitor, msg, t_ns)
        self.monitor.update(t_ns)
        inputs = EcuInputs(
            t_ns=t_ns,
            wheel_speeds=self._received("WHEEL_SPEEDS"),
            gnss=self._received("GNSS_SPEED"),
            driver=self._received("DRIVER_DEMAND"),
            rain_light=self._received("RAIN_LIGHT"),
            mcu=self._received("MCU_STATUS"),
            health=RuntimeHealth(
                step_time_us=self._step_time_us,
                overrun_count=self.overrun_count,
                overrun_last_cycle=self._overrun_last,
                rx_fault_count=self.monitor.fault_count,
                tx_error_last_cycle=self._tx_error_last,
            ),
        )
        w1 = time.perf_counter_ns()
        stamps = self.stage_stamps
        if stamps is not None:
            stamps.set(0, w0)
            stamps.set(1, wd)
            stamps.set(2, w1)
        try:
            outputs, self.state = ecu_step(
                inputs, self.state, self.params, None if stamps is None else stamps.mark
            )
        except Exception:
            # A fault inside the step must not stop the ECU, and nothing computed by a
            # failed step may go out: this cycle sends no frame (the motor controller
            # times out to the driver's torques) and the error is counted.
            c.step_errors += 1
            outputs = None
        w2 = time.perf_counter_ns()
        out_frames = [] if outputs is None else self._encode_due(outputs, t_ns)
        w3 = time.perf_counter_ns()
        for frame in out_frames:
            try:
                self.bus.send(frame)
                c.frames_sent += 1
            except can.CanError:
                c.send_errors += 1
        w4 = time.perf_counter_ns()
        if stamps is not None:
            if outputs is None:  # the step raised: its whole time counts as the estimator
                stamps.set(3, w2)
                stamps.set(4, w2)
            stamps.set(5, w2)
            stamps.set(6, w3)
            stamps.set(7, w4)
            stamps.end_cycle()
        c.codec_wall_ns += (w1 - wd) + (w3 - w2)
        c.bus_io_wall_ns += (wd - w0) + (w4 - w3)
        c.step_wall_ns += w2 - w1
        c.cycle_wall_ns_max = max(c.cycle_wall_ns_max, w4 - w0)
        c.cycles += 1
        self._overrun_last = False
        self._step_time_us = (self.clock.now_ns() - start_ns) // 1000
        return outputs

    def _encode_due(self, outputs: EcuOutputs, t_ns: int) -> list[can.Message]:
        """Frames of the messages due this cycle, counter and CRC applied last."""
        c = self.counters
        out_frames: list[can.Message] = []
        self._tx_error_last = False
        for tx in self._tx:
            if c.cycles % tx.every:
                continue
            try:
                out_frames.append(tx.transmitter.frame(tx.signals(outputs), t_ns))
            except EncodeError:
                # The step clamps every value it sends; reaching this is a bug, and the
                # frame is withheld (the receiver times out to its fallback) rather than
                # sent with an invented value; the next TVAL_STATUS shows FAULT_TX.
                c.encode_errors += 1
                self._tx_error_last = True
        return out_frames
