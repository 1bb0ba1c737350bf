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
from typing import TypedDict

import numpy as np

from tval_ecu.core.allocation import driver_wheel_torques
from tval_ecu.core.controller.dcee import DceeInput, dcee_action
from tval_ecu.core.controller.tuning import TvalTuning
from tval_ecu.core.controller.tval import (
    Demand,
    RearFeedback,
    TvalDecision,
    TvalInput,
    TvalPolicy,
    TvalSetup,
    TvalState,
    capped_force_n,
    tval_step,
)
from tval_ecu.core.estimator.filter import (
    Estimate,
    EstimatorParams,
    FilterState,
    Measurements,
    ParticleFilter,
)
from tval_ecu.core.estimator.model import LongitudinalModel
from tval_ecu.core.messages import (
    EcuInputs,
    EcuOutputs,
    Mode,
    PublishedRanges,
    TorqueCommand,
    Torques,
    TvalBounds,
    TvalDiag,
    TvalDiagBelief,
    TvalDiagEst,
    TvalEstimate,
    TvalLearning,
    TvalSafety,
    TvalStatus,
)
from tval_ecu.core.plausibility import FrozenCheck, WheelCheck, frozen_check, wheel_check
from tval_ecu.core.tyre import mu_and_slope_particles, slip_ratio
from tval_ecu.core.vehicle import GRAVITY_M_S2, VehicleParams

NS_PER_S = 1_000_000_000

#: Default base period of the ECU (ns): 10 ms.
BASE_PERIOD_NS = 10_000_000

ZERO_TORQUES: Torques = (0.0, 0.0, 0.0, 0.0)

#: The estimator's change test (:mod:`~tval_ecu.core.estimator.filter`, step 6) runs only
#: once TVAL has been off this long (ns): a learning cycle re-identifies the road by
#: itself, and its torque ramps are transients the model follows least well (on
#: short-mixed every false alarm came at a ramp's end).
CHANGE_TEST_QUIET_NS = 1_000_000_000

#: How long an estimator event (re-initialisation, gated measurement, retrogressive
#: reset, a road change detected from the innovations) or a withheld frame
#: (``FAULT_TX``, TVAL's request off meanwhile) stays flagged on TVAL_STATUS (ns).
EVENT_FLAG_NS = 1_000_000_000

#: Smallest friction used for STOP_DIST_MIN: a 5 % quantile of D below it (at zero: "no
#: grip known") brakes at this friction, about 1,250 m from 35 m/s.
STOP_MIN_FRICTION = 0.05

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
    ranges: PublishedRanges | None = None
    """The published figures' signal ranges, from the DBC
    (:func:`tval_ecu.can.frames.published_ranges`): the application sets them from the
    DBC it runs with; :func:`ecu_step` refuses to run without."""
    particle_filter: ParticleFilter = field(init=False, repr=False, compare=False)
    """The estimator's computation for this vehicle and these settings (derived; it
    holds no state between steps, :class:`~tval_ecu.core.estimator.filter.ParticleFilter`)."""
    tval_setup: TvalSetup = field(init=False, repr=False, compare=False)
    """What the controller runs with (derived: model, tuning, policy, period, noise)."""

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
        model = LongitudinalModel(self.vehicle)
        object.__setattr__(self, "particle_filter", ParticleFilter(model, self.estimator))
        setup = TvalSetup(
            model,
            self.tuning,
            self.policy,
            self.period_ns,
            self.estimator.wheel_speed_variance_rad2_s2,
        )
        object.__setattr__(self, "tval_setup", setup)


