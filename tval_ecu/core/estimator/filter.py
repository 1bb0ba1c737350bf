r"""The regularized particle filter with sensor-driven retrogressive resampling.

Augmented state per particle (paper eq. abssystdyn):
:math:`\chi = [v, \omega_f, \omega_r, B, C, D, E]`, stored as a (7, N) array. One call of
:meth:`ParticleFilter.step` is one ECU cycle:

1. **Retrogressive reset** (paper Algorithm retro): if the rain/light sensor's surface
   state differs from the previous cycle's, the parameter rows and the weights go back
   to their initial draws :math:`\Theta_0^i, w_0^i`; the vehicle states are kept.
2. **Prediction** with the 3-DOF model (:mod:`.model`) and the torques applied over the
   last cycle, plus Gaussian process noise on the states (the prediction model is
   simpler than the car: no suspension, no pitch); parameters are piecewise constant.
3. **Update** with the measurements that are fresh this cycle (paper eq. sysmod,
   :math:`y = x + V`, variances 0.2 (m/s)^2 for GNSS speed and 0.5 (rad/s)^2 per wheel);
   a missing one does not enter. Each measurement is first gated against the predicted
   cloud: one more than ``gate_sigma`` predictive standard deviations away (a stuck or
   broken sensor) is left out and counted. Log-weights are accumulated with a max shift.
4. **Resample-move** when :math:`N_{eff} < K_o N`: systematic resampling, then each copy
   is jittered with the Gaussian kernel :math:`h_{opt} L \varepsilon`,
   :math:`L L^T = \Sigma` (weighted covariance before resampling), around a centre
   of the parameters shrunk towards their weighted mean :math:`\bar\Theta`,
   :math:`\Theta^* = a \Theta^i + (1 - a) \bar\Theta + (h_{opt} L \varepsilon)_\Theta`
   (the states are jittered without shrinkage: they move with the car and have their
   own process noise), with
   :math:`a = \sqrt{1 - h_{opt}^2}` (Liu and West 2001: the move then keeps the cloud's
   mean and covariance, where the plain kernel would inflate the covariance by
   :math:`1 + h_{opt}^2` at every resampling), and the jittered
   particle is accepted by a Metropolis-Hastings test whose target is this cycle's
   likelihood restricted to the prior box for the parameters (Musso et al.'s
   post-regularized filter with an MCMC step). A proposal outside the box has zero
   target and is rejected, so the parameters never leave the box (reject, rather than
   redraw or reflect).
5. **Estimates** (paper eq. exp): weighted means and variances of :math:`\chi`, the
   friction each axle used over the cycle, D's mean and standard deviation, and the
   maximum rear tyre force :math:`D F_{z,r}` per wheel with its variance :math:`S^2_k`.

Robustness: a non-finite measurement is left out; particles whose prediction is not
finite get zero weight; if every fresh measurement has been gated out for
``reinit_after_steps`` cycles in a row (the filter has lost the car), or no particle has
a finite weight, the filter re-initialises: parameters to their initial draws, states
around the latest measurements. Every such event is counted and reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from tval_ecu.core import jit
from tval_ecu.core.estimator.model import LongitudinalModel, PredictOutput
from tval_ecu.core.estimator.smc import (
    effective_sample_size,
    gather_columns,
    kernel_bandwidth,
    metropolis_hastings,
    normalized_weights,
    regularization_factor,
    systematic_resample,
    weighted_mean_cov,
    weighted_mean_var,
)
from tval_ecu.core.noise import standard_normal
from tval_ecu.core.prior import PRIOR_BOX

FloatArray = npt.NDArray[np.float64]

N_DIMS = 7
N_STATES = 3
STATE_ROWS = slice(0, N_STATES)
PARAM_ROWS = slice(3, 7)
#: Row of D in the particle array.
D_ROW = 5
_BOX = np.array(list(PRIOR_BOX.values()))  # (7, 2): low, high per dimension
#: Bounds of the likelihood's check, per row from the first: for the update the states
#: finite (the parameters cannot leave the box), for the Metropolis-Hastings target the
#: states finite and the parameters inside the prior box.
_FINITE_LOW, _FINITE_HIGH = np.full(N_STATES, -np.inf), np.full(N_STATES, np.inf)
_MOVE_LOW = np.concatenate([_FINITE_LOW, _BOX[PARAM_ROWS, 0]])
_MOVE_HIGH = np.concatenate([_FINITE_HIGH, _BOX[PARAM_ROWS, 1]])


@dataclass(frozen=True, slots=True)
class EstimatorParams:
    """Settings of the particle filter."""

    n_particles: int = 10_000
    resample_threshold: float = 0.5
    gnss_variance_m2_s2: float = 0.2
    wheel_speed_variance_rad2_s2: float = 0.5
    process_sd_v_m_s: float = 0.01
    process_sd_omega_rad_s: float = 0.05
    gate_sigma: float = 6.0
    reinit_after_steps: int = 50

    def __post_init__(self) -> None:
        if self.n_particles < 10:
            raise ValueError(f"n_particles = {self.n_particles} must be >= 10")
        if not 0.0 < self.resample_threshold <= 1.0:
            raise ValueError(f"resample_threshold = {self.resample_threshold} must be in (0, 1]")
        for name in (
            "gnss_variance_m2_s2",
            "wheel_speed_variance_rad2_s2",
            "gate_sigma",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} = {value} must be > 0")
        for name in ("process_sd_v_m_s", "process_sd_omega_rad_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} = {value} must be >= 0")
        if self.reinit_after_steps < 1:
            raise ValueError(f"reinit_after_steps = {self.reinit_after_steps} must be >= 1")


@dataclass(frozen=True, slots=True)
class Measurements:
    """Measurements fresh this cycle (None: not received this cycle)."""

    speed_m_s: float | None
    wheel_speeds_rad_s: tuple[float, float, float, float] | None


@dataclass(frozen=True, slots=True)
class Estimate:
    """What the filter knows after one step (means and variances are weighted)."""

    mean: FloatArray
    var: FloatArray
    mu_front: float
    mu_rear: float
    peak_mu: float
    peak_mu_std: float
    fz_front_n: float
    fz_rear_n: float
    fmax_rear_mean_n: float
    fmax_rear_var_n2: float
    accel_m_s2: float
    ess: float
    resampled: bool
    reinitialised: bool
    retro_reset: bool
    rejected_measurements: int


@dataclass(slots=True)
class FilterCounters:
    """Events since start."""

    steps: int = 0
    resamples: int = 0
    reinits: int = 0
    retro_resets: int = 0
    rejected_measurements: int = 0
    mh_accepted: int = 0
    mh_proposed: int = 0


class ParticleFilter:
    """The filter (module docstring). Arrays are updated in place, for speed.

    Parameters
    ----------
    model
        Prediction model (vehicle data).
    params
        Filter settings.
    rng
        The filter's own seeded generator; every draw comes from it.
    """

    def __init__(
        self, model: LongitudinalModel, params: EstimatorParams, rng: np.random.Generator
    ) -> None:
        self.model = model
        self.params = params
        self.rng = rng
        n = params.n_particles
        self.particles = np.empty((N_DIMS, n))
        self.log_weights = np.zeros(n)
        self.theta0 = np.empty((4, n))
        self.initialised = False
        self._weights = np.full(n, 1.0 / n)
        self._pred = PredictOutput(np.empty(n), np.empty(n), np.empty(n))
        self._eps = np.empty((N_DIMS, n))  # normal draws
        self._scratch = np.empty((N_DIMS, n))
        self.counters = FilterCounters()
        self.bandwidth = kernel_bandwidth(n, N_DIMS)
        self._shrink = math.sqrt(1.0 - self.bandwidth * self.bandwidth)
        self._floor_sd = 1e-3 * (_BOX[:, 1] - _BOX[:, 0])
        self._rain_state: str | None = None
        self._accel_m_s2 = 0.0
        self._gated_steps = 0

    @property
    def weights(self) -> FloatArray:
        """Normalised weights of the particles after the last step (shared, not a copy)."""
        return self._weights

    # -- initialisation -----------------------------------------------------------------

    def initialise(self, meas: Measurements) -> None:
        """Draw the initial cloud: parameters and states from the prior box (Table init).

        A state whose measurement lies outside the box's state range (the ECU started
        while the car was already moving faster) is drawn around the measurement instead.
        """
        n = self.params.n_particles
        lo, hi = _BOX[:, 0:1], _BOX[:, 1:2]
        self.particles[:] = lo + (hi - lo) * self.rng.random((N_DIMS, n))
        self.theta0[:] = self.particles[PARAM_ROWS]
        self._states_from(meas, only_outside_box=True)
        self._reset_weights()
        self.initialised = True
        self._gated_steps = 0

    def _states_from(self, meas: Measurements, only_outside_box: bool) -> None:
        n = self.params.n_particles
        p = self.params
        values: list[tuple[int, float, float]] = []
        if meas.speed_m_s is not None and math.isfinite(meas.speed_m_s):
            values.append((0, meas.speed_m_s, p.gnss_variance_m2_s2))
        if meas.wheel_speeds_rad_s is not None:
            w = meas.wheel_speeds_rad_s
            for row, pair in ((1, w[0:2]), (2, w[2:4])):
                good = [x for x in pair if math.isfinite(x)]
                if good:
                    values.append((row, sum(good) / len(good), p.wheel_speed_variance_rad2_s2))
        for row, y, var in values:
            lo, hi = _BOX[row]
            if only_outside_box and lo <= y <= hi:
                continue
            self.particles[row] = y + math.sqrt(var) * self.rng.standard_normal(n)

    def reinitialise(self, meas: Measurements) -> None:
        """Parameters back to their initial draws, states around the measurements."""
        self.particles[PARAM_ROWS] = self.theta0
        self._states_from(meas, only_outside_box=False)
        self._reset_weights()
        self._gated_steps = 0
        self.counters.reinits += 1

    def _reset_weights(self) -> None:
        self.log_weights[:] = 0.0
        self._weights = np.full(self.params.n_particles, 1.0 / self.params.n_particles)

    def retrogressive_reset(self) -> None:
        r"""Paper Algorithm retro: :math:`\Theta^i \gets \Theta^i_0`, :math:`w^i \gets w^i_0`."""
        self.particles[PARAM_ROWS] = self.theta0
        self._reset_weights()
        self.counters.retro_resets += 1

    # -- one cycle ----------------------------------------------------------------------

    def _gate(self, meas: Measurements, weights: FloatArray) -> tuple[list[_Item], int]:
        r"""The fresh measurements that pass the gate, and how many did not.

        A measurement is gated out when it is not finite or lies more than
        ``gate_sigma`` predictive standard deviations :math:`\sqrt{r + \sigma^2_x}` from
        the predicted weighted mean.
        """
        p = self.params
        items: list[_Item] = []
        if meas.speed_m_s is not None:
            items.append((0, meas.speed_m_s, p.gnss_variance_m2_s2))
        if meas.wheel_speeds_rad_s is not None:
            for i, y in enumerate(meas.wheel_speeds_rad_s):
                items.append((1 if i < 2 else 2, y, p.wheel_speed_variance_rad2_s2))
        if not items:
            return [], 0
        mean, var = weighted_mean_var(self.particles[STATE_ROWS], weights)
        used = [
            (row, y, r)
            for row, y, r in items
            if math.isfinite(y) and abs(y - mean[row]) <= p.gate_sigma * math.sqrt(r + var[row])
        ]
        return used, len(items) - len(used)

    def step(
        self,
        meas: Measurements,
        torque_front_nm: float,
        torque_rear_nm: float,
        dt_s: float,
        rain_state: str | None,
    ) -> Estimate:
        """One cycle (module docstring). Call :meth:`initialise` first.

        Parameters
        ----------
        meas
            Measurements fresh this cycle.
        torque_front_nm, torque_rear_nm
            Mean wheel torque per axle applied over the last cycle.
        dt_s
            Time since the last step (s).
        rain_state
            The rain/light sensor's surface state (None: not available).
        """
        if not self.initialised:
            raise RuntimeError("ParticleFilter.step before initialise")
        p = self.params
        c = self.counters
        c.steps += 1
        x = self.particles
        n = p.n_particles

        retro = False
        if rain_state is not None:
            if self._rain_state is not None and rain_state != self._rain_state:
                self.retrogressive_reset()
                retro = True
            self._rain_state = rain_state

        # The previous step's normalised weights (uniform after a reset).
        weights = self._weights
        fz_f, fz_r = self.model.wheel_loads_n(self._accel_m_s2)
        pred = self.model.predict(x, torque_front_nm, torque_rear_nm, fz_f, fz_r, dt_s, self._pred)
        if p.process_sd_v_m_s > 0.0 or p.process_sd_omega_rad_s > 0.0:
            eps = standard_normal(self.rng, self._eps[STATE_ROWS])
            eps[0] *= p.process_sd_v_m_s
            eps[1:3] *= p.process_sd_omega_rad_s
            x[STATE_ROWS] += eps

        items, rejected = self._gate(meas, weights)
        used = len(items)
        ll = log_likelihood(x, items, _FINITE_LOW, _FINITE_HIGH)  # -inf where not finite
        c.rejected_measurements += rejected
        reinit = False
        if rejected and not used:
            self._gated_steps += 1
        elif used:
            self._gated_steps = 0
        logw = self.log_weights + ll
        if self._gated_steps >= p.reinit_after_steps or not np.isfinite(logw).any():
            self.reinitialise(meas)
            reinit = True
            pred = self.model.predict(x.copy(), torque_front_nm, torque_rear_nm, fz_f, fz_r, 0.0)
        else:
            self.log_weights[:] = logw - np.max(logw)

        weights = normalized_weights(self.log_weights)
        ess = effective_sample_size(weights)
        mu_f, mu_r, accel = pred.mu_front, pred.mu_rear, pred.accel_m_s2
        resampled = False
        if not reinit and ess < p.resample_threshold * n:
            mean_before, cov = weighted_mean_cov(x, weights)
            idx = systematic_resample(weights, self.rng)
            gather_columns(x, idx, self._scratch)
            x[:] = self._scratch
            ll = ll[idx]
            mu_f, mu_r, accel = mu_f[idx], mu_r[idx], accel[idx]
            chol = regularization_factor(cov, self._floor_sd, self.bandwidth)
            # Liu-West shrinkage: the kernel's centres move towards the mean by
            # 1 - a, a = sqrt(1 - h^2), so the jitter keeps the cloud's variance
            # instead of inflating it by 1 + h^2 per resampling (which, in directions
            # the data do not inform, such as D while the tyres work in their linear
            # region, would make the belief diffuse between road changes).
            # Only the parameters are shrunk: the states move with the car and have their
            # own process noise.
            eps = standard_normal(self.rng, self._eps)
            proposal = np.matmul(chol, eps, out=self._scratch)
            _add_centres(x, mean_before, 1.0 - self._shrink, proposal)
            ll_prop = log_likelihood(proposal, items, _MOVE_LOW, _MOVE_HIGH)
            accepted = metropolis_hastings(x, proposal, ll, ll_prop, self.rng)
            c.mh_accepted += int(accepted.sum())
            c.mh_proposed += n
            self._reset_weights()
            weights = self._weights
            c.resamples += 1
            resampled = True

        self._weights = weights
        mean, cov_diag = weighted_mean_var(x, weights)
        self._accel_m_s2 = float(accel @ weights)
        d_mean, d_var = float(mean[D_ROW]), float(cov_diag[D_ROW])
        return Estimate(
            mean=mean,
            var=cov_diag,
            mu_front=float(mu_f @ weights),
            mu_rear=float(mu_r @ weights),
            peak_mu=d_mean,
            peak_mu_std=math.sqrt(d_var),
            fz_front_n=fz_f,
            fz_rear_n=fz_r,
            fmax_rear_mean_n=d_mean * fz_r,
            fmax_rear_var_n2=d_var * fz_r * fz_r,
            accel_m_s2=self._accel_m_s2,
            ess=ess,
            resampled=resampled,
            reinitialised=reinit,
            retro_reset=retro,
            rejected_measurements=rejected,
        )


_Item = tuple[int, float, float]
"""A measurement: particle row it observes, value, noise variance."""


@jit.kernel
def _add_centres(x: FloatArray, mean: FloatArray, shrink: float, out: FloatArray) -> None:
    r"""Add the kernel centres to the jitter ``out`` (:math:`L\varepsilon`) in place.

    States :math:`x`, parameters shrunk towards the mean,
    :math:`x_\Theta - (1 - a)(x_\Theta - \bar x_\Theta)` (module docstring).
    """
    for row in range(x.shape[0]):
        s = shrink if row >= N_STATES else 0.0
        m = mean[row]
        for i in range(x.shape[1]):
            out[row, i] += x[row, i] - s * (x[row, i] - m)


def log_likelihood(
    states: FloatArray, items: list[_Item], low: FloatArray, high: FloatArray
) -> FloatArray:
    r"""Gaussian log-likelihood of measurements of the state rows, up to a constant.

    .. math:: \log p(y \mid x^i) = -\sum_j \frac{(y_j - x^i_{r(j)})^2}{2 r_j}

    A particle with any of the first ``len(low)`` rows outside the open interval
    (``low``, ``high``) of that row (with infinite bounds: not finite) gets
    :math:`-\infty`.
    """
    rows = np.array([row for row, _, _ in items], dtype=np.intp)
    values = np.array([y for _, y, _ in items], dtype=np.float64)
    scales = np.array([0.5 / r for _, _, r in items], dtype=np.float64)
    out = np.empty(states.shape[1])
    _log_likelihood_kernel(states, rows, values, scales, low, high, out)
    return out


@jit.kernel
def _log_likelihood_kernel(
    x: FloatArray,
    rows: npt.NDArray[np.intp],
    values: FloatArray,
    scales: FloatArray,
    low: FloatArray,
    high: FloatArray,
    out: FloatArray,
) -> None:
    # One vectorised pass per measurement and per row of the bounds check.
    n = x.shape[1]
    for i in range(n):
        out[i] = 0.0
    for k in range(rows.shape[0]):
        row, y, c = rows[k], values[k], scales[k]
        for i in range(n):
            d = x[row, i] - y
            out[i] -= c * d * d
    for row in range(low.shape[0]):
        lo, hi = low[row], high[row]
        for i in range(n):
            if not (lo < x[row, i] < hi):
                out[i] = -np.inf
