r"""One cycle of the TVAL controller: reference, DCEE action, regulation, blending.

Called by the ECU step after the estimator's update, every cycle in which the estimate
is valid (also while TVAL is not blended in: the energy and stability checks need the
action TVAL would take). :func:`tval_step` runs four phases in turn, each a function of
the belief (:class:`~tval_ecu.core.estimator.belief.Belief`), a small typed input and
the tuning. Per side of the car (both sides alike, all N m and N per wheel):

1. **Reference** (:func:`reference`, :func:`reactive_wheel`): the driver's force demand
   per side is the tyre force the driver's own torques would produce,
   :math:`F_{ref} = m a_{ref} / 2 - f_{rr} (F_{z,f} + F_{z,r})` (the paper's
   :math:`m a_{ref}/2`, less the rolling-resistance moment the wheel torques also
   carry), so that blending TVAL in leaves the car's acceleration unchanged. The
   reactive (front) wheel completes it for a given rear torque u. The rear force
   expected from u is its torque balance capped by each particle's peak,
   :math:`\hat F_r = \sum_i W^i \min\big((u - f_{rr} R F_{z,r} - I_w a_{ref}/R)/R,
   \ D^i F_{z,r}\big)` (the force the wheel settles at, not the one-cycle prediction
   from the wheel's present slip: while w1 < 1 the rear wheel is still below the TVAL
   torque, and the one-cycle force would leave the front short of braking). The front
   force is :math:`F_f = F_{ref} - \hat F_r`, with :math:`\hat F_r` in the applied
   torques also bounded by the estimated present rear force plus this cycle's torque
   change (feedback: a rear wheel that spins because the belief's D is still too high
   gives less than the belief says), and, past the peak of the mean curve (the
   particles' mean slope :math:`\sum_i W^i \mu'_i(\hat\kappa)` negative at the belief's
   slip), kept at least at the present force when the rear torque is cut (the wheel
   slows back to its peak and its inertia gives its spin to the road), and its torque
   the wheel's quasi-static balance :math:`u_{k,a} = R F_f + f_{rr} R F_{z,f} + I_w
   a_{ref} / R`. A torque-controlled wheel settles at the slip where the tyre gives
   that force on the stable side of its curve if and only if :math:`|F_f|` is below the
   tyre's peak :math:`\hat D F_{z,f}`: the availability check (:mod:`.regulation`)
   requires it.
2. **DCEE action** (:func:`tval_action`): :func:`~.dcee.dcee_action` moves the rear
   ("DCEE") wheel's torque :math:`u_{k,d}` by one increment towards the predicted
   maximum force, and the reactive front wheel answers it: together the TVAL action
   :math:`U_{tv}`. Spin limit (:func:`spin_limit`): if the measured rear slip exceeds
   ``max_rear_slip`` (beyond the peak of every road), the DCEE torque is cut at once to
   90 % of the torque that the lesser of the estimated present rear force and the
   estimated peak force balances, and never above the driver's own rear torque (a
   traction-control reflex that does not trust a belief whose D may be too high; the
   DCEE's 100 N m steps take several cycles, in which a wheel at low speed spins up to
   a slip of 1 and more).
3. **Regulation** (:func:`regulate`): energy switch on :math:`S^2_k / S^2_{k+1|k}`,
   whose reset point is tested only after ``release_s`` at :math:`w_1 = 1`, or at
   :math:`w_1 = 0` (the predicted variance assumes the TVAL action applied; while it is
   still being blended in, the wheel has not been where the prediction puts it, and a
   converged-looking belief learnt at part torque would end the cycle before the rear
   tyre ever worked at its peak; the paper's cycle has 0.5 s at full weight between its
   ramps), and after that only once the estimated peak friction has settled: the mean
   of :math:`\hat D` over the last ``settle_window_s`` differs from the previous
   window's by at most ``settle_tol`` of it, or ``max_dwell_s`` have passed at
   :math:`w_1 = 1` (the variance ratio cannot see a mean that is still moving: an
   over-confident belief says there is nothing left to learn while :math:`\hat D` still
   falls); stability from the cornering stiffnesses at the TVAL forces, on the
   belief's pessimistic side (:func:`stability_figures`: the most oversteering of the
   tyre's :math:`\mu` at D's 5 % quantile, its mean and its 95 % quantile); availability
   with the estimated peak friction :math:`\hat D` as the front tyre's, plus
   the requirement that the action's total force after the motor limits stays within
   ``max_force_error_n`` of the driver's demand; speed: the estimated speed is at least
   ``min_speed_m_s`` (below it a wheel past its peak spins up faster than a 100 Hz loop
   can hold it there).
4. **Blending and input management** (:func:`input_management`, :func:`blending`):
   request counter and weight :math:`w_1`. Eq. linmapweight blends the DCEE (rear)
   wheel, :math:`u_{veh,r} = w_1 u_{k,d} + (1 - w_1) u_{driver,r}`, and the reactive
   (front) wheel is solved as in phase 1 for that blended rear torque. At
   :math:`w_1 = 0` this gives the driver's torques exactly; in between it keeps the
   total force the driver's, which blending the front torque linearly would not (the
   rear force saturates at the peak, its torque does not).

The policy selects the baselines a user compares with: ``regulated`` (TVAL), ``always_on``
(torque vectoring with the request forced on, no regulation) and ``passive`` (the
request forced off: driver-only with the estimator running).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from tval_ecu import jit
from tval_ecu.core.controller.dcee import DceeInput, DceeResult, dcee_action
from tval_ecu.core.controller.regulation import (
    availability_ok,
    blend,
    cornering_stiffness_n_rad,
    critical_speed_m_s,
    energy_switch,
    reduced_cornering_stiffness_n_rad,
    request_counter,
    stability_ok,
    understeer_gradient,
)
from tval_ecu.core.controller.tuning import TvalTuning
from tval_ecu.core.estimator.belief import Belief
from tval_ecu.core.estimator.model import LongitudinalModel
from tval_ecu.core.estimator.smc import dot
from tval_ecu.core.tyre import mu_and_slope_particles, slip_ratio
from tval_ecu.core.vehicle import VehicleParams

FloatArray = npt.NDArray[np.float64]
Torques = tuple[float, float, float, float]


class TvalPolicy(enum.Enum):
    """Which controller the ECU runs (ECU configuration ``[tval].policy``)."""

    REGULATED = "regulated"
    ALWAYS_ON = "always_on"
    PASSIVE = "passive"


#: The spin limit cuts the DCEE torque to this fraction of the force the rear tyre can
#: give (the lesser of its estimated present force and the estimated peak).
SPIN_CUT = 0.9

#: Below this slip ratio every Magic Formula curve of the prior box still rises (the
#: box's earliest peak is at 0.029: B = 21, C = 1.7, E = -12).
PAST_PEAK_MIN_SLIP = 0.02

#: The policies' names (``--tval-policy``, ``[tval].policy``).
POLICY_NAMES = tuple(p.value for p in TvalPolicy)


@dataclass(frozen=True, slots=True)
class TvalState:
    """Controller state between cycles."""

    rear_nm: float = 0.0
    """u_{k-1,d}: the DCEE wheel torque chosen last cycle (per rear wheel)."""
    count: int = 0
    """f_k, the request counter, in [0, Delta_P]."""
    energy_on: bool = False
    """State of the energy hysteresis switch (tau_p)."""
    dwell_count: int = 0
    """Cycles at w1 = 1 since the energy switch turned on."""
    d_window_sum: float = 0.0
    """Sum of the D estimates in the current settling window at w1 = 1."""
    d_window_mean: float = math.nan
    """Mean D estimate of the last whole settling window (NaN: none yet)."""
    d_settled: bool = False
    """The last whole window's mean moved by at most ``settle_tol`` from the one before."""


