"""The bench on the bus: sensor nodes, the motor controller, the bus log and the ECU.

:class:`BusLink` is what the runner talks to each tick when an ECU is in the loop
(``--ecu internal`` or ``external``). One tick at bench time t:

1. the sensor and driver nodes send the frames due at t (stamped t);
2. ``internal`` lock-step only: the ECU runs its cycle at t (its clock is the bench's);
3. the bench drains the bus (it receives its own frames too): every frame goes to the
   log, and the motor controller takes the ones it listens to;
4. the motor controller chooses the torques for [t, t + tick) and sends ``MCU_STATUS``.

Lock-step (default) keeps the ECU and bench on one simulated clock in one process on
python-can's virtual bus: deterministic, faster than real time, and the ECU's command
of cycle t acts from t on (the bus has no transport delay in simulated time). With
``realtime`` the bench paces each tick on the monotonic clock and the ECU runs on its
own wall-clock scheduler, in a thread (``internal``) or in another process
(``external``, e.g. ``tval-ecu --interface socketcan --channel vcan0``); frames then carry
the bus's receive timestamps and the command that acts is the last one received.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from sim_bench.buslog import FrameLog
from sim_bench.driver import DRIVER_PERIOD_NS
from sim_bench.faults import DroppingBus, FaultConfigError, FaultInjector
from sim_bench.nodes import BenchSetupError, MotorController, SensorNodes
from sim_bench.replay import write_side_file
from sim_bench.scenario import Scenario
from sim_bench.sensors import period_ns_from_rate
from tval_ecu.can.bus import DEFAULT_CHANNEL, DEFAULT_INTERFACE, drain, open_bus
from tval_ecu.can.dbc import CanDatabase
from tval_ecu.config import EcuConfig, default_config
from tval_ecu.core.messages import (
    TvalBounds,
    TvalDiagBelief,
    TvalEstimate,
    TvalLearning,
    TvalSafety,
    TvalStatus,
)
from tval_ecu.runtime.app import EcuApp
from tval_ecu.runtime.clock import MonotonicClock, SimulatedClock
from tval_ecu.runtime.process import prepare_process
from tval_ecu.runtime.realtime import EcuRunResult, run_ecu_realtime

FloatArray = npt.NDArray[np.float64]

ECU_MODES = ("internal", "external", "none")

#: Upper bound on the frames the bench takes from the bus in one tick.
BENCH_MAX_RX_FRAMES = 100_000


@dataclass(frozen=True, slots=True)
class BusOptions:
    """How the bench connects to the ECU."""

    ecu: str = "internal"
    interface: str = DEFAULT_INTERFACE
    channel: str = DEFAULT_CHANNEL
    realtime: bool = False
    log_path: Path | None = None
    ecu_config: EcuConfig | None = None

    def __post_init__(self) -> None:
        if self.ecu not in ("internal", "external"):
            raise BenchSetupError(f"ecu = {self.ecu!r}: the bus link needs internal or external")
        if self.ecu == "external" and not self.realtime:
            raise BenchSetupError(
                "--ecu external needs --realtime: an ECU in another process runs on the wall "
                "clock, so the bench cannot lock-step it"
            )
        if not self.realtime and self.interface != "virtual":
            raise BenchSetupError(
                f"lock-step runs on python-can's virtual interface; --interface "
                f"{self.interface} needs --realtime"
            )


@dataclass(frozen=True, slots=True)
class TickInputs:
    """What the bench's sensors and driver produced this tick (None: nothing due)."""

    t_ns: int
    gnss_speed_m_s: float | None
    wheel_speeds_rad_s: FloatArray | None
    accel_request_m_s2: float | None
    rain_state: str


@dataclass(frozen=True, slots=True)
class TickOutputs:
    """What the motor controller applies from this tick on, and what it saw."""

    torque_nm: FloatArray
    mcu_fallback: bool
    ecu_mode: int
    estimate: TvalEstimate
    safety: TvalSafety
    status: TvalStatus | None
    learning: TvalLearning
    bounds: TvalBounds
    diag_belief: TvalDiagBelief | None
    """The last accepted ``TVAL_DIAG_BELIEF`` (None: none yet)."""


