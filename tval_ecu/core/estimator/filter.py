r"""The regularized particle filter with sensor-driven retrogressive resampling.

Augmented state per particle (paper eq. abssystdyn):
:math:`\chi = [v, \omega_f, \omega_r, B, C, D, E]`, stored as a (7, N) array. One call of
:meth:`ParticleFilter.step` is one ECU cycle:

1. **Retrogressive reset** (paper Algorithm retro): if the rain/light sensor's surface
   state differs from the previous cycle's, or the previous cycle's change test (step 6)
   fired, the parameter rows and the weights go back to their initial draws
   :math:`\Theta_0^i, w_0^i`; the vehicle states are kept.
2. **Prediction** with the 3-DOF model (:mod:`.model`) and the torques applied over the
   last cycle, in ``substeps_tval`` sub-steps after a cycle in which TVAL acted (the
   rear wheel near its tyre's peak, where one 10 ms step of the first-order method
   errs most) and ``substeps`` otherwise, with the normal loads of the body's heave and
   pitch (:mod:`.loads`, driven by the axles' friction of the cycle before), plus
   Gaussian process noise on the states (the prediction model is simpler than the car:
   one tyre for four wheels, no relaxation, no actuator lag). The parameters take a random walk
   (diffusion), :math:`\theta \mathrel{+}= \sigma\sqrt{\Delta t}\,\varepsilon\,\theta`
   for B, C and D (relative: a road's grip changes by a fraction of itself) and
   :math:`\sigma\sqrt{\Delta t}\,\varepsilon` for E, reflected at the prior box, with
   :math:`\sigma` = ``diffusion_per_sqrt_s`` (0.5 %/sqrt(s): a D known to 1 % is known to
   3.2 % after 36 s in which nothing is learnt, 8.7 % after 5 min; 1 %/sqrt(s) cost the
   learning cycles accuracy, as the walk also forgets what a cycle has just measured:
   docs/estimator.md). Roads do change under a
   car without a step the rain sensor sees (water film, temperature, dust and wear
   along a road); without the walk a belief that has stopped learning keeps the width
   it had when it last learnt, however long ago that was, and reads as knowledge the
   filter no longer has. Abrupt changes are the resets' (steps 1 and 6).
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
   D's bounds for safety functions are its weighted 5 % and 95 % quantiles, rounded
   outwards to a 4,096th of D's range (:func:`~.smc.weighted_quantile_bounds`). The
   belief is *at the prior's edge* when more than half its weight lies within 2 % of the
   range of one bound of B, C, D or E (E's top, E <= 1, is a physical limit and does not
   count): the truth may then lie outside the box, where no particle can follow, and
   the bounds become the prior's whole D range.
6. **Change test** (:func:`_change_test`): a road change the rain sensor does not see
   shows in the wheel speeds as slip the belief does not predict. Page's CUSUM over the
   normalised innovations of the axles' mean wheel speed, signed by the axle's force so
   that less grip than believed counts up one sum and more grip the other, taken about
   the innovations' own 2 s mean (the model's bias, which moves with the driving), with
   drift ``change_drift`` (k) and threshold ``change_threshold`` (h); it runs only while
   D is known to 10 % of itself, above 5 m/s, when the caller says so (the ECU: after
   1 s without TVAL), and warms up for 2 s whenever it restarts. For independent N(0, 1)
   innovations, k = 0.5 and h = 12 give an average run length of about 10^6 cycles
   between false alarms on one side (Siegmund's approximation,
   :math:`(e^{2k(h + 1.166)} - 2k(h + 1.166) - 1) / (2k^2)`), about 5,000 s at the 10 ms
   period for the two (the innovations of a model that is not the car are neither
   independent nor N(0, 1): the bench measures the rate), and a shift of 1.5 standard
   deviations is found in about :math:`h / (1.5 - k)` = 12 cycles. When either sum
   passes h, the next step begins with the retrogressive reset of step 1 (and both sums
   restart from 0); every reset restarts them.

Robustness: a non-finite measurement is left out; particles whose prediction is not
finite get zero weight; if every fresh measurement has been gated out for
``reinit_after_steps`` cycles in a row (the filter has lost the car), or no particle has
a finite weight, the filter re-initialises: parameters to their initial draws, states
around the latest measurements. Every such event is counted and reported.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from tval_ecu import jit
from tval_ecu.core.estimator.belief import N_DIMS, N_STATES, PARAM_ROWS, STATE_ROWS, Belief, Row
from tval_ecu.core.estimator.loads import STATIC, BodyState, SuspensionModel
from tval_ecu.core.estimator.model import MAX_SUBSTEPS, LongitudinalModel, PredictOutput
from tval_ecu.core.estimator.smc import (
    add_log_likelihood,
    dot,
    edge_mass,
    gather_columns,
    kernel_bandwidth,
    regularization_factor,
    shift_and_normalise,
    subsample_cov,
    systematic_resample,
    weighted_mean_var,
    weighted_quantile_bounds,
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
#: The one-sided probability of D's published bounds: its 5 % and 95 % quantiles.
BOUND_PROBABILITY = 0.05
#: Bins of D's range in which its quantiles are found (:func:`~.smc.weighted_quantile_bounds`):
#: 4,096 over [0.05, 1.6], 0.000378 each.
QUANTILE_BINS = 4096
#: The belief is at the prior's edge when more than :data:`EDGE_MASS` of its weight lies
#: within :data:`EDGE_MARGIN` of the range from one bound of a parameter.
EDGE_MARGIN = 0.02
EDGE_MASS = 0.5
#: Bounds of the box that are physical limits, not the prior's choice (low, high per
#: parameter row B, C, D, E): E <= 1 (``tval_ecu/core/prior.py``). A belief there is
#: not at the prior's edge.
_PHYSICAL_BOUNDS = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
#: Parameter rows whose diffusion is relative (B, C and D: positive and scale-free) or
#: absolute (E, of order 1 and crossing zero).
_RELATIVE_DIFFUSION = np.array([1.0, 1.0, 1.0, 0.0])
#: An axle enters the change test only while its estimated friction is at least this
#: (in either direction): below it the slip, and with it the test, says nothing of D.
CHANGE_MIN_MU = 0.02
#: The change test runs only while D's standard deviation is at most this fraction of its
#: mean: a belief still learning follows the data by itself, and the innovations of a
#: diffuse cloud (a mixture whose mean moves as it learns) are neither centred nor
#: independent.
CHANGE_MAX_REL_STD = 0.1
#: The change test's innovations are clipped to this many standard deviations (a
#: Huber-type CUSUM): a short transient the model does not follow (a torque step) adds at
#: most this much per cycle, where a change of the road shifts every cycle's innovation.
CHANGE_CLIP_SD = 3.0
#: Sub-steps of the body's heave and pitch per cycle (:mod:`.loads`): 2 ms, the body
#: modes' 1-2 Hz resolved many times over.
BODY_SUBSTEPS = 5
#: Time constant (s) of the slow mean of the innovations that the change test is taken
#: about (:func:`_change_test`).
CHANGE_BIAS_TIME_S = 2.0
#: The change test runs only at or above this estimated speed (m/s): below it the slip,
#: a difference of two nearly equal speeds over a small one, is dominated by noise.
CHANGE_MIN_SPEED_M_S = 5.0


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
    diffusion_per_sqrt_s: float = 0.005
    change_drift: float = 0.5
    change_threshold: float = 12.0
    substeps: int = 1
    substeps_tval: int = 1

    def __post_init__(self) -> None:
        if self.n_particles < 10:
            raise ValueError(f"n_particles = {self.n_particles} must be >= 10")
        if not 0.0 < self.resample_threshold <= 1.0:
            raise ValueError(f"resample_threshold = {self.resample_threshold} must be in (0, 1]")
        for name in (
            "gnss_variance_m2_s2",
            "wheel_speed_variance_rad2_s2",
            "gate_sigma",
            "change_threshold",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} = {value} must be > 0")
        for name in ("substeps", "substeps_tval"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{name} = {value!r} must be an integer")
            if not 1 <= value <= MAX_SUBSTEPS:
                raise ValueError(f"{name} = {value} must be in 1..{MAX_SUBSTEPS}")
        for name in ("process_sd_v_m_s", "process_sd_omega_rad_s", "diffusion_per_sqrt_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} = {value} must be >= 0")
        if not (math.isfinite(self.change_drift) and self.change_drift >= 0.0):
            raise ValueError(f"change_drift = {self.change_drift} must be >= 0")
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
    peak_mu_p05: float
    """D's 5 % quantile (rounded down; the prior's lowest D at the prior's edge)."""
    peak_mu_p95: float
    """D's 95 % quantile (rounded up; the prior's highest D at the prior's edge)."""
    fz_front_n: float
    fz_rear_n: float
    next_fz_n: tuple[float, float]
    """The wheel loads (front, rear; N per wheel) the next cycle's prediction takes."""
    fmax_rear_mean_n: float
    fmax_rear_var_n2: float
    ess: float
    resampled: bool
    reinitialised: bool
    retro_reset: bool
    rejected_measurements: int
    prior_edge: bool
    """The belief is at the prior's edge (module docstring, step 5)."""
    change_detected: bool
    """The change test fired this cycle (module docstring, step 6): the next resets."""
    change_statistic: float
    """The larger of the two CUSUM sums after this cycle (>= 0)."""


