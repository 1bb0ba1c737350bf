r"""The ECU step: one pure function from monitored inputs and state to outputs and state.

``ecu_step(inputs, state, params) -> (outputs, state)`` has no I/O and no clock: time
is ``inputs.t_ns`` and the step period is ``params.period_ns``. The step runs the
estimator (:mod:`tval_ecu.core.estimator`) on the fresh measurements with the torques
applied over the previous cycle (its own commands, or the motor controller's fallback
torques while ``MCU_STATUS`` reports one: :func:`applied_torques`), then the TVAL controller
(:mod:`tval_ecu.core.controller`) on the updated belief, then the torque arbiter.

Arbitration (all torques N m, FL FR RL RR):

- Target: the driver's torques from ``ACCEL_REQUEST``
  (:func:`~tval_ecu.core.allocation.driver_wheel_torques`), blended with the TVAL
  action, :math:`U_{veh} = w_1 U_{tv} + (1 - w_1) U_{driver}` (eq. linmapweight). TVAL
  may act only in the normal modes (``DRIVER_ONLY`` and the ``TVAL_*`` modes), with
  valid wheel speeds, GNSS and driver demand and a valid estimate, and while the motor
  controller applies the commands (no fallback in ``MCU_STATUS``; ``FAULT_MCU`` shows
  it) and the brake pedal is released; otherwise its request counter is cleared
  (w1 = 0) and the fallbacks below bring the torques to the driver's. A frame withheld
  by the encoder (``FAULT_TX``, for :data:`EVENT_FLAG_NS`) turns TVAL's request off.
- ``INIT``: until every required input has been valid; the output ramps from zero to
  the target (no TVAL action exists yet to hold).
- ``DRIVER_ONLY``: the output is the target.
- ``FALLBACK_HOLD`` then ``FALLBACK_RAMP``: when a required input (wheel speeds, GNSS,
  driver demand) turns invalid, the output is held for ``fallback_hold_ns``; then its
  difference from the driver's torques decays to zero at ``fallback_ramp_nm_s`` while the
  output follows the driver's own changes (:math:`T_k = T^*_k + \Delta_k`, with
  :math:`\Delta` ramped to 0 as below), so the hand-back takes at most
  :math:`|\Delta_0| / \dot T_{ramp}` whatever the driver does meanwhile (a ramp towards
  a moving request would chase a driver who moves faster than the ramp). At
  :math:`\Delta = 0` the mode is ``DRIVER_ONLY`` again (with the fault flags still
  showing). The same ramp is used to rejoin the driver after a ``NO_DRIVER_DEMAND``
  episode, so the torque never steps.
- ``NO_DRIVER_DEMAND``: the driver's request itself is invalid (frame invalid or its
  validity bit clear). Drive torque is cut to zero as fast as the motor allows
  (coasting is safe); brake torque is held for ``fallback_hold_ns`` and then ramped to
  zero.
- The mode reported in the normal modes follows w1: ``TVAL_RAMP_UP`` / ``TVAL_RAMP_DOWN``
  while it moves, ``TVAL_ACTIVE`` at 1, ``TVAL_INHIBITED`` when the energy switch asks
  for learning that stability, availability or the minimum speed forbids, else
  ``DRIVER_ONLY``.

Wheel speeds are checked for plausibility before anything uses them
(:mod:`tval_ecu.core.plausibility`: frozen values, a wheel that jumps faster than any
torque can turn it, a wheel far faster than the other three and GNSS); implausible
wheel speeds count as invalid (``FAULT_WHEEL_SPEEDS``).

Brake pedal: while ``DRIVER_DEMAND`` reports the brake pedal pressed, TVAL is handed back
at once (its request and weight cleared, the output still moving at the motor's rate)
and no wheel is asked for drive torque: the driver's torques are cut to
:math:`\min(T^*_k, 0)` (``BRAKE_OVERRIDE``).

The ramp of one step moves each wheel torque towards its target by at most
:math:`\dot T_{max} \Delta t`:

.. math::

    T_{k+1} = T_k + \mathrm{clip}(T^{*} - T_k,\ -\dot T_{max}\Delta t,\ \dot T_{max}\Delta t)

Every output is clamped to the vehicle's drive and brake limits and moves by at most
the motor's torque rate (``max_torque_rate_nm_s``) per cycle before it leaves.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from tval_ecu.core.allocation import driver_wheel_torques
from tval_ecu.core.controller.dcee import dcee_action
from tval_ecu.core.controller.tuning import TvalTuning
from tval_ecu.core.controller.tval import (
    TvalDecision,
    TvalPolicy,
    TvalState,
    capped_force_n,
    tval_step,
)
from tval_ecu.core.estimator.filter import Estimate, EstimatorParams, Measurements, ParticleFilter
from tval_ecu.core.estimator.model import LongitudinalModel
from tval_ecu.core.messages import (
    EcuInputs,
    EcuOutputs,
    Mode,
    TorqueCommand,
    Torques,
    TvalDiag,
    TvalDiagEst,
    TvalEstimate,
    TvalLearning,
    TvalSafety,
    TvalStatus,
)
from tval_ecu.core.plausibility import FrozenCheck, WheelCheck, frozen_check, wheel_check
from tval_ecu.core.tyre import mu_and_slope_particles, slip_ratio
from tval_ecu.vehicle import GRAVITY_M_S2, VehicleParams

NS_PER_S = 1_000_000_000

#: Default base period of the ECU (ns): 10 ms.
BASE_PERIOD_NS = 10_000_000

ZERO_TORQUES: Torques = (0.0, 0.0, 0.0, 0.0)

#: How long an estimator event (re-initialisation, gated measurement, retrogressive
#: reset) or a withheld frame (``FAULT_TX``, TVAL's request off meanwhile) stays flagged
#: on TVAL_STATUS (ns).
EVENT_FLAG_NS = 1_000_000_000
#: One-sided 95 % quantile of the standard normal: D's lower confidence bound is
#: mean - 1.645 std for STOP_DIST_MIN.
STOP_CONFIDENCE_Z = 1.645

#: Smallest friction used for STOP_DIST_MIN (a lower bound at or below zero means "no
#: grip known"; the distance then saturates at the signal's maximum).
STOP_MIN_FRICTION = 0.05

#: Limits of the published figures (the DBC ranges of their signals).
STOP_DIST_MAX_M = 800.0
K_US_LIMIT = 3.0
V_CRIT_MAX_M_S = 150.0
FMAX_REAR_MAX_N = 8000.0
FMAX_STD_FINE_MAX_N = 655.0
ENERGY_RATIO_MAX = 40.0
DCEE_INCREMENT_MAX_NM = 100.0

#: Modes in which TVAL may act (the others are start-up and the fallbacks).
NORMAL_MODES = frozenset(
    {
        Mode.DRIVER_ONLY,
        Mode.TVAL_ACTIVE,
        Mode.TVAL_RAMP_UP,
        Mode.TVAL_RAMP_DOWN,
        Mode.TVAL_INHIBITED,
    }
)


@dataclass(frozen=True, slots=True)
class EcuParams:
    """Parameters of the step (from the ECU configuration)."""

    vehicle: VehicleParams
    period_ns: int = BASE_PERIOD_NS
    fallback_hold_ns: int = 50_000_000
    fallback_ramp_nm_s: float = 2000.0
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    estimator_seed: int = 0
    tuning: TvalTuning = field(default_factory=TvalTuning)
    policy: TvalPolicy = TvalPolicy.REGULATED
    overrun_degrade_cycles: int = 3
    overrun_recover_cycles: int = 100

    def __post_init__(self) -> None:
        if self.period_ns <= 0:
            raise ValueError(f"period_ns = {self.period_ns} must be > 0")
        for name in ("overrun_degrade_cycles", "overrun_recover_cycles"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} = {getattr(self, name)} must be >= 1")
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
    filter: ParticleFilter | None = None
    reinit_flag_until_ns: int = -1
    rejected_flag_until_ns: int = -1
    retro_flag_until_ns: int = -1
    tx_flag_until_ns: int = -1
    """Until when ``FAULT_TX`` shows (and TVAL's request stays off) after a withheld frame."""
    tval: TvalState = field(default_factory=TvalState)
    applied_nm: Torques = ZERO_TORQUES
    """The torques the motors applied over the last cycle, as the estimator models them
    (the command, or the motor controller's own fallback, :func:`applied_torques`)."""
    overrun_run: int = 0
    clean_run: int = 0
    degraded: bool = False
    frozen: FrozenCheck = field(default_factory=FrozenCheck)
    """The frozen wheel-speed check's memory."""
    wheels: WheelCheck = field(default_factory=WheelCheck)
    """The implausible-wheel check's memory."""
    ramp_offset_nm: Torques = ZERO_TORQUES
    """What the output still differs from the driver's torques by in ``FALLBACK_RAMP``
    (it decays to zero at the fallback ramp's rate, :func:`arbitrate`)."""

    @classmethod
    def initial(cls, params: EcuParams) -> EcuState:
        """Start-up state with the estimator allocated (its generator seeded from params).

        The particle arrays are updated in place by each step (no copy of 7 x N values per
        cycle); the state owns them.
        """
        model = LongitudinalModel(params.vehicle)
        # SFC64: the fastest of numpy's bit generators for the ~3 N normals per step.
        rng = np.random.Generator(np.random.SFC64(params.estimator_seed))
        return cls(filter=ParticleFilter(model, params.estimator, rng))


def warm_up_kernels(vehicle: VehicleParams) -> None:
    """Run every compiled kernel of the core once, on 64 particles.

    The kernels (:mod:`tval_ecu.jit`) are compiled, or loaded from numba's cache, at
    their first call; that takes 10 ms (cached) to seconds (not), so the application
    calls this before its first cycle. It goes through the same code paths as a cycle
    (a filter step that resamples and one that moves, a DCEE choice, the friction at a
    slip), so every kernel is called with the argument types the cycle uses
    (``tests/tval_ecu/core/test_jit.py`` checks that none is left out).
    """
    model = LongitudinalModel(vehicle)
    params = EstimatorParams(n_particles=64, resample_threshold=1.0)
    pf = ParticleFilter(model, params, np.random.Generator(np.random.SFC64(0)))
    speed_m_s = 10.0
    omega = speed_m_s / vehicle.radius_m
    meas = Measurements(speed_m_s, (omega, omega, omega, omega))
    pf.initialise(meas)
    # Two steps: the first resamples, the second runs its deferred move.
    pf.step(meas, 0.0, 0.0, 0.01, None)
    pf.step(meas, 0.0, 0.0, 0.01, None)
    fz_r = model.wheel_loads_n(0.0)[1]
    dcee_action(
        pf.particles, pf.weights, model, 0.0, 0.0, fz_r, 0.02, 0.01,
        (0.0, 1.0, -1.0), (-100.0, 100.0), 10.0, 0.5, 16, 2, 1,
    )  # fmt: skip
    mu_and_slope_particles(0.1, *pf.particles[3:7])
    capped_force_n(pf.weights, pf.particles[5], fz_r, 0.0)


def _towards(current: Torques, target: Torques, step_nm: float) -> Torques:
    c = current
    t = target
    return (
        c[0] + min(max(t[0] - c[0], -step_nm), step_nm),
        c[1] + min(max(t[1] - c[1], -step_nm), step_nm),
        c[2] + min(max(t[2] - c[2], -step_nm), step_nm),
        c[3] + min(max(t[3] - c[3], -step_nm), step_nm),
    )


def _clip(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)


def _clamp(torques: Torques, vehicle: VehicleParams) -> Torques:
    hi, lo = vehicle.max_drive_torque_nm, -vehicle.max_brake_torque_nm
    a, b, c, d = (_clip(x, lo, hi) for x in torques)
    return (a, b, c, d)


def _checked_wheels(
    inputs: EcuInputs, state: EcuState, params: EcuParams
) -> tuple[EcuInputs, FrozenCheck, WheelCheck]:
    """The inputs with the wheel speeds' plausibility applied, and the checks' memories."""
    ws, frozen = frozen_check(inputs.wheel_speeds, state.frozen, params.vehicle.radius_m)
    gnss = inputs.gnss.message if _gnss_ok(inputs) else None
    gnss_speed = None if gnss is None else gnss.speed_m_s
    ws, wheels = wheel_check(
        ws, gnss_speed, inputs.t_ns, state.wheels, params.vehicle, params.period_ns
    )
    if ws is not inputs.wheel_speeds:
        inputs = replace(inputs, wheel_speeds=ws)
    return inputs, frozen, wheels


def _brake_pressed(inputs: EcuInputs) -> bool:
    """Whether a valid ``DRIVER_DEMAND`` reports the brake pedal pressed."""
    drv = inputs.driver
    return drv.valid and drv.message is not None and drv.message.brake_pedal_pressed


def _driver_target(inputs: EcuInputs, vehicle: VehicleParams, brake: bool) -> Torques | None:
    """The driver's wheel torques (None: no valid request); no drive torque under the brake."""
    drv = inputs.driver
    if not drv.valid or drv.message is None or not drv.message.accel_request_valid:
        return None
    a_req = drv.message.accel_request_m_s2
    if not math.isfinite(a_req):
        return None
    fl, fr, rl, rr = (float(x) for x in driver_wheel_torques(a_req, vehicle, brake))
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
    brake: bool = False,
) -> tuple[Torques, EcuState]:
    r"""Torque arbitration (module docstring): torques out and the new state.

    Parameters
    ----------
    t_ns
        Time of this step (ns).
    target
        The torques wanted in the normal modes (the driver's, blended with TVAL's), or
        None when the driver's request is invalid.
    sensors_ok
        Whether the required sensor inputs (wheel speeds, GNSS) are valid.
    state, params
        Arbiter state and parameters.
    brake
        The brake pedal is pressed: in every mode no wheel is asked for drive torque
        (a held or ramped output included), :math:`T_k \le 0` before the rate limit.
    """
    ramp_nm = params.fallback_ramp_nm_s * params.period_ns / NS_PER_S
    rate_nm = params.vehicle.max_torque_rate_nm_s * params.period_ns / NS_PER_S
    prev = state.torque_nm

    if target is None:
        hold_until = state.hold_until_ns
        if not state.driver_lost:
            hold_until = t_ns + params.fallback_hold_ns
        cut: Torques = (min(prev[0], 0.0), min(prev[1], 0.0), min(prev[2], 0.0), min(prev[3], 0.0))
        out = cut if t_ns < hold_until else _towards(cut, ZERO_TORQUES, ramp_nm)
        out = _towards(prev, _clamp(out, params.vehicle), rate_nm)
        mode = Mode.INIT if state.mode is Mode.INIT else Mode.NO_DRIVER_DEMAND
        new = replace(state, mode=mode, torque_nm=out, hold_until_ns=hold_until, driver_lost=True)
        return out, new

    mode = state.mode
    hold_until = state.hold_until_ns
    offset = ZERO_TORQUES
    if mode is Mode.INIT:
        out = _towards(prev, target, ramp_nm)
        if sensors_ok and out == _clamp(target, params.vehicle):
            mode = Mode.DRIVER_ONLY
    elif state.driver_lost:
        # The driver is back: rejoin the request on the ramp, never with a step.
        offset = _towards(_minus(prev, target), ZERO_TORQUES, ramp_nm)
        out = _plus(target, offset)
        mode = Mode.DRIVER_ONLY if offset == ZERO_TORQUES else Mode.FALLBACK_RAMP
    elif not sensors_ok and not state.fault_active:
        hold_until = t_ns + params.fallback_hold_ns
        out = prev
        mode = Mode.FALLBACK_HOLD
    elif mode is Mode.FALLBACK_HOLD and t_ns < hold_until:
        out = prev
    elif mode in (Mode.FALLBACK_HOLD, Mode.FALLBACK_RAMP):
        # The difference from the driver's torques decays at the ramp's rate while the
        # output follows the driver's own changes: the hand-back ends after at most
        # |offset| / ramp, however the driver's request moves meanwhile.
        start = mode is Mode.FALLBACK_HOLD
        offset = _minus(prev, target) if start else state.ramp_offset_nm
        offset = _towards(offset, ZERO_TORQUES, ramp_nm)
        out = _plus(target, offset)
        mode = Mode.DRIVER_ONLY if offset == ZERO_TORQUES else Mode.FALLBACK_RAMP
    else:
        out = target
        mode = Mode.DRIVER_ONLY
    if brake:
        out = _no_drive(out)
        if mode is Mode.FALLBACK_RAMP:
            offset = _minus(out, target)  # what is left of the difference, braking
    out = _towards(prev, _clamp(out, params.vehicle), rate_nm)
    new = replace(
        state,
        mode=mode,
        torque_nm=out,
        hold_until_ns=hold_until,
        fault_active=not sensors_ok,
        driver_lost=False,
        ramp_offset_nm=offset if mode is Mode.FALLBACK_RAMP else ZERO_TORQUES,
    )
    return out, new


