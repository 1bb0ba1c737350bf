"""The belief's safety side: D's quantile bounds, the prior's edge, diffusion, the change test."""

import math

import numpy as np
import pytest

from tval_ecu.core.estimator.belief import PARAM_ROWS, Belief, Row
from tval_ecu.core.estimator.filter import (
    BOUND_PROBABILITY,
    CHANGE_BIAS_TIME_S,
    CHANGE_CLIP_SD,
    EDGE_MARGIN,
    QUANTILE_BINS,
    ChangeTest,
    EstimatorParams,
    FilterState,
    Measurements,
    ParticleFilter,
    _change_test,
    _Moments,
)
from tval_ecu.core.estimator.model import LongitudinalModel
from tval_ecu.core.estimator.smc import edge_mass, weighted_quantile_bounds
from tval_ecu.core.prior import PRIOR_BOX
from tval_ecu.vehicle import load_vehicle

MODEL = LongitudinalModel(load_vehicle())
D_LO, D_HI = PRIOR_BOX["D"]
BOX = np.array(list(PRIOR_BOX.values()))


def _exact_quantile(x, w, q):
    order = np.argsort(x, kind="stable")
    c = np.cumsum(w[order])
    return x[order][np.searchsorted(c, q * c[-1])]


@pytest.mark.parametrize("case", ["normal", "bimodal", "heavy", "point", "edge"])
def test_the_quantile_bounds_hold_the_exact_quantiles_within_one_bin(case):
    rng = np.random.default_rng(11)
    n = 10_000
    x = {
        "normal": rng.normal(0.7, 0.05, n),
        "bimodal": np.where(
            rng.random(n) < 0.3, rng.normal(0.3, 0.01, n), rng.normal(1.0, 0.02, n)
        ),
        "heavy": 0.8 + 0.02 * rng.standard_cauchy(n),
        "point": np.full(n, 0.4321),
        "edge": D_LO + 0.001 * rng.random(n),
    }[case]
    x = np.clip(x, D_LO, D_HI)
    w = rng.exponential(size=n)
    w /= w.sum()
    bins = np.empty(QUANTILE_BINS)
    lo, hi = weighted_quantile_bounds(x, w, D_LO, D_HI, BOUND_PROBABILITY, bins)
    width = (D_HI - D_LO) / QUANTILE_BINS
    q_lo = _exact_quantile(x, w, BOUND_PROBABILITY)
    q_hi = _exact_quantile(x, w, 1.0 - BOUND_PROBABILITY)
    assert lo <= q_lo + 1e-12 and q_lo - lo <= width + 1e-12
    assert hi >= q_hi - 1e-12 and hi - q_hi <= width + 1e-12
    assert D_LO <= lo <= hi <= D_HI


def test_edge_mass_counts_the_weight_near_each_bound_but_physical_ones():
    n = 1000
    x = np.empty((4, n))
    for r, (lo, hi) in enumerate(BOX[PARAM_ROWS]):
        x[r] = 0.5 * (lo + hi)
    w = np.full(n, 1.0 / n)
    closed = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    assert edge_mass(x, w, BOX[PARAM_ROWS], EDGE_MARGIN, closed) == 0.0
    # 60 % of the weight at D's low bound, then at E's top (a physical limit: ignored).
    x[2, :600] = D_LO
    assert edge_mass(x, w, BOX[PARAM_ROWS], EDGE_MARGIN, closed) == pytest.approx(0.6)
    x[2, :600] = 0.5
    x[3, :] = 1.0
    assert edge_mass(x, w, BOX[PARAM_ROWS], EDGE_MARGIN, closed) == 0.0
    x[1, :700] = PRIOR_BOX["C"][1] - 0.001
    assert edge_mass(x, w, BOX[PARAM_ROWS], EDGE_MARGIN, closed) == pytest.approx(0.7)


def _filter(n=4000, **kw):
    pf = ParticleFilter(MODEL, EstimatorParams(n_particles=n, **kw))
    state = pf.initialise(FilterState.unstarted(np.random.default_rng(5)), Measurements(0.0, None))
    return pf, state


def _narrow(state, d=0.5, sd=0.005, seed=0):
    """The state with its D drawn narrowly around ``d`` (the other rows as drawn)."""
    x = state.particles.copy()
    x[Row.D] = d + sd * np.random.default_rng(seed).standard_normal(x.shape[1])
    return FilterState(x, state.log_weights, state.weights, state.theta0, state.rng_state,
                       initialised=True)  # fmt: skip