@dataclass(frozen=True, slots=True)
class FilterCounters:
    """Events since start."""

    steps: int = 0
    resamples: int = 0
    reinits: int = 0
    retro_resets: int = 0
    rejected_measurements: int = 0
    mh_accepted: int = 0
    mh_proposed: int = 0
    prior_edge_events: int = 0
    """Cycles at which the belief reached the prior's edge (was not there the cycle before)."""
    change_detections: int = 0


class ChangeTest(NamedTuple):
    """The change test between two cycles (module docstring, step 6; :func:`_change_test`)."""

    plus: float = 0.0
    """S+: the CUSUM sum of less grip than believed."""
    minus: float = 0.0
    """S-: the CUSUM sum of more grip than believed."""
    bias: float = 0.0
    """m: the slow mean of the innovations that the sums are taken about."""
    cycles: int = 0
    """Cycles the test has run since it last (re)started (its warm-up)."""
    pattern: int = 0
    """Which axles were in the test and in which direction their force acted."""

    def restarted(self) -> ChangeTest:
        """The test stopped: the sums at 0 and a new warm-up, the slow mean kept."""
        return ChangeTest(bias=self.bias, pattern=self.pattern)


_NEW_TEST = ChangeTest()


@dataclass(frozen=True, slots=True)
class FilterState:
    """The filter between two cycles, as a value.

    :meth:`ParticleFilter.step` takes one and returns the next without writing into it:
    each step works on its own copy of the cloud and its weights and returns new arrays
    (``theta0`` is never written, so the states share it). The generator's state is
    kept as numpy's bit-generator state dictionary.
    """

    particles: FloatArray
    """The (7, N) cloud (rows :class:`~.belief.Row`); (7, 0) before initialisation."""
    log_weights: FloatArray
    weights: FloatArray
    """The normalised weights after the last step."""
    theta0: FloatArray
    """The parameters' initial draws (4, N): what a reset returns to."""
    rng_state: Mapping[str, Any]
    """The filter's own generator, as ``np.random.BitGenerator.state``."""
    counters: FilterCounters = FilterCounters()
    initialised: bool = False
    pending: _PendingMove | None = None
    """The previous step's move of its resampled cloud (module docstring, step 4)."""
    rain_state: str | None = None
    """The rain/light sensor's surface state at the last step that had one."""
    body: BodyState = STATIC
    """The car's heave and pitch at this step's start (:mod:`.loads`): its loads."""
    axle_mu: tuple[float, float] = (0.0, 0.0)
    """The friction the axles used over the last step (front, rear): the jacking forces."""
    gated_steps: int = 0
    """Steps in a row in which every fresh measurement was gated out."""
    change: ChangeTest = _NEW_TEST
    """The change test's state (step 6, :func:`_change_test`)."""
    change_pending: bool = False
    """The last step's change test fired: this step begins with the reset."""
    at_edge: bool = False
    """The last step's belief was at the prior's edge."""

    @classmethod
    def unstarted(cls, rng: np.random.Generator) -> FilterState:
        """The state before :meth:`ParticleFilter.initialise`, with the filter's generator.

        ``rng`` is not advanced: its state is copied.
        """
        empty = np.empty((N_DIMS, 0))
        return cls(empty, np.empty(0), np.empty(0), empty[PARAM_ROWS], rng.bit_generator.state)


