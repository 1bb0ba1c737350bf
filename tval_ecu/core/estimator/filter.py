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
   :math:`L L^T = \Sigma` (the weighted cloud's covariance, estimated about its
   weighted mean from a systematic subsample of ``COV_SAMPLE_SIZE`` resampled
   particles: :func:`~.smc.subsample_cov`), around a centre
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

   The move runs at the start of the next step, before its prediction, not at the end
   of the step that resampled: the same operation on the same cloud with the same
   target, so the filter's sequence of computations is unchanged, but a resampling
   cycle's cost (the covariance, the resampling, the move's draws and test) is split
   over two cycles (docs/performance.md).
5. **Estimates** (paper eq. exp), from the weighted cloud before any resampling (the
   resampling only adds noise to them): weighted means and variances of :math:`\chi`,
   the friction each axle used over the cycle, D's mean and standard deviation, and the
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

from tval_ecu import jit
from tval_ecu.core.estimator.belief import N_DIMS, N_STATES, PARAM_ROWS, STATE_ROWS, Belief, Row
from tval_ecu.core.estimator.model import LongitudinalModel, PredictOutput
from tval_ecu.core.estimator.smc import (
    add_log_likelihood,
    dot,
    gather_columns,
    kernel_bandwidth,
    regularization_factor,
    shift_and_normalise,
    subsample_cov,
    systematic_resample,
    weighted_mean_var,
)
from tval_ecu.core.noise import standard_exponential, standard_normal
from tval_ecu.core.prior import PRIOR_BOX

FloatArray = npt.NDArray[np.float64]