def _no_drive(torques: Torques) -> Torques:
    t = torques
    return (min(t[0], 0.0), min(t[1], 0.0), min(t[2], 0.0), min(t[3], 0.0))


def _minus(a: Torques, b: Torques) -> Torques:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2], a[3] - b[3])


def _plus(a: Torques, b: Torques) -> Torques:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3])


def mcu_fallback(inputs: EcuInputs) -> bool:
    """Whether a valid ``MCU_STATUS`` says the motors apply the MCU's driver fallback."""
    mcu = inputs.mcu
    return mcu is not None and mcu.valid and mcu.message is not None and mcu.message.driver_fallback


def applied_torques(
    fallback: bool, target: Torques | None, state: EcuState, params: EcuParams
) -> Torques:
    r"""The torques the motors applied over the last cycle, as far as the ECU can tell.

    The ECU's own command :math:`T_{k-1}`, unless ``MCU_STATUS`` reports the motor
    controller's fallback (``fallback``, :func:`mcu_fallback`): then the MCU applies the driver's
    torques :math:`T^*_{drv}` from ``DRIVER_DEMAND`` (zero without a valid request), at
    most at the motor's rate from what it applied before,

    .. math::

        A_k = A_{k-1} + \mathrm{clip}(T^*_{drv} - A_{k-1},\ -\dot T_{max}\Delta t,\
              \dot T_{max}\Delta t)

    (a silent or invalid ``MCU_STATUS`` counts as the commands being applied).
    """
    if not fallback:
        return state.torque_nm
    rate_nm = params.vehicle.max_torque_rate_nm_s * params.period_ns / NS_PER_S
    driver = target if target is not None else ZERO_TORQUES
    return _towards(state.applied_nm, _clamp(driver, params.vehicle), rate_nm)