@dataclass(slots=True)
class _Cloud:
    """One step's working copy of the cloud (written in place within the step only)."""

    x: FloatArray
    log_weights: FloatArray
    weights: FloatArray
    """The previous step's normalised weights until the update (uniform after a reset)."""


class ParticleFilter:
    """The filter's computation (module docstring) for one model and one set of settings.

    It keeps nothing between calls: the state is the :class:`FilterState` value that
    :meth:`initialise` and :meth:`step` take and return. Its mutable members are scratch
    space whose contents never outlive a call and are never part of what a call returns:
    a generator per bit-generator kind (set from the state's ``rng_state`` at the start
    of a call and read back at its end, so that no generator is built per cycle), and
    the buffers of the prediction's per-particle outputs, the draws and the move's
    decisions (so that a cycle allocates only the arrays it returns). One object serves
    one caller at a time.

    Parameters
    ----------
    model
        Prediction model (vehicle data).
    params
        Filter settings.
    """

    def __init__(self, model: LongitudinalModel, params: EstimatorParams) -> None:
        self.model = model
        self.params = params
        self.suspension = SuspensionModel(model.vehicle)
        self.bandwidth = kernel_bandwidth(params.n_particles, N_DIMS)
        self._process_sd = np.array(
            [params.process_sd_v_m_s, params.process_sd_omega_rad_s, params.process_sd_omega_rad_s]
        )
        self._shrink_rows = np.zeros(N_DIMS)
        self._shrink_rows[PARAM_ROWS] = 1.0 - math.sqrt(1.0 - self.bandwidth * self.bandwidth)
        self._floor_sd = 1e-3 * (_BOX[:, 1] - _BOX[:, 0])
        self._scratch_rngs: dict[str, np.random.Generator] = {}
        n = params.n_particles
        self._pred = PredictOutput(np.empty(n), np.empty(n), np.empty(n))
        self._normals = np.empty((N_DIMS, n), dtype=np.float32)
        self._exponentials = np.empty(n, dtype=np.float32)
        self._accepted = np.empty(n, dtype=np.bool_)
        self._bins = np.empty(QUANTILE_BINS)

    def _generator(self, rng_state: Mapping[str, Any]) -> np.random.Generator:
        """The scratch generator of this state's kind, set to the state's position."""
        kind = str(rng_state["bit_generator"])
        rng = self._scratch_rngs.get(kind)
        if rng is None:
            rng = np.random.Generator(getattr(np.random, kind)(0))
            self._scratch_rngs[kind] = rng
        rng.bit_generator.state = rng_state
        return rng

    def _uniform(self) -> FloatArray:
        n = self.params.n_particles
        return np.full(n, 1.0 / n)

    # -- initialisation -----------------------------------------------------------------

    def initialise(self, state: FilterState, meas: Measurements) -> FilterState:
        """Draw the initial cloud: parameters and states from the prior box (Table init).

        A state whose measurement lies outside the box's state range (the ECU started
        while the car was already moving faster) is drawn around the measurement instead.
        """
        n = self.params.n_particles
        rng = self._generator(state.rng_state)
        lo, hi = _BOX[:, 0:1], _BOX[:, 1:2]
        x = lo + (hi - lo) * rng.random((N_DIMS, n))
        theta0 = x[PARAM_ROWS].copy()
        self._states_from(x, meas, rng, only_outside_box=True)
        return replace(
            state,
            particles=x,
            log_weights=np.zeros(n),
            weights=self._uniform(),
            theta0=theta0,
            rng_state=rng.bit_generator.state,
            initialised=True,
            pending=None,
            gated_steps=0,
        )

    def _states_from(
        self, x: FloatArray, meas: Measurements, rng: np.random.Generator, only_outside_box: bool
    ) -> None:
        """Draw the state rows of ``x`` around the measurements, in place."""
        n = self.params.n_particles
        p = self.params
        values: list[tuple[Row, float, float]] = []
        if meas.speed_m_s is not None and math.isfinite(meas.speed_m_s):
            values.append((Row.SPEED, meas.speed_m_s, p.gnss_variance_m2_s2))
        if meas.wheel_speeds_rad_s is not None:
            w = meas.wheel_speeds_rad_s
            for row, pair in ((Row.OMEGA_FRONT, w[0:2]), (Row.OMEGA_REAR, w[2:4])):
                good = [v for v in pair if math.isfinite(v)]
                if good:
                    values.append((row, sum(good) / len(good), p.wheel_speed_variance_rad2_s2))
        for row, y, var in values:
            lo, hi = _BOX[row]
            if only_outside_box and lo <= y <= hi:
                continue
            x[row] = y + math.sqrt(var) * rng.standard_normal(n)

    def _reset(self, cloud: _Cloud, theta0: FloatArray) -> None:
        r"""Paper Algorithm retro: :math:`\Theta^i \gets \Theta^i_0`, :math:`w^i \gets w^i_0`."""
        cloud.x[PARAM_ROWS] = theta0
        cloud.log_weights[:] = 0.0
        cloud.weights = self._uniform()

    # -- one cycle ----------------------------------------------------------------------

    def _gate(
        self, meas: Measurements, cloud: _Cloud
    ) -> tuple[list[_Item], int, tuple[FloatArray, FloatArray] | None]:
        r"""The fresh measurements that pass the gate, how many did not, and the prediction.

        A measurement is gated out when it is not finite or lies more than
        ``gate_sigma`` predictive standard deviations :math:`\sqrt{r + \sigma^2_x}` from
        the predicted weighted mean. The prediction's weighted mean and variance of the
        state rows are returned too (None: no fresh measurement).
        """
        p = self.params
        items: list[_Item] = []
        if meas.speed_m_s is not None:
            items.append((Row.SPEED, meas.speed_m_s, p.gnss_variance_m2_s2))
        if meas.wheel_speeds_rad_s is not None:
            for i, y in enumerate(meas.wheel_speeds_rad_s):
                row = Row.OMEGA_FRONT if i < 2 else Row.OMEGA_REAR
                items.append((row, y, p.wheel_speed_variance_rad2_s2))
        if not items:
            return [], 0, None
        mean, var = weighted_mean_var(cloud.x[STATE_ROWS], cloud.weights)
        used = [
            (row, y, r)
            for row, y, r in items
            if math.isfinite(y) and abs(y - mean[row]) <= p.gate_sigma * math.sqrt(r + var[row])
        ]
        return used, len(items) - len(used), (mean, var)

    def _move(self, x: FloatArray, pending: _PendingMove, rng: np.random.Generator) -> int:
        """The previous step's move of its resampled cloud, in place; the accepted count."""
        kernel = MoveKernel(pending.chol, pending.mean, self._shrink_rows)
        bounds = (_MOVE_LOW, _MOVE_HIGH)
        draws = (self._normals, self._exponentials)
        move(x, pending.log_target, pending.target, bounds, kernel, rng, self._accepted, draws)
        return int(np.count_nonzero(self._accepted))

    def step(
        self,
        state: FilterState,
        meas: Measurements,
        torque_front_nm: float,
        torque_rear_nm: float,
        dt_s: float,
        rain_state: str | None,
        change_test: bool = True,
        tval_acting: bool = False,
    ) -> tuple[Estimate, FilterState]:
        """One cycle (module docstring) from ``state``, which is not written.

        Parameters
        ----------
        state
            The filter after the previous cycle (:meth:`initialise` first).
        meas
            Measurements fresh this cycle.
        torque_front_nm, torque_rear_nm
            Mean wheel torque per axle applied over the last cycle.
        dt_s
            Time since the last step (s).
        rain_state
            The rain/light sensor's surface state (None: not available).
        change_test
            Whether the change test runs this cycle (step 6); off, its sums restart.
        tval_acting
            Whether TVAL's action was in the torques of the last cycle: the prediction
            then takes ``substeps_tval`` sub-steps (the wheels near the tyre's peak),
            else ``substeps`` (step 2).

        Returns
        -------
        estimate, state
            The estimates of this cycle and the filter's next state.
        """
        if not state.initialised:
            raise RuntimeError("ParticleFilter.step before initialise")
        rng = self._generator(state.rng_state)
        cloud = _Cloud(state.particles.copy(), state.log_weights.copy(), state.weights)
        accepted = 0 if state.pending is None else self._move(cloud.x, state.pending, rng)
        rain_change = rain_state is not None and state.rain_state not in (None, rain_state)
        retro = rain_change or state.change_pending
        if retro:
            self._reset(cloud, state.theta0)
        axle_f, axle_r = self.suspension.axle_loads_n(state.body, *state.axle_mu)
        fz_f, fz_r = 0.5 * axle_f, 0.5 * axle_r
        torques = (torque_front_nm, torque_rear_nm)
        substeps = self.params.substeps_tval if tval_acting else self.params.substeps
        pred = self._predict(cloud.x, torques, (fz_f, fz_r), (dt_s, substeps), rng)
        items, rejected, predicted = self._gate(meas, cloud)
        target = _quadratic_target(items)
        ll = log_likelihood(cloud.x, *target, _FINITE_LOW, _FINITE_HIGH)  # -inf: not finite
        # Steps in a row in which every fresh measurement was gated out.
        gated = 0 if items else state.gated_steps + (rejected > 0)
        ess = self._update(cloud, ll, lost=gated >= self.params.reinit_after_steps)
        lost = ess is None
        if ess is None:  # lost: re-initialise around the measurements
            self._reset(cloud, state.theta0)
            self._states_from(cloud.x, meas, rng, only_outside_box=False)
            gated = 0
            pred = self.model.predict(cloud.x.copy(), *torques, fz_f, fz_r, 0.0, self._pred)
            ess = float(self.params.n_particles)
        moments = _Moments.of(cloud, pred, fz_f, fz_r)
        bounds, at_edge = self._bounds(cloud)
        test = state.change.restarted() if retro or lost or not change_test else state.change
        if change_test:
            test = _change_test(test, items, predicted, moments, (self.params, dt_s))
        statistic = max(test.plus, test.minus)
        detected = statistic > self.params.change_threshold
        pending = None if lost else self._resample(cloud, ess, (ll, target), moments, rng)
        events = _Events(pending is not None, lost, retro, rejected, at_edge, detected, statistic)
        proposed = 0 if state.pending is None else cloud.x.shape[1]
        counters = events.counted(state.counters, (accepted, proposed), not state.at_edge)
        rain = rain_state if rain_state is not None else state.rain_state
        axle_mu = (moments.mu_front, moments.mu_rear)
        body = self.suspension.advance(state.body, *axle_mu, dt_s, BODY_SUBSTEPS)
        next_f, next_r = self.suspension.axle_loads_n(body, *axle_mu)
        next_fz = (0.5 * next_f, 0.5 * next_r)
        after = FilterState(
            cloud.x, cloud.log_weights, cloud.weights, state.theta0, rng.bit_generator.state,
            counters, True, pending, rain, body, axle_mu, gated,
            test.restarted() if detected else test, detected, at_edge,
        )  # fmt: skip
        return moments.estimate(cloud, ess, (bounds, next_fz), events), after

    def _bounds(self, cloud: _Cloud) -> tuple[tuple[float, float], bool]:
        """D's published bounds and whether the belief is at the prior's edge (step 5)."""
        w = cloud.weights
        at_edge = edge_mass(cloud.x[PARAM_ROWS], w, _BOX[PARAM_ROWS], EDGE_MARGIN, _PHYSICAL_BOUNDS)
        d_low, d_high = _BOX[Row.D]
        if at_edge > EDGE_MASS:
            return (float(d_low), float(d_high)), True
        d = cloud.x[Row.D]
        return weighted_quantile_bounds(d, w, d_low, d_high, BOUND_PROBABILITY, self._bins), False

    def _update(self, cloud: _Cloud, ll: FloatArray, lost: bool) -> float | None:
        r"""The weights' update with this cycle's log-likelihood, in ``cloud``; the ESS.

        :math:`\ell^i \mathrel{+}= \log p(y \mid x^i)`, shifted by the maximum and
        normalised. None (nothing updated) when the filter has lost the car: ``lost``
        (every measurement gated out for ``reinit_after_steps`` cycles), or no particle
        with a finite likelihood.
        """
        if lost:
            return None
        top = add_log_likelihood(cloud.log_weights, ll)
        if not math.isfinite(top):
            return None
        cloud.weights = np.empty(self.params.n_particles)
        return shift_and_normalise(cloud.log_weights, top, cloud.weights)

    def _predict(
        self,
        x: FloatArray,
        torques_nm: tuple[float, float],
        loads_n: tuple[float, float],
        interval: tuple[float, int],
        rng: np.random.Generator,
    ) -> PredictOutput:
        """Prediction (module docstring, step 2) in place, with the states' process noise.

        ``interval`` is the cycle's (dt_s, sub-steps).
        """
        dt_s, substeps = interval
        pred = self.model.predict(x, *torques_nm, *loads_n, dt_s, self._pred, substeps)
        p = self.params
        if p.process_sd_v_m_s > 0.0 or p.process_sd_omega_rad_s > 0.0:
            eps = standard_normal(rng, self._normals[STATE_ROWS])
            _add_state_noise(x, eps, self._process_sd)
        if p.diffusion_per_sqrt_s > 0.0 and dt_s > 0.0:
            eps = standard_normal(rng, self._normals[PARAM_ROWS])
            sd = p.diffusion_per_sqrt_s * math.sqrt(dt_s)
            _diffuse(x[PARAM_ROWS], eps, (sd, _RELATIVE_DIFFUSION), _BOX[PARAM_ROWS])
        return pred

    def _resample(
        self,
        cloud: _Cloud,
        ess: float,
        likelihood: tuple[FloatArray, tuple[FloatArray, FloatArray]],
        moments: _Moments,
        rng: np.random.Generator,
    ) -> _PendingMove | None:
        """Resampling when :math:`N_{eff} < K_o N` (module docstring, step 4), in ``cloud``.

        ``likelihood`` is this cycle's log-likelihood per particle and its target (the
        move's). The resampled cloud replaces ``cloud.x`` with uniform weights; its move
        waits for the next step (returned; None: no resampling).
        """
        n = self.params.n_particles
        if ess >= self.params.resample_threshold * n:
            return None
        idx = systematic_resample(cloud.weights, rng)
        resampled = np.empty_like(cloud.x)
        gather_columns(cloud.x, idx, resampled)
        cloud.x = resampled
        cov = subsample_cov(resampled, moments.mean, COV_SAMPLE_SIZE)
        chol = regularization_factor(cov, self._floor_sd, self.bandwidth)
        cloud.log_weights = np.zeros(n)
        cloud.weights = self._uniform()
        ll, target = likelihood
        return _PendingMove(ll[idx], target, chol, moments.mean)


