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
(:math:`\omega_f R - v` held). Until this version the rollouts ran the whole 3-DOF model
with the front torque held at the last cycle's, which let a candidate's rear force
accelerate the body; the front wheel was about half of their work
(``docs/performance.md``).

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
polynomials, :data:`~tval_ecu.jit.F32`). Over seven steps of 1,000 diffuse particles
at 2, 12 and 30 m/s the predicted rear slip differs from a float64 rollout by 1.6e-7 to
1.1e-6 (p99; 2.9e-5 at most, at 2 m/s) and the friction by under 6e-6;
``tests/tval_ecu/core/controller/test_controller.py`` checks that the choice and the
predicted variance are those of float64 rollouts.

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
  100 N m of excess torque, so a one-cycle cost rewards torques far beyond the peak (on
  the bench the DCEE torque settled at 1.5 times the wet road's peak torque at 30 m/s),
  while a long horizon at low speed, where a spin shows within a cycle, makes the choice
  timid (on the bench it stopped short of the peak and left D 12 % high). A horizon
  proportional to speed makes a given excess torque show as the same slip at every
  speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from tval_ecu import jit
from tval_ecu.core.estimator.model import LongitudinalModel, StepConstants, rear_wheel_step_1
from tval_ecu.core.estimator.smc import LOG_WEIGHT_FLOOR, dot
from tval_ecu.core.tyre import mu_and_slope_1

FloatArray = npt.NDArray[np.float64]

_D_ROW = 5
#: Cost term, in units of the peak force D Fz_r, of a rollout that is not finite.
_BLOWUP_COST = 10.0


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


def subsample(
    particles: FloatArray,
    weights: FloatArray,
    size: int,
    dtype: type[np.floating[Any]] = np.float64,
) -> tuple[npt.NDArray[np.floating[Any]], FloatArray, FloatArray]:
    """Every ``N // size``-th particle: its columns, its D and its weight, renormalised.

    Returns the (7, M) columns in ``dtype`` (C-contiguous), their D row in float64 and
    their weights (uniform if they are all zero or not finite).
    """
    n = particles.shape[1]
    stride = _stride(n, size)
    m = len(range(0, n, stride))
    sub = np.empty((particles.shape[0], m), dtype=dtype)
    d, w = np.empty(m), np.empty(m)
    _strided_columns(particles, weights, stride, sub, d, w)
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
    weights: FloatArray,
    stride: int,
    sub: npt.NDArray[np.floating[Any]],
    d: FloatArray,
    w: FloatArray,
) -> None:
    # Column i of the subsample is particle i * stride (cast to sub's type, rounded to
    # nearest as numpy's astype does), with its D (row 5) and its weight.
    for i in range(w.shape[0]):
        j = i * stride
        for r in range(particles.shape[0]):
            sub[r, i] = particles[r, j]
        d[i] = particles[_D_ROW, j]
        w[i] = weights[j]


def dcee_action(
    particles: FloatArray,
    weights: FloatArray,
    model: LongitudinalModel,
    rear_prev_nm: float,
    body_accel_m_s2: float,
    fz_rear_n: float,
    horizon_s: float,
    period_s: float,
    increments_nm: tuple[float, ...],
    torque_limits_nm: tuple[float, float],
    max_step_nm: float,
    wheel_variance_rad2_s2: float,
    n_sub: int,
    substeps: int,
    horizon_steps: int,
    rollout_dtype: type[np.floating[Any]] = np.float32,
) -> DceeResult:
    """Choose the rear torque increment (module docstring).

    Parameters
    ----------
    particles, weights
        The belief after this cycle's update: (7, N) particles and normalised weights.
    model
        The estimator's model (its vehicle constants for the rollouts).
    rear_prev_nm
        u_{k-1,d}: the DCEE wheel torque chosen last cycle (N m).
    body_accel_m_s2
        The body's acceleration over the prediction: the driver's request, which the
        reactive front wheel completes (module docstring); not finite counts as 0.
    fz_rear_n
        Normal load per rear wheel, held over the prediction (N).
    horizon_s
        Prediction horizon of the cost (s).
    period_s
        ECU cycle (s), predicted in ``substeps`` fine steps; the rest of the horizon
        in ``horizon_steps`` long ones.
    increments_nm
        The action set T; the first of several equal-cost candidates wins, so the set
        is ordered by preference (0 first).
    torque_limits_nm
        (min, max) wheel torque of the motor (N m); candidates are clipped into it.
    max_step_nm
        Largest change of the wheel torque in one cycle (the motor's rate limit).
    wheel_variance_rad2_s2
        Noise variance of one wheel-speed measurement; each axle's two wheels are
        observed, so its mean has half of it.
    n_sub
        Subsample size.
    substeps, horizon_steps
        Model steps in the first cycle, and in the rest of the horizon.
    rollout_dtype
        Floating-point type of the candidates' rollouts (module docstring).
    """
    # The rollouts in float32 (module docstring): the candidates are compared, not kept.
    real = np.dtype(rollout_dtype).type
    sub, d, w = subsample(particles, weights, n_sub, real)
    m = sub.shape[1]
    lo, hi = torque_limits_nm
    step_lo, step_hi = rear_prev_nm - max_step_nm, rear_prev_nm + max_step_nm
    low, high = max(lo, step_lo), min(hi, step_hi)
    cands = np.array([min(max(rear_prev_nm + inc, low), high) for inc in increments_nm])
    k = cands.size
    # The first cycle in fine sub-steps, the rest of the horizon in a few long, linearly
    # implicit steps (stable, and exact at the wheel's equilibrium).
    rest = horizon_s - period_s
    long_steps = horizon_steps if rest > 0.0 and horizon_steps > 0 else 0
    # The rear wheel per candidate; the body and the front wheel do not depend on it.
    wheel_r = np.empty(k * m, dtype=real)
    speed_h, wheel_f = np.empty(m, dtype=real), np.empty(m, dtype=real)
    force, err = np.empty(k * m, dtype=real), np.empty(k * m, dtype=real)
    _rollouts_kernel(
        sub,
        cands.astype(real),
        real(body_accel_m_s2 if math.isfinite(body_accel_m_s2) else 0.0),
        real(fz_rear_n),
        real(period_s / substeps),
        substeps,
        real(rest / horizon_steps) if long_steps else real(0.0),
        long_steps,
        real(_BLOWUP_COST),
        model.step_constants(np.dtype(real)),
        jit.real_of(np.dtype(real)),
        wheel_r,
        speed_h,
        wheel_f,
        force,
        err,
    )
    costs = np.empty(k)
    summary = np.empty(4)
    best = int(
        _choose_kernel(
            wheel_r, speed_h, wheel_f, force, err, w, d, float(fz_rear_n),
            0.5 * wheel_variance_rad2_s2, costs, summary,
        )
    )  # fmt: skip
    rear_force, speed, s2_now, s2_pred = summary
    return DceeResult(
        rear_torque_nm=float(cands[best]),
        increment_nm=float(cands[best] - rear_prev_nm),
        costs_n=costs,
        rear_force_n=float(rear_force),
        speed_m_s=(
            float(speed)
            if math.isfinite(speed)
            else dot(w, particles[0, :: _stride(particles.shape[1], n_sub)])
        ),
        s2_now_n2=float(s2_now),
        s2_pred_n2=float(s2_pred),
    )


