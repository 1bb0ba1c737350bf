"""The estimator: SMC building blocks, the model's stable step, the filter on the plant."""

import dataclasses
import math

import numpy as np
import pytest

from sim_bench.plant import VehiclePlant
from sim_bench.runner import make_rngs
from sim_bench.sensors import SensorConfig, SensorModel
from sim_bench.surfaces import BUILTIN_SURFACES
from tval_ecu import jit
from tval_ecu.core.estimator.filter import (
    EstimatorParams,
    FilterState,
    Measurements,
    MoveKernel,
    ParticleFilter,
    log_likelihood,
    move,
)
from tval_ecu.core.estimator.model import LongitudinalModel, rear_wheel_step_1
from tval_ecu.core.estimator.smc import (
    LOG_WEIGHT_FLOOR,
    _systematic_indices,
    add_log_likelihood,
    gather_columns,
    kernel_bandwidth,
    regularization_factor,
    shift_and_normalise,
    subsample_cov,
    systematic_resample,
)
from tval_ecu.core.prior import PRIOR_BOX
from tval_ecu.core.tyre import mu_and_slope, peak, slip_ratio
from tval_ecu.vehicle import load_vehicle

VEHICLE = load_vehicle()
MODEL = LongitudinalModel(VEHICLE)
R = VEHICLE.radius_m
DT = 0.01


# --- SMC building blocks -------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_systematic_resampling_copies_each_particle_within_one_of_n_w(seed):
    rng = np.random.default_rng(seed)
    n = 5000
    w = rng.exponential(size=n) ** 3
    w /= w.sum()
    idx = systematic_resample(w, rng)
    counts = np.bincount(idx, minlength=n)
    assert counts.sum() == n
    assert np.all(np.abs(counts - n * w) < 1.0 + 1e-9)