@dataclass(frozen=True, slots=True)
class EcuState:
    """The ECU's state between steps, as a value (the step returns a new one).

    Build it with :meth:`initial` (the estimator's seeded state, not yet initialised) or,
    on purpose, :meth:`without_estimator` (the arbiter alone, driver only).
    """

    estimator: FilterState | None
    """The particle filter's state (None: no estimator runs, :meth:`without_estimator`)."""
    mode: Mode = Mode.INIT
    torque_nm: Torques = ZERO_TORQUES
    hold_until_ns: int = 0
    fault_active: bool = False
    driver_lost: bool = False
    reinit_flag_until_ns: int = -1
    rejected_flag_until_ns: int = -1
    retro_flag_until_ns: int = -1
    change_flag_until_ns: int = -1
    """Until when ``EST_CHANGE_DETECTED`` shows after a road change detected from the
    innovations."""
    tx_flag_until_ns: int = -1
    """Until when ``FAULT_TX`` shows (and TVAL's request stays off) after a withheld frame."""
    tval: TvalState = field(default_factory=TvalState)
    tval_quiet_cycles: int = 0
    """Cycles since the blend weight was last above 0 (counted up to
    :data:`CHANGE_TEST_QUIET_NS`'s cycles): the estimator's change test runs only after
    that long without TVAL."""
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
        """Start-up state: the estimator's generator seeded from ``params``, no cloud yet.

        The filter draws its cloud in the first cycle with valid wheel speeds and GNSS.
        """
        # SFC64: the fastest of numpy's bit generators for the ~3 N normals per step.
        rng = np.random.Generator(np.random.SFC64(params.estimator_seed))
        return cls(estimator=FilterState.unstarted(rng))

    @classmethod
    def without_estimator(cls) -> EcuState:
        """A state whose steps run the arbiter alone (driver only, no estimates)."""
        return cls(estimator=None)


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
    pf = ParticleFilter(model, params)
    speed_m_s = 10.0
    omega = speed_m_s / vehicle.radius_m
    meas = Measurements(speed_m_s, (omega, omega, omega, omega))
    state = pf.initialise(FilterState.unstarted(np.random.Generator(np.random.SFC64(0))), meas)
    # Two steps: the first resamples, the second runs its deferred move.
    _, state = pf.step(state, meas, 0.0, 0.0, 0.01, None)
    est, state = pf.step(state, meas, 0.0, 0.0, 0.01, None)
    fz_r = model.wheel_loads_n(0.0)[1]
    belief = est.belief
    dcee_action(
        belief,
        DceeInput(
            rear_prev_nm=0.0,
            body_accel_m_s2=0.0,
            fz_rear_n=fz_r,
            horizon_s=0.02,
            period_s=0.01,
            torque_limits_nm=(-100.0, 100.0),
            max_step_nm=10.0,
            wheel_variance_rad2_s2=0.5,
        ),
        TvalTuning(
            increments_nm=(0.0, 1.0, -1.0), dcee_particles=16, dcee_substeps=2, horizon_steps=1
        ),
        model,
    )
    mu_and_slope_particles(0.1, *est.belief.magic_formula)
    capped_force_n(est.belief.weights, est.belief.d, fz_r, 0.0)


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
        return _without_driver_demand(t_ns, state, params, ramp_nm, rate_nm)
    out, mode, hold_until, offset = _mode_output(t_ns, target, sensors_ok, state, params)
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


def _without_driver_demand(
    t_ns: int, state: EcuState, params: EcuParams, ramp_nm: float, rate_nm: float
) -> tuple[Torques, EcuState]:
    """``NO_DRIVER_DEMAND`` (module docstring): drive torque cut, brake torque held, ramped."""
    prev = state.torque_nm
    hold_until = state.hold_until_ns
    if not state.driver_lost:
        hold_until = t_ns + params.fallback_hold_ns
    cut: Torques = (min(prev[0], 0.0), min(prev[1], 0.0), min(prev[2], 0.0), min(prev[3], 0.0))
    out = cut if t_ns < hold_until else _towards(cut, ZERO_TORQUES, ramp_nm)
    out = _towards(prev, _clamp(out, params.vehicle), rate_nm)
    mode = Mode.INIT if state.mode is Mode.INIT else Mode.NO_DRIVER_DEMAND
    new = replace(state, mode=mode, torque_nm=out, hold_until_ns=hold_until, driver_lost=True)
    return out, new