@dataclass(frozen=True, slots=True)
class Demand:
    """The driver's demand this cycle and the normal loads that carry it (per wheel)."""

    accel_request_m_s2: float
    """a_ref: the driver's acceleration request."""
    driver_nm: Torques
    """U_driver: the driver's wheel torques for that request (FL FR RL RR, N m)."""
    fz_front_n: float
    """Normal load per front wheel (N)."""
    fz_rear_n: float
    """Normal load per rear wheel (N)."""


@dataclass(frozen=True, slots=True)
class RearFeedback:
    """What the rear wheel did over the last cycle: the reactive wheel's feedback."""

    force_n: float
    """The estimated rear tyre force per wheel over the last cycle, mu_rear Fz_r (N)."""
    applied_nm: float
    """The rear torque per wheel applied over it (N m)."""
    slip: float
    """Measured rear slip ratio this cycle (NaN: not measured; the belief's is used)."""


@dataclass(frozen=True, slots=True)
class TvalInput:
    """One cycle's input to the controller besides the belief and the state."""

    demand: Demand
    rear: RearFeedback
    allowed: bool
    """Whether TVAL may act at all (valid inputs, valid estimate, no fallback); when
    False the counter is cleared and the request is off."""
    degraded: bool
    """The runtime is degraded (a run of overruns, a withheld frame): the request is
    off, so w1 ramps down over Delta_P."""


@dataclass(frozen=True, slots=True)
class TvalSetup:
    """What the controller runs with, the same every cycle of a run."""

    model: LongitudinalModel
    """The estimator's model (vehicle data and prediction)."""
    tuning: TvalTuning
    policy: TvalPolicy
    period_ns: int
    """ECU cycle (ns)."""
    wheel_variance_rad2_s2: float
    """Wheel-speed noise variance (the estimator's, rad^2/s^2)."""