def _measurements(inputs: EcuInputs) -> Measurements:
    ws, gn = inputs.wheel_speeds, inputs.gnss
    speed = None
    if gn.fresh and gn.valid and gn.message is not None and gn.message.speed_valid:
        speed = gn.message.speed_m_s
    wheels = None
    if ws.fresh and ws.valid and ws.message is not None:
        wheels = ws.message.omega_rad_s
    return Measurements(speed, wheels)


def _run_estimator(
    inputs: EcuInputs, state: EcuState, params: EcuParams, sensors_ok: bool, applied: Torques
) -> Estimate | None:
    """One filter step with the torques applied over the last cycle (None: not running yet)."""
    pf = state.filter
    if pf is None:
        return None
    meas = _measurements(inputs)
    if not pf.initialised:
        if sensors_ok and meas.speed_m_s is not None and meas.wheel_speeds_rad_s is not None:
            pf.initialise(meas)
        return None
    t = applied
    return pf.step(
        meas,
        0.5 * (t[0] + t[1]),
        0.5 * (t[2] + t[3]),
        params.period_ns / NS_PER_S,
        _rain_state(inputs),
    )


def _rain_state(inputs: EcuInputs) -> str | None:
    """The rain/light sensor's surface state, None if invalid or SNA (``FAULT_RAIN_LIGHT``)."""
    rain = inputs.rain_light
    return rain.message.surface_state if rain.valid and rain.message is not None else None