_BOX = np.array(list(PRIOR_BOX.values()))  # (7, 2): low, high per dimension
#: Bounds of the likelihood's check, per row from the first: for the update the states
#: finite (the parameters cannot leave the box, and the measurements only see the
#: states), for the Metropolis-Hastings target the states finite and the parameters
#: inside the prior box.
_FINITE_LOW, _FINITE_HIGH = np.full(N_STATES, -np.inf), np.full(N_STATES, np.inf)
_MOVE_LOW = np.concatenate([_FINITE_LOW, _BOX[PARAM_ROWS, 0]])
_MOVE_HIGH = np.concatenate([_FINITE_HIGH, _BOX[PARAM_ROWS, 1]])
#: Particles of the resampled cloud whose covariance shapes the kernel (step 4,
#: :func:`~.smc.subsample_cov`).
COV_SAMPLE_SIZE = 1_000
#: Row and column indices of the (7, 7) kernel factor's lower triangle, row by row.
_TRIL = np.tril_indices(N_DIMS)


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

    belief: Belief
    """The cloud after the step (resampled, if it was) with the mean below."""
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
        self._pending: _PendingMove | None = None
        self._scratch = np.empty((N_DIMS, n))
        self._accepted = np.empty(n, dtype=np.bool_)
        # float32 draws (tval_ecu.core.noise): normals for the process noise and the
        # kernel's jitter, exponentials for the Metropolis-Hastings test.
        self._normals = np.empty((N_DIMS, n), dtype=np.float32)
        self._exponentials = np.empty(n, dtype=np.float32)
        self._process_sd = np.array(
            [params.process_sd_v_m_s, params.process_sd_omega_rad_s, params.process_sd_omega_rad_s]
        )
        self._shrink_rows = np.zeros(N_DIMS)
        self.counters = FilterCounters()
        self.bandwidth = kernel_bandwidth(n, N_DIMS)
        self._shrink_rows[PARAM_ROWS] = 1.0 - math.sqrt(1.0 - self.bandwidth * self.bandwidth)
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
        self._pending = None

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
        self._pending = None  # the cloud it was for is gone
        self.counters.reinits += 1

    def _reset_weights(self) -> None:
        self.log_weights[:] = 0.0
        self._weights[:] = 1.0 / self.params.n_particles

    def retrogressive_reset(self) -> None:
        r"""Paper Algorithm retro: :math:`\Theta^i \gets \Theta^i_0`, :math:`w^i \gets w^i_0`."""
        self.particles[PARAM_ROWS] = self.theta0
        self._reset_weights()
        self._pending = None  # the cloud it was for is gone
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

    def _apply_pending_move(self) -> None:
        """The previous step's move of its resampled cloud (module docstring, step 4)."""
        pending = self._pending
        assert pending is not None
        self._pending = None
        move(
            self.particles, pending.log_target, pending.target, _MOVE_LOW, _MOVE_HIGH,
            pending.chol, pending.mean, self._shrink_rows, self.rng, self._accepted,
            self._normals, self._exponentials,
        )  # fmt: skip
        self.counters.mh_accepted += int(np.count_nonzero(self._accepted))
        self.counters.mh_proposed += self.params.n_particles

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
        if self._pending is not None:
            self._apply_pending_move()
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
            eps = standard_normal(self.rng, self._normals[STATE_ROWS])
            _add_state_noise(x, eps, self._process_sd)

        items, rejected = self._gate(meas, weights)
        used = len(items)
        target = _quadratic_target(items)
        ll = log_likelihood(x, *target, _FINITE_LOW, _FINITE_HIGH)  # -inf where not finite
        c.rejected_measurements += rejected
        reinit = False
        if rejected and not used:
            self._gated_steps += 1
        elif used:
            self._gated_steps = 0
        lost = self._gated_steps >= p.reinit_after_steps
        if not lost:
            top = add_log_likelihood(self.log_weights, ll)
            lost = not math.isfinite(top)  # no particle explains the measurements
        if lost:
            self.reinitialise(meas)
            reinit = True
            pred = self.model.predict(x.copy(), torque_front_nm, torque_rear_nm, fz_f, fz_r, 0.0)
            ess = float(n)
        else:
            ess = shift_and_normalise(self.log_weights, top, self._weights)
        weights = self._weights
        # The friction and acceleration estimates over this cycle's prediction, from the
        # weights before any resampling.
        mu_front = dot(pred.mu_front, weights)
        mu_rear = dot(pred.mu_rear, weights)
        self._accel_m_s2 = dot(pred.accel_m_s2, weights)
        # The estimates from the weighted cloud, before any resampling (step 5).
        mean, cov_diag = weighted_mean_var(x, weights)
        resampled = False
        if not reinit and ess < p.resample_threshold * n:
            idx = systematic_resample(weights, self.rng)
            # The resampled cloud becomes the particles; the old array is the next
            # scratch. Its move waits for the next step (module docstring).
            gather_columns(x, idx, self._scratch)
            self.particles, self._scratch = self._scratch, self.particles
            x = self.particles
            cov = subsample_cov(x, mean, COV_SAMPLE_SIZE)
            self._pending = _PendingMove(
                ll[idx], target, regularization_factor(cov, self._floor_sd, self.bandwidth),
                mean,
            )  # fmt: skip
            self._reset_weights()
            c.resamples += 1
            resampled = True

        d_mean, d_var = float(mean[Row.D]), float(cov_diag[Row.D])
        return Estimate(
            belief=Belief(x, self._weights, mean),
            mean=mean,
            var=cov_diag,
            mu_front=mu_front,
            mu_rear=mu_rear,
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


@dataclass(frozen=True, slots=True)
class _PendingMove:
    """A resampled cloud's move, left for the next step (module docstring, step 4)."""

    log_target: FloatArray
    """The resampled particles' log-likelihood under ``target``."""
    target: tuple[FloatArray, FloatArray]
    """The resampling step's likelihood, k and y-bar per row (:func:`_quadratic_target`)."""
    chol: FloatArray
    """The kernel's factor L (from the weighted cloud before resampling)."""
    mean: FloatArray
    """The weighted mean before resampling (the centres' shrinkage target)."""


def _quadratic_target(items: list[_Item]) -> tuple[FloatArray, FloatArray]:
    r"""The measurements' log-likelihood as one quadratic per particle row.

    .. math::

        -\sum_j \frac{(y_j - x_{r(j)})^2}{2 r_j}
        = -\sum_r k_r (x_r - \bar y_r)^2 + \text{const}, \qquad
        k_r = \sum_{j: r(j) = r} \frac{1}{2 r_j}, \quad
        \bar y_r = \frac{1}{k_r} \sum_{j: r(j) = r} \frac{y_j}{2 r_j}

    (the measurements of one row combined by completing the square; the constant is
    the same for every particle and drops out of the weights and of the
    Metropolis-Hastings ratio). Returns (k, y-bar) per row, 0 where no measurement.
    """
    k, y = [0.0] * N_DIMS, [0.0] * N_DIMS
    for row, value, variance in items:
        c = 0.5 / variance
        k[row] += c
        y[row] += c * value
    return np.array(k), np.array([s / c if c > 0.0 else 0.0 for s, c in zip(y, k, strict=True)])


def log_likelihood(
    states: FloatArray, k: FloatArray, y: FloatArray, low: FloatArray, high: FloatArray
) -> FloatArray:
    r"""Gaussian log-likelihood of the measurements, up to a constant (:func:`_quadratic_target`).

    .. math:: \log p(y \mid x^i) = -\sum_r k_r (x^i_r - \bar y_r)^2

    over the first ``len(low)`` rows (the others must have k = 0); a particle with any of
    them outside the open interval (``low``, ``high``) of that row (with infinite bounds:
    not finite) gets :math:`-\infty`.
    """
    out = np.empty(states.shape[1])
    _log_likelihood_kernel(states, k, y, low, high, out)
    return out


@jit.kernel
def _log_likelihood_kernel(
    x: FloatArray, k: FloatArray, y: FloatArray, low: FloatArray, high: FloatArray, out: FloatArray
) -> None:
    # One vectorised pass per row; rows are added in order, as in _move_kernel.
    n = x.shape[1]
    for i in range(n):
        out[i] = 0.0
    for row in range(low.shape[0]):
        c, m, lo, hi = k[row], y[row], low[row], high[row]
        for i in range(n):
            d = x[row, i] - m
            out[i] -= c * d * d
            if not (lo < x[row, i] < hi):
                out[i] = -np.inf


@jit.kernel
def _add_state_noise(x: FloatArray, eps: npt.NDArray[np.float32], sd: FloatArray) -> None:
    r"""Process noise on the state rows: :math:`x_{r,i} \mathrel{+}= \sigma_r \varepsilon_{r,i}`."""
    for r in range(eps.shape[0]):
        s = sd[r]
        for i in range(x.shape[1]):
            x[r, i] += s * np.float64(eps[r, i])


def move(
    particles: FloatArray,
    log_target: FloatArray,
    target: tuple[FloatArray, FloatArray],
    low: FloatArray,
    high: FloatArray,
    chol: FloatArray,
    mean: FloatArray,
    shrink: FloatArray,
    rng: np.random.Generator,
    accepted: npt.NDArray[np.bool_],
    normals: npt.NDArray[np.float32] | None = None,
    exponentials: npt.NDArray[np.float32] | None = None,
) -> None:
    r"""Jitter every particle with the kernel and accept it by Metropolis-Hastings, in place.

    The step's move (module docstring, step 4; :func:`_move_kernel`). ``particles``
    (7, N), C-contiguous; ``log_target`` its :func:`log_likelihood` under ``target``
    (k, y-bar per row, :func:`_quadratic_target`) and the bounds ``low``, ``high``;
    ``chol`` the (7, 7) lower-triangular kernel factor L; ``mean`` and ``shrink`` the
    centres' :math:`\bar x` and s per row. The draws (7 normals and one exponential per
    particle) come from ``rng`` (:mod:`tval_ecu.core.noise`), into the float32 buffers
    ``normals`` (7, N) and ``exponentials`` (N,) where given; ``accepted`` (N,) is set to
    the decisions.
    """
    if particles.shape[0] != N_DIMS or not particles.flags.c_contiguous:
        raise ValueError("particles must be a C-contiguous (7, N) array")
    n = particles.shape[1]
    if normals is None:
        normals = np.empty((N_DIMS, n), dtype=np.float32)
    if exponentials is None:
        exponentials = np.empty(n, dtype=np.float32)
    standard_normal(rng, normals)
    standard_exponential(rng, exponentials)

    def values(a: FloatArray) -> tuple[float, ...]:
        return tuple(float(v) for v in a)

    _move_kernel(
        particles, log_target, values(target[0]), values(target[1]), values(low),
        values(high), values(chol[_TRIL]), values(mean), values(shrink),
        normals, exponentials, accepted,
    )  # fmt: skip


@jit.kernel
def _move_kernel(
    x: FloatArray,
    ll: FloatArray,
    k: tuple[float, ...],
    y: tuple[float, ...],
    low: tuple[float, ...],
    high: tuple[float, ...],
    chol: tuple[float, ...],
    mean: tuple[float, ...],
    shrink: tuple[float, ...],
    normals: npt.NDArray[np.float32],
    exponentials: npt.NDArray[np.float32],
    accepted: npt.NDArray[np.bool_],
) -> None:
    r"""The kernel's jitter and the Metropolis-Hastings step of the resampled cloud, in place.

    For every particle i of the resampled cloud x (module docstring, step 4):

    .. math::

        x^* = x^i - s \odot (x^i - \bar x) + L \varepsilon^i, \qquad
        x^i \gets \begin{cases} x^*, & -E^i < \log\pi(x^*) - \log\pi(x^i) \\
                                x^i, & \text{otherwise} \end{cases}

    with :math:`\log\pi(x) = -\sum_r k_r (x_r - \bar y_r)^2` inside the bounds and
    :math:`-\infty` outside (:func:`log_likelihood`; ``ll`` holds it for x), ``shrink``
    s per row, L lower-triangular (``chol``: its 28 entries row by row),
    :math:`\varepsilon^i` column i of ``normals`` and :math:`E^i \sim \mathrm{Exp}(1)`
    (:math:`-\ln u^i`) entry i of ``exponentials``. Written for the filter's seven rows,
    unrolled, with the constants passed as tuples (values, which no store can alias), so
    that the loop over the particles is one vector loop. (The gather of the resampling
    is a separate pass: LLVM does not vectorise it here, and inside this loop it kept
    the whole loop scalar.)
    """
    k0, k1, k2, k3, k4, k5, k6 = k
    y0, y1, y2, y3, y4, y5, y6 = y
    lo0, lo1, lo2, lo3, lo4, lo5, lo6 = low
    hi0, hi1, hi2, hi3, hi4, hi5, hi6 = high
    m0, m1, m2, m3, m4, m5, m6 = mean
    s0, s1, s2, s3, s4, s5, s6 = shrink
    (
        l00,
        l10, l11,
        l20, l21, l22,
        l30, l31, l32, l33,
        l40, l41, l42, l43, l44,
        l50, l51, l52, l53, l54, l55,
        l60, l61, l62, l63, l64, l65, l66,
    ) = chol  # fmt: skip
    for i in range(x.shape[1]):
        a0, a1, a2, a3 = x[0, i], x[1, i], x[2, i], x[3, i]
        a4, a5, a6 = x[4, i], x[5, i], x[6, i]
        e0, e1, e2, e3 = normals[0, i], normals[1, i], normals[2, i], normals[3, i]
        e4, e5, e6 = normals[4, i], normals[5, i], normals[6, i]
        p0 = a0 - s0 * (a0 - m0) + l00 * e0
        p1 = a1 - s1 * (a1 - m1) + (l10 * e0 + l11 * e1)
        p2 = a2 - s2 * (a2 - m2) + (l20 * e0 + l21 * e1 + l22 * e2)
        p3 = a3 - s3 * (a3 - m3) + (l30 * e0 + l31 * e1 + l32 * e2 + l33 * e3)
        p4 = a4 - s4 * (a4 - m4) + (l40 * e0 + l41 * e1 + l42 * e2 + l43 * e3 + l44 * e4)
        p5 = a5 - s5 * (a5 - m5) + (l50 * e0 + l51 * e1 + l52 * e2 + l53 * e3 + l54 * e4 + l55 * e5)
        p6 = (
            a6
            - s6 * (a6 - m6)
            + (l60 * e0 + l61 * e1 + l62 * e2 + l63 * e3 + l64 * e4 + l65 * e5 + l66 * e6)
        )
        d0, d1, d2, d3 = p0 - y0, p1 - y1, p2 - y2, p3 - y3
        d4, d5, d6 = p4 - y4, p5 - y5, p6 - y6
        lp = 0.0
        lp -= k0 * d0 * d0
        lp -= k1 * d1 * d1
        lp -= k2 * d2 * d2
        lp -= k3 * d3 * d3
        lp -= k4 * d4 * d4
        lp -= k5 * d5 * d5
        lp -= k6 * d6 * d6
        inside = (
            (lo0 < p0 < hi0)
            & (lo1 < p1 < hi1)
            & (lo2 < p2 < hi2)
            & (lo3 < p3 < hi3)
            & (lo4 < p4 < hi4)
            & (lo5 < p5 < hi5)
            & (lo6 < p6 < hi6)
        )
        # A proposal outside the bounds (or not finite) is never taken.
        take = inside & (-exponentials[i] < lp - ll[i])
        accepted[i] = take
        x[0, i] = p0 if take else a0
        x[1, i] = p1 if take else a1
        x[2, i] = p2 if take else a2
        x[3, i] = p3 if take else a3
        x[4, i] = p4 if take else a4
        x[5, i] = p5 if take else a5
        x[6, i] = p6 if take else a6