@dataclass(frozen=True, slots=True)
class Reference:
    """Phase 1: the driver's force demand per side, and what the reactive wheel needs."""

    force_n: float
    """F_ref = m a_ref / 2 - f_rr (Fz_f + Fz_r): the force the driver's torques give (N)."""
    inertia_nm: float
    """I_w a_ref / R: the torque that turns a wheel with the car's acceleration (N m)."""
    belief_slip: float
    """The belief's rear slip ratio (of its mean rear wheel and body speeds)."""
    demand: Demand
    vehicle: VehicleParams


@dataclass(frozen=True, slots=True)
class ReactiveForces:
    """The reactive wheel's answer to one rear torque (per wheel)."""

    rear_n: float
    """The rear force expected from the rear torque (N)."""
    front_n: float
    """The front force that completes the driver's demand, F_ref - rear_n (N)."""
    front_nm: float
    """The front torque that gives it, before the motor's limits (N m)."""


@dataclass(frozen=True, slots=True)
class TvalAction:
    """Phase 2: U_tv, the DCEE rear torque and the reactive front torque (per wheel)."""

    dcee: DceeResult
    front_nm: float
    """The reactive wheel's torque, within the motor's limits (N m)."""
    rear_nm: float
    """u_{k,d}: the DCEE wheel's torque after the spin limit (N m)."""
    force_front_n: float
    force_rear_n: float
    force_error_n: float
    """How far the front's torque limits leave the total force from F_ref (N)."""
    present: RearFeedback
    """The rear wheel now, for the reactive wheel's feedback (:func:`spin_limit`)."""


@dataclass(frozen=True, slots=True)
class Energy:
    """The energy request tau_p after this cycle, with its dwell and settling test."""

    on: bool
    dwell_count: int
    """Cycles at w1 = 1 since the switch turned on (0 while it is off)."""
    d_window_sum: float
    d_window_mean: float
    d_settled: bool


@dataclass(frozen=True, slots=True)
class Regulation:
    """Phase 3: the regulation's checks this cycle."""

    energy: Energy
    stable: bool
    available: bool
    fast: bool
    """The estimated speed is at least ``min_speed_m_s``."""
    k_us: float
    v_crit_m_s: float


@dataclass(frozen=True, slots=True)
class TvalDecision:
    """What the controller decided this cycle."""

    torques_nm: Torques
    """U_tv: the TVAL wheel torques (FL FR RL RR), within the motor's torque limits."""
    vehicle_nm: Torques
    """U_veh: the torques to apply (blended rear, reactive front; the driver's at w1 = 0)."""
    blend_weight: float
    """w_1 after this cycle's counter update (``TVAL_STATUS.BLEND_WEIGHT``)."""
    req_energy: bool
    req_stability: bool
    req_availability: bool
    req_speed: bool
    """The estimated speed is at least ``min_speed_m_s``."""
    req_active: bool
    rising: bool
    """Whether the counter went up this cycle (ramping towards TVAL)."""
    k_us: float
    """K_us of the torques applied, U_veh, on the belief's pessimistic side
    (:func:`stability_figures`; ``TVAL_SAFETY.K_US``)."""
    v_crit_m_s: float
    """v_crit of the torques applied (``TVAL_SAFETY.V_CRIT``)."""
    force_front_n: float
    force_rear_n: float
    force_ref_n: float
    dcee: DceeResult


def _cycles(seconds: float, period_ns: int, at_least: int = 1) -> int:
    """A tuning duration in ECU cycles, rounded, at least ``at_least``."""
    return max(at_least, round(seconds * 1e9 / period_ns))


def delta_p_steps(tuning: TvalTuning, period_ns: int) -> int:
    """Delta_P in cycles (at least one)."""
    return _cycles(tuning.delta_p_s, period_ns)


def release_steps(tuning: TvalTuning, period_ns: int) -> int:
    """The minimum dwell at w1 = 1 before the energy switch may release, in cycles."""
    return _cycles(tuning.release_s, period_ns)


def settle_steps(tuning: TvalTuning, period_ns: int) -> tuple[int, int]:
    """The settling window and the longest wait for D to settle at w1 = 1, in cycles."""
    return _cycles(tuning.settle_window_s, period_ns), _cycles(tuning.max_dwell_s, period_ns, 0)


def torque_limits_nm(vehicle: VehicleParams) -> tuple[float, float]:
    """(min, max) wheel torque of the motor: its brake and drive limits (N m)."""
    return -vehicle.max_brake_torque_nm, vehicle.max_drive_torque_nm


