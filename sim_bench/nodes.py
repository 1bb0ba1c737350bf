"""The bench's CAN nodes: sensor and driver nodes that send, the motor controller that obeys.

Each transmitting node sends its message when the bench clock is a whole multiple of
the message's DBC cycle time, with its own alive counter (a
:class:`~tval_ecu.can.transmitter.Transmitter`; CRC and counter applied last). Values
are clamped to the DBC range before encoding, as a real sensor saturates, and quantised
by the signal's resolution.

The motor controller (``BENCH_MCU``) monitors ``TVAL_TORQUE_CMD`` with the same receive
monitor as the ECU and applies its torques (clamped to the vehicle's limits, and moved by
at most the motor's torque rate per tick, as an inverter does). If the
command is invalid (timed out after 3 of its cycles, or rejected frames) it falls back to
the driver's torques, which it computes itself from ``DRIVER_DEMAND`` with the ECU's
allocation, or to zero torque when the driver's demand is invalid too; ``MCU_STATUS``
flags the fallback.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import numpy.typing as npt
from can import Message

from sim_bench.driver import DriverGains
from sim_bench.faults import FaultInjector
from tval_ecu.can import frames
from tval_ecu.can.bus import data_frame, feed
from tval_ecu.can.dbc import CanDatabase, MessageCodec, SignalValue
from tval_ecu.can.monitor import MonitorParams, ReceiveMonitor
from tval_ecu.can.transmitter import Transmitter
from tval_ecu.core.allocation import driver_wheel_torques
from tval_ecu.core.messages import (
    DriverDemand,
    GnssSpeed,
    McuStatus,
    RainLight,
    RxStatus,
    TvalBounds,
    TvalDiagBelief,
    TvalEstimate,
    TvalLearning,
    TvalSafety,
    TvalStatus,
    WheelSpeeds,
)
from tval_ecu.core.vehicle import VehicleParams

FloatArray = npt.NDArray[np.float64]

NS_PER_S = 1_000_000_000

#: Rain intensity (%) the simulated rain/light sensor reports per surface state. The
#: bench has no precipitation model; the ECU uses only SURFACE_STATE (paper sec. 4.2).
RAIN_INTENSITY_PCT = {"dry": 0.0, "rain": 60.0, "snow": 30.0}

#: Deceleration (m/s^2) up to which the driver slows with the accelerator released (the
#: motors' lift-off regeneration, about 0.1 g); a request for more is made with the brake
#: pedal (``BRAKE_PEDAL_PRESSED``).
LIFT_OFF_DECEL_M_S2 = 1.0

#: Timeout of TVAL_TORQUE_CMD in the motor controller, in the message's cycles.
MCU_CMD_TIMEOUT_PERIODS = 3


class BenchSetupError(ValueError):
    """The scenario and the DBC do not fit together (for example sensor rates)."""


class TxNode(Transmitter):
    """One message a bench node sends: its transmitter, DBC saturation and faults."""

    def __init__(self, codec: MessageCodec) -> None:
        super().__init__(codec)
        #: Set by the bench when the scenario injects faults.
        self.injector: FaultInjector | None = None
        self._ranges = {s.name: (s.minimum, s.maximum) for s in codec.spec.signals}

    def clamp(self, signal: str, value: float) -> float:
        """``value`` saturated to the DBC range of ``signal``."""
        lo, hi = self._ranges[signal]
        return min(max(value, lo), hi)

    def due(self, t_ns: int) -> bool:
        """Whether the message is due at ``t_ns`` (a multiple of its cycle time)."""
        return t_ns % self.codec.spec.cycle_ns == 0

    def frame(self, signals: Mapping[str, SignalValue], t_ns: int) -> Message:
        """Encode one frame (counter and CRC last) stamped with ``t_ns``, faults applied."""
        inj = self.injector
        if inj is None:
            return super().frame(signals, t_ns)
        name = self.codec.spec.name
        faulty = inj.signals(name, dict(signals), t_ns)
        data = self.encode(faulty, inj.counter(name, self.counter, t_ns))
        return data_frame(self.codec.spec.frame_id, inj.payload(self.codec, data, t_ns), t_ns)


class SensorNodes:
    """Wheel-speed, GNSS, driver-demand and rain/light nodes.

    Parameters
    ----------
    db
        Compiled DBC.
    gnss_period_ns, wheel_period_ns
        The scenario's sensor periods; they must equal the DBC cycle times.
    gains
        The driver's request limits (for the pedal position).
    """

    def __init__(
        self, db: CanDatabase, gnss_period_ns: int, wheel_period_ns: int, gains: DriverGains
    ) -> None:
        self.wheels = TxNode(db["WHEEL_SPEEDS"])
        self.gnss = TxNode(db["GNSS_SPEED"])
        self.driver = TxNode(db["DRIVER_DEMAND"])
        self.rain_light = TxNode(db["RAIN_LIGHT"])
        for node, period, what in (
            (self.gnss, gnss_period_ns, "sensors.gnss_rate_hz"),
            (self.wheels, wheel_period_ns, "sensors.wheel_speed_rate_hz"),
        ):
            if node.codec.spec.cycle_ns != period:
                raise BenchSetupError(
                    f"{what} gives a period of {period} ns, but {node.codec.spec.name} has a "
                    f"DBC cycle time of {node.codec.spec.cycle_ns} ns; on the bus the DBC rules"
                )
        self._accel_max = gains.accel_max_m_s2

    @property
    def nodes(self) -> tuple[TxNode, ...]:
        """All sensor transmitters."""
        return (self.wheels, self.gnss, self.driver, self.rain_light)

    def wheel_frame(self, omega_meas_rad_s: FloatArray, t_ns: int) -> Message:
        """``WHEEL_SPEEDS`` from measured spins (saturated to the DBC range)."""
        fl, fr, rl, rr = (
            self.wheels.clamp(f"WHEEL_SPEED_{w}", float(x))
            for w, x in zip(frames.WHEELS, omega_meas_rad_s, strict=True)
        )
        return self.wheels.frame(frames.wheel_speeds_signals(WheelSpeeds((fl, fr, rl, rr))), t_ns)

    def gnss_frame(self, speed_meas_m_s: float, t_ns: int) -> Message:
        """``GNSS_SPEED`` from a measured speed (saturated to the DBC range)."""
        v = self.gnss.clamp("SPEED", speed_meas_m_s)
        return self.gnss.frame(frames.gnss_signals(GnssSpeed(v, True)), t_ns)

    def driver_frame(self, accel_request_m_s2: float, t_ns: int) -> Message:
        """``DRIVER_DEMAND`` from the driver model's request."""
        a = self.driver.clamp("ACCEL_REQUEST", accel_request_m_s2)
        pedal = min(max(100.0 * a / self._accel_max, 0.0), 100.0) if a > 0.0 else 0.0
        msg = DriverDemand(
            accel_request_m_s2=a,
            accel_request_valid=True,
            brake_pedal_pressed=a < -LIFT_OFF_DECEL_M_S2,
            accel_pedal_pressed=a > 0.0,
            accel_pedal_position_pct=pedal,
        )
        return self.driver.frame(frames.driver_demand_signals(msg), t_ns)

    def rain_light_frame(self, state: str, t_ns: int) -> Message:
        """``RAIN_LIGHT`` from the sensor's state."""
        msg = RainLight(state, RAIN_INTENSITY_PCT[state])
        return self.rain_light.frame(frames.rain_light_signals(msg), t_ns)