def _mode_output(
    t_ns: int, target: Torques, sensors_ok: bool, state: EcuState, params: EcuParams
) -> tuple[Torques, Mode, int, Torques]:
    """The mode's output towards ``target`` (module docstring), before brake and rate limit.

    Returns the output, the mode, the hold's end and the ramp's remaining offset.
    """
    ramp_nm = params.fallback_ramp_nm_s * params.period_ns / NS_PER_S
    prev = state.torque_nm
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
    return out, mode, hold_until, offset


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
) -> tuple[Estimate | None, FilterState | None]:
    """One filter step with the torques applied over the last cycle, and the filter's state.

    The estimate is None while the filter has not drawn its cloud (it does so in the
    first cycle with fresh, valid wheel speeds and GNSS) and without an estimator.
    """
    fs = state.estimator
    if fs is None:
        return None, None
    pf = params.particle_filter
    meas = _measurements(inputs)
    if not fs.initialised:
        if sensors_ok and meas.speed_m_s is not None and meas.wheel_speeds_rad_s is not None:
            fs = pf.initialise(fs, meas)
        return None, fs
    t = applied
    front_nm, rear_nm = 0.5 * (t[0] + t[1]), 0.5 * (t[2] + t[3])
    dt_s = params.period_ns / NS_PER_S
    quiet = state.tval_quiet_cycles >= CHANGE_TEST_QUIET_NS // params.period_ns
    # No cycle without TVAL since the last: its action was in the torques just applied.
    # (Approximate: the rate limit still carries some of it for a few cycles after the
    # weight drops to 0, and a fallback replaces it; either only costs accuracy.)
    acting = state.tval_quiet_cycles == 0
    return pf.step(
        fs,
        meas,
        front_nm,
        rear_nm,
        dt_s,
        _rain_state(inputs),
        change_test=quiet,
        tval_acting=acting,
    )


def _rain_state(inputs: EcuInputs) -> str | None:
    """The rain/light sensor's surface state, None if invalid or SNA (``FAULT_RAIN_LIGHT``)."""
    rain = inputs.rain_light
    return rain.message.surface_state if rain.valid and rain.message is not None else None


def _floor_to(x: float, step: float) -> float:
    """The largest multiple of ``step`` at most ``x`` (non-finite ``x`` unchanged).

    Exact in floating point: the result ``k step`` as computed is never above ``x``.
    """
    if not math.isfinite(x):
        return x
    k = math.floor(x / step)
    if (k + 1) * step <= x:
        k += 1
    elif k * step > x:
        k -= 1
    return k * step


def _ceil_to(x: float, step: float) -> float:
    """The smallest multiple of ``step`` at least ``x`` (non-finite ``x`` unchanged).

    :func:`_floor_to` mirrored (negation is exact), so never below ``x`` either.
    """
    return -_floor_to(-x, step)