@dataclass(frozen=True, slots=True)
class _Moments:
    """The step's estimates from the weighted cloud before any resampling (step 5)."""

    mean: FloatArray
    var: FloatArray
    mu_front: float
    mu_rear: float
    fz_front_n: float
    fz_rear_n: float

    @classmethod
    def of(cls, cloud: _Cloud, pred: PredictOutput, fz_f: float, fz_r: float) -> _Moments:
        """The friction over this cycle's prediction, and the moments."""
        w = cloud.weights
        mu_front = dot(pred.mu_front, w)
        mu_rear = dot(pred.mu_rear, w)
        mean, var = weighted_mean_var(cloud.x, w)
        return cls(mean, var, mu_front, mu_rear, fz_f, fz_r)

    def estimate(
        self,
        cloud: _Cloud,
        ess: float,
        ahead: tuple[tuple[float, float], tuple[float, float]],
        events: _Events,
    ) -> Estimate:
        """The :class:`Estimate` (paper eq. exp), with the cloud after any resampling.

        ``ahead`` is D's bounds and the next cycle's wheel loads.
        """
        bounds, next_fz = ahead
        d_mean, d_var = float(self.mean[Row.D]), float(self.var[Row.D])
        fz_r = self.fz_rear_n
        return Estimate(
            belief=Belief(cloud.x, cloud.weights, self.mean, bounds),
            mean=self.mean,
            var=self.var,
            mu_front=self.mu_front,
            mu_rear=self.mu_rear,
            peak_mu=d_mean,
            peak_mu_std=math.sqrt(d_var),
            peak_mu_p05=bounds[0],
            peak_mu_p95=bounds[1],
            fz_front_n=self.fz_front_n,
            fz_rear_n=fz_r,
            next_fz_n=next_fz,
            fmax_rear_mean_n=d_mean * fz_r,
            fmax_rear_var_n2=d_var * fz_r * fz_r,
            ess=ess,
            resampled=events.resampled,
            reinitialised=events.reinitialised,
            retro_reset=events.retro_reset,
            rejected_measurements=events.rejected,
            prior_edge=events.prior_edge,
            change_detected=events.change_detected,
            change_statistic=events.change_statistic,
        )