@jit.kernel
def _choose_kernel(
    wheel_r: FloatArray,
    speed_h: FloatArray,
    wheel_f: FloatArray,
    force: FloatArray,
    err: FloatArray,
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
    sub: npt.NDArray[np.floating[Any]],
    rear_nm: FloatArray,
    accel: float,
    fz_r: float,
    h_fine: float,
    fine_steps: int,
    h_long: float,
    long_steps: int,
    blowup: float,
    k: StepConstants,
    c: jit.Real,
    wheel_r: FloatArray,
    speed_h: FloatArray,
    wheel_f: FloatArray,
    force: FloatArray,
    err: FloatArray,
) -> None:
    r"""Every candidate's rollout of the subsample, and its rear force and cost term.

    Candidate j's rear wheel of particle i is ``wheel_r[j m + i]`` (the parameters are
    read from ``sub``, not copied). The body follows the prescribed acceleration
    ``accel``, :math:`v(t) = v_0 + a t`, and the front wheel keeps its slip speed,
    :math:`\omega_f(t) = \omega_{f,0} + a t / R`, the same for every candidate: at the
    horizon they are ``speed_h[i]`` and ``wheel_f[i]``. The rear wheel takes ``fine_steps``
    steps of ``h_fine`` and ``long_steps`` of ``h_long``
    (:func:`~tval_ecu.core.estimator.model.rear_wheel_step_1`). At the horizon: the rear
    force per wheel :math:`F_r = \mu(\kappa_r) F_{z,r}` and the cost term
    :math:`|F_r - D F_{z,r}|`, or ``blowup`` :math:`|D| F_{z,r}` where the rollout is not
    finite (a candidate that blows up is not preferred).
    """
    m = sub.shape[1]
    n_cand = rear_nm.shape[0]
    for j in range(n_cand):
        for i in range(m):
            wheel_r[j * m + i] = sub[2, i]
    t = c.zero
    for s in range(fine_steps + long_steps):
        h = h_fine if s < fine_steps else h_long
        dv = accel * h
        for j in range(n_cand):
            tr = rear_nm[j]
            for i in range(m):
                col = j * m + i
                wheel_r[col] = rear_wheel_step_1(
                    sub[0, i] + accel * t, dv, wheel_r[col],
                    sub[3, i], sub[4, i], sub[5, i], sub[6, i], tr, fz_r, h, k, c,
                )  # fmt: skip
        t = t + h
    for i in range(m):
        speed_h[i] = sub[0, i] + accel * t
        wheel_f[i] = sub[1, i] + accel * t / k.radius_m
    for j in range(n_cand):
        for i in range(m):
            col = j * m + i
            v, wr, D = speed_h[i], wheel_r[col], sub[5, i]
            kappa = (wr * k.radius_m - v) / max(abs(v), k.slip_floor_m_s)
            f = mu_and_slope_1(kappa, sub[3, i], sub[4, i], D, sub[6, i], c)[0] * fz_r
            e = abs(f - D * fz_r)
            force[col] = f
            err[col] = e if math.isfinite(e) else abs(D) * fz_r * blowup