def _published(
    est: Estimate | None, decision: TvalDecision | None, valid: bool
) -> tuple[TvalEstimate, TvalSafety, TvalLearning]:
    r"""Estimate, safety and learning figures, limited to their DBC ranges.

    Minimum stopping distance at the estimated speed, braking at the lower confidence
    bound of the peak friction:

    .. math:: d_{min} = \frac{\hat v^2}{2 g \max(\hat D - z\,\sigma_D,\ \mu_{min})}

    The critical speed and the understeer gradient are those of the TVAL action (SNA
    while no controller decision exists); an understeering car has no critical speed
    (UNLIMITED).
    """
    if est is None or not valid:
        return (
            TvalEstimate.not_available(),
            TvalSafety.not_available(),
            TvalLearning.not_available(),
        )
    estimate = TvalEstimate(
        valid=True,
        mu_front=_clip(est.mu_front, -2.0, 2.0),
        mu_rear=_clip(est.mu_rear, -2.0, 2.0),
        peak_mu=_clip(est.peak_mu, 0.0, 2.0),
        peak_mu_std=_clip(est.peak_mu_std, 0.0, 0.5),
        fmax_rear_std_n=_clip(math.sqrt(est.fmax_rear_var_n2), 0.0, 5000.0),
    )
    d_low = max(est.peak_mu - STOP_CONFIDENCE_Z * est.peak_mu_std, STOP_MIN_FRICTION)
    speed = float(est.mean[0])
    stop = _clip(speed * speed / (2.0 * GRAVITY_M_S2 * d_low), 0.0, STOP_DIST_MAX_M)
    v_crit: float | None = None
    k_us: float | None = None
    learning = TvalLearning.not_available()
    if decision is not None:
        k_us = _clip(decision.k_us, -K_US_LIMIT, K_US_LIMIT)
        v_crit = (
            math.inf if decision.k_us >= 0.0 else _clip(decision.v_crit_m_s, 0.0, V_CRIT_MAX_M_S)
        )
        d = decision.dcee
        ratio = d.s2_now_n2 / d.s2_pred_n2 if d.s2_pred_n2 > 0.0 else ENERGY_RATIO_MAX
        learning = TvalLearning(
            valid=True,
            fmax_rear_n=_clip(est.fmax_rear_mean_n, 0.0, FMAX_REAR_MAX_N),
            fmax_rear_std_n=_clip(math.sqrt(est.fmax_rear_var_n2), 0.0, FMAX_STD_FINE_MAX_N),
            energy_ratio=_clip(ratio, 0.0, ENERGY_RATIO_MAX),
            dcee_increment_nm=_clip(d.increment_nm, -DCEE_INCREMENT_MAX_NM, DCEE_INCREMENT_MAX_NM),
        )
    safety = TvalSafety(valid=True, v_crit_m_s=v_crit, k_us=k_us, stop_dist_min_m=stop)
    return estimate, safety, learning