class _Events(NamedTuple):
    """What happened in one step, as the :class:`Estimate` reports it."""

    resampled: bool
    reinitialised: bool
    retro_reset: bool
    rejected: int
    prior_edge: bool
    change_detected: bool
    change_statistic: float

    def counted(
        self, before: FilterCounters, moves: tuple[int, int], edge_is_new: bool
    ) -> FilterCounters:
        """The counters after this step.

        ``moves`` are the move's accepted and proposed particles, ``edge_is_new`` whether
        the step before was not at the prior's edge.
        """
        c = before
        return FilterCounters(
            steps=c.steps + 1,
            resamples=c.resamples + self.resampled,
            reinits=c.reinits + self.reinitialised,
            retro_resets=c.retro_resets + self.retro_reset,
            rejected_measurements=c.rejected_measurements + self.rejected,
            mh_accepted=c.mh_accepted + moves[0],
            mh_proposed=c.mh_proposed + moves[1],
            prior_edge_events=c.prior_edge_events + (self.prior_edge and edge_is_new),
            change_detections=c.change_detections + self.change_detected,
        )


def _change_test(
    test: ChangeTest,
    items: list[_Item],
    predicted: tuple[FloatArray, FloatArray] | None,
    moments: _Moments,
    settings: tuple[EstimatorParams, float],
) -> ChangeTest:
    r"""The change test's state after this step (module docstring, step 6).

    Per axle j with :math:`|\hat\mu_j| \ge \mu_{min}` (:data:`CHANGE_MIN_MU`) and
    :math:`n_j \ge 1` fresh wheel speeds that passed the gate, the normalised innovation
    of their mean, signed so that it is positive when the wheels slip more than the
    belief predicts (less grip):

    .. math::

        g_j = \operatorname{sign}(\hat\mu_j)\,
              \frac{\bar y_j - \hat\omega_j}{\sqrt{r / n_j + \sigma^2_{\omega_j}}},
        \qquad z = \frac{1}{\sqrt{J}} \sum_j g_j

    with :math:`\hat\omega_j, \sigma^2_{\omega_j}` the prediction's weighted mean and
    variance. The model is not the car: its innovations have a bias that moves slowly
    with the driving (a few tenths of a standard deviation on the bench's plant), and a
    test about zero would count it up to a false alarm every few seconds. So the test
    is taken about their slow mean m, an exponential average over
    :data:`CHANGE_BIAS_TIME_S` (:math:`m \gets m + (\Delta t / \tau)(z - m)`, after the
    sums' update): a change of the road moves the innovations at once, the bias does not.
    With :math:`e = \mathrm{clip}(z - m, \pm` :data:`CHANGE_CLIP_SD`:math:`)`, Page's two
    one-sided sums with drift k, :math:`S^+ \gets \max(0, S^+ + e - k)`,
    :math:`S^- \gets \max(0, S^- - e - k)`, held at 0 for the first :math:`\tau` of
    cycles after the test (re)starts, while m is the plain mean of those cycles'
    innovations (the bias of the present driving), and the exponential average after.
    The bias depends on how the car is driven, so the test restarts (a new warm-up,
    m kept) whenever the axles in it or the direction of their force change (driving to
    braking); it stops (the same restart) below :data:`CHANGE_MIN_SPEED_M_S` and while
    D is not yet known to :data:`CHANGE_MAX_REL_STD`. A step without an axle in the
    test leaves everything as it is. ``settings`` are the filter's settings (k) and
    the step's length :math:`\Delta t`.
    """
    params, dt_s = settings
    d_mean, d_var = float(moments.mean[Row.D]), float(moments.var[Row.D])
    known = math.sqrt(d_var) <= CHANGE_MAX_REL_STD * d_mean
    if not (known and moments.mean[Row.SPEED] >= CHANGE_MIN_SPEED_M_S):
        return test.restarted()
    if predicted is None:
        return test
    mean, var = predicted
    mus = ((Row.OMEGA_FRONT, moments.mu_front), (Row.OMEGA_REAR, moments.mu_rear))
    total, axles, pattern = 0.0, 0, 0
    for place, (row, mu) in enumerate(mus):
        ys = [(y, r) for r_row, y, r in items if r_row == row]
        if not ys or abs(mu) < CHANGE_MIN_MU:
            continue
        n = len(ys)
        y_bar = sum(y for y, _ in ys) / n
        sd = math.sqrt(ys[0][1] / n + float(var[row]))
        sign = 1.0 if mu > 0.0 else -1.0
        total += sign * (y_bar - float(mean[row])) / sd
        axles += 1
        pattern += (1 if mu > 0.0 else 2) * 3**place
    if axles == 0:
        return test
    if pattern != test.pattern:
        test = ChangeTest(bias=test.bias, pattern=pattern)
    z = total / math.sqrt(axles)
    e = min(max(z - test.bias, -CHANGE_CLIP_SD), CHANGE_CLIP_SD)
    k = params.change_drift
    gain = min(dt_s / CHANGE_BIAS_TIME_S, 1.0)
    if test.cycles * gain < 1.0:  # warming up: m is the mean of the warm-up's innovations
        bias = test.bias + (z - test.bias) / (test.cycles + 1)
        return ChangeTest(0.0, 0.0, bias, test.cycles + 1, pattern)
    bias = test.bias + gain * (z - test.bias)
    plus, minus = max(0.0, test.plus + e - k), max(0.0, test.minus - e - k)
    return ChangeTest(plus, minus, bias, test.cycles, pattern)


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


