"""Typed inputs and outputs of the ECU step: the bus messages in SI units, without CAN.

Each received message reaches the step as a :class:`Received` value: the last accepted
content (or ``None`` if none was ever accepted) and the receive monitor's debounced
validity. Outputs are plain values; the CAN layer (:mod:`tval_ecu.can.frames`) maps both
to DBC signals. ``None`` in an output means "not available" and goes on the bus as the
signal's SNA raw value.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")

Torques = tuple[float, float, float, float]
"""Wheel torques (N m) in the order FL, FR, RL, RR."""

#: States the rain/light sensor reports (``RAIN_LIGHT.SURFACE_STATE``, value table
#: ``SurfaceState``), in raw-value order.
SURFACE_STATES = ("dry", "rain", "snow")


class Mode(enum.IntEnum):
    """Arbitration mode (value table ``TvalMode`` of ``TVAL_STATUS.MODE``).

    ``TVAL_RAMP_UP`` / ``TVAL_RAMP_DOWN``: w1 between 0 and 1, rising or falling;
    ``TVAL_ACTIVE``: w1 = 1; ``TVAL_INHIBITED``: the energy switch asks for active
    learning but the stability or availability check (``REQ_*`` flags) forbids it.
    ``FALLBACK_*`` is the degraded mode, with its fault on the ``FAULT_*`` flags.
    """

    INIT = 0
    DRIVER_ONLY = 1
    TVAL_ACTIVE = 2
    FALLBACK_HOLD = 3
    FALLBACK_RAMP = 4
    NO_DRIVER_DEMAND = 5
    TVAL_RAMP_UP = 6
    TVAL_RAMP_DOWN = 7
    TVAL_INHIBITED = 8


class RxStatus(enum.Enum):
    """Receive state of one message, from the receive monitor."""

    OK = "ok"
    NEVER_RECEIVED = "never_received"
    TIMEOUT = "timeout"
    FRAME_ERRORS = "frame_errors"
    RECOVERING = "recovering"
    SIGNAL_NOT_AVAILABLE = "signal_not_available"
    """The frame is intact but a signal the ECU needs is SNA (a sensor reports a fault)."""
    FROZEN = "frozen"
    """Intact frames whose values repeat exactly while the car moves (a stuck sensor or
    gateway; :func:`tval_ecu.core.plausibility.frozen_check`)."""
    IMPLAUSIBLE = "implausible"
    """Intact frames with a value no car can produce (a wheel that jumps faster than any
    torque turns it; :func:`tval_ecu.core.plausibility.wheel_check`)."""


@dataclass(frozen=True, slots=True)
class Received(Generic[T]):
    """Last accepted content of a message and whether it may be used now."""

    message: T | None
    status: RxStatus
    fresh: bool = False
    """Whether a new frame was accepted since the previous cycle."""
    steps: int = 0
    """The sender's periods from the previous cycle's newest frame to this one's (the
    alive counter's advance, lost frames included; 0: no new frame)."""

    @property
    def valid(self) -> bool:
        """Whether the message is fresh, intact and debounced (status OK)."""
        return self.status is RxStatus.OK and self.message is not None


@dataclass(frozen=True, slots=True)
class WheelSpeeds:
    """``WHEEL_SPEEDS``: measured wheel spin rates (rad/s), FL FR RL RR."""

    omega_rad_s: tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class GnssSpeed:
    """``GNSS_SPEED``: ground speed over ground (m/s) and the receiver's validity bit."""

    speed_m_s: float
    speed_valid: bool


@dataclass(frozen=True, slots=True)
class DriverDemand:
    """``DRIVER_DEMAND``: the driver's longitudinal acceleration request and pedals."""

    accel_request_m_s2: float
    accel_request_valid: bool
    brake_pedal_pressed: bool
    accel_pedal_pressed: bool
    accel_pedal_position_pct: float


@dataclass(frozen=True, slots=True)
class RainLight:
    """``RAIN_LIGHT``: the rain/light sensor's surface state (None: SNA) and intensity."""

    surface_state: str | None
    rain_intensity_pct: float


@dataclass(frozen=True, slots=True)
class McuStatus:
    """``MCU_STATUS``: which torques the motor controller applies."""

    driver_fallback: bool
    cmd_timeout: bool
    cmd_reject_count: int


@dataclass(frozen=True, slots=True)
class RuntimeHealth:
    """What the runtime knows about itself, passed into the step for ``TVAL_DIAG``."""

    step_time_us: int
    overrun_count: int
    overrun_last_cycle: bool
    rx_fault_count: int
    tx_error_last_cycle: bool = False
    """A frame failed to encode in the previous cycle and was withheld."""


@dataclass(frozen=True, slots=True)
class EcuInputs:
    """Everything one cycle of the step sees: time, monitored messages, runtime health."""

    t_ns: int
    wheel_speeds: Received[WheelSpeeds]
    gnss: Received[GnssSpeed]
    driver: Received[DriverDemand]
    rain_light: Received[RainLight]
    health: RuntimeHealth
    mcu: Received[McuStatus] | None = None
    """``MCU_STATUS`` (None: not monitored; then the commands count as applied)."""


@dataclass(frozen=True, slots=True)
class TorqueCommand:
    """``TVAL_TORQUE_CMD``: wheel torques requested from the motor controller."""

    torque_nm: Torques