def _published(
    est: Estimate | None, decision: TvalDecision | None, valid: bool, ranges: PublishedRanges
) -> tuple[TvalEstimate, TvalSafety, TvalLearning, TvalBounds]:
    r"""Estimate, safety, learning figures and D's bounds, each clipped to its DBC range.

    D's 5 % quantile is rounded down and its 95 % quantile up to their signals'
    resolution (``TVAL_BOUNDS`` never narrows the belief). The minimum stopping distance
    at the estimated speed brakes at the 5 % quantile as published,
    :math:`\lfloor D_{05} \rfloor`, and is rounded up to its signal's resolution (never
    less than computed):

    .. math::

        d_{min} = \left\lceil \frac{\hat v^2}{2 g \max(\lfloor D_{05} \rfloor,\ \mu_{min})}
                  \right\rceil

    The critical speed and the understeer gradient are those of the torques applied, on
    the belief's pessimistic side (:attr:`TvalDecision.k_us`; SNA while no controller
    decision exists); an understeering car has no critical speed
    (UNLIMITED).
    """
    if est is None or not valid:
        return (
            TvalEstimate.not_available(),
            TvalSafety.not_available(),
            TvalLearning.not_available(),
            TvalBounds.not_available(),
        )
    e, s, r, b = ranges.estimate, ranges.safety, ranges.learning, ranges.bounds
    step = ranges.resolution
    fmax_std_n = math.sqrt(est.fmax_rear_var_n2)
    estimate = TvalEstimate(
        valid=True,
        mu_front=_clip(est.mu_front, *e["mu_front"]),
        mu_rear=_clip(est.mu_rear, *e["mu_rear"]),
        peak_mu=_clip(est.peak_mu, *e["peak_mu"]),
        peak_mu_std=_clip(est.peak_mu_std, *e["peak_mu_std"]),
        fmax_rear_std_n=_clip(fmax_std_n, *e["fmax_rear_std_n"]),
    )
    p05 = _clip(_floor_to(est.peak_mu_p05, step["peak_mu_p05"]), *b["peak_mu_p05"])
    p95 = _clip(_ceil_to(est.peak_mu_p95, step["peak_mu_p95"]), *b["peak_mu_p95"])
    bounds = TvalBounds(valid=True, peak_mu_p05=p05, peak_mu_p95=p95)
    speed = est.belief.speed_m_s
    stop_m = speed * speed / (2.0 * GRAVITY_M_S2 * max(p05, STOP_MIN_FRICTION))
    stop = _clip(_ceil_to(stop_m, step["stop_dist_min_m"]), *s["stop_dist_min_m"])
    v_crit: float | None = None
    k_us: float | None = None
    learning = TvalLearning.not_available()
    if decision is not None:
        k_us = _clip(decision.k_us, *s["k_us"])
        v_crit = math.inf if decision.k_us >= 0.0 else _clip(decision.v_crit_m_s, *s["v_crit_m_s"])
        d = decision.dcee
        ratio_range = r["energy_ratio"]
        ratio = d.s2_now_n2 / d.s2_pred_n2 if d.s2_pred_n2 > 0.0 else ratio_range[1]
        learning = TvalLearning(
            valid=True,
            fmax_rear_n=_clip(est.fmax_rear_mean_n, *r["fmax_rear_n"]),
            fmax_rear_std_n=_clip(fmax_std_n, *r["fmax_rear_std_n"]),
            energy_ratio=_clip(ratio, *ratio_range),
            dcee_increment_nm=_clip(d.increment_nm, *r["dcee_increment_nm"]),
        )
    safety = TvalSafety(valid=True, v_crit_m_s=v_crit, k_us=k_us, stop_dist_min_m=stop)
    return estimate, safety, learning, bounds


@dataclass(frozen=True, slots=True)
class _Readings:
    """What one cycle's inputs say, once checked (:func:`_read`)."""

    inputs: EcuInputs
    """The inputs with the wheel speeds' plausibility applied."""
    frozen: FrozenCheck
    wheels: WheelCheck
    brake: bool
    """The brake pedal is pressed (a valid ``DRIVER_DEMAND`` says so)."""
    target: Torques | None
    """The driver's wheel torques (None: no valid request)."""
    gnss_ok: bool
    sensors_ok: bool
    """Wheel speeds and GNSS valid."""
    fallback: bool
    """``MCU_STATUS`` reports the motor controller's own fallback."""
    applied: Torques
    """The torques applied over the last cycle (:func:`applied_torques`)."""


def _read(inputs: EcuInputs, state: EcuState, params: EcuParams) -> _Readings:
    """Check this cycle's inputs and derive what the stages need from them."""
    inputs, frozen, wheels = _checked_wheels(inputs, state, params)
    brake = _brake_pressed(inputs)
    target = _driver_target(inputs, params.vehicle, brake)
    gnss_ok = _gnss_ok(inputs)
    fallback = mcu_fallback(inputs)
    return _Readings(
        inputs=inputs,
        frozen=frozen,
        wheels=wheels,
        brake=brake,
        target=target,
        gnss_ok=gnss_ok,
        sensors_ok=inputs.wheel_speeds.valid and gnss_ok,
        fallback=fallback,
        applied=applied_torques(fallback, target, state, params),
    )


