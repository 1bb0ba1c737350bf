r"""The ECU step: one pure function from monitored inputs and state to outputs and state.

``ecu_step(inputs, state, params) -> (outputs, state)`` has no I/O and no clock: time
is ``inputs.t_ns`` and the step period is ``params.period_ns``. This issue's step is the
driver-only torque arbiter; the estimator and the TVAL controller plug in here later.

Arbitration (all torques N m, FL FR RL RR):

- Target: the driver's torques from ``ACCEL_REQUEST``
  (:func:`~tval_ecu.core.allocation.driver_wheel_torques`).
- ``INIT``: until every required input has been valid; the output ramps from zero to
  the target (no TVAL action exists yet to hold).
- ``DRIVER_ONLY``: the output is the target.
- ``FALLBACK_HOLD`` then ``FALLBACK_RAMP``: when a required input (wheel speeds, GNSS,
  driver demand) turns invalid, the output is held for ``fallback_hold_ns``, then ramps
  to the driver's torques at ``fallback_ramp_nm_s``; once it meets them the mode is
  ``DRIVER_ONLY`` again (with the fault flags still showing). The same ramp is used to
  rejoin the driver after a ``NO_DRIVER_DEMAND`` episode, so the torque never steps.
- ``NO_DRIVER_DEMAND``: the driver's request itself is invalid (frame invalid or its
  validity bit clear). Drive torque is cut to zero at once (coasting is safe); brake
  torque is held for ``fallback_hold_ns`` and then ramped to zero.

The ramp of one step moves each wheel torque towards its target by at most
:math:`\dot T_{max} \Delta t`:

.. math::

    T_{k+1} = T_k + \mathrm{clip}(T^{*} - T_k,\ -\dot T_{max}\Delta t,\ \dot T_{max}\Delta t)

Every output is clamped to the vehicle's drive and brake limits before it leaves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from tval_ecu.core.allocation import driver_wheel_torques
from tval_ecu.core.messages import (
    EcuInputs,
    EcuOutputs,
    Mode,
    TorqueCommand,
    Torques,
    TvalDiag,
    TvalEstimate,
    TvalSafety,
    TvalStatus,
)
from tval_ecu.vehicle import VehicleParams

NS_PER_S = 1_000_000_000

#: Default base period of the ECU (ns): 10 ms.
BASE_PERIOD_NS = 10_000_000

ZERO_TORQUES: Torques = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class EcuParams:
    """Parameters of the step (from the ECU configuration)."""

    vehicle: VehicleParams
    period_ns: int = BASE_PERIOD_NS
    fallback_hold_ns: int = 50_000_000
    fallback_ramp_nm_s: float = 2000.0

    def __post_init__(self) -> None:
        if self.period_ns <= 0:
            raise ValueError(f"period_ns = {self.period_ns} must be > 0")
        if self.fallback_hold_ns < 0:
            raise ValueError(f"fallback_hold_ns = {self.fallback_hold_ns} must be >= 0")
        if not (math.isfinite(self.fallback_ramp_nm_s) and self.fallback_ramp_nm_s > 0.0):
            raise ValueError(f"fallback_ramp_nm_s = {self.fallback_ramp_nm_s} must be > 0")


@dataclass(frozen=True, slots=True)
class EcuState:
    """Discrete state of the arbiter between steps."""

    mode: Mode = Mode.INIT
    torque_nm: Torques = ZERO_TORQUES
    hold_until_ns: int = 0
    fault_active: bool = False
    driver_lost: bool = False


def _towards(current: Torques, target: Torques, step_nm: float) -> Torques:
    c = current
    t = target
    return (
        c[0] + min(max(t[0] - c[0], -step_nm), step_nm),
        c[1] + min(max(t[1] - c[1], -step_nm), step_nm),
        c[2] + min(max(t[2] - c[2], -step_nm), step_nm),
        c[3] + min(max(t[3] - c[3], -step_nm), step_nm),
    )


def _clamp(torques: Torques, vehicle: VehicleParams) -> Torques:
    hi, lo = vehicle.max_drive_torque_nm, -vehicle.max_brake_torque_nm
    a, b, c, d = (min(max(x, lo), hi) for x in torques)
    return (a, b, c, d)


def _driver_target(inputs: EcuInputs, vehicle: VehicleParams) -> Torques | None:
    drv = inputs.driver
    if not drv.valid or drv.message is None or not drv.message.accel_request_valid:
        return None
    a_req = drv.message.accel_request_m_s2
    if not math.isfinite(a_req):
        return None
    fl, fr, rl, rr = (float(x) for x in driver_wheel_torques(a_req, vehicle))
    return (fl, fr, rl, rr)


def _gnss_ok(inputs: EcuInputs) -> bool:
    gnss = inputs.gnss
    return gnss.valid and gnss.message is not None and gnss.message.speed_valid


def arbitrate(
    t_ns: int,
    target: Torques | None,
    sensors_ok: bool,
    state: EcuState,
    params: EcuParams,
) -> tuple[Torques, EcuState]:
    """Driver-only torque arbitration (module docstring): torques out and the new state.

    Parameters
    ----------
    t_ns
        Time of this step (ns).
    target
        The driver's torques, or None when the driver's request is invalid.
    sensors_ok
        Whether the required sensor inputs (wheel speeds, GNSS) are valid.
    state, params
        Arbiter state and parameters.
    """
    ramp_nm = params.fallback_ramp_nm_s * params.period_ns / NS_PER_S
    prev = state.torque_nm

    if target is None:
        hold_until = state.hold_until_ns
        if not state.driver_lost:
            hold_until = t_ns + params.fallback_hold_ns
        cut: Torques = (min(prev[0], 0.0), min(prev[1], 0.0), min(prev[2], 0.0), min(prev[3], 0.0))
        out = cut if t_ns < hold_until else _towards(cut, ZERO_TORQUES, ramp_nm)
        mode = Mode.INIT if state.mode is Mode.INIT else Mode.NO_DRIVER_DEMAND
        new = replace(state, mode=mode, torque_nm=out, hold_until_ns=hold_until, driver_lost=True)
        return out, new

    mode = state.mode
    hold_until = state.hold_until_ns
    if mode is Mode.INIT:
        out = _towards(prev, target, ramp_nm)
        if sensors_ok and out == target:
            mode = Mode.DRIVER_ONLY
    elif state.driver_lost:
        # The driver is back: rejoin the request on the ramp, never with a step.
        out = _towards(prev, target, ramp_nm)
        mode = Mode.DRIVER_ONLY if out == target else Mode.FALLBACK_RAMP
    elif not sensors_ok and not state.fault_active:
        hold_until = t_ns + params.fallback_hold_ns
        out = prev
        mode = Mode.FALLBACK_HOLD
    elif mode is Mode.FALLBACK_HOLD and t_ns < hold_until:
        out = prev
    elif mode in (Mode.FALLBACK_HOLD, Mode.FALLBACK_RAMP):
        out = _towards(prev, target, ramp_nm)
        mode = Mode.DRIVER_ONLY if out == target else Mode.FALLBACK_RAMP
    else:
        out = target
        mode = Mode.DRIVER_ONLY
    out = _clamp(out, params.vehicle)
    new = EcuState(
        mode=mode,
        torque_nm=out,
        hold_until_ns=hold_until,
        fault_active=not sensors_ok,
        driver_lost=False,
    )
    return out, new


def ecu_step(inputs: EcuInputs, state: EcuState, params: EcuParams) -> tuple[EcuOutputs, EcuState]:
    """One ECU cycle: arbitration, status, and the (not yet available) estimates.

    Parameters
    ----------
    inputs
        Monitored messages, time and runtime health of this cycle.
    state
        State after the previous cycle (``EcuState()`` at start-up).
    params
        Step parameters.

    Returns
    -------
    outputs, state
        What to send this cycle and the state for the next.
    """
    target = _driver_target(inputs, params.vehicle)
    gnss_ok = _gnss_ok(inputs)
    sensors_ok = inputs.wheel_speeds.valid and gnss_ok
    torques, new_state = arbitrate(inputs.t_ns, target, sensors_ok, state, params)
    h = inputs.health
    status = TvalStatus(
        mode=new_state.mode,
        blend_weight=0.0,
        req_energy=False,
        req_stability=False,
        req_availability=False,
        req_active=False,
        fault_wheel_speeds=not inputs.wheel_speeds.valid,
        fault_gnss=not gnss_ok,
        fault_driver_demand=target is None,
        fault_rain_light=not inputs.rain_light.valid,
        fault_overrun=h.overrun_last_cycle,
        fault_estimator=True,
    )
    outputs = EcuOutputs(
        torque_cmd=TorqueCommand(torques),
        status=status,
        estimate=TvalEstimate.not_available(),
        safety=TvalSafety.not_available(),
        diag=TvalDiag(h.step_time_us, h.overrun_count, None, h.rx_fault_count),
    )
    return outputs, new_state