def test_without_data_the_parameters_diffuse_at_the_set_rate_and_stay_in_the_box():
    # Standing still with no measurement: nothing is learnt, time passes. D's relative
    # spread grows as sigma sqrt(t) in quadrature with the start's.
    pf, state = _filter(diffusion_per_sqrt_s=0.01)
    state = _narrow(state)
    seconds = 20.0
    for _ in range(int(seconds / 0.01)):
        est, state = pf.step(state, Measurements(None, None), 0.0, 0.0, 0.01, None)
    expected = 0.5 * math.sqrt(0.01**2 + (0.01 * math.sqrt(seconds)) ** 2)
    assert est.peak_mu_std == pytest.approx(expected, rel=0.08)
    assert est.peak_mu == pytest.approx(0.5, abs=3 * expected / math.sqrt(400))
    for row in range(Row.B, Row.E + 1):
        assert np.all(state.particles[row] >= BOX[row, 0])
        assert np.all(state.particles[row] <= BOX[row, 1])
    assert not est.resampled and not est.prior_edge
    # Off: the belief keeps its width.
    pf, state = _filter(diffusion_per_sqrt_s=0.0)
    state = _narrow(state)
    for _ in range(200):
        est, state = pf.step(state, Measurements(None, None), 0.0, 0.0, 0.01, None)
    assert est.peak_mu_std == pytest.approx(0.005, rel=0.05)


def test_the_estimate_publishes_the_bounds_and_flags_a_belief_at_the_prior_edge():
    pf, state = _filter(diffusion_per_sqrt_s=0.0)
    est, state = pf.step(_narrow(state, d=0.8, sd=0.02), Measurements(None, None), 0, 0, 0.01, None)
    assert not est.prior_edge
    assert est.peak_mu_p05 == pytest.approx(0.8 - 1.645 * 0.02, abs=0.004)
    assert est.peak_mu_p95 == pytest.approx(0.8 + 1.645 * 0.02, abs=0.004)
    assert est.belief.peak_mu_bounds == (est.peak_mu_p05, est.peak_mu_p95)
    assert est.peak_mu_p05 <= est.belief.peak_mu_low <= est.peak_mu
    # Piled at D's lowest value (the truth is lower than the box): flagged once, and
    # the bounds are the prior's whole D range.
    est, state = pf.step(_narrow(state, d=D_LO + 0.002, sd=0.0005), Measurements(None, None),
                         0, 0, 0.01, None)  # fmt: skip
    assert est.prior_edge and (est.peak_mu_p05, est.peak_mu_p95) == (D_LO, D_HI)
    assert state.counters.prior_edge_events == 1
    est, state = pf.step(state, Measurements(None, None), 0, 0, 0.01, None)
    assert est.prior_edge and state.counters.prior_edge_events == 1


def _moments(mu_front, mu_rear, d=0.8, d_sd=0.01):
    mean = np.array([20.0, 66.0, 66.0, 10.0, 1.6, d, 0.3])
    var = np.array([0.01, 0.01, 0.01, 1.0, 0.01, d_sd**2, 0.01])
    return _Moments(mean, var, mu_front, mu_rear, 4000.0, 4000.0)


def _items(front, rear, r=0.5):
    return [(1, front, r), (1, front, r), (2, rear, r), (2, rear, r)]


def test_the_change_test_sums_the_signed_clipped_innovations_about_their_slow_mean():
    params = (EstimatorParams(), 0.01)
    predicted = (np.array([20.0, 66.0, 66.0]), np.array([0.01, 0.0, 0.0]))
    sd = math.sqrt(0.5 / 2)
    z = 1.5 * math.sqrt(2)
    drive, brake = 1 + 3, 2 + 2 * 3  # both axles driving; both braking
    armed = 1_000  # past the warm-up
    # Both axles driving, their wheels 1.5 sd faster than predicted: z = 1.5 sqrt(2).
    items = _items(66.0 + 1.5 * sd, 66.0 + 1.5 * sd)
    test = _change_test(ChangeTest(0.0, 0.0, 0.0, armed, drive), items, predicted,
                        _moments(0.1, 0.1), params)  # fmt: skip
    assert test.plus == pytest.approx(z - 0.5) and test.minus == 0.0
    assert test.bias == pytest.approx(0.01 / CHANGE_BIAS_TIME_S * z)
    # Braking, the same innovation means more grip than believed.
    test = _change_test(ChangeTest(0.0, 0.0, 0.0, armed, brake), items, predicted,
                        _moments(-0.1, -0.1), params)  # fmt: skip
    assert test.plus == 0.0 and test.minus == pytest.approx(z - 0.5)
    # Driving with the wheels slower than predicted: more grip (the other sum).
    slower = _items(66.0 - 1.5 * sd, 66.0 - 1.5 * sd)
    test = _change_test(ChangeTest(0.0, 0.0, 0.0, armed, drive), slower, predicted,
                        _moments(0.1, 0.1), params)  # fmt: skip
    assert test.plus == 0.0 and test.minus == pytest.approx(z - 0.5)
    # An outlier adds at most the clip.
    test = _change_test(ChangeTest(5.0, 0.0, 0.0, armed, drive), _items(80.0, 80.0), predicted,
                        _moments(0.1, 0.1), params)  # fmt: skip
    assert test.plus == pytest.approx(5.0 + CHANGE_CLIP_SD - 0.5)
    # A bias the innovations have had for a while is not a change.
    test = _change_test(ChangeTest(0.0, 0.0, z, armed, drive), items, predicted,
                        _moments(0.1, 0.1), params)  # fmt: skip
    assert (test.plus, test.minus) == (0.0, 0.0) and test.bias == pytest.approx(z)
    # From driving to braking (or another set of axles), the test warms up again for
    # CHANGE_BIAS_TIME_S: the sums stay at 0 while the slow mean is the plain mean of
    # the new driving's innovations (here -z, braking).
    test = ChangeTest(4.0, 0.0, 0.0, armed, drive)
    for _ in range(round(CHANGE_BIAS_TIME_S / 0.01)):
        test = _change_test(test, items, predicted, _moments(-0.1, -0.1), params)
        assert (test.plus, test.minus) == (0.0, 0.0) and test.pattern == brake
    test = _change_test(test, items, predicted, _moments(-0.1, -0.1), params)
    assert (test.plus, test.minus) == (0.0, 0.0) and test.bias == pytest.approx(-z)
    # Then a step away from that bias counts: the wheels back on the prediction.
    on = _items(66.0, 66.0)
    test = _change_test(test, on, predicted, _moments(-0.1, -0.1), params)
    assert test.plus == pytest.approx(z - 0.5) and test.minus == 0.0
    # An axle below the friction floor does not enter; none: the state stays.
    test = _change_test(ChangeTest(2.0, 1.0, 0.0, armed, 1), items, predicted,
                        _moments(0.1, 0.001), params)  # fmt: skip
    assert test.plus == pytest.approx(2.0 + 1.5 - 0.5)
    still = ChangeTest(2.0, 1.0, 0.3, armed, drive)
    assert _change_test(still, items, predicted, _moments(0.0, 0.0), params) == still
    # A belief that does not yet know D, or a car below the test's speed: restarted.
    stopped = ChangeTest(0.0, 0.0, 0.3, 0, drive)
    moments = _moments(0.1, 0.1, d=0.8, d_sd=0.2)
    assert _change_test(ChangeTest(9.0, 3.0, 0.3, armed, drive), items, predicted, moments,
                        params) == stopped  # fmt: skip
    slow = _moments(0.1, 0.1)
    slow.mean[Row.SPEED] = 2.0
    assert _change_test(ChangeTest(9.0, 3.0, 0.3, armed, drive), items, predicted, slow,
                        params) == stopped  # fmt: skip