class MotorController:
    """The ``BENCH_MCU`` node (module docstring)."""

    def __init__(self, db: CanDatabase, vehicle: VehicleParams) -> None:
        self.vehicle = vehicle
        self.monitor = ReceiveMonitor(
            db, "BENCH_MCU", MonitorParams(timeout_periods=MCU_CMD_TIMEOUT_PERIODS)
        )
        self._cmd = self.monitor.by_name["TVAL_TORQUE_CMD"]
        self._driver = self.monitor.by_name["DRIVER_DEMAND"]
        self._status = self.monitor.by_name["TVAL_STATUS"]
        self._estimate = self.monitor.by_name["TVAL_ESTIMATE"]
        self._safety = self.monitor.by_name["TVAL_SAFETY"]
        self._learning = self.monitor.by_name["TVAL_LEARNING"]
        self._bounds = self.monitor.by_name["TVAL_BOUNDS"]
        self._diag_belief = self.monitor.by_name["TVAL_DIAG_BELIEF"]
        self.tx = TxNode(db["MCU_STATUS"])
        self.fallback = True
        self.fallback_ticks = 0
        self._applied: FloatArray | None = None
        self._last_t_ns: int | None = None

    @property
    def commands_accepted(self) -> int:
        """``TVAL_TORQUE_CMD`` frames accepted since start."""
        return self._cmd.stats.accepted

    def on_frame(self, msg: Message, t_ns: int) -> None:
        """Take one frame from the bus."""
        feed(self.monitor, msg, t_ns)

    def torques(self, t_ns: int) -> FloatArray:
        """Torques applied from ``t_ns`` on (N m, FL FR RL RR)."""
        self.monitor.update(t_ns)
        v = self.vehicle
        command = self._cmd.decoded(frames.torque_cmd_from)
        if self._cmd.status is RxStatus.OK and command is not None:
            self.fallback = False
            target: FloatArray = np.array(command.torque_nm)
        else:
            self.fallback = True
            self.fallback_ticks += 1
            drv = self._driver.decoded(frames.driver_demand_from)
            ok = self._driver.status is RxStatus.OK and drv is not None
            if ok and drv is not None and drv.accel_request_valid:
                target = driver_wheel_torques(drv.accel_request_m_s2, v, drv.brake_pedal_pressed)
            else:
                target = np.zeros(4)
        np.clip(target, -v.max_brake_torque_nm, v.max_drive_torque_nm, out=target)
        if self._applied is not None and self._last_t_ns is not None:
            # The inverter's own rate limit: a fallback ramps, it does not step.
            step = v.max_torque_rate_nm_s * (t_ns - self._last_t_ns) / NS_PER_S
            target = np.clip(target, self._applied - step, self._applied + step)
        self._applied, self._last_t_ns = target.copy(), t_ns
        return target

    def ecu_mode(self) -> int:
        """Mode in the last accepted ``TVAL_STATUS`` (-1: none yet)."""
        status = self.status()
        return -1 if status is None else int(status.mode)

    def status(self) -> TvalStatus | None:
        """Last accepted ``TVAL_STATUS`` (None: none yet)."""
        return self._status.decoded(frames.status_from)

    def learning(self) -> TvalLearning:
        """Last accepted ``TVAL_LEARNING`` (not available before)."""
        msg = self._learning.decoded(frames.learning_from)
        return TvalLearning.not_available() if msg is None else msg

    def bounds(self) -> TvalBounds:
        """Last accepted ``TVAL_BOUNDS`` (not available before)."""
        msg = self._bounds.decoded(frames.bounds_from)
        return TvalBounds.not_available() if msg is None else msg

    def diag_belief(self) -> TvalDiagBelief | None:
        """Last accepted ``TVAL_DIAG_BELIEF`` (None: none yet)."""
        return self._diag_belief.decoded(frames.diag_belief_from)

    def estimate(self) -> tuple[TvalEstimate, TvalSafety]:
        """Last accepted ``TVAL_ESTIMATE`` and ``TVAL_SAFETY`` (not available before)."""
        est = self._estimate.decoded(frames.estimate_from)
        saf = self._safety.decoded(frames.safety_from)
        return (
            TvalEstimate.not_available() if est is None else est,
            TvalSafety.not_available() if saf is None else saf,
        )

    def status_frame(self, t_ns: int) -> Message:
        """``MCU_STATUS`` for the torques just chosen."""
        msg = McuStatus(
            driver_fallback=self.fallback,
            cmd_timeout=self._cmd.status is RxStatus.TIMEOUT,
            cmd_reject_count=self._cmd.stats.rejected_total,
        )
        return self.tx.frame(frames.mcu_status_signals(msg), t_ns)