def settling(
    state: TvalState, peak_mu: float, dwell: int, window: int, tol: float
) -> tuple[float, float, bool]:
    r"""The settling test's window sum, last window mean and verdict after this cycle.

    Over consecutive windows of ``window`` cycles at :math:`w_1 = 1` (``dwell`` counts
    them from 1), with :math:`\bar D_j` the mean estimate of window j:

    .. math:: \text{settled} \iff |\bar D_j - \bar D_{j-1}| \le \text{tol}\,|\bar D_j|

    tested at the end of each window (not settled before two whole windows, or where
    an estimate is not finite). ``dwell = 0`` (not at full weight) starts over.
    """
    if dwell <= 0:
        return 0.0, math.nan, False
    total = state.d_window_sum + peak_mu
    if dwell % window:
        return total, state.d_window_mean, state.d_settled
    mean = total / window
    settled = abs(mean - state.d_window_mean) <= tol * abs(mean)  # False for NaN
    return 0.0, mean, settled


def dcee_horizon_s(tuning: TvalTuning, speed_m_s: float, period_s: float) -> float:
    r"""Horizon of the DCEE cost: :math:`\mathrm{clip}(c\,|v|,\ \Delta t,\ H_{max})`."""
    if not math.isfinite(speed_m_s):
        return period_s
    return min(max(tuning.horizon_s_per_m_s * abs(speed_m_s), period_s), tuning.horizon_max_s)


def tval_step(
    belief: Belief, inputs: TvalInput, state: TvalState, setup: TvalSetup
) -> tuple[TvalDecision, TvalState]:
    r"""One controller cycle: its four phases (module docstring).

    Parameters
    ----------
    belief
        The estimator's belief after this cycle's update (its mean D is the estimated
        peak friction :math:`\hat D`).
    inputs
        The driver's demand, the rear wheel's feedback, and whether TVAL may act.
    state
        The controller's state after the last cycle.
    setup
        Model, tuning, policy, cycle and wheel-speed noise.

    Returns
    -------
    decision, state
        This cycle's decision and the state for the next.
    """
    ref = reference(belief, inputs.demand, setup.model.vehicle)
    action = tval_action(belief, ref, inputs.rear, state, setup)
    reg = regulate(belief, ref, action, state, setup)
    request, count, weight = input_management(reg, inputs, state, setup)
    front_veh, rear_veh, rear_force_n = blending(belief, ref, action, weight, setup.tuning)
    k_us, v_crit = stability_figures(belief, ref, rear_force_n, setup.tuning)
    energy = reg.energy
    decision = TvalDecision(
        torques_nm=(action.front_nm, action.front_nm, action.rear_nm, action.rear_nm),
        vehicle_nm=(front_veh, front_veh, rear_veh, rear_veh),
        blend_weight=weight,
        req_energy=energy.on,
        req_stability=reg.stable,
        req_availability=reg.available,
        req_speed=reg.fast,
        req_active=request and inputs.allowed,
        rising=count > state.count,
        k_us=k_us,
        v_crit_m_s=v_crit,
        force_front_n=action.force_front_n,
        force_rear_n=action.force_rear_n,
        force_ref_n=ref.force_n,
        dcee=action.dcee,
    )
    return decision, TvalState(
        rear_nm=action.rear_nm,
        count=count,
        energy_on=energy.on,
        dwell_count=energy.dwell_count,
        d_window_sum=energy.d_window_sum,
        d_window_mean=energy.d_window_mean,
        d_settled=energy.d_settled,
    )


# -- Phase 1: reference ------------------------------------------------------------------


def reference(belief: Belief, demand: Demand, vehicle: VehicleParams) -> Reference:
    r"""The driver's force demand per side (module docstring, phase 1).

    .. math:: F_{ref} = m a_{ref} / 2 - f_{rr} (F_{z,f} + F_{z,r})

    with the torque :math:`I_w a_{ref} / R` that turns a wheel with the car, and the
    belief's rear slip for the past-the-peak rule of :func:`reactive_wheel` (a single
    noisy measured slip misjudges it at low speed: 0.5 rad/s of noise on an axle's two
    wheel speeds is a slip of 0.02 at 8.5 m/s).
    """
    r = vehicle.radius_m
    f_rr = vehicle.rolling_resistance_coeff
    a_ref = demand.accel_request_m_s2
    return Reference(
        force_n=0.5 * vehicle.mass_kg * a_ref - f_rr * (demand.fz_front_n + demand.fz_rear_n),
        inertia_nm=vehicle.inertia_kg_m2 * a_ref / r,
        belief_slip=float(slip_ratio(belief.omega_rear_rad_s, belief.speed_m_s, r)),
        demand=demand,
        vehicle=vehicle,
    )