@jit.kernel
def _diffuse(
    x: FloatArray,
    eps: npt.NDArray[np.float32],
    sd: tuple[float, FloatArray],
    box: FloatArray,
) -> None:
    r"""The parameters' random walk (module docstring, step 2), in place, inside the box.

    :math:`\theta_{r,i} \mathrel{+}= \sigma \varepsilon_{r,i} (\theta_{r,i})^{[r\ relative]}`
    (``sd`` is :math:`\sigma` and the per-row flag, 1.0 relative, 0.0 absolute), a step
    across a bound of ``box`` (rows' low, high) reflected back into it.
    """
    s, relative = sd
    for r in range(x.shape[0]):
        lo, hi, rel = box[r, 0], box[r, 1], relative[r]
        for i in range(x.shape[1]):
            v = x[r, i]
            v += s * np.float64(eps[r, i]) * (rel * v + (1.0 - rel))
            v = 2.0 * lo - v if v < lo else v
            v = 2.0 * hi - v if v > hi else v
            x[r, i] = min(max(v, lo), hi)


class MoveKernel(NamedTuple):
    """The move's kernel: factor, centre and shrinkage (module docstring, step 4)."""

    chol: FloatArray
    """The (7, 7) lower-triangular kernel factor L."""
    mean: FloatArray
    """The centres' shrinkage target :math:`\\bar x` per row."""
    shrink: FloatArray
    """The shrinkage s per row (0 for the states)."""