def _controller(
    inputs: EcuInputs,
    est: Estimate | None,
    state: EcuState,
    params: EcuParams,
    sensors_ok: bool,
    target: Torques | None,
    degraded: bool,
    applied: Torques,
    fallback: bool,
) -> tuple[TvalDecision | None, TvalState]:
    """Run the TVAL controller when there is a belief and a driver request to work with."""
    pf = state.filter
    drv = inputs.driver.message
    if est is None or pf is None or drv is None or target is None:
        return None, replace(state.tval, count=0)
    road_changed = est.reinitialised or est.retro_reset
    allowed = (
        sensors_ok
        and inputs.driver.valid
        and drv.accel_request_valid
        and state.mode in NORMAL_MODES
        and not road_changed
        and not fallback
    )
    tval_state = state.tval
    if road_changed:
        # The belief the TVAL action was built on is gone: drop the action (at the
        # motor's rate) and start the DCEE again from the driver's torques.
        tval_state = TvalState(rear_nm=target[2])
    fz_f, fz_r = pf.model.wheel_loads_n(est.accel_m_s2)
    return tval_step(
        pf.particles,
        pf.weights,
        est.mean,
        est.peak_mu,
        pf.model,
        fz_f,
        fz_r,
        drv.accel_request_m_s2,
        target,
        est.mu_rear * est.fz_rear_n,
        0.5 * (applied[2] + applied[3]),
        _measured_rear_slip(inputs, float(est.mean[0]), pf.model.radius_m),
        allowed,
        degraded,
        tval_state,
        params.tuning,
        params.policy,
        params.period_ns,
        params.estimator.wheel_speed_variance_rad2_s2,
    )


