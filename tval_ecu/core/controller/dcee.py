r"""Dual control for exploration and exploitation (DCEE) of the rear wheel, eq. aebopt.

Each cycle the rear ("DCEE") wheel torque moves by one increment from the action set
:math:`\mathcal T` (tuning ``[dcee].increments_nm``), :math:`u_{k,d} = u_{k-1,d} + \tau_k`,
chosen to minimise the expected distance of the rear tyre force from the maximum force
the belief predicts:

.. math::

    \tau_k = \arg\min_{\tau \in \mathcal T}
        \sum_i W^i \big| \mu(\kappa^i_{r,k+1|k}(\tau); \Theta^i)\,F_{z,r}
                         - D^i F_{z,r} \big|

with each particle's rear wheel advanced over the prediction horizon by the estimator's
wheel equation and tyre model
(:func:`~tval_ecu.core.estimator.model.rear_wheel_step_1`), the parameters and normal
loads held (paper: :math:`\Theta_{k+1|k} = \Theta_k`, :math:`F_{z,k+1|k} = F_{z,k}`), and
the body following the driver's requested acceleration, :math:`v(t) = v_k + a_{ref} t`:
that is what the reactive front wheel makes it do (it supplies
:math:`m a_{ref} / 2 - F_r`, eq. aebopt's last lines), so a candidate's rear force moves
the front wheel's force, not the car. The front wheel keeps its slip speed
(:math:`\omega_f R - v` held): rolling out the whole 3-DOF model with the front torque
held would let a candidate's rear force accelerate the body (``docs/performance.md``).

The paper nests an expectation over the predicted observations inside the one over the
belief; for a cost that is a function of the particle alone that inner expectation
leaves the value unchanged (the law of total expectation), so the sum above is eq.
aebopt exactly.

The predicted observations enter the **predicted variance** :math:`S^2_{k+1|k}` of the
maximum rear force :math:`D F_{z,r}` used by the energy switch: the wheel speeds the
chosen action predicts at the horizon, observed at their expected value :math:`\hat y` (eq. exp)
with the wheel-speed noise, reweight the particles,
:math:`W'^i \propto W^i \exp(-\lVert y^i - \hat y \rVert^2 / 2r)`, and
:math:`S^2_{k+1|k} = \mathrm{Var}_{W'}(D) F_{z,r}^2`; :math:`S^2_k = \mathrm{Var}_W(D)
F_{z,r}^2` on the same particles. An action that separates the particles (the rear wheel
near the peak of some of them) predicts a smaller variance; one in the linear region of
every particle predicts none.

The candidates' rollouts run in float32 (the estimator's own belief stays in float64):
they are only compared with each other and with the belief's peak force, never kept.
They run in one compiled kernel (:func:`_rollouts_kernel`, with
:func:`~tval_ecu.core.estimator.model.rear_wheel_step_1` and float32's shorter
polynomials, :data:`~tval_ecu.jit.F32`);
``tests/tval_ecu/core/controller/test_controller.py`` checks that the choice and the
predicted variance are those of float64 rollouts. The kernels read the subsample's rows
through the row indices of :class:`~tval_ecu.core.estimator.belief.Row`
(:data:`ROLLOUT_ROWS`) and take their constants and outputs as tuples
(:data:`RolloutPlan`, :data:`Rollouts`).

Two choices the paper leaves open, measured in ``docs/controller.md``:

- **Subsample**: the candidates are evaluated on a strided subsample of the belief
  (tuning ``[dcee].particles``, with its weights renormalised), not on all N particles.
- **Horizon**: the paper predicts one cycle ahead (k+1|k), which is what happens here at
  low speed. The cost looks ahead by a horizon that grows with speed (tuning
  ``[dcee].horizon_s_per_m_s``, at least one cycle, at most ``horizon_max_s``): the
  first cycle in ``[dcee].substeps`` fine steps (the wheel's time constant, ~2.5 ms, is
  shorter than the cycle), the rest in ``[dcee].horizon_steps`` long ones. A wheel
  driven past its peak spins up at a slip rate :math:`\dot\kappa \approx R\,\Delta
  T/(I_w v)` that falls with speed: at 30 m/s its slip grows by about 0.01 per cycle for
  100 N m of excess torque, so a one-cycle cost rewards torques far beyond the peak,
  while a long horizon at low speed, where a spin shows within a cycle, makes the choice
  timid (it stops short of the peak and leaves D too high). A horizon proportional to
  speed makes a given excess torque show as the same slip at every speed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from tval_ecu import jit
from tval_ecu.core.controller.tuning import TvalTuning
from tval_ecu.core.estimator.belief import Belief, Row
from tval_ecu.core.estimator.model import LongitudinalModel, StepConstants, rear_wheel_step_1
from tval_ecu.core.estimator.smc import LOG_WEIGHT_FLOOR, dot
from tval_ecu.core.tyre import mu_and_slope_1

FloatArray = npt.NDArray[np.float64]
RealArray = npt.NDArray[np.floating[Any]]

#: Cost term, in units of the peak force D Fz_r, of a rollout that is not finite.
_BLOWUP_COST = 10.0


@dataclass(frozen=True, slots=True)
class DceeInput:
    """What one DCEE choice needs besides the belief, the tuning and the model."""

    rear_prev_nm: float
    """u_{k-1,d}: the DCEE wheel torque chosen last cycle (N m)."""
    body_accel_m_s2: float
    """The body's acceleration over the prediction: the driver's request, which the
    reactive front wheel completes (module docstring); not finite counts as 0."""
    fz_rear_n: float
    """Normal load per rear wheel, held over the prediction (N)."""
    horizon_s: float
    """Prediction horizon of the cost (s)."""
    period_s: float
    """ECU cycle (s), predicted in ``[dcee].substeps`` fine steps; the rest of the
    horizon in ``[dcee].horizon_steps`` long ones."""
    torque_limits_nm: tuple[float, float]
    """(min, max) wheel torque of the motor (N m); candidates are clipped into it."""
    max_step_nm: float
    """Largest change of the wheel torque in one cycle (the motor's rate limit, N m)."""
    wheel_variance_rad2_s2: float
    """Noise variance of one wheel-speed measurement; each axle's two wheels are
    observed, so its mean has half of it."""


@dataclass(frozen=True, slots=True)
class DceeResult:
    """The chosen rear action and the predictions made for it."""

    rear_torque_nm: float
    """Chosen rear wheel torque u_{k,d} (N m)."""
    increment_nm: float
    """Chosen increment tau_k (N m), after the motor limits."""
    costs_n: FloatArray
    """Expected cost J of every candidate (N), in the tuning's order."""
    rear_force_n: float
    """Expected rear tyre force per wheel at the horizon with the chosen action (N)."""
    speed_m_s: float
    """Expected body speed at the horizon with the chosen action (m/s)."""
    s2_now_n2: float
    """S^2_k: variance of the maximum rear force D Fz_r on the subsample (N^2)."""
    s2_pred_n2: float
    """S^2_{k+1|k}: its variance after the predicted observation (N^2)."""


# The kernels' tuple arguments: plain tuples, each in the order written here (numba's
# dispatcher types a plain tuple in compiled code, a NamedTuple in Python, which costs
# tens of microseconds a call).

RolloutRows = tuple[int, int, int, int, int, int, int]
"""Where the rollouts find what they read in the subsample's rows (:data:`ROLLOUT_ROWS`):
``(speed, omega_front, omega_rear, B, C, D, E)``."""

#: The belief's rows (:class:`Row`) that the rollouts read, as :data:`RolloutRows`.
ROLLOUT_ROWS: RolloutRows = (
    int(Row.SPEED), int(Row.OMEGA_FRONT), int(Row.OMEGA_REAR),
    int(Row.B), int(Row.C), int(Row.D), int(Row.E),
)  # fmt: skip

RolloutPlan = tuple[float, float, float, int, float, int, float]
"""How the rollouts are stepped and loaded (:func:`rollout_plan`; the floats in the
rollouts' type): ``(accel, fz_r, h_fine, fine_steps, h_long, long_steps, blowup)``, the
body's prescribed acceleration (m/s^2), the normal load per rear wheel (N), the fine
steps of the first cycle and the long steps of the rest of the horizon (s, count), and
the cost, in units of :math:`|D| F_{z,r}`, of a rollout that is not finite."""

Rollouts = tuple[RealArray, RealArray, RealArray, RealArray, RealArray]
"""The rollouts at the horizon (:func:`empty_rollouts`): ``(wheel_rear, speed,
wheel_front, force, err)``, the rear wheel speed per candidate (K M,), the body and front
wheel speeds (M,; the same for every candidate), the rear tyre force per wheel and the
cost term :math:`|F_r - D F_{z,r}|` (K M,); candidate j's entry of particle i is at
:math:`j M + i`."""


def empty_rollouts(n_cand: int, m: int, dtype: type[np.floating[Any]]) -> Rollouts:
    """Uninitialised rollouts of ``n_cand`` candidates on ``m`` particles."""
    km = n_cand * m
    return (
        np.empty(km, dtype=dtype), np.empty(m, dtype=dtype), np.empty(m, dtype=dtype),
        np.empty(km, dtype=dtype), np.empty(km, dtype=dtype),
    )  # fmt: skip


def subsample(
    belief: Belief, size: int, dtype: type[np.floating[Any]] = np.float64
) -> tuple[RealArray, FloatArray, FloatArray]:
    """Every ``N // size``-th particle: its columns, its D and its weight, renormalised.

    Returns the (7, M) columns in ``dtype`` (C-contiguous, rows :class:`Row`), their D
    in float64 and their weights (uniform if they are all zero or not finite).
    """
    particles = belief.particles
    n = particles.shape[1]
    stride = _stride(n, size)
    m = len(range(0, n, stride))
    sub = np.empty((particles.shape[0], m), dtype=dtype)
    d, w = np.empty(m), np.empty(m)
    _strided_columns(particles, belief.d, belief.weights, stride, sub, d, w)
    total = float(w.sum())
    if total > 0.0 and np.isfinite(total):
        w /= total
    else:
        w = np.full(m, 1.0 / m)
    return sub, d, w


def _stride(n: int, size: int) -> int:
    """The subsample's stride: every ``n // size``-th of ``n`` particles (at least 1)."""
    return max(1, n // size)


@jit.kernel
def _strided_columns(
    particles: FloatArray,
    d_row: FloatArray,
    weights: FloatArray,
    stride: int,
    sub: RealArray,
    d: FloatArray,
    w: FloatArray,
) -> None:
    # Column i of the subsample is particle i * stride (cast to sub's type, rounded to
    # nearest as numpy's astype does), with its D (from the belief's D row) and weight.
    for i in range(w.shape[0]):
        j = i * stride
        for r in range(particles.shape[0]):
            sub[r, i] = particles[r, j]
        d[i] = d_row[j]
        w[i] = weights[j]


def candidates_nm(inputs: DceeInput, increments_nm: tuple[float, ...]) -> FloatArray:
    r"""The candidate torques :math:`u_{k-1,d} + \tau`, clipped to the motor's limits and rate."""
    prev = inputs.rear_prev_nm
    lo, hi = inputs.torque_limits_nm
    step_lo, step_hi = prev - inputs.max_step_nm, prev + inputs.max_step_nm
    low, high = max(lo, step_lo), min(hi, step_hi)
    return np.array([min(max(prev + inc, low), high) for inc in increments_nm])


def rollout_plan(
    inputs: DceeInput, tuning: TvalTuning, real: type[np.floating[Any]]
) -> RolloutPlan:
    """How the rollouts step over the horizon, in the rollouts' type ``real``.

    The first cycle in ``dcee_substeps`` fine sub-steps, the rest of the horizon in
    ``horizon_steps`` long, linearly implicit steps (stable, and exact at the wheel's
    equilibrium); a request that is not finite counts as no acceleration.
    """
    # Typed as float for the kernel's annotations; the values are numpy scalars of `real`.
    f = cast(Callable[[float], float], real)
    accel = inputs.body_accel_m_s2
    rest = inputs.horizon_s - inputs.period_s
    long_steps = tuning.horizon_steps if rest > 0.0 and tuning.horizon_steps > 0 else 0
    return (
        f(accel if math.isfinite(accel) else 0.0),
        f(inputs.fz_rear_n),
        f(inputs.period_s / tuning.dcee_substeps),
        tuning.dcee_substeps,
        f(rest / tuning.horizon_steps) if long_steps else f(0.0),
        long_steps,
        f(_BLOWUP_COST),
    )


def dcee_action(
    belief: Belief,
    inputs: DceeInput,
    tuning: TvalTuning,
    model: LongitudinalModel,
    rollout_dtype: type[np.floating[Any]] = np.float32,
) -> DceeResult:
    """Choose the rear torque increment (module docstring, eq. aebopt).

    Parameters
    ----------
    belief
        The belief after this cycle's update.
    inputs
        This cycle's torques, load, horizon and limits (:class:`DceeInput`).
    tuning
        The action set ``increments_nm`` (the first of several equal-cost candidates
        wins, so the set is ordered by preference, 0 first), the subsample size
        ``dcee_particles`` and the steps ``dcee_substeps`` and ``horizon_steps``.
    model
        The estimator's model (its vehicle constants for the rollouts).
    rollout_dtype
        Floating-point type of the candidates' rollouts (module docstring).
    """
    # The rollouts in float32 (module docstring): the candidates are compared, not kept.
    real = np.dtype(rollout_dtype).type
    sub, d, w = subsample(belief, tuning.dcee_particles, real)
    cands = candidates_nm(inputs, tuning.increments_nm)
    # The rear wheel per candidate; the body and the front wheel do not depend on it.
    rollouts = empty_rollouts(cands.size, sub.shape[1], real)
    _rollouts_kernel(
        sub,
        ROLLOUT_ROWS,
        cands.astype(real),
        rollout_plan(inputs, tuning, real),
        model.step_constants(np.dtype(real)),
        jit.real_of(np.dtype(real)),
        rollouts,
    )
    costs = np.empty(cands.size)
    summary = np.empty(4)
    r_axle = 0.5 * inputs.wheel_variance_rad2_s2
    best = int(_choose_kernel(rollouts, w, d, float(inputs.fz_rear_n), r_axle, costs, summary))
    rear_force, speed, s2_now, s2_pred = summary
    stride = _stride(belief.particles.shape[1], tuning.dcee_particles)
    return DceeResult(
        rear_torque_nm=float(cands[best]),
        increment_nm=float(cands[best] - inputs.rear_prev_nm),
        costs_n=costs,
        rear_force_n=float(rear_force),
        speed_m_s=(
            float(speed) if math.isfinite(speed) else dot(w, belief.row(Row.SPEED)[::stride])
        ),
        s2_now_n2=float(s2_now),
        s2_pred_n2=float(s2_pred),
    )


@jit.kernel
def _choose_kernel(
    rollouts: Rollouts,
    w: FloatArray,
    d: FloatArray,
    fz_r: float,
    r_axle: float,
    costs: FloatArray,
    summary: FloatArray,
) -> int:
    r"""The candidates' costs, the choice and what it predicts (module docstring).

    ``costs[j]`` :math:`= \sum_i W^i e_{jm+i}`; returns the first j of least cost. Then
    for that candidate, in ``summary``: the expected rear force and speed over the
    rollouts that stayed finite (NaN speed if none did), :math:`S^2_k` and
    :math:`S^2_{k+1|k}` (the belief reweighted by the predicted observation of both
    axles' wheel speeds at their expected value, noise ``r_axle`` each; where that is
    not finite, the belief itself).
    """
    wheel_r, speed_h, wheel_f, force, err = rollouts
    m = w.shape[0]
    best = 0
    for j in range(costs.shape[0]):
        total = 0.0
        for i in range(m):
            total += w[i] * np.float64(err[j * m + i])
        costs[j] = total
        if total < costs[best]:
            best = j
    base = best * m
    s2_now = _weighted_var(d, w, 1.0) * fz_r * fz_r
    mean_f = mean_r = 0.0
    for i in range(m):
        mean_f += w[i] * np.float64(wheel_f[i])
        mean_r += w[i] * np.float64(wheel_r[base + i])
    # Log-likelihood of the predicted observation, its maximum, and the reweighting.
    top = -np.inf
    ll = np.empty(m)
    for i in range(m):
        df = np.float64(wheel_f[i]) - mean_f
        dr = np.float64(wheel_r[base + i]) - mean_r
        value = -(df * df + dr * dr) / (2.0 * r_axle)
        ll[i] = value if math.isfinite(value) else -np.inf
        top = max(top, ll[i])
    if math.isfinite(top):
        w_pred = np.empty(m)
        total = 0.0
        for i in range(m):
            shifted = ll[i] - top
            w_pred[i] = w[i] * jit.exp_normal(shifted) if shifted > LOG_WEIGHT_FLOOR else 0.0
            total += w_pred[i]
        s2_pred = _weighted_var(d, w_pred, 1.0 / total) * fz_r * fz_r
    else:
        s2_pred = s2_now
    kept = force_sum = speed_sum = 0.0
    for i in range(m):
        f, v = np.float64(force[base + i]), np.float64(speed_h[i])
        if math.isfinite(f) and math.isfinite(v):
            kept += w[i]
            force_sum += w[i] * f
            speed_sum += w[i] * v
    scale = 1.0 / max(kept, 1e-300)
    summary[0] = force_sum * scale if kept > 0.0 else 0.0
    summary[1] = speed_sum * scale if kept > 0.0 else np.nan
    summary[2] = s2_now
    summary[3] = s2_pred
    return best


@jit.inline
def _weighted_var(values: FloatArray, weights: FloatArray, scale: float) -> float:
    # Variance of values under weights * scale (weights summing to 1 / scale).
    mean = 0.0
    for i in range(values.shape[0]):
        mean += weights[i] * values[i]
    mean *= scale
    var = 0.0
    for i in range(values.shape[0]):
        dv = values[i] - mean
        var += weights[i] * dv * dv
    return var * scale


@jit.kernel
def _rollouts_kernel(
    sub: RealArray,
    rows: RolloutRows,
    rear_nm: RealArray,
    plan: RolloutPlan,
    k: StepConstants,
    c: jit.Real,
    out: Rollouts,
) -> None:
    r"""Every candidate's rollout of the subsample, and its rear force and cost term.

    Candidate j's rear wheel of particle i is ``wheel_r[j m + i]`` (the parameters are
    read from ``sub``, not copied). The body follows the prescribed acceleration
    ``accel``, :math:`v(t) = v_0 + a t`, and the front wheel keeps its slip speed,
    :math:`\omega_f(t) = \omega_{f,0} + a t / R`, the same for every candidate: at the
    horizon they are ``speed_h[i]`` and ``wheel_f[i]``. The rear wheel takes
    ``fine_steps`` steps of ``h_fine`` and ``long_steps`` of ``h_long``
    (:func:`~tval_ecu.core.estimator.model.rear_wheel_step_1`). At the horizon: the rear
    force per wheel :math:`F_r = \mu(\kappa_r) F_{z,r}` and the cost term
    :math:`|F_r - D F_{z,r}|`, or ``blowup`` :math:`|D| F_{z,r}` where the rollout is
    not finite (a candidate that blows up is not preferred). ``sub`` is the (7, M)
    subsample, its rows found through ``rows``; ``rows``, ``plan`` and ``out`` are
    :data:`RolloutRows`, :data:`RolloutPlan` and :data:`Rollouts`.
    """
    i_v, i_wf, i_wr, i_b, i_c, i_d, i_e = rows
    accel, fz_r, h_fine, fine_steps, h_long, long_steps, blowup = plan
    wheel_r, speed_h, wheel_f, force, err = out
    m = sub.shape[1]
    n_cand = rear_nm.shape[0]
    for j in range(n_cand):
        for i in range(m):
            wheel_r[j * m + i] = sub[i_wr, i]
    t = c.zero
    for s in range(fine_steps + long_steps):
        h = h_fine if s < fine_steps else h_long
        dv = accel * h
        for j in range(n_cand):
            tr = rear_nm[j]
            for i in range(m):
                col = j * m + i
                wheel_r[col] = rear_wheel_step_1(
                    sub[i_v, i] + accel * t, dv, wheel_r[col],
                    (sub[i_b, i], sub[i_c, i], sub[i_d, i], sub[i_e, i]), (tr, fz_r, h), k, c,
                )  # fmt: skip
        t = t + h
    for i in range(m):
        speed_h[i] = sub[i_v, i] + accel * t
        wheel_f[i] = sub[i_wf, i] + accel * t / k.radius_m
    for j in range(n_cand):
        for i in range(m):
            col = j * m + i
            v, wr, D = speed_h[i], wheel_r[col], sub[i_d, i]
            kappa = (wr * k.radius_m - v) / max(abs(v), k.slip_floor_m_s)
            f = mu_and_slope_1(kappa, sub[i_b, i], sub[i_c, i], D, sub[i_e, i], c)[0] * fz_r
            ef = abs(f - D * fz_r)
            force[col] = f
            err[col] = ef if math.isfinite(ef) else abs(D) * fz_r * blowup