@dataclass(frozen=True, slots=True)
class TvalStatus:
    """``TVAL_STATUS``: mode, blend weight w1, regulation requests and input faults."""

    mode: Mode
    blend_weight: float
    req_energy: bool
    req_stability: bool
    req_availability: bool
    req_active: bool
    fault_wheel_speeds: bool
    fault_gnss: bool
    fault_driver_demand: bool
    fault_rain_light: bool
    fault_overrun: bool
    fault_estimator: bool
    est_reinit: bool = False
    est_meas_rejected: bool = False
    est_retro_reset: bool = False
    req_speed: bool = False
    """The estimated speed is high enough for TVAL (``[limits].min_speed_m_s``)."""
    fault_mcu: bool = False
    """The motor controller reports its own driver fallback (``MCU_STATUS``)."""
    brake_override: bool = False
    """The brake pedal is pressed: TVAL handed back, no drive torque requested."""
    fault_tx: bool = False
    """A frame of the ECU failed its own DBC check and was withheld within the last second."""
    est_prior_edge: bool = False
    """The estimator's belief is at its prior box's edge this cycle (its bounds are then
    conservative)."""
    est_change_detected: bool = False
    """The estimator's innovation test detected a road change the rain/light sensor did
    not report within the last second."""


@dataclass(frozen=True, slots=True)
class TvalEstimate:
    """``TVAL_ESTIMATE``: friction estimates; all None while ``valid`` is False."""

    valid: bool
    mu_front: float | None
    mu_rear: float | None
    peak_mu: float | None
    peak_mu_std: float | None
    fmax_rear_std_n: float | None

    @classmethod
    def not_available(cls) -> TvalEstimate:
        """The estimate sent while no estimator runs: invalid, every value SNA."""
        return cls(False, None, None, None, None, None)


@dataclass(frozen=True, slots=True)
class TvalSafety:
    """``TVAL_SAFETY``: critical speed (inf: none), K_us, minimum stopping distance."""

    valid: bool
    v_crit_m_s: float | None
    k_us: float | None
    stop_dist_min_m: float | None

    @classmethod
    def not_available(cls) -> TvalSafety:
        """The safety figures sent while no estimator runs: invalid, every value SNA."""
        return cls(False, None, None, None)


@dataclass(frozen=True, slots=True)
class TvalLearning:
    """``TVAL_LEARNING``: active-learning figures; all None while ``valid`` is False."""

    valid: bool
    fmax_rear_n: float | None
    fmax_rear_std_n: float | None
    energy_ratio: float | None
    dcee_increment_nm: float | None

    @classmethod
    def not_available(cls) -> TvalLearning:
        """Sent while no controller runs: invalid, every value SNA."""
        return cls(False, None, None, None, None)


@dataclass(frozen=True, slots=True)
class TvalBounds:
    """``TVAL_BOUNDS``: the 5 % and 95 % quantiles of the peak friction D.

    Both None while ``valid`` is False (exactly while ``TVAL_ESTIMATE`` is invalid).
    """

    valid: bool
    peak_mu_p05: float | None
    """D's 5 % quantile, rounded down to the signal's resolution."""
    peak_mu_p95: float | None
    """D's 95 % quantile, rounded up to the signal's resolution."""

    @classmethod
    def not_available(cls) -> TvalBounds:
        """The bounds sent while no estimator runs: invalid, every value SNA."""
        return cls(False, None, None)


#: A signal's [minimum, maximum] in physical units.
Range = tuple[float, float]


@dataclass(frozen=True, slots=True)
class PublishedRanges:
    """The ranges of the published figures' signals, by the messages' field names.

    The DBC is their one source: the application reads them from it
    (:func:`tval_ecu.can.frames.published_ranges`), and the step clips every figure of
    :class:`TvalEstimate`, :class:`TvalSafety` (``v_crit_m_s``: its finite values),
    :class:`TvalLearning`, :class:`TvalBounds` and :class:`TvalDiagBelief`'s
    ``change_statistic`` to its signal's range, as a value outside it cannot be sent.
    """

    estimate: Mapping[str, Range]
    safety: Mapping[str, Range]
    learning: Mapping[str, Range]
    bounds: Mapping[str, Range]
    diag_belief: Mapping[str, Range]
    """``change_statistic``'s range (the counts saturate at their 16 bits instead)."""
    resolution: Mapping[str, float]
    """The signal's step (its DBC scale) of each figure the step rounds outwards, by field
    name: ``peak_mu_p05`` (down), ``peak_mu_p95`` and ``stop_dist_min_m`` (up)."""


@dataclass(frozen=True, slots=True)
class TvalDiag:
    """``TVAL_DIAG``: ECU timing and health (ESS None while no filter runs)."""

    step_time_us: int
    overrun_count: int
    ess: float | None
    rx_fault_count: int


@dataclass(frozen=True, slots=True)
class TvalDiagEst:
    """``TVAL_DIAG_EST``: estimator event counts since start."""

    resample_count: int
    reinit_count: int
    meas_reject_count: int
    retro_reset_count: int


@dataclass(frozen=True, slots=True)
class TvalDiagBelief:
    """``TVAL_DIAG_BELIEF``: the estimator's belief events since start and its CUSUM.

    ``change_statistic`` (dimensionless, >= 0) is None while no estimate exists.
    """

    prior_edge_count: int
    change_detect_count: int
    change_statistic: float | None


@dataclass(frozen=True, slots=True)
class EcuOutputs:
    """Everything one cycle sends (the runtime picks which are due this cycle)."""

    torque_cmd: TorqueCommand
    status: TvalStatus
    estimate: TvalEstimate
    safety: TvalSafety
    diag: TvalDiag
    diag_est: TvalDiagEst
    bounds: TvalBounds
    diag_belief: TvalDiagBelief
    learning: TvalLearning = TvalLearning(False, None, None, None, None)
