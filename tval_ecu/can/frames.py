"""Typed messages to DBC signals and back, one pair of functions per message.

The step sees :mod:`tval_ecu.core.messages` types with units in their field names; the
codec sees DBC signal dictionaries. These functions are the only place where the two
meet, so a renamed signal shows up here and nowhere else.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any

from tval_ecu.can.dbc import CanDatabase, DecodedValue, SignalSpec, SignalValue
from tval_ecu.core.messages import (
    SURFACE_STATES,
    DriverDemand,
    GnssSpeed,
    McuStatus,
    Mode,
    PublishedRanges,
    RainLight,
    Range,
    TorqueCommand,
    TvalBounds,
    TvalDiag,
    TvalDiagBelief,
    TvalDiagEst,
    TvalEstimate,
    TvalLearning,
    TvalSafety,
    TvalStatus,
    WheelSpeeds,
)

Signals = Mapping[str, DecodedValue]

#: Wheel order on the bus and in every torque/speed tuple.
WHEELS = ("FL", "FR", "RL", "RR")

#: Name of ``TVAL_SAFETY.V_CRIT``'s entry for "no critical speed" (understeering car).
V_CRIT_UNLIMITED = "UNLIMITED"


def _num(signals: Signals, name: str) -> float:
    value = signals[name]
    if not isinstance(value, float):
        raise ValueError(f"signal {name} is {value!r}, not a number")
    return value


def _opt(signals: Signals, name: str) -> float | None:
    value = signals[name]
    if isinstance(value, str):
        raise ValueError(f"signal {name} is {value!r}, not a number or SNA")
    return value


def _flag(signals: Signals, name: str) -> bool:
    return _num(signals, name) >= 0.5


# --- bench -> ECU ------------------------------------------------------------------------


def wheel_speeds_signals(msg: WheelSpeeds) -> dict[str, SignalValue]:
    """Signals of ``WHEEL_SPEEDS``."""
    return {f"WHEEL_SPEED_{w}": v for w, v in zip(WHEELS, msg.omega_rad_s, strict=True)}


def wheel_speeds_from(signals: Signals) -> WheelSpeeds:
    """``WHEEL_SPEEDS`` to :class:`WheelSpeeds`."""
    fl, fr, rl, rr = (_num(signals, f"WHEEL_SPEED_{w}") for w in WHEELS)
    return WheelSpeeds((fl, fr, rl, rr))


def gnss_signals(msg: GnssSpeed) -> dict[str, SignalValue]:
    """Signals of ``GNSS_SPEED``."""
    return {"SPEED": msg.speed_m_s, "SPEED_VALID": int(msg.speed_valid)}


def gnss_from(signals: Signals) -> GnssSpeed:
    """``GNSS_SPEED`` to :class:`GnssSpeed`."""
    return GnssSpeed(_num(signals, "SPEED"), _flag(signals, "SPEED_VALID"))


def driver_demand_signals(msg: DriverDemand) -> dict[str, SignalValue]:
    """Signals of ``DRIVER_DEMAND``."""
    return {
        "ACCEL_REQUEST": msg.accel_request_m_s2,
        "ACCEL_REQUEST_VALID": int(msg.accel_request_valid),
        "BRAKE_PEDAL_PRESSED": int(msg.brake_pedal_pressed),
        "ACCEL_PEDAL_PRESSED": int(msg.accel_pedal_pressed),
        "ACCEL_PEDAL_POSITION": msg.accel_pedal_position_pct,
    }


def driver_demand_from(signals: Signals) -> DriverDemand:
    """``DRIVER_DEMAND`` to :class:`DriverDemand`."""
    return DriverDemand(
        accel_request_m_s2=_num(signals, "ACCEL_REQUEST"),
        accel_request_valid=_flag(signals, "ACCEL_REQUEST_VALID"),
        brake_pedal_pressed=_flag(signals, "BRAKE_PEDAL_PRESSED"),
        accel_pedal_pressed=_flag(signals, "ACCEL_PEDAL_PRESSED"),
        accel_pedal_position_pct=_num(signals, "ACCEL_PEDAL_POSITION"),
    )


def rain_light_signals(msg: RainLight) -> dict[str, SignalValue]:
    """Signals of ``RAIN_LIGHT`` (surface state by value-table name, None for SNA)."""
    return {"SURFACE_STATE": msg.surface_state, "RAIN_INTENSITY": msg.rain_intensity_pct}


def rain_light_from(signals: Signals) -> RainLight:
    """``RAIN_LIGHT`` to :class:`RainLight`."""
    raw = _opt(signals, "SURFACE_STATE")
    state = None if raw is None else SURFACE_STATES[round(raw)]
    return RainLight(state, _num(signals, "RAIN_INTENSITY"))


def mcu_status_signals(msg: McuStatus) -> dict[str, SignalValue]:
    """Signals of ``MCU_STATUS``."""
    return {
        "TORQUE_SOURCE": int(msg.driver_fallback),
        "CMD_TIMEOUT": int(msg.cmd_timeout),
        "CMD_REJECT_COUNT": min(msg.cmd_reject_count, 0xFFFF),
    }


def mcu_status_from(signals: Signals) -> McuStatus:
    """``MCU_STATUS`` to :class:`McuStatus`."""
    return McuStatus(
        driver_fallback=_flag(signals, "TORQUE_SOURCE"),
        cmd_timeout=_flag(signals, "CMD_TIMEOUT"),
        cmd_reject_count=round(_num(signals, "CMD_REJECT_COUNT")),
    )


# --- ECU -> bench ------------------------------------------------------------------------


def torque_cmd_signals(msg: TorqueCommand) -> dict[str, SignalValue]:
    """Signals of ``TVAL_TORQUE_CMD``."""
    return {f"TORQUE_{w}": v for w, v in zip(WHEELS, msg.torque_nm, strict=True)}


def torque_cmd_from(signals: Signals) -> TorqueCommand:
    """``TVAL_TORQUE_CMD`` to :class:`TorqueCommand`."""
    fl, fr, rl, rr = (_num(signals, f"TORQUE_{w}") for w in WHEELS)
    return TorqueCommand((fl, fr, rl, rr))


_STATUS_FLAGS = (
    ("REQ_ENERGY", "req_energy"),
    ("REQ_STABILITY", "req_stability"),
    ("REQ_AVAILABILITY", "req_availability"),
    ("REQ_ACTIVE", "req_active"),
    ("FAULT_WHEEL_SPEEDS", "fault_wheel_speeds"),
    ("FAULT_GNSS", "fault_gnss"),
    ("FAULT_DRIVER_DEMAND", "fault_driver_demand"),
    ("FAULT_RAIN_LIGHT", "fault_rain_light"),
    ("FAULT_OVERRUN", "fault_overrun"),
    ("FAULT_ESTIMATOR", "fault_estimator"),
    ("EST_REINIT", "est_reinit"),
    ("EST_MEAS_REJECTED", "est_meas_rejected"),
    ("EST_RETRO_RESET", "est_retro_reset"),
    ("REQ_SPEED", "req_speed"),
    ("FAULT_MCU", "fault_mcu"),
    ("BRAKE_OVERRIDE", "brake_override"),
    ("FAULT_TX", "fault_tx"),
    ("EST_PRIOR_EDGE", "est_prior_edge"),
    ("EST_CHANGE_DETECTED", "est_change_detected"),
)


def status_signals(msg: TvalStatus) -> dict[str, SignalValue]:
    """Signals of ``TVAL_STATUS``."""
    out: dict[str, SignalValue] = {"MODE": int(msg.mode), "BLEND_WEIGHT": msg.blend_weight}
    for sig, field in _STATUS_FLAGS:
        out[sig] = int(getattr(msg, field))
    return out


def status_from(signals: Signals) -> TvalStatus:
    """``TVAL_STATUS`` to :class:`TvalStatus`."""
    flags: dict[str, Any] = {field: _flag(signals, sig) for sig, field in _STATUS_FLAGS}
    return TvalStatus(
        mode=Mode(round(_num(signals, "MODE"))),
        blend_weight=_num(signals, "BLEND_WEIGHT"),
        **flags,
    )


#: (signal, field) of the optional values of ``TVAL_ESTIMATE``, after ``ESTIMATE_VALID``.
_ESTIMATE_VALUES = (
    ("MU_FRONT", "mu_front"),
    ("MU_REAR", "mu_rear"),
    ("PEAK_MU", "peak_mu"),
    ("PEAK_MU_STD", "peak_mu_std"),
    ("FMAX_REAR_STD", "fmax_rear_std_n"),
)
#: (signal, field) of the optional values of ``TVAL_SAFETY`` but V_CRIT.
_SAFETY_VALUES = (("K_US", "k_us"), ("STOP_DIST_MIN", "stop_dist_min_m"))
#: (signal, field) of the optional values of ``TVAL_LEARNING``, after ``LEARNING_VALID``.
_LEARNING_VALUES = (
    ("FMAX_REAR", "fmax_rear_n"),
    ("FMAX_REAR_STD_FINE", "fmax_rear_std_n"),
    ("ENERGY_RATIO", "energy_ratio"),
    ("DCEE_INCREMENT", "dcee_increment_nm"),
)
#: (signal, field) of the optional values of ``TVAL_BOUNDS``, after ``BOUNDS_VALID``.
_BOUNDS_VALUES = (("PEAK_MU_P05", "peak_mu_p05"), ("PEAK_MU_P95", "peak_mu_p95"))
#: (signal, field) of ``TVAL_DIAG_BELIEF``'s value that the step clips to its range.
_DIAG_BELIEF_VALUES = (("CHANGE_STAT", "change_statistic"),)


def published_ranges(db: CanDatabase) -> PublishedRanges:
    """The DBC's [minimum, maximum] of every published figure's signal, by field name.

    ``TVAL_ESTIMATE``, ``TVAL_SAFETY``, ``TVAL_LEARNING`` and ``TVAL_BOUNDS``'s values and
    ``TVAL_DIAG_BELIEF.CHANGE_STAT`` (the step clips each figure to its range,
    :class:`~tval_ecu.core.messages.PublishedRanges`), and the resolution of the figures
    the step rounds outwards (``PEAK_MU_P05``, ``PEAK_MU_P95``, ``STOP_DIST_MIN``).
    """

    def signals(message: str) -> dict[str, SignalSpec]:
        return {s.name: s for s in db[message].spec.signals}

    def ranges(message: str, values: tuple[tuple[str, str], ...]) -> Mapping[str, Range]:
        specs = signals(message)
        return MappingProxyType(
            {field: (specs[sig].minimum, specs[sig].maximum) for sig, field in values}
        )

    bounds, safety = signals("TVAL_BOUNDS"), signals("TVAL_SAFETY")
    resolution = {field: bounds[sig].scale for sig, field in _BOUNDS_VALUES}
    resolution["stop_dist_min_m"] = safety["STOP_DIST_MIN"].scale
    return PublishedRanges(
        estimate=ranges("TVAL_ESTIMATE", _ESTIMATE_VALUES),
        safety=ranges("TVAL_SAFETY", (("V_CRIT", "v_crit_m_s"), *_SAFETY_VALUES)),
        learning=ranges("TVAL_LEARNING", _LEARNING_VALUES),
        bounds=ranges("TVAL_BOUNDS", _BOUNDS_VALUES),
        diag_belief=ranges("TVAL_DIAG_BELIEF", _DIAG_BELIEF_VALUES),
        resolution=MappingProxyType(resolution),
    )


def _valid_and_values(
    msg: TvalEstimate | TvalSafety | TvalLearning | TvalBounds,
    valid: str,
    values: tuple[tuple[str, str], ...],
) -> dict[str, SignalValue]:
    """Signals of a message with a validity flag and optional values (None goes out as SNA).

    Parameters
    ----------
    msg
        The message; its field ``valid`` goes to the signal ``valid``.
    valid
        Name of the validity flag's signal.
    values
        (signal, field) of each optional value.
    """
    out: dict[str, SignalValue] = {valid: int(msg.valid)}
    for sig, field in values:
        out[sig] = getattr(msg, field)
    return out


def _valid_and_values_from(
    signals: Signals, valid: str, values: tuple[tuple[str, str], ...]
) -> dict[str, Any]:
    """The fields :func:`_valid_and_values` encoded (``valid`` and each value, SNA as None)."""
    fields: dict[str, Any] = {"valid": _flag(signals, valid)}
    for sig, field in values:
        fields[field] = _opt(signals, sig)
    return fields


def estimate_signals(msg: TvalEstimate) -> dict[str, SignalValue]:
    """Signals of ``TVAL_ESTIMATE`` (None values go out as SNA)."""
    return _valid_and_values(msg, "ESTIMATE_VALID", _ESTIMATE_VALUES)


def estimate_from(signals: Signals) -> TvalEstimate:
    """``TVAL_ESTIMATE`` to :class:`TvalEstimate`."""
    return TvalEstimate(**_valid_and_values_from(signals, "ESTIMATE_VALID", _ESTIMATE_VALUES))


def safety_signals(msg: TvalSafety) -> dict[str, SignalValue]:
    """Signals of ``TVAL_SAFETY`` (an infinite critical speed goes out as UNLIMITED)."""
    v_crit: SignalValue = msg.v_crit_m_s
    if v_crit is not None and v_crit == float("inf"):
        v_crit = V_CRIT_UNLIMITED
    return {**_valid_and_values(msg, "SAFETY_VALID", _SAFETY_VALUES), "V_CRIT": v_crit}


def safety_from(signals: Signals) -> TvalSafety:
    """``TVAL_SAFETY`` to :class:`TvalSafety` (UNLIMITED decodes to infinity)."""
    raw = signals["V_CRIT"]
    v_crit = float("inf") if raw == V_CRIT_UNLIMITED else _opt(signals, "V_CRIT")
    fields = _valid_and_values_from(signals, "SAFETY_VALID", _SAFETY_VALUES)
    return TvalSafety(v_crit_m_s=v_crit, **fields)


def diag_signals(msg: TvalDiag) -> dict[str, SignalValue]:
    """Signals of ``TVAL_DIAG`` (counts saturate at the 16-bit maximum)."""
    return {
        "STEP_TIME_US": min(max(msg.step_time_us, 0), 0xFFFF),
        "OVERRUN_COUNT": min(msg.overrun_count, 0xFFFF),
        "ESS": None if msg.ess is None else min(max(msg.ess, 0.0), 0xFFFE),
        "RX_FAULT_COUNT": min(msg.rx_fault_count, 0xFFFF),
    }


def diag_from(signals: Signals) -> TvalDiag:
    """``TVAL_DIAG`` to :class:`TvalDiag`."""
    return TvalDiag(
        step_time_us=round(_num(signals, "STEP_TIME_US")),
        overrun_count=round(_num(signals, "OVERRUN_COUNT")),
        ess=_opt(signals, "ESS"),
        rx_fault_count=round(_num(signals, "RX_FAULT_COUNT")),
    )


_DIAG_EST = (
    ("RESAMPLE_COUNT", "resample_count"),
    ("REINIT_COUNT", "reinit_count"),
    ("MEAS_REJECT_COUNT", "meas_reject_count"),
    ("RETRO_RESET_COUNT", "retro_reset_count"),
)


def diag_est_signals(msg: TvalDiagEst) -> dict[str, SignalValue]:
    """Signals of ``TVAL_DIAG_EST`` (counts saturate at the 16-bit maximum)."""
    return {sig: min(getattr(msg, field), 0xFFFF) for sig, field in _DIAG_EST}


def diag_est_from(signals: Signals) -> TvalDiagEst:
    """``TVAL_DIAG_EST`` to :class:`TvalDiagEst`."""
    counts: dict[str, Any] = {field: round(_num(signals, sig)) for sig, field in _DIAG_EST}
    return TvalDiagEst(**counts)


def learning_signals(msg: TvalLearning) -> dict[str, SignalValue]:
    """Signals of ``TVAL_LEARNING`` (None values go out as SNA)."""
    return _valid_and_values(msg, "LEARNING_VALID", _LEARNING_VALUES)


def learning_from(signals: Signals) -> TvalLearning:
    """``TVAL_LEARNING`` to :class:`TvalLearning`."""
    return TvalLearning(**_valid_and_values_from(signals, "LEARNING_VALID", _LEARNING_VALUES))


def bounds_signals(msg: TvalBounds) -> dict[str, SignalValue]:
    """Signals of ``TVAL_BOUNDS`` (None values go out as SNA)."""
    return _valid_and_values(msg, "BOUNDS_VALID", _BOUNDS_VALUES)


def bounds_from(signals: Signals) -> TvalBounds:
    """``TVAL_BOUNDS`` to :class:`TvalBounds`."""
    return TvalBounds(**_valid_and_values_from(signals, "BOUNDS_VALID", _BOUNDS_VALUES))


def diag_belief_signals(msg: TvalDiagBelief) -> dict[str, SignalValue]:
    """Signals of ``TVAL_DIAG_BELIEF`` (counts saturate at the 16-bit maximum).

    A ``change_statistic`` of None goes out as SNA.
    """
    return {
        "PRIOR_EDGE_COUNT": min(msg.prior_edge_count, 0xFFFF),
        "CHANGE_DETECT_COUNT": min(msg.change_detect_count, 0xFFFF),
        "CHANGE_STAT": msg.change_statistic,
    }


def diag_belief_from(signals: Signals) -> TvalDiagBelief:
    """``TVAL_DIAG_BELIEF`` to :class:`TvalDiagBelief`."""
    return TvalDiagBelief(
        prior_edge_count=round(_num(signals, "PRIOR_EDGE_COUNT")),
        change_detect_count=round(_num(signals, "CHANGE_DETECT_COUNT")),
        change_statistic=_opt(signals, "CHANGE_STAT"),
    )


#: Decoders of the messages the ECU receives, by DBC message name.
ECU_RX_DECODERS: dict[str, Callable[[Signals], object]] = {
    "WHEEL_SPEEDS": wheel_speeds_from,
    "GNSS_SPEED": gnss_from,
    "DRIVER_DEMAND": driver_demand_from,
    "RAIN_LIGHT": rain_light_from,
    "MCU_STATUS": mcu_status_from,
}