def _controller(
    r: _Readings, est: Estimate | None, state: EcuState, params: EcuParams, held_off: bool
) -> tuple[TvalDecision | None, TvalState]:
    """Run the TVAL controller when there is a belief and a driver request to work with.

    ``held_off``: TVAL's request is off (degraded runtime, or a frame withheld by the
    encoder), so w1 ramps down.
    """
    inputs, target, applied = r.inputs, r.target, r.applied
    model = params.particle_filter.model
    drv = inputs.driver.message
    if est is None or drv is None or target is None:
        return None, replace(state.tval, count=0)
    road_changed = est.reinitialised or est.retro_reset
    allowed = (
        r.sensors_ok
        and not r.brake
        and inputs.driver.valid
        and drv.accel_request_valid
        and state.mode in NORMAL_MODES
        and not road_changed
        and not r.fallback
    )
    tval_state = state.tval
    if road_changed:
        # The belief the TVAL action was built on is gone: drop the action (at the
        # motor's rate) and start the DCEE again from the driver's torques.
        tval_state = TvalState(rear_nm=target[2])
    # The loads the filter's next prediction takes (its body model's).
    fz_f, fz_r = est.next_fz_n
    tval_input = TvalInput(
        demand=Demand(drv.accel_request_m_s2, target, fz_f, fz_r),
        rear=RearFeedback(
            force_n=est.mu_rear * est.fz_rear_n,
            applied_nm=0.5 * (applied[2] + applied[3]),
            slip=_measured_rear_slip(inputs, est.belief.speed_m_s, model.radius_m),
        ),
        allowed=allowed,
        degraded=held_off,
    )
    return tval_step(est.belief, tval_input, tval_state, params.tval_setup)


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
    if target is None or decision is None or decision.blend_weight <= 0.0:
        return target
    return decision.vehicle_nm


def _tval_mode(mode: Mode, decision: TvalDecision | None, policy: TvalPolicy) -> Mode:
    """The reported mode in the normal modes (module docstring)."""
    if mode is not Mode.DRIVER_ONLY or decision is None:
        return mode
    if decision.blend_weight >= 1.0:
        return Mode.TVAL_ACTIVE
    if decision.blend_weight > 0.0:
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
    if params.ranges is None:
        raise ValueError("EcuParams.ranges: set it with tval_ecu.can.frames.published_ranges")
    r = _read(inputs, state, params)
    est, filter_state = _run_estimator(r.inputs, state, params, r.sensors_ok, r.applied)
    if probe is not None:
        probe()
    h, t = inputs.health, inputs.t_ns
    overrun_run, clean_run, degraded = _overrun_policy(h.overrun_last_cycle, state, params)
    tx_until = t + EVENT_FLAG_NS if h.tx_error_last_cycle else state.tx_flag_until_ns
    tx_fault = t < tx_until
    decision, tval_state = _controller(r, est, state, params, degraded or tx_fault)
    if probe is not None:
        probe()
    blended = _blended(r.target, decision)
    torques, new_state = arbitrate(t, blended, r.sensors_ok, state, params, r.brake)
    new_state = replace(
        new_state,
        estimator=filter_state,
        mode=_tval_mode(new_state.mode, decision, params.policy),
        tval=tval_state,
        tval_quiet_cycles=_quiet_cycles(state, decision, params),
        applied_nm=r.applied,
        frozen=r.frozen,
        wheels=r.wheels,
        overrun_run=overrun_run,
        clean_run=clean_run,
        degraded=degraded,
        tx_flag_until_ns=tx_until,
        **_event_flags(state, est, t),
    )
    estimate, safety, learning, bounds = _published(est, decision, r.sensors_ok, params.ranges)
    faults = _Faults(
        wheel_speeds=not r.inputs.wheel_speeds.valid,
        gnss=not r.gnss_ok,
        driver_demand=r.target is None,
        rain_light=_rain_state(r.inputs) is None,
        overrun=h.overrun_last_cycle or degraded,
        estimator=not estimate.valid,
        mcu=r.fallback,
        tx=tx_fault,
    )
    ess = None if est is None else est.ess
    outputs = EcuOutputs(
        torque_cmd=TorqueCommand(torques),
        status=_status(new_state, decision, faults, r.brake, est is not None and est.prior_edge, t),
        estimate=estimate,
        safety=safety,
        diag=TvalDiag(h.step_time_us, h.overrun_count, ess, h.rx_fault_count),
        diag_est=_diag_est(filter_state),
        bounds=bounds,
        diag_belief=_diag_belief(filter_state, est, params.ranges),
        learning=learning,
    )
    return outputs, new_state