def _overrun_policy(overrun: bool, state: EcuState, params: EcuParams) -> tuple[int, int, bool]:
    """Degraded mode on overruns: (overruns in a row, clean cycles in a row, degraded).

    ``overrun_degrade_cycles`` overrunning cycles in a row make the ECU degraded: TVAL's
    request is off, so w1 ramps to the driver over Delta_P, and ``FAULT_OVERRUN`` stays
    set. It recovers after ``overrun_recover_cycles`` cycles in a row without an overrun.
    """
    run = state.overrun_run + 1 if overrun else 0
    clean = 0 if overrun else state.clean_run + 1
    degraded = state.degraded
    if not degraded and run >= params.overrun_degrade_cycles:
        degraded = True
    elif degraded and clean >= params.overrun_recover_cycles:
        degraded = False
    return run, clean, degraded


def _measured_rear_slip(inputs: EcuInputs, speed_m_s: float, radius_m: float) -> float:
    """Rear slip ratio from this cycle's wheel speeds and the estimated speed (NaN: none)."""
    ws = inputs.wheel_speeds
    if not (ws.fresh and ws.valid and ws.message is not None):
        return math.nan
    omega = 0.5 * (ws.message.omega_rad_s[2] + ws.message.omega_rad_s[3])
    slip = float(slip_ratio(omega, speed_m_s, radius_m))
    return slip if math.isfinite(slip) else math.nan