def reactive_wheel(
    belief: Belief,
    ref: Reference,
    rear_nm: float,
    tuning: TvalTuning,
    present: RearFeedback | None = None,
) -> ReactiveForces:
    r"""The rear force expected at ``rear_nm`` and the front force and torque that answer it.

    .. math::

        \hat F_r = \sum_i W^i \,\mathrm{clip}(F_b, -D^i F_{z,r}, D^i F_{z,r}), \quad
        F_b = (u - f_{rr} R F_{z,r} - I_w a_{ref}/R) / R

        F_f = F_{ref} - \hat F_r, \qquad
        u_{k,a} = R F_f + f_{rr} R F_{z,f} + I_w a_{ref} / R

    (the torque balance capped by each particle's peak, past which the wheel spins up
    instead). With ``present`` (the torques to apply: feedback), :math:`\hat F_r` is
    also bounded as :func:`_feedback_force_n` says.
    """
    v = ref.vehicle
    r = v.radius_m
    f_rr = v.rolling_resistance_coeff
    fz_r = ref.demand.fz_rear_n
    balance_n = (rear_nm - f_rr * r * fz_r - ref.inertia_nm) / r
    f_rear = float(capped_force_n(belief.weights, belief.d, fz_r, balance_n))
    if present is not None and math.isfinite(present.force_n):
        f_rear = _feedback_force_n(belief, ref, rear_nm, f_rear, present, tuning)
    f_front = ref.force_n - f_rear
    front_nm = r * f_front + f_rr * r * ref.demand.fz_front_n + ref.inertia_nm
    return ReactiveForces(rear_n=f_rear, front_n=f_front, front_nm=front_nm)


def _feedback_force_n(
    belief: Belief,
    ref: Reference,
    rear_nm: float,
    f_rear: float,
    present: RearFeedback,
    tuning: TvalTuning,
) -> float:
    r"""The expected rear force ``f_rear`` bounded by what the rear wheel does now.

    With :math:`F_0` the present force and :math:`\Delta F = (u - u_{applied}) / R`:
    driving, :math:`\hat F_r \le F_0 + \max(\Delta F, 0)` (braking, mirrored): a rear
    wheel that spins (a belief whose D is still too high) gives less than the belief
    says, and the front must not brake against the rest. Past the peak of the mean curve
    (:func:`past_peak` at the belief's slip, beyond :data:`PAST_PEAK_MIN_SLIP`) a cut
    does not lower the force at once: the wheel slows back towards the peak and its
    inertia keeps the force at or above the present one meanwhile, so
    :math:`\hat F_r = F_0` (checked only where it would bound the force). Of the change
    from the present force the front answers the share ``front_anticipation``
    (``docs/controller.md``): at the peak being learnt a torque step may or may not
    move the force, :math:`\hat F_r \gets F_0 + a (\hat F_r - F_0)`.
    """
    present_n = present.force_n
    change_n = (rear_nm - present.applied_nm) / ref.vehicle.radius_m
    if rear_nm >= 0.0:
        f_rear = min(f_rear, present_n + max(change_n, 0.0))
    else:
        f_rear = max(f_rear, present_n + min(change_n, 0.0))
    # Driving (sign 1) a cut lowers the force below the present one; braking (sign -1)
    # it raises it: in both, the rule keeps the present force.
    sign = 1.0 if rear_nm >= 0.0 else -1.0
    slip = ref.belief_slip
    if (
        sign * slip > PAST_PEAK_MIN_SLIP
        and sign * (present_n - f_rear) > 0.0
        and past_peak(slip, belief)
    ):
        f_rear = present_n
    if tuning.front_anticipation < 1.0:
        f_rear = present_n + tuning.front_anticipation * (f_rear - present_n)
    return f_rear


def past_peak(slip: float, belief: Belief) -> bool:
    r"""Whether the belief's mean curve falls at ``slip``: :math:`\sum_i W^i \mu'_i(|\kappa|) < 0`.

    The weighted mean of the particles' slopes (the slope of the mean curve), not the
    slope of the mean parameters' curve: for a belief spread over E that is no curve of
    the belief's, and its peak can lie well below the slip at which the true curve
    still rises, so that the reactive front would brake for a force that is not there
    (``docs/controller.md``, "The prior's E"). The caller passes the belief's slip, not
    the measured one, whose noise at low speed can fire the rule the same way.
    """
    return dot(belief.weights, mu_and_slope_particles(abs(slip), *belief.magic_formula)[1]) < 0.0


@jit.kernel
def capped_force_n(weights: FloatArray, d: FloatArray, fz_n: float, balance_n: float) -> float:
    r"""Expected rear force of a torque balance capped by each particle's peak force.

    .. math:: \sum_i W^i \, \mathrm{clip}(F_b, -D^i F_z, D^i F_z)

    (the reactive wheel's rear force; eight partial sums added in a fixed order).
    """
    n = weights.shape[0]
    blocks = n // 8
    acc = np.zeros(8)
    for k in range(blocks):
        for lane in range(8):
            i = 8 * k + lane
            cap = d[i] * fz_n
            acc[lane] += weights[i] * min(max(balance_n, -cap), cap)
    total = ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]))
    for i in range(8 * blocks, n):
        cap = d[i] * fz_n
        total += weights[i] * min(max(balance_n, -cap), cap)
    return float(total)