def _quiet_cycles(state: EcuState, decision: TvalDecision | None, params: EcuParams) -> int:
    """Cycles without TVAL after this one, counted up to :data:`CHANGE_TEST_QUIET_NS`'s."""
    if decision is not None and decision.blend_weight > 0.0:
        return 0
    return min(state.tval_quiet_cycles + 1, CHANGE_TEST_QUIET_NS // params.period_ns)


class _EventFlags(TypedDict):
    """The :class:`EcuState` fields of the estimator events' flags (:func:`_event_flags`)."""

    reinit_flag_until_ns: int
    rejected_flag_until_ns: int
    retro_flag_until_ns: int
    change_flag_until_ns: int


def _event_flags(state: EcuState, est: Estimate | None, t_ns: int) -> _EventFlags:
    """Until when the estimator events' flags show, :data:`EVENT_FLAG_NS` after each.

    The ends for a re-initialisation, a rejected measurement, a retrogressive reset and a
    road change detected from the innovations.
    """
    until = t_ns + EVENT_FLAG_NS
    e = est
    return _EventFlags(
        reinit_flag_until_ns=until if e and e.reinitialised else state.reinit_flag_until_ns,
        rejected_flag_until_ns=(
            until if e and e.rejected_measurements else state.rejected_flag_until_ns
        ),
        retro_flag_until_ns=until if e and e.retro_reset else state.retro_flag_until_ns,
        change_flag_until_ns=until if e and e.change_detected else state.change_flag_until_ns,
    )


@dataclass(frozen=True, slots=True)
class _Faults:
    """The fault flags of ``TVAL_STATUS`` in one cycle."""

    wheel_speeds: bool
    gnss: bool
    driver_demand: bool
    rain_light: bool
    overrun: bool
    estimator: bool
    mcu: bool
    tx: bool


def _status(
    state: EcuState,
    decision: TvalDecision | None,
    faults: _Faults,
    brake: bool,
    prior_edge: bool,
    t_ns: int,
) -> TvalStatus:
    """``TVAL_STATUS`` of one cycle.

    The mode, w1 and the requests of the controller's decision, the faults, whether the
    belief is at its prior's edge this cycle (``prior_edge``), and the estimator events
    still flagged at ``t_ns``.
    """
    d = decision
    active = d is not None and d.blend_weight > 0.0
    return TvalStatus(
        mode=state.mode,
        blend_weight=d.blend_weight if active and d is not None else 0.0,
        req_energy=d is not None and d.req_energy,
        req_stability=d is not None and d.req_stability,
        req_availability=d is not None and d.req_availability,
        req_speed=d is not None and d.req_speed,
        req_active=d is not None and d.req_active,
        fault_wheel_speeds=faults.wheel_speeds,
        fault_gnss=faults.gnss,
        fault_driver_demand=faults.driver_demand,
        fault_rain_light=faults.rain_light,
        fault_overrun=faults.overrun,
        fault_estimator=faults.estimator,
        est_reinit=t_ns < state.reinit_flag_until_ns,
        est_meas_rejected=t_ns < state.rejected_flag_until_ns,
        est_retro_reset=t_ns < state.retro_flag_until_ns,
        fault_mcu=faults.mcu,
        brake_override=brake,
        fault_tx=faults.tx,
        est_prior_edge=prior_edge,
        est_change_detected=t_ns < state.change_flag_until_ns,
    )


def _diag_est(filter_state: FilterState | None) -> TvalDiagEst:
    """``TVAL_DIAG_EST``: the filter's event counts since start (0 without an estimator)."""
    c = filter_state.counters if filter_state is not None else None
    return TvalDiagEst(
        resample_count=c.resamples if c else 0,
        reinit_count=c.reinits if c else 0,
        meas_reject_count=c.rejected_measurements if c else 0,
        retro_reset_count=c.retro_resets if c else 0,
    )


def _diag_belief(
    filter_state: FilterState | None, est: Estimate | None, ranges: PublishedRanges
) -> TvalDiagBelief:
    """``TVAL_DIAG_BELIEF``: the filter's belief events since start and its CUSUM statistic.

    The counts are 0 without an estimator; the statistic is this cycle's, clipped to its
    signal's range (None while no estimate exists).
    """
    c = filter_state.counters if filter_state is not None else None
    statistic = None
    if est is not None:
        statistic = _clip(est.change_statistic, *ranges.diag_belief["change_statistic"])
    return TvalDiagBelief(
        prior_edge_count=c.prior_edge_events if c else 0,
        change_detect_count=c.change_detections if c else 0,
        change_statistic=statistic,
    )