@pytest.mark.parametrize("case", ["spread", "sparse", "few", "one", "uniform"])
def test_systematic_indices_are_the_first_cumulative_weight_above_each_point(case):
    # The kernel's counting (no merge) against the definition: index i is the first j
    # with C_j > (u0 + i) / n (numpy's cumsum and searchsorted), the last particle past
    # the end of the sum.
    rng = np.random.default_rng(7)
    n = 4001
    w = {
        "spread": rng.exponential(size=n) ** 3,
        "sparse": rng.exponential(size=n) * (rng.random(n) < 0.1),
        "few": np.bincount(rng.integers(0, n, 5), minlength=n).astype(float),
        "one": np.eye(1, n, n // 2).ravel(),
        "uniform": np.ones(n),
    }[case]
    w /= w.sum()
    for u0 in (0.0, 0.5, 1.0 - 2.0**-53, *rng.random(20)):
        points = (u0 + np.arange(n)) * (1.0 / n)
        expected = np.minimum(np.searchsorted(np.cumsum(w), points, side="right"), n - 1)
        out = np.empty(n, dtype=np.intp)
        _systematic_indices(w, u0, out)
        np.testing.assert_array_equal(out, expected)


def _weights_of(log_weights):
    """The filter's two weight kernels on a copy: (weights, ESS, maximum)."""
    shifted = np.array(log_weights, dtype=np.float64)
    top = add_log_likelihood(shifted, np.zeros_like(shifted))
    if not math.isfinite(top):
        return None, None, top
    weights = np.empty_like(shifted)
    return weights, shift_and_normalise(shifted, top, weights), top


def test_effective_sample_size_and_max_shifted_weights():
    assert _weights_of(np.zeros(100))[1] == pytest.approx(100.0)
    one_hot = np.full(50, -np.inf)
    one_hot[7] = 0.0
    weights, ess, _ = _weights_of(one_hot)
    assert ess == pytest.approx(1.0) and weights[7] == 1.0
    _, ess, _ = _weights_of(np.log([0.5, 0.25, 0.25]))
    assert ess == pytest.approx(1.0 / (0.25 + 0.0625 + 0.0625))
    # Log-weights far below exp's range still normalise (max shift), and in order.
    weights, _, top = _weights_of(np.array([-1e6, -1e6 - 1.0, -np.inf]))
    assert top == -1e6
    assert weights == pytest.approx([1 / (1 + math.exp(-1)), math.exp(-1) / (1 + math.exp(-1)), 0])
    # At or below the floor, exactly 0; every particle impossible: no finite maximum.
    weights, _, _ = _weights_of(np.array([0.0, LOG_WEIGHT_FLOOR, LOG_WEIGHT_FLOOR + 1.0]))
    assert weights[1] == 0.0 and weights[2] > 0.0
    assert _weights_of(np.full(3, -np.inf))[2] == -np.inf
    assert _weights_of(np.array([np.nan, -np.inf]))[2] == -np.inf


def _weighted_mean_cov(x, w):
    return x @ w, np.cov(x, aweights=w, bias=True)


@pytest.mark.parametrize("n", [500, 10_000])
def test_the_kernels_covariance_from_a_systematic_subsample_of_the_resampled_cloud(n):
    """filter step 4: Sigma about the weighted mean from every s-th resampled particle.

    Up to 1,000 particles the subsample is the whole resampled cloud (exact, by numpy's
    covariance about the given centre); at 10,000 every tenth copy, whose covariance is
    within a few standard errors (sqrt(2 / 1,000) = 4.5 % on a variance) of the weighted
    cloud's, on a skewed 7-D cloud with correlated rows.
    """
    rng = np.random.default_rng(11)
    a = rng.standard_normal((7, 7))
    x = a @ rng.standard_normal((7, n)) + np.arange(7.0)[:, None] * 10
    w = np.exp(0.8 * rng.standard_normal(n) + 0.3 * x[0] / x[0].std())
    w /= w.sum()
    mean, cov = _weighted_mean_cov(x, w)
    resampled = np.empty_like(x)
    gather_columns(x, systematic_resample(w, rng), resampled)
    sub = subsample_cov(resampled, mean, 1_000)
    assert sub.shape == (7, 7)
    np.testing.assert_array_equal(sub, sub.T)
    if n <= 1_000:
        d = resampled - mean[:, None]
        np.testing.assert_allclose(sub, d @ d.T / n, rtol=1e-12)
    sd = np.sqrt(np.diag(cov))
    corr_error = (sub - cov) / np.outer(sd, sd)
    tolerance = 4 * math.sqrt(2 / min(n, 1_000))
    assert np.max(np.abs(corr_error)) < tolerance
    # A cloud of copies of one particle has no spread about its own mean.
    one = np.repeat(x[:, :1], n, axis=1)
    np.testing.assert_array_equal(subsample_cov(one, x[:, 0], 1_000), np.zeros((7, 7)))


def test_regularization_keeps_the_mean_and_inflates_the_covariance_by_the_kernel():
    rng = np.random.default_rng(4)
    n, dims = 40_000, 7
    a = rng.standard_normal((dims, dims))
    sigma = a @ a.T / dims + np.eye(dims)
    x = np.linalg.cholesky(sigma) @ rng.standard_normal((dims, n)) + np.arange(dims)[:, None]
    w = np.full(n, 1.0 / n)
    mean, cov = _weighted_mean_cov(x, w)
    h = kernel_bandwidth(n, dims)
    assert h == pytest.approx((4 / 9) ** (1 / 11) * n ** (-1 / 11))
    chol = regularization_factor(cov, np.zeros(dims), h)
    jittered = x + chol @ rng.standard_normal((dims, n))
    mean_j, cov_j = _weighted_mean_cov(jittered, w)
    sd = np.sqrt(np.diag(cov))
    assert np.all(np.abs(mean_j - mean) < 4 * sd * h / math.sqrt(n) + 1e-12)
    np.testing.assert_allclose(cov_j, (1 + h * h) * cov, atol=0.03 * np.max(np.diag(cov)))
    # A collapsed dimension still factorises (the floor), instead of raising.
    x[3] = 2.5
    _, cov = _weighted_mean_cov(x, w)
    regularization_factor(cov, np.full(dims, 1e-3), h)
    # The compiled factor is numpy's; a matrix that does not factorise (not finite)
    # gives the floor alone.
    np.testing.assert_allclose(
        regularization_factor(cov, np.full(dims, 1e-3), h),
        h * np.linalg.cholesky(cov + 1e-6 * np.eye(dims)),
        rtol=1e-10,
        atol=1e-14,
    )
    floor = np.arange(1.0, dims + 1.0)
    broken = regularization_factor(np.full((dims, dims), np.nan), floor, h)
    np.testing.assert_array_equal(broken, h * np.diag(floor))


def test_the_move_leaves_its_target_invariant():
    """The filter's jitter-and-accept step (filter.move) samples its target.

    Rows 0-2: Gaussian targets -k (x - y)^2 without bounds; rows 3-6: uniform on a box
    (k = 0). Started from exact draws, forty moves with a symmetric kernel (no
    shrinkage) keep the means and spreads; the moves do move.
    """
    rng = np.random.default_rng(9)
    n = 50_000
    centre = np.array([1.0, -2.0, 30.0])
    sd = np.array([2.0, 0.5, 0.1])
    k = np.concatenate([0.5 / sd**2, np.zeros(4)])
    y = np.concatenate([centre, np.zeros(4)])
    low = np.array([-np.inf, -np.inf, -np.inf, 4.0, 1.0, 0.1, -1.0])
    high = np.array([np.inf, np.inf, np.inf, 12.0, 2.0, 1.0, 1.0])
    x = np.empty((7, n))
    x[:3] = centre[:, None] + sd[:, None] * rng.standard_normal((3, n))
    x[3:] = low[3:, None] + (high[3:] - low[3:])[:, None] * rng.random((4, n))
    spread = np.concatenate([sd, (high[3:] - low[3:]) / math.sqrt(12.0)])
    chol = np.diag(0.8 * spread)
    chol[1, 0] = 0.3 * spread[1]  # a correlated kernel is symmetric too
    accepted = np.empty(n, dtype=bool)
    moved = 0
    for _ in range(40):
        before = x.copy()
        ll = log_likelihood(x, k, y, low, high)
        kernel = MoveKernel(chol, np.zeros(7), np.zeros(7))
        move(x, ll, (k, y), (low, high), kernel, rng, accepted)
        moved += int(accepted.sum())
        assert np.array_equal(x[:, ~accepted], before[:, ~accepted])
    assert 0.2 < moved / (40 * n) < 0.9
    mean_sd = spread / math.sqrt(n)
    assert np.all(np.abs(x[:3].mean(axis=1) - centre) < 5 * mean_sd[:3])
    box_mid = 0.5 * (low[3:] + high[3:])
    assert np.all(np.abs(x[3:].mean(axis=1) - box_mid) < 5 * mean_sd[3:])
    np.testing.assert_allclose(x.std(axis=1), spread, rtol=0.02)
    assert np.all(x[3:] > low[3:, None]) and np.all(x[3:] < high[3:, None])


# --- the model's step ----------------------------------------------------------------


def true_particle(surface: str, v: float, slip: float) -> np.ndarray:
    t = BUILTIN_SURFACES[surface].tyre
    w = v * (1 + slip) / R
    return np.array([[v], [w], [w], [t.B], [t.C], [t.D], [t.E]])


def fine_reference(x0, torque_f, torque_r, fz, seconds, h=1e-5):
    """Explicit Euler at 10 us: stable, the reference for the 10 ms step."""
    v, wf, wr = float(x0[0, 0]), float(x0[1, 0]), float(x0[2, 0])
    B, C, D, E = (float(x0[i, 0]) for i in range(3, 7))
    for _ in range(round(seconds / h)):
        den = max(abs(v), 0.5)
        mf = mu_and_slope((wf * R - v) / den, B, C, D, E)[0] * fz[0]
        mr = mu_and_slope((wr * R - v) / den, B, C, D, E)[0] * fz[1]
        dv = (2 * (mf + mr) - MODEL.drag_k * v * abs(v)) / VEHICLE.mass_kg
        dwf = (torque_f - R * mf - MODEL.rolling * R * fz[0]) / VEHICLE.inertia_kg_m2
        dwr = (torque_r - R * mr - MODEL.rolling * R * fz[1]) / VEHICLE.inertia_kg_m2
        v, wf, wr = v + h * dv, wf + h * dwf, wr + h * dwr
    return v, wf, wr


@pytest.mark.parametrize("speed", [0.5, 2.0, 10.0, 25.0, 40.0])
@pytest.mark.parametrize("surface", ["dry", "snow"])
def test_prediction_is_stable_at_10_ms_from_half_to_40_m_s(speed, surface):
    fz = MODEL.wheel_loads_n(0.0)
    torque_f, torque_r = 60.0, -30.0
    x = true_particle(surface, speed, 0.05)  # released from 5 % slip
    start = x.copy()
    slips = []
    for _ in range(50):
        MODEL.predict(x, torque_f, torque_r, *fz, DT)
        assert np.all(np.isfinite(x))
        slips.append([float(slip_ratio(x[row, 0], x[0, 0], R)) for row in (1, 2)])
    # No oscillation: each wheel's slip moves monotonically to its equilibrium (changes
    # below 1e-6 are the slow drift of the equilibrium with the speed).
    for wheel in range(2):
        steps = np.diff(np.array(slips)[:, wheel])
        steps = steps[np.abs(steps) > 1e-6]
        assert np.all(steps < 0) or np.all(steps > 0), wheel
    ref = fine_reference(start, torque_f, torque_r, fz, 0.5)
    assert x[0, 0] == pytest.approx(ref[0], abs=2e-3)
    assert x[1, 0] * R == pytest.approx(ref[1] * R, abs=5e-3 + 2e-3 * speed)
    assert x[2, 0] * R == pytest.approx(ref[2] * R, abs=5e-3 + 2e-3 * speed)


@pytest.mark.parametrize("speed", [0.5, 2.0, 10.0, 25.0, 40.0])
@pytest.mark.parametrize("surface", ["dry", "snow"])
@pytest.mark.parametrize("share_of_peak", [-0.05, 0.8])
def test_rear_wheel_step_with_the_body_prescribed_is_stable_and_follows_the_reference(
    speed, surface, share_of_peak
):
    """The DCEE's rollouts step the rear wheel alone, the body following a prescribed
    acceleration (model.rear_wheel_step_1): released from 5 % slip at 10 ms, the slip
    moves monotonically to its equilibrium, as a 10 us explicit integration does."""
    t = BUILTIN_SURFACES[surface].tyre
    fz_r = MODEL.wheel_loads_n(0.0)[1]
    torque = share_of_peak * t.D * fz_r * R
    accel = 0.4
    k, c = MODEL.step_constants(np.dtype(np.float64)), jit.F64
    b, c_shape, d, e = (float(p) for p in t)
    v, wr = speed, speed * 1.05 / R
    v_ref, wr_ref = v, wr
    slips = []
    for _ in range(50):
        wr = rear_wheel_step_1(v, accel * DT, wr, (b, c_shape, d, e), (torque, fz_r, DT), k, c)
        v += accel * DT
        assert math.isfinite(wr)
        slips.append(float(slip_ratio(wr, v, R)))
    steps = np.diff(slips)
    steps = steps[np.abs(steps) > 1e-6]  # the equilibrium's slow drift with the speed
    assert np.all(steps < 0) or np.all(steps > 0)
    h = 1e-5
    for _ in range(round(0.5 / h)):
        force = mu_and_slope((wr_ref * R - v_ref) / max(abs(v_ref), 0.5), *t)[0] * fz_r
        wr_ref += h * (torque - R * force - MODEL.rolling * R * fz_r) / VEHICLE.inertia_kg_m2
        v_ref += h * accel
    assert v == pytest.approx(v_ref, abs=1e-9)
    assert wr * R == pytest.approx(wr_ref * R, abs=5e-3 + 2e-3 * speed)


def test_forward_euler_at_10_ms_would_diverge_where_the_step_is_stable():
    # The paper's forward Euler wheel update: factor 1 - dt R^2 Fz mu' / (I v) per step.
    t = BUILTIN_SURFACES["dry"].tyre
    fz = MODEL.wheel_loads_n(0.0)[0]
    slope = float(mu_and_slope(0.0, *t)[1])
    factor = 1 - DT * R * R * fz * slope / (VEHICLE.inertia_kg_m2 * 20.0)
    assert factor < -1  # |factor| > 1: the explicit step diverges at 20 m/s
    x = true_particle("dry", 20.0, 0.02)
    for _ in range(100):
        MODEL.predict(x, 0.0, 0.0, *MODEL.wheel_loads_n(0.0), DT)
    assert abs(float(slip_ratio(x[1, 0], x[0, 0], R))) < 1e-3


# --- the filter ----------------------------------------------------------------------


class SteppedFilter:
    """The filter with its state kept here, stepped state to state (the tests' driver)."""

    def __init__(self, n, seed, **kw):
        self.pf = ParticleFilter(MODEL, EstimatorParams(n_particles=n, **kw))
        self.state = FilterState.unstarted(np.random.default_rng(seed))

    def initialise(self, meas):
        self.state = self.pf.initialise(self.state, meas)

    def step(self, *args):
        est, self.state = self.pf.step(self.state, *args)
        return est

    def __getattr__(self, name):  # particles, log_weights, theta0, counters
        return getattr(self.state, name)


def make_filter(n=2000, seed=1, **kw):
    return SteppedFilter(n, seed, **kw)


def steady(v=20.0):
    w = v / R
    return Measurements(v, (w, w, w, w))


def test_initial_draws_fill_the_prior_box_and_states_follow_a_fast_start():
    pf = make_filter(n=20_000)
    pf.initialise(Measurements(3.0, (9.0, 9.0, 9.0, 9.0)))
    for row, (lo, hi) in enumerate(PRIOR_BOX.values()):
        assert pf.particles[row].min() >= lo and pf.particles[row].max() <= hi
        assert pf.particles[row].mean() == pytest.approx(0.5 * (lo + hi), rel=0.05, abs=0.1)
    pf = make_filter()
    pf.initialise(steady(20.0))  # 20 m/s is outside the box's v range: drawn around it
    assert pf.particles[0].mean() == pytest.approx(20.0, abs=0.05)
    assert pf.particles[1].mean() == pytest.approx(20.0 / R, abs=0.1)


def test_retrogressive_reset_restores_the_initial_parameters_and_weights_exactly():
    pf = make_filter()
    pf.initialise(steady())
    theta0 = pf.particles[3:].copy()
    rng = np.random.default_rng(3)
    for _ in range(200):
        w = 20.0 / R + 0.7 * rng.standard_normal(4)
        pf.step(Measurements(None, tuple(w)), 40.0, 0.0, DT, "dry")
    assert pf.counters.resamples > 0
    assert not np.array_equal(pf.particles[3:], theta0)
    states = pf.particles[:3].copy()
    est = pf.step(Measurements(None, None), 40.0, 0.0, 0.0, "rain")
    assert est.retro_reset and pf.counters.retro_resets == 1
    np.testing.assert_array_equal(pf.particles[3:], theta0)
    # The states were kept (a zero-length prediction step leaves them as they were).
    np.testing.assert_allclose(pf.particles[:3], states, atol=5 * 0.05 + 1e-12)
    assert np.all(pf.log_weights == 0.0)
    # The same state again does nothing; an unknown state (None) never resets.
    pf.step(Measurements(None, None), 40.0, 0.0, DT, "rain")
    pf.step(Measurements(None, None), 40.0, 0.0, DT, None)
    assert pf.counters.retro_resets == 1


def test_same_seed_same_estimates():
    def run(seed):
        pf = make_filter(seed=seed)
        pf.initialise(steady())
        rng = np.random.default_rng(0)
        out = []
        for k in range(100):
            w = tuple(20.0 / R + 0.7 * rng.standard_normal(4))
            out.append(
                pf.step(Measurements(20.0 if k % 10 == 0 else None, w), 50.0, 0.0, DT, "dry")
            )
        return np.array([[e.peak_mu, e.mean[0], e.ess] for e in out])

    np.testing.assert_array_equal(run(1), run(1))
    assert not np.array_equal(run(1), run(2))


def test_bad_measurements_neither_crash_nor_produce_nan_and_are_flagged():
    pf = make_filter()
    pf.initialise(steady())
    w = 20.0 / R
    est = pf.step(Measurements(float("nan"), (w, float("inf"), w, w)), 40.0, 0.0, DT, "dry")
    assert est.rejected_measurements == 2 and np.all(np.isfinite(est.mean))
    # A stuck wheel-speed sensor (FL reads 0) is gated out every cycle; the rest carry on.
    for _ in range(100):
        est = pf.step(Measurements(None, (0.0, w, w, w)), 40.0, 0.0, DT, "dry")
        assert est.rejected_measurements == 1 and not est.reinitialised
    assert est.mean[1] == pytest.approx(w, abs=0.5)
    assert np.all(np.isfinite(est.mean)) and math.isfinite(est.peak_mu_std)


def test_a_lost_filter_reinitialises_around_the_measurements_and_says_so():
    pf = make_filter(reinit_after_steps=20)
    pf.initialise(steady(20.0))
    # The car is suddenly measured at 30 m/s by every sensor (the filter has lost it).
    w = 30.0 / R
    reinit_at = None
    for k in range(40):
        est = pf.step(Measurements(30.0, (w, w, w, w)), 0.0, 0.0, DT, "dry")
        if est.reinitialised:
            reinit_at = k
            break
        assert est.rejected_measurements == 5
    assert reinit_at == 19 and pf.counters.reinits == 1
    assert est.mean[0] == pytest.approx(30.0, abs=0.1)
    np.testing.assert_array_equal(pf.particles[3:], pf.theta0)
    # Particles that went non-finite get no weight; all of them: re-initialise.
    nan_speeds = pf.particles.copy()
    nan_speeds[0, :] = np.nan
    pf.state = dataclasses.replace(pf.state, particles=nan_speeds)
    est = pf.step(Measurements(30.0, (w, w, w, w)), 0.0, 0.0, DT, "dry")
    assert est.reinitialised and np.all(np.isfinite(est.mean))


def drive_and_hold_rear_peak(surface, n_particles, seed, hold_steps=50, cruise_steps=200):
    """Cruise at 20 m/s, then brake the rear wheels at their peak slip (scripted from the
    truth, as a stand-in for the DCEE), with the front wheels driving against it.

    Returns the filter's estimates during the hold, one per 10 ms.
    """
    tyre = BUILTIN_SURFACES[surface].tyre
    kappa_peak = float(peak(*tyre).kappa)
    plant = VehiclePlant(VEHICLE)
    state = plant.initial_state(20.0)
    sensors = SensorModel(SensorConfig(), *make_rngs(seed))
    pf = make_filter(n=n_particles, seed=seed)
    fz_f, fz_r = MODEL.wheel_loads_n(0.0)
    cruise = (MODEL.drag_k * 400.0 / 4 + MODEL.rolling * fz_f) * R
    torque = np.array([2 * cruise, 2 * cruise, 0.0, 0.0])
    estimates = []
    for k in range(cruise_steps + hold_steps + 1):
        t_ns = k * 10_000_000
        gnss = sensors.gnss_speed(state.speed_m_s) if sensors.gnss_due(t_ns) else None
        meas = Measurements(gnss, tuple(sensors.wheel_speeds(state.omega_rad_s)))
        if k == 0:
            pf.initialise(meas)
        else:
            u = torque
            est = pf.step(meas, 0.5 * (u[0] + u[1]), 0.5 * (u[2] + u[3]), DT, surface)
            if k > cruise_steps:
                estimates.append(est)
        if k >= cruise_steps:
            omega_star = state.speed_m_s * (1 - kappa_peak) / R
            rear = -R * tyre.D * fz_r - MODEL.rolling * R * fz_r
            rear += 50.0 * (omega_star - state.omega_rad_s[2:].mean())
            torque = np.array([cruise - rear, cruise - rear, rear, rear])
        plant.advance(state, torque, tyre, 10_000_000)
    return estimates, tyre


@pytest.mark.parametrize("surface", ["dry", "wet", "snow"])
def test_holding_the_rear_wheel_at_its_peak_identifies_d_within_5_percent_in_half_a_second(
    surface,
):
    """D enters the 5 % band within 0.5 s and ends within 6 %; where it ends is reported.

    The weighted mean of D can drift a few per cent above the truth while the wheel is
    held at its peak: the data bound D from below (the force at the peak slip), and
    curves with a higher peak elsewhere still pass through that point. On dry the data
    also leave the curve's shape open: a seed may settle on a curve with the right peak
    but the wrong shape (C at the box edge), whose friction at the held slip is low, or
    on a lower peak. So D and the friction are checked on three seeds in four per
    surface, except the friction on dry, on two in four, and the belief's contraction
    on all (docs/estimator.md gives the figures over 16 seeds).
    """
    friction_ok = 0
    d_ok = 0
    for seed in (1, 2, 3, 4):
        estimates, tyre = drive_and_hold_rear_peak(surface, n_particles=10_000, seed=seed)
        assert len(estimates) == 50
        errors = np.array([e.peak_mu / tyre.D - 1.0 for e in estimates])
        inside = np.flatnonzero(np.abs(errors) <= 0.05)
        first_ms = 10 * (inside[0] + 1) if inside.size else None
        final = estimates[-1]
        print(
            f"{surface} seed {seed}: within 5 % from {first_ms} ms; at 0.5 s D "
            f"{final.peak_mu:.3f} +- {final.peak_mu_std:.3f} (truth {tyre.D}), "
            f"{100 * errors[-1]:+.1f} %"
        )
        d_ok += first_ms is not None and first_ms <= 500 and abs(errors[-1]) < 0.06
        assert final.peak_mu_std < 0.25 * estimates[0].peak_mu_std
        friction_ok += abs(final.mu_rear / -tyre.D - 1.0) <= 0.05
    assert d_ok >= 3
    assert friction_ok >= (2 if surface == "dry" else 3)


def test_estimator_flags_reach_the_ecu_status():
    from tests.helpers import RANGES
    from tval_ecu.core.messages import (
        DriverDemand,
        EcuInputs,
        GnssSpeed,
        RainLight,
        Received,
        RuntimeHealth,
        RxStatus,
        WheelSpeeds,
    )
    from tval_ecu.core.step import EcuParams, EcuState, ecu_step

    params = EcuParams(vehicle=VEHICLE, estimator=EstimatorParams(n_particles=500), ranges=RANGES)
    state = EcuState.initial(params)
    ok = RxStatus.OK

    def inputs(k, fl=20.0 / R, surface="dry"):
        w = 20.0 / R
        return EcuInputs(
            t_ns=k * 10_000_000,
            wheel_speeds=Received(WheelSpeeds((fl, w, w, w)), ok, True),
            gnss=Received(GnssSpeed(20.0, True), ok, k % 10 == 0),
            driver=Received(DriverDemand(0.0, True, False, False, 0.0), ok, True),
            rain_light=Received(RainLight(surface, 0.0), ok, k % 10 == 0),
            health=RuntimeHealth(0, 0, False, 0),
        )

    out, state = ecu_step(inputs(0), state, params)
    assert not out.estimate.valid and out.status.fault_estimator  # initialised this cycle
    initialised = state
    out, state = ecu_step(inputs(1), state, params)
    assert out.estimate.valid and not out.status.fault_estimator
    # The stability figures of the TVAL action: free-rolling car, understeering.
    assert out.safety.valid and out.safety.k_us is not None and out.safety.k_us > 0.0
    assert out.safety.v_crit_m_s == math.inf
    d_low = out.bounds.peak_mu_p05  # D's 5 % quantile as TVAL_BOUNDS carries it
    assert out.bounds.valid and d_low is not None
    assert out.safety.stop_dist_min_m == pytest.approx(
        20.0**2 / (2 * 9.81 * max(d_low, 0.05)), rel=0.01
    )
    # The ranges are the DBC's, given with the parameters: a DBC whose STOP_DIST_MIN ends
    # at 10 m has the figure clipped there.
    safety = {**RANGES.safety, "stop_dist_min_m": (0.0, 10.0)}
    narrow = dataclasses.replace(params, ranges=dataclasses.replace(RANGES, safety=safety))
    assert ecu_step(inputs(1), initialised, narrow)[0].safety.stop_dist_min_m == 10.0
    # FL reads 20 rad/s low: a change a wheel can make in 10 ms (so the plausibility check
    # passes it) but far outside the filter's predictive spread (gated).
    out, state = ecu_step(inputs(2, fl=20.0 / R - 20.0), state, params)
    assert out.status.mode is not None and not out.status.fault_wheel_speeds
    assert out.status.est_meas_rejected and out.diag_est.meas_reject_count == 1
    out, state = ecu_step(inputs(3, surface="snow"), state, params)
    assert out.status.est_retro_reset and out.diag_est.retro_reset_count == 1
    for k in range(4, 104):
        out, state = ecu_step(inputs(k, surface="snow"), state, params)
    assert not out.status.est_meas_rejected and not out.status.est_retro_reset  # 1 s later
    assert out.diag.ess is not None and 0 < out.diag.ess <= 500