#: Longest wait for a real-time ECU thread to boot (its JIT cache loading; minutes only
#: under emulation).
ECU_BOOT_TIMEOUT_S = 600.0


@dataclass(slots=True)
class _EcuThread:
    thread: threading.Thread
    stop: threading.Event
    ready: threading.Event = field(default_factory=threading.Event)
    result: list[EcuRunResult] = field(default_factory=list)
    error: list[BaseException] = field(default_factory=list)


class BusLink:
    """The bench's side of the bus (module docstring); use as a context manager."""

    def __init__(
        self, scenario: Scenario, db: CanDatabase, options: BusOptions, tick_ns: int
    ) -> None:
        self.options = options
        self.db = db
        self.tick_ns = tick_ns
        sensors = scenario.sensors
        self.nodes = SensorNodes(
            db,
            period_ns_from_rate(sensors.gnss_rate_hz, "sensors.gnss_rate_hz"),
            period_ns_from_rate(sensors.wheel_speed_rate_hz, "sensors.wheel_speed_rate_hz"),
            scenario.driver,
        )
        if self.nodes.driver.codec.spec.cycle_ns % DRIVER_PERIOD_NS:
            raise BenchSetupError(
                f"DRIVER_DEMAND's DBC cycle time {self.nodes.driver.codec.spec.cycle_ns} ns "
                f"is not a multiple of the driver model's period {DRIVER_PERIOD_NS} ns"
            )
        for codec in (*(n.codec for n in self.nodes.nodes), db["MCU_STATUS"]):
            if codec.spec.cycle_ns % tick_ns:
                raise BenchSetupError(
                    f"{codec.spec.name}: cycle time {codec.spec.cycle_ns} ns is not a multiple "
                    f"of the bench tick {tick_ns} ns"
                )
        self.mcu = MotorController(db, scenario.vehicle)
        self.injector: FaultInjector | None = None
        if scenario.faults:
            try:
                self.injector = FaultInjector(scenario.faults, db, scenario.seed)
            except FaultConfigError as exc:
                raise BenchSetupError(f"{scenario.source}: {exc}") from None
            for node in (*self.nodes.nodes, self.mcu.tx):
                node.injector = self.injector
            if self.injector.drops_ecu_frames and (options.realtime or options.ecu != "internal"):
                raise BenchSetupError(
                    f"{scenario.source}: dropping the ECU's frames needs lock-step with the "
                    "internal ECU"
                )
        self.ecu_config = (
            options.ecu_config
            if options.ecu_config is not None
            else default_config(scenario.vehicle)
        )
        if options.ecu == "internal" and self.ecu_config.period_ns % tick_ns:
            raise BenchSetupError(
                f"ECU period {self.ecu_config.period_ns} ns is not a multiple of the bench "
                f"tick {tick_ns} ns"
            )
        self._bench_bus: can.BusABC | None = None
        self._ecu_bus: can.BusABC | None = None
        self._dropper: DroppingBus | None = None
        self._log: FrameLog | None = None
        self.ecu_app: EcuApp | None = None
        self._ecu_clock = SimulatedClock()
        self._ecu_thread: _EcuThread | None = None
        self._wall = MonotonicClock()
        self._wall_start_ns = 0
        self.bench_overruns = 0
        self.bench_sent = 0
        self.ecu_ticks = 0

    # -- set-up and tear-down -----------------------------------------------------------

    def __enter__(self) -> BusLink:
        o = self.options
        try:
            self._log = FrameLog(o.log_path) if o.log_path is not None else None
            if o.log_path is not None and o.ecu == "internal":
                # The ECU's configuration (seed and particles included) goes next to the
                # log, so that `tval-bench replay LOG` runs the same ECU without flags.
                write_side_file(o.log_path, self.ecu_config)
            self._bench_bus = open_bus(
                o.interface,
                o.channel,
                receive_own_messages=True,
                preserve_timestamps=not o.realtime,
            )
            if o.ecu == "internal":
                prepare_process()  # the ECU runs in this process (tval_ecu.runtime.process)
            if o.ecu == "internal" and not o.realtime:
                bus = open_bus(o.interface, o.channel)
                if self.injector is not None and self.injector.drops_ecu_frames:
                    self._dropper = DroppingBus(bus, self.injector)
                    bus = self._dropper
                self._ecu_bus = bus
                self.ecu_app = EcuApp(self.db, self.ecu_config, bus, self._ecu_clock)
            elif o.ecu == "internal":
                self._start_ecu_thread()
            self._wall_start_ns = self._wall.now_ns()
        except BaseException:
            self.close()
            raise
        return self

    def _start_ecu_thread(self) -> None:
        stop = threading.Event()
        holder = _EcuThread(threading.Thread(), stop)

        def target() -> None:
            try:
                holder.result.append(
                    run_ecu_realtime(
                        self.db,
                        self.ecu_config,
                        self.options.interface,
                        self.options.channel,
                        stop,
                        ready=holder.ready,
                    )
                )
            except BaseException as exc:  # handed to the main thread at close
                holder.error.append(exc)

        holder.thread = threading.Thread(target=target, name="tval-ecu", daemon=True)
        holder.thread.start()
        self._ecu_thread = holder
        # The bench's clock starts when the ECU has booted (its first cycle is due), as on
        # a HIL rig; an ECU that fails to start ends the wait with its error.
        waited = 0.0
        while not holder.ready.wait(0.05):
            waited += 0.05
            if not holder.thread.is_alive():
                raise RuntimeError("the ECU thread failed to start") from (
                    holder.error[0] if holder.error else None
                )
            if waited >= ECU_BOOT_TIMEOUT_S:
                holder.stop.set()
                raise RuntimeError(f"the ECU thread did not start in {ECU_BOOT_TIMEOUT_S:g} s")

    def close(self) -> None:
        """Stop the ECU thread, take the last frames into the log, close buses and log."""
        try:
            if self._ecu_thread is not None:
                self._ecu_thread.stop.set()
                self._ecu_thread.thread.join(timeout=5.0)
            if self._bench_bus is not None and self._log is not None:
                frames, _ = drain(self._bench_bus, BENCH_MAX_RX_FRAMES)
                for msg in frames:
                    self._log.write(msg)
        finally:
            for bus in (self._ecu_bus, self._bench_bus):
                if bus is not None:
                    bus.shutdown()
            self._ecu_bus = self._bench_bus = None
            if self._log is not None:
                self._log.close()
        if self._ecu_thread is not None and self._ecu_thread.error:
            raise RuntimeError("the ECU thread failed") from self._ecu_thread.error[0]

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- one tick -----------------------------------------------------------------------

    def _send(self, msg: can.Message, t_ns: int, inject: bool = True) -> None:
        assert self._bench_bus is not None
        out = [msg] if self.injector is None or not inject else self.injector.route(msg, t_ns)
        for m in out:
            if self.options.realtime:
                m.timestamp = self._wall.now_ns() / 1e9
            self._bench_bus.send(m)
            self.bench_sent += 1

    def exchange(self, tick: TickInputs) -> TickOutputs:
        """Run one bench tick on the bus (module docstring)."""
        bus = self._bench_bus
        if bus is None:
            raise RuntimeError("BusLink used outside its with-block")
        t = tick.t_ns
        if self.options.realtime:
            deadline = self._wall_start_ns + t
            if self._wall.now_ns() > deadline + self.tick_ns:
                self.bench_overruns += 1
            self._wall.sleep_until_ns(deadline)
        n = self.nodes
        if self.injector is not None:
            for msg in self.injector.extra(t):
                self._send(msg, t, inject=False)
        if tick.wheel_speeds_rad_s is not None:
            self._send(n.wheel_frame(tick.wheel_speeds_rad_s, t), t)
        if tick.gnss_speed_m_s is not None:
            self._send(n.gnss_frame(tick.gnss_speed_m_s, t), t)
        if tick.accel_request_m_s2 is not None and n.driver.due(t):
            self._send(n.driver_frame(tick.accel_request_m_s2, t), t)
        if n.rain_light.due(t):
            self._send(n.rain_light_frame(tick.rain_state, t), t)
        if self.ecu_app is not None and t % self.ecu_config.period_ns == 0:
            self._ecu_clock.set_ns(t)
            self.ecu_app.cycle(t)
            self.ecu_ticks += 1
        frames, _ = drain(bus, BENCH_MAX_RX_FRAMES)
        inj = self.injector
        for msg in frames:
            if self._log is not None:
                self._log.write(msg)
            if inj is None or inj.mcu_receives(msg, t):
                self.mcu.on_frame(msg, t)
        torque = self.mcu.torques(t)
        if self.mcu.tx.due(t):
            self._send(self.mcu.status_frame(t), t)
        est, saf = self.mcu.estimate()
        status = self.mcu.status()
        mode = -1 if status is None else int(status.mode)
        return TickOutputs(
            torque_nm=torque,
            mcu_fallback=self.mcu.fallback,
            ecu_mode=mode,
            estimate=est,
            safety=saf,
            status=status,
            learning=self.mcu.learning(),
            bounds=self.mcu.bounds(),
            diag_belief=self.mcu.diag_belief(),
        )

    # -- figures ------------------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        """Bus and ECU figures for ``summary.json`` (call after :meth:`close`)."""
        o = self.options
        out: dict[str, Any] = {
            "interface": o.interface,
            "channel": o.channel,
            "timing": "realtime" if o.realtime else "lockstep",
            "log": None if o.log_path is None else str(o.log_path),
            "frames_logged": None if self._log is None else self._log.frames,
            "frames_sent_bench": self.bench_sent,
            "mcu_commands_accepted": self.mcu.commands_accepted,
            "mcu_command_rejected": self.mcu.monitor.by_name[
                "TVAL_TORQUE_CMD"
            ].stats.rejected_total,
            "mcu_fallback_s": self.mcu.fallback_ticks * self.tick_ns / 1e9,
            "bench_overruns": self.bench_overruns,
        }
        app = self.ecu_app
        counters = None
        if app is not None:
            counters = app.counters
            out["ecu_rx_fault_count"] = app.monitor.fault_count
            out["ecu_unknown_frames"] = app.monitor.unknown_frames
        elif self._ecu_thread is not None and self._ecu_thread.result:
            r = self._ecu_thread.result[0]
            counters = r.counters
            out["ecu_rx_fault_count"] = r.rx_fault_count
            out["ecu_unknown_frames"] = r.unknown_frames
            out["ecu_overruns"] = r.loop.overruns
            out["ecu_missed_deadlines"] = r.loop.missed_deadlines
            # From the ECU's first deadline (before the bench's clock started) to the
            # moment it saw the stop (after the bench's last tick).
            out["ecu_run_s"] = (r.loop.stop_ns - r.loop.start_ns) / 1e9
        dropped = 0 if self._dropper is None else self._dropper.dropped
        if counters is not None:
            cycles = max(counters.cycles, 1)
            out.update(
                {
                    "ecu_cycles": counters.cycles,
                    # Frames the ECU put on the bus (injected drops never got there).
                    "frames_sent_ecu": counters.frames_sent - dropped,
                    "ecu_send_errors": counters.send_errors,
                    "ecu_encode_errors": counters.encode_errors,
                    "ecu_step_errors": counters.step_errors,
                    "ecu_codec_us_per_cycle": counters.codec_wall_ns / cycles / 1e3,
                    "ecu_bus_io_us_per_cycle": counters.bus_io_wall_ns / cycles / 1e3,
                    "ecu_step_us_per_cycle": counters.step_wall_ns / cycles / 1e3,
                    "ecu_cycle_wall_us_max": counters.cycle_wall_ns_max / 1e3,
                }
            )
            if self._log is not None:
                out["frames_lost"] = (
                    self.bench_sent + counters.frames_sent - dropped - self._log.frames
                )
        if self._dropper is not None:
            out["frames_dropped_injected"] = dropped
        if self.injector is not None:
            out["faults"] = self.injector.summary()
        return out