# -- Phase 2: DCEE action ----------------------------------------------------------------


def tval_action(
    belief: Belief, ref: Reference, rear: RearFeedback, state: TvalState, setup: TvalSetup
) -> TvalAction:
    """U_tv: the DCEE rear torque after the spin limit, the reactive front torque.

    The DCEE (eq. aebopt, :func:`~.dcee.dcee_action`) starts from last cycle's torque
    within the motor's limits, with the horizon :func:`dcee_horizon_s` at the belief's
    speed; the front torque is :func:`reactive_wheel`'s (no feedback: the action as
    TVAL would take it) within the motor's limits.
    """
    v = setup.model.vehicle
    dt_s = setup.period_ns * 1e-9
    limits = torque_limits_nm(v)
    dcee_input = DceeInput(
        rear_prev_nm=_clip(state.rear_nm, *limits),
        body_accel_m_s2=ref.demand.accel_request_m_s2,
        fz_rear_n=ref.demand.fz_rear_n,
        horizon_s=dcee_horizon_s(setup.tuning, belief.speed_m_s, dt_s),
        period_s=dt_s,
        torque_limits_nm=limits,
        max_step_nm=v.max_torque_rate_nm_s * dt_s,
        wheel_variance_rad2_s2=setup.wheel_variance_rad2_s2,
    )
    dcee = dcee_action(belief, dcee_input, setup.tuning, setup.model)
    rear_nm, present = spin_limit(belief, ref, dcee.rear_torque_nm, rear, setup.tuning)
    forces = reactive_wheel(belief, ref, rear_nm, setup.tuning)
    front_nm = _clip(forces.front_nm, *limits)
    return TvalAction(
        dcee=dcee,
        front_nm=front_nm,
        rear_nm=rear_nm,
        force_front_n=forces.front_n,
        force_rear_n=forces.rear_n,
        force_error_n=abs((front_nm - forces.front_nm) / v.radius_m),
        present=present,
    )


def spin_limit(
    belief: Belief, ref: Reference, rear_nm: float, rear: RearFeedback, tuning: TvalTuning
) -> tuple[float, RearFeedback]:
    r"""The spin limit on the DCEE torque (module docstring, phase 2), and the rear wheel now.

    The slip is the measured one where the wheel speeds are fresh, else the belief's.
    Beyond ``max_rear_slip`` (past every road's peak) the wheel is brought back at once
    below the torque its force can balance, instead of at the DCEE's 100 N m per cycle:
    driving,

    .. math::

        u \le \min\big(R F_g + f_{rr} R F_{z,r} + I_w a_{ref}/R,\ \max(u_{driver,r}, 0)\big),
        \quad F_g = 0.9 \min(|F_0|, \max(\hat D, 0) F_{z,r})

    (braking, mirrored), with :math:`F_0` the present force: the belief's friction at
    the measured slip (on the flat part of the curve the slip's noise hardly matters),
    without the estimator's one-cycle lag, so that the front wheel answers it at once.
    Never above the driver's own rear torque either: a belief that overstates the grip
    (its D too high) would otherwise keep a spinning wheel spinning, and the
    estimator's gate then rejects the wheel speeds that would correct it. Returns the
    torque and the rear wheel's feedback with that slip and present force.
    """
    slip = rear.slip if math.isfinite(rear.slip) else ref.belief_slip
    present_n = rear.force_n
    if abs(slip) > tuning.max_rear_slip:
        v = ref.vehicle
        r = v.radius_m
        f_rr = v.rolling_resistance_coeff
        fz_r = ref.demand.fz_rear_n
        mu = mu_and_slope_particles(slip, *belief.magic_formula)[0]
        present_n = dot(belief.weights, mu) * fz_r
        grip_n = SPIN_CUT * min(abs(present_n), max(belief.peak_mu, 0.0) * fz_r)
        if not math.isfinite(grip_n):
            grip_n = 0.0
        driver_rear = ref.demand.driver_nm[2]
        if slip > 0.0:
            rear_nm = min(
                rear_nm, r * grip_n + f_rr * r * fz_r + ref.inertia_nm, max(driver_rear, 0.0)
            )
        else:
            rear_nm = max(
                rear_nm, -r * grip_n + f_rr * r * fz_r + ref.inertia_nm, min(driver_rear, 0.0)
            )
    return rear_nm, RearFeedback(force_n=present_n, applied_nm=rear.applied_nm, slip=slip)


# -- Phase 3: regulation -----------------------------------------------------------------


