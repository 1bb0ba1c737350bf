r"""Dual control for exploration and exploitation (DCEE) of the rear wheel, eq. aebopt.

Each cycle the rear ("DCEE") wheel torque moves by one increment from the action set
:math:`\mathcal T` (tuning ``[dcee].increments_nm``), :math:`u_{k,d} = u_{k-1,d} + \tau_k`,
chosen to minimise the expected distance of the rear tyre force from the maximum force
the belief predicts:

.. math::

    \tau_k = \arg\min_{\tau \in \mathcal T}
        \sum_i W^i \big| \mu(\kappa^i_{r,k+1|k}(\tau); \Theta^i)\,F_{z,r}
                         - D^i F_{z,r} \big|

with each particle's states advanced over the prediction horizon by the estimator's own
model
(:class:`~tval_ecu.core.estimator.model.LongitudinalModel`), the parameters and normal
loads held (paper: :math:`\Theta_{k+1|k} = \Theta_k`, :math:`F_{z,k+1|k} = F_{z,k}`).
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
they are only compared with each other and with the belief's peak force, never kept,
and the model step costs half as much (0.09 vs 0.18 ms for 7,000 particles here).
Over seven steps the predicted rear slip differs from a float64 rollout by 2.6e-7
(p99) and the friction by under 5e-6; ``tests/test_controller.py`` checks that the
choice and the predicted variance are those of float64 rollouts.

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

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from tval_ecu.core.estimator.model import LongitudinalModel, PredictOutput
from tval_ecu.core.tyre import mu_particles, slip_ratio

FloatArray = npt.NDArray[np.float64]

_D_ROW = 5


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
    particles: FloatArray, weights: FloatArray, size: int
) -> tuple[FloatArray, FloatArray]:
    """Every ``N // size``-th particle with its weight, renormalised (uniform if all zero)."""
    n = particles.shape[1]
    stride = max(1, n // size)
    sub = particles[:, ::stride]
    w = weights[::stride].astype(np.float64)
    total = float(w.sum())
    if total > 0.0 and np.isfinite(total):
        w /= total
    else:
        w = np.full(sub.shape[1], 1.0 / sub.shape[1])
    return sub, w


def dcee_action(
    particles: FloatArray,
    weights: FloatArray,
    model: LongitudinalModel,
    rear_prev_nm: float,
    front_nm: float,
    fz_front_n: float,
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
        The estimator's prediction model.
    rear_prev_nm
        u_{k-1,d}: the DCEE wheel torque chosen last cycle (N m).
    front_nm
        Front wheel torque assumed over the prediction (N m).
    fz_front_n, fz_rear_n
        Normal load per wheel, held over the prediction (N).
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
    sub, w = subsample(particles, weights, n_sub)
    m = sub.shape[1]
    lo, hi = torque_limits_nm
    step_lo, step_hi = rear_prev_nm - max_step_nm, rear_prev_nm + max_step_nm
    cands = np.clip(rear_prev_nm + np.asarray(increments_nm), max(lo, step_lo), min(hi, step_hi))
    k = cands.size
    # The rollouts in float32 (module docstring): the candidates are compared, not kept.
    x = np.tile(sub.astype(rollout_dtype), (1, k))
    rear = np.repeat(cands.astype(rollout_dtype), m)
    # The first cycle in fine sub-steps, the rest of the horizon in a few long, linearly
    # implicit steps (stable, and exact at the wheel's equilibrium).
    pred = PredictOutput(*(np.empty(k * m, dtype=rollout_dtype) for _ in range(3)))
    h = period_s / substeps
    for _ in range(substeps):
        model.predict(x, front_nm, rear, fz_front_n, fz_rear_n, h, pred)
    rest = horizon_s - period_s
    if rest > 0.0 and horizon_steps > 0:
        for _ in range(horizon_steps):
            model.predict(x, front_nm, rear, fz_front_n, fz_rear_n, rest / horizon_steps, pred)
    observed = x[1:3]
    D = x[5]
    kappa_r = slip_ratio(x[2], x[0], model.radius_m)
    force = mu_particles(kappa_r, x[3], x[4], D, x[6]) * fz_rear_n
    err = np.abs(force - D * fz_rear_n)
    finite = np.isfinite(err)
    if not finite.all():
        err[~finite] = np.abs(D[~finite]) * fz_rear_n * 10.0
    costs = err.reshape(k, m) @ w
    best = int(np.argmin(costs))
    block = slice(best * m, (best + 1) * m)

    d = sub[_D_ROW]
    s2_now = _weighted_var(d, w) * fz_rear_n * fz_rear_n
    r_axle = 0.5 * wheel_variance_rad2_s2
    wf, wr = observed[0, block], observed[1, block]
    ll = -((wf - float(w @ wf)) ** 2 + (wr - float(w @ wr)) ** 2) / (2.0 * r_axle)
    ll = np.where(np.isfinite(ll), ll, -np.inf)
    top = float(np.max(ll))
    if np.isfinite(top):
        w_pred = w * np.exp(ll - top)
        w_pred /= w_pred.sum()
    else:
        w_pred = w
    s2_pred = _weighted_var(d, w_pred) * fz_rear_n * fz_rear_n
    f_best = force[block]
    v_best = x[0, block]
    ok = np.isfinite(f_best) & np.isfinite(v_best)
    wo = w[ok] / max(float(w[ok].sum()), 1e-300)
    return DceeResult(
        rear_torque_nm=float(cands[best]),
        increment_nm=float(cands[best] - rear_prev_nm),
        costs_n=costs,
        rear_force_n=float(wo @ f_best[ok]) if ok.any() else 0.0,
        speed_m_s=float(wo @ v_best[ok]) if ok.any() else float(w @ sub[0]),
        s2_now_n2=s2_now,
        s2_pred_n2=s2_pred,
    )


def _weighted_var(values: FloatArray, weights: FloatArray) -> float:
    mean = float(weights @ values)
    d = values - mean
    return float(weights @ (d * d))