def test_a_fired_change_test_resets_the_belief_next_cycle_and_is_counted():
    pf, state = _filter(diffusion_per_sqrt_s=0.0, change_threshold=1.0)
    state = _narrow(state, d=0.8, sd=0.01)
    # Driving with wheels that turn far faster than a belief near D = 0.8 allows.
    v = 20.0
    omega = v / MODEL.radius_m
    n = state.particles.shape[1]
    x = np.vstack([np.full(n, v), np.full((2, n), omega), state.particles[PARAM_ROWS]])
    state = FilterState(
        x, state.log_weights, state.weights, state.theta0, state.rng_state, initialised=True
    )
    # The wheels as they turn for the warm-up (their bias, whatever the model makes of
    # it, is learnt), then the rear ones 3 % faster: a step the slow mean has not seen.
    warm_up = round(CHANGE_BIAS_TIME_S / 0.01)
    fired = None
    for k in range(warm_up + 300):
        rear = omega * (1.03 if k >= warm_up + 50 else 1.0)
        meas = Measurements(None, (omega, omega, rear, rear))
        est, state = pf.step(state, meas, 300.0, 300.0, 0.01, "dry")
        if est.change_detected:
            fired = k
            break
    assert fired is not None and warm_up + 50 <= fired < warm_up + 100, fired
    assert state.change_pending and (state.change.plus, state.change.minus) == (0.0, 0.0)
    assert state.counters.change_detections == 1 and state.counters.retro_resets == 0
    est, state = pf.step(state, Measurements(None, None), 300.0, 300.0, 0.0, "dry")
    assert est.retro_reset and state.counters.retro_resets == 1 and not state.change_pending
    np.testing.assert_array_equal(state.particles[PARAM_ROWS], state.theta0)
    # Off (TVAL acting or just stopped: the step says so), the sums stay at 0.
    pf, state = _filter(diffusion_per_sqrt_s=0.0, change_threshold=1.0)
    state = _narrow(state, d=0.8, sd=0.01)
    state = FilterState(
        x, state.log_weights, state.weights, state.theta0, state.rng_state, initialised=True
    )
    for _ in range(20):
        meas = Measurements(None, (omega, omega, omega * 1.02, omega * 1.02))
        est, state = pf.step(state, meas, 300.0, 300.0, 0.01, "dry", change_test=False)
        assert not est.change_detected and (state.change.plus, state.change.minus) == (0.0, 0.0)


def test_belief_without_bounds_falls_back_to_its_lowest_particle():
    x = np.zeros((7, 3))
    x[Row.D] = (0.3, 0.5, 0.7)
    w = np.array([0.2, 0.3, 0.5])
    belief = Belief(x, w, x @ w)
    assert belief.peak_mu_low == 0.3
    assert Belief(x, w, x @ w, (0.35, 0.69)).peak_mu_low == 0.35