def regulate(
    belief: Belief, ref: Reference, action: TvalAction, state: TvalState, setup: TvalSetup
) -> Regulation:
    r"""The regulation's checks of the TVAL action (module docstring, phase 3).

    Energy (:func:`energy_check`), stability (:func:`stability_check`), availability
    (:func:`availability_check`) and speed, :math:`\hat v \ge v_{min}`.
    """
    tuning = setup.tuning
    k_us, v_crit, stable = stability_check(belief, ref, action, tuning)
    return Regulation(
        energy=energy_check(belief, action.dcee, state, tuning, setup.period_ns),
        stable=stable,
        available=availability_check(belief, ref, action, tuning),
        fast=belief.speed_m_s >= tuning.min_speed_m_s,
        k_us=k_us,
        v_crit_m_s=v_crit,
    )


def energy_check(
    belief: Belief, dcee: DceeResult, state: TvalState, tuning: TvalTuning, period_ns: int
) -> Energy:
    r"""The energy request :math:`\tau_p` after this cycle (eq. power, hysteresis switch).

    :func:`~.regulation.energy_switch` on :math:`S^2_k / S^2_{k+1|k}`; once on, its reset
    point counts only after ``release_s`` at :math:`w_1 = 1` (or with :math:`w_1` back
    at 0), and then only once D has settled (:func:`settling`) or ``max_dwell_s`` have
    passed at :math:`w_1 = 1` (module docstring, phase 3).
    """
    on = energy_switch(state.energy_on, dcee.s2_now_n2, dcee.s2_pred_n2, tuning.k_s1, tuning.k_s2)
    n_steps = delta_p_steps(tuning, period_ns)
    window, max_dwell = settle_steps(tuning, period_ns)
    # Cycles spent at w1 = 1 since the switch turned on.
    dwell = state.dwell_count + (state.count >= n_steps) if state.energy_on else 0
    if state.energy_on and not on and state.count > 0:
        # The predicted variance assumes U_tv applied; while it is being blended in it
        # has not been, so the reset point is tested only after release_s at w1 = 1, or
        # once w1 is back at 0 (the other checks stopped the ramp).
        # Nor while D still moves (module docstring), for at most max_dwell_s.
        on = dwell < release_steps(tuning, period_ns) or (not state.d_settled and dwell < max_dwell)
    d_sum, d_mean, d_settled = settling(
        state, belief.peak_mu, dwell if on else 0, window, tuning.settle_tol
    )
    return Energy(
        on=on,
        dwell_count=dwell if on else 0,
        d_window_sum=d_sum,
        d_window_mean=d_mean,
        d_settled=d_settled,
    )


def stability_check(
    belief: Belief, ref: Reference, action: TvalAction, tuning: TvalTuning
) -> tuple[float, float, bool]:
    r"""Understeer gradient, critical speed and :math:`\tau_s` (eqs. undsteer, vcritical, vcrit).

    At the predicted forces :math:`F_{k+1|k}`: the rear force the belief predicts at the
    horizon under the chosen action and the front force :math:`F_{ref} - F_r` that
    reacts (:func:`stability_figures`), and the predicted speed against :math:`v_{crit}`.
    """
    dcee = action.dcee
    k_us, v_crit = stability_figures(belief, ref, dcee.rear_force_n, tuning)
    return k_us, v_crit, stability_ok(dcee.speed_m_s, k_us, v_crit)


def stability_figures(
    belief: Belief, ref: Reference, rear_force_n: float, tuning: TvalTuning
) -> tuple[float, float]:
    r"""Understeer gradient and critical speed at a rear force, on the pessimistic side.

    Each axle's stiffness :math:`2 C_\alpha` reduced for its force with the friction
    :math:`\mu` (eq. undsteer): at the belief's mean D with the rear force F =
    ``rear_force_n`` (the paper's check), and at D's lower bound, its mean and its upper
    bound with the rear force a road of that friction gives at most under the spin
    limit, :math:`F_r = \mathrm{sign}(F)\min(|F|, s\,\mu F_{z,r})`, s =
    :data:`SPIN_CUT`; the front reacts with :math:`F_{ref} - F_r`. The smallest
    :math:`K_{us}` of the four (the most oversteering) is kept, with its
    :math:`v_{crit}`: never less strict than the paper's check, and a diffuse belief
    (after a reset) reads the critical speed of its low-grip side. (The
    action's own force on the low-grip road would saturate the rear, and a saturated
    rear has no lateral stiffness at any speed: the check would then forbid every probe
    of the peak, which is what TVAL learns from.)
    """
    fz_f, fz_r = ref.demand.fz_front_n, ref.demand.fz_rear_n
    c0_f = cornering_stiffness_n_rad(tuning.c1_per_rad, tuning.c2, tuning.fz0_n, fz_f)
    c0_r = cornering_stiffness_n_rad(tuning.c1_per_rad, tuning.c2, tuning.fz0_n, fz_r)
    load_f, load_r = ref.vehicle.static_axle_loads_n
    bounds = belief.peak_mu_bounds or (belief.peak_mu_low, belief.peak_mu)
    k_us = math.inf
    # (mu, the rear force's cap): the mean with the force itself (eq. undsteer as the
    # paper takes it), then each friction with what the spin limit holds the rear at.
    cases = ((belief.peak_mu, math.inf), *((mu, SPIN_CUT * max(mu, 0.0) * fz_r) for mu in
             (bounds[0], belief.peak_mu, bounds[1])))  # fmt: skip
    for mu, cap_n in cases:
        d = max(mu, 0.0)
        rear_n = math.copysign(min(abs(rear_force_n), cap_n), rear_force_n)
        c_f = 2.0 * reduced_cornering_stiffness_n_rad(
            c0_f, d, fz_f, ref.force_n - rear_n, tuning.pacejka_n
        )
        c_r = 2.0 * reduced_cornering_stiffness_n_rad(c0_r, d, fz_r, rear_n, tuning.pacejka_n)
        k_us = min(k_us, understeer_gradient(load_f, load_r, c_f, c_r))
    return k_us, critical_speed_m_s(k_us, ref.vehicle.wheelbase_m)