def _blended(target: Torques | None, decision: TvalDecision | None) -> Torques | None:
    if target is None or decision is None or decision.weight <= 0.0:
        return target
    return decision.vehicle_nm


def _tval_mode(mode: Mode, decision: TvalDecision | None, policy: TvalPolicy) -> Mode:
    """The reported mode in the normal modes (module docstring)."""
    if mode is not Mode.DRIVER_ONLY or decision is None:
        return mode
    if decision.weight >= 1.0:
        return Mode.TVAL_ACTIVE
    if decision.weight > 0.0:
        return Mode.TVAL_RAMP_UP if decision.rising else Mode.TVAL_RAMP_DOWN
    inhibited = decision.req_energy and not (
        decision.req_stability and decision.req_availability and decision.req_speed
    )
    if policy is TvalPolicy.REGULATED and inhibited:
        return Mode.TVAL_INHIBITED
    return Mode.DRIVER_ONLY


def ecu_step(
    inputs: EcuInputs,
    state: EcuState,
    params: EcuParams,
    probe: Callable[[], None] | None = None,
) -> tuple[EcuOutputs, EcuState]:
    """One ECU cycle: estimator, TVAL controller, arbitration, status, estimates.

    Parameters
    ----------
    inputs
        Monitored messages, time and runtime health of this cycle.
    state
        State after the previous cycle (:meth:`EcuState.initial` at start-up; a state
        without a filter runs the arbiter alone, driver only).
    params
        Step parameters.
    probe
        Called after the estimator and again after the controller, so that a caller at
        the edge can time the stages (``tval-ecu timing``); it must not touch the state.

    Returns
    -------
    outputs, state
        What to send this cycle and the state for the next.
    """
    inputs, frozen, wheels = _checked_wheels(inputs, state, params)
    brake = _brake_pressed(inputs)
    target = _driver_target(inputs, params.vehicle, brake)
    gnss_ok = _gnss_ok(inputs)
    sensors_ok = inputs.wheel_speeds.valid and gnss_ok
    fallback = mcu_fallback(inputs)
    applied = applied_torques(fallback, target, state, params)
    est = _run_estimator(inputs, state, params, sensors_ok, applied)
    if probe is not None:
        probe()
    h = inputs.health
    overrun_run, clean_run, degraded = _overrun_policy(h.overrun_last_cycle, state, params)
    t = inputs.t_ns
    tx_until = t + EVENT_FLAG_NS if h.tx_error_last_cycle else state.tx_flag_until_ns
    tx_fault = t < tx_until
    decision, tval_state = _controller(
        inputs,
        est,
        state,
        params,
        sensors_ok and not brake,
        target,
        degraded or tx_fault,
        applied,
        fallback,
    )
    if probe is not None:
        probe()
    torques, new_state = arbitrate(
        inputs.t_ns, _blended(target, decision), sensors_ok, state, params, brake
    )
    until = t + EVENT_FLAG_NS  # an estimator event's flag shows this long
    new_state = replace(
        new_state,
        mode=_tval_mode(new_state.mode, decision, params.policy),
        tval=tval_state,
        applied_nm=applied,
        frozen=frozen,
        wheels=wheels,
        overrun_run=overrun_run,
        clean_run=clean_run,
        degraded=degraded,
        reinit_flag_until_ns=(
            until if est is not None and est.reinitialised else state.reinit_flag_until_ns
        ),
        rejected_flag_until_ns=(
            until if est is not None and est.rejected_measurements else state.rejected_flag_until_ns
        ),
        retro_flag_until_ns=(
            until if est is not None and est.retro_reset else state.retro_flag_until_ns
        ),
        tx_flag_until_ns=tx_until,
    )
    estimate, safety, learning = _published(est, decision, sensors_ok)
    active = decision is not None and decision.weight > 0.0
    status = TvalStatus(
        mode=new_state.mode,
        blend_weight=decision.weight if active and decision is not None else 0.0,
        req_energy=decision is not None and decision.req_energy,
        req_stability=decision is not None and decision.req_stability,
        req_availability=decision is not None and decision.req_availability,
        req_speed=decision is not None and decision.req_speed,
        req_active=decision is not None and decision.req_active,
        fault_wheel_speeds=not inputs.wheel_speeds.valid,
        fault_gnss=not gnss_ok,
        fault_driver_demand=target is None,
        fault_rain_light=_rain_state(inputs) is None,
        fault_overrun=h.overrun_last_cycle or degraded,
        fault_estimator=not estimate.valid,
        est_reinit=t < new_state.reinit_flag_until_ns,
        est_meas_rejected=t < new_state.rejected_flag_until_ns,
        est_retro_reset=t < new_state.retro_flag_until_ns,
        fault_mcu=fallback,
        brake_override=brake,
        fault_tx=tx_fault,
    )
    counters = state.filter.counters if state.filter is not None else None
    diag_est = TvalDiagEst(
        resample_count=counters.resamples if counters else 0,
        reinit_count=counters.reinits if counters else 0,
        meas_reject_count=counters.rejected_measurements if counters else 0,
        retro_reset_count=counters.retro_resets if counters else 0,
    )
    outputs = EcuOutputs(
        torque_cmd=TorqueCommand(torques),
        status=status,
        estimate=estimate,
        safety=safety,
        diag=TvalDiag(
            h.step_time_us, h.overrun_count, None if est is None else est.ess, h.rx_fault_count
        ),
        diag_est=diag_est,
        learning=learning,
    )
    return outputs, new_state