def move(
    particles: FloatArray,
    log_target: FloatArray,
    target: tuple[FloatArray, FloatArray],
    bounds: tuple[FloatArray, FloatArray],
    kernel: MoveKernel,
    rng: np.random.Generator,
    accepted: npt.NDArray[np.bool_],
    draws: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]] | None = None,
) -> None:
    r"""Jitter every particle with the kernel and accept it by Metropolis-Hastings, in place.

    The step's move (module docstring, step 4; :func:`_move_kernel`). ``particles``
    (7, N), C-contiguous; ``log_target`` its :func:`log_likelihood` under ``target``
    (k, y-bar per row, :func:`_quadratic_target`) and ``bounds`` (low, high per row);
    ``kernel`` the factor L and the centres' :math:`\bar x` and s. The draws (7 normals
    and one exponential per particle) come from ``rng`` (:mod:`tval_ecu.core.noise`),
    into the float32 buffers ``draws`` ((7, N) and (N,)) where given; ``accepted`` (N,) is
    set to the decisions.
    """
    if particles.shape[0] != N_DIMS or not particles.flags.c_contiguous:
        raise ValueError("particles must be a C-contiguous (7, N) array")
    n = particles.shape[1]
    if draws is None:
        draws = np.empty((N_DIMS, n), dtype=np.float32), np.empty(n, dtype=np.float32)
    normals, exponentials = draws
    standard_normal(rng, normals)
    standard_exponential(rng, exponentials)

    def values(a: FloatArray) -> tuple[float, ...]:
        return tuple(float(v) for v in a)

    constants = (
        values(target[0]), values(target[1]), values(bounds[0]), values(bounds[1]),
        values(kernel.chol[_TRIL]), values(kernel.mean), values(kernel.shrink),
    )  # fmt: skip
    _move_kernel(particles, log_target, constants, normals, exponentials, accepted)


@jit.kernel
def _move_kernel(
    x: FloatArray,
    ll: FloatArray,
    constants: tuple[tuple[float, ...], ...],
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
    :math:`-\infty` outside (:func:`log_likelihood`; ``ll`` holds it for x); ``constants``
    holds, as tuples, k and y-bar, the bounds low and high, L lower-triangular (its 28
    entries row by row), the centres' :math:`\bar x` and the shrinkage s per row,
    :math:`\varepsilon^i` column i of ``normals`` and :math:`E^i \sim \mathrm{Exp}(1)`
    (:math:`-\ln u^i`) entry i of ``exponentials``. Written for the filter's seven rows,
    unrolled, with the constants passed as tuples (values, which no store can alias), so
    that the loop over the particles is one vector loop. (The gather of the resampling
    is a separate pass: LLVM does not vectorise it here, and inside this loop it kept
    the whole loop scalar.)
    """
    k, y, low, high, chol, mean, shrink = constants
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