def availability_check(
    belief: Belief, ref: Reference, action: TvalAction, tuning: TvalTuning
) -> bool:
    r""":math:`\tau_a` (eq. ava) and the reactive wheel's own limits.

    .. math::

        |F_{ref} - \hat D F_{z,r}| \le \hat D F_{z,f}, \quad |F_f| \le \hat D F_{z,f},
        \quad |F_{error}| \le F_{error,max}

    with :math:`\hat D = \max(\hat D, 0)`: the front tyre at its estimated peak covers
    the reactive force, and the front's torque limits leave the total force within
    ``max_force_error_n`` of the driver's demand.
    """
    d_hat = max(belief.peak_mu, 0.0)
    fmax_front, fmax_rear = d_hat * ref.demand.fz_front_n, d_hat * ref.demand.fz_rear_n
    return (
        availability_ok(ref.force_n, fmax_rear, fmax_front)
        and abs(action.force_front_n) <= fmax_front
        and action.force_error_n <= tuning.max_force_error_n
    )


# -- Phase 4: blending and input management ----------------------------------------------


def input_management(
    reg: Regulation, inputs: TvalInput, state: TvalState, setup: TvalSetup
) -> tuple[bool, int, float]:
    r"""The request :math:`\tau_r`, the counter :math:`f_k` and :math:`w_1 = f_k / \Delta P`.

    :math:`\tau_r = \tau_p \wedge \tau_s \wedge \tau_a` and the speed check under the
    regulated policy, on or off under the baselines, and off while degraded; the
    counter moves by eqs. linmapfn and hystf, and is cleared where TVAL is not allowed.
    """
    if setup.policy is TvalPolicy.REGULATED:
        request = reg.energy.on and reg.stable and reg.available and reg.fast
    else:
        request = setup.policy is TvalPolicy.ALWAYS_ON
    request = request and not inputs.degraded
    allowed = inputs.allowed
    n_steps = delta_p_steps(setup.tuning, setup.period_ns)
    count = request_counter(state.count, request and allowed, n_steps) if allowed else 0
    return request, count, count / n_steps


def blending(
    belief: Belief, ref: Reference, action: TvalAction, weight: float, tuning: TvalTuning
) -> tuple[float, float, float]:
    r"""U_veh's front and rear torque per wheel at :math:`w_1` = ``weight``, and its rear force.

    Eq. linmapweight on the DCEE wheel, :math:`u_{veh,r} = w_1 u_{k,d} + (1 - w_1)
    u_{driver,r}`; the reactive wheel answers the blended rear torque, with feedback
    (:func:`reactive_wheel`), so the total force stays the driver's at every
    :math:`w_1` (blending the front torque too would not: the rear force is not linear
    in its torque near the peak). At :math:`w_1 = 0` these are the driver's torques. The
    rear force is the one expected from the rear torque (:func:`reactive_wheel`), for the
    stability figures of what is applied.
    """
    driver = ref.demand.driver_nm
    rear_veh = blend(weight, action.rear_nm, driver[2])
    if weight > 0.0:
        forces = reactive_wheel(belief, ref, rear_veh, tuning, action.present)
        return _clip(forces.front_nm, *torque_limits_nm(ref.vehicle)), rear_veh, forces.rear_n
    return driver[0], rear_veh, reactive_wheel(belief, ref, rear_veh, tuning).rear_n


def _clip(x: float, lo: float, hi: float) -> float:
    if not math.isfinite(x):
        return 0.0
    return min(max(x, lo), hi)
