"""The estimator's model error: the prediction's sub-steps and the body's dynamic loads."""

import dataclasses

import numpy as np
import pytest

from sim_bench.plant import VehiclePlant
from sim_bench.surfaces import BUILTIN_SURFACES
from tval_ecu.config import EcuConfigError, load_config
from tval_ecu.core.estimator.filter import (
    EstimatorParams,
    FilterState,
    Measurements,
    ParticleFilter,
)
from tval_ecu.core.estimator.loads import STATIC, SuspensionModel
from tval_ecu.core.estimator.model import LongitudinalModel
from tval_ecu.core.vehicle import GRAVITY_M_S2
from tval_ecu.vehicle import load_vehicle

VEHICLE = load_vehicle()
MODEL = LongitudinalModel(VEHICLE)
SUSPENSION = SuspensionModel(VEHICLE)
R = VEHICLE.radius_m


def _cloud(n: int, speed_m_s: float, slip_rear: float) -> np.ndarray:
    rng = np.random.default_rng(3)
    x = np.empty((7, n))
    x[0] = speed_m_s
    x[1] = speed_m_s / R * (1.0 + 0.2 * slip_rear)
    x[2] = speed_m_s / R * (1.0 + slip_rear)
    x[3] = rng.uniform(4.0, 12.0, n)
    x[4] = rng.uniform(1.3, 1.7, n)
    x[5] = rng.uniform(0.05, 1.6, n)
    x[6] = rng.uniform(-2.0, 1.0, n)
    return x


# --- sub-steps ------------------------------------------------------------------------


@pytest.mark.parametrize("substeps", [2, 5])
def test_substeps_are_that_many_steps_of_the_shorter_interval(substeps):
    x = _cloud(64, 18.0, 0.08)
    y = x.copy()
    out = MODEL.predict(x, 150.0, 600.0, 4300.0, 4000.0, 0.01, substeps=substeps)
    mu_f, mu_r, accel = np.zeros(64), np.zeros(64), np.zeros(64)
    for _ in range(substeps):
        step = MODEL.predict(y, 150.0, 600.0, 4300.0, 4000.0, 0.01 / substeps)
        mu_f += step.mu_front
        mu_r += step.mu_rear
        accel += step.accel_m_s2
    np.testing.assert_array_equal(x, y)
    np.testing.assert_allclose(out.mu_front, mu_f / substeps, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(out.mu_rear, mu_r / substeps, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(out.accel_m_s2, accel / substeps, rtol=1e-14, atol=1e-14)


def test_substeps_converge_to_the_fine_solution_at_the_tyres_peak():
    # A rear wheel driven near its peak: the one-step error falls as the sub-steps'
    # length (the step is first order), towards a 1,000-step reference.
    x0 = _cloud(200, 20.0, 0.12)
    ref = x0.copy()
    for _ in range(20):
        MODEL.predict(ref, 0.0, 900.0, 4300.0, 4000.0, 0.0005, substeps=50)
    errors = []
    for substeps in (1, 5, 25):
        x = x0.copy()
        MODEL.predict(x, 0.0, 900.0, 4300.0, 4000.0, 0.01, substeps=substeps)
        errors.append(float(np.abs(x[2] - ref[2]).max()))
    assert errors[1] < 0.4 * errors[0]
    assert errors[2] < 0.4 * errors[1]


@pytest.mark.parametrize("substeps", [0, 51])
def test_a_substep_count_out_of_range_is_refused(substeps):
    with pytest.raises(ValueError, match="substeps"):
        MODEL.predict(_cloud(8, 10.0, 0.0), 0.0, 0.0, 4000.0, 4000.0, 0.01, substeps=substeps)
    with pytest.raises(ValueError, match="substeps_tval"):
        EstimatorParams(substeps_tval=substeps)


@pytest.mark.parametrize("value", [2.0, True])
def test_a_substep_count_that_is_not_an_integer_is_refused(value):
    with pytest.raises(ValueError, match=r"substeps.*integer"):
        EstimatorParams(substeps=value)


def test_the_config_file_refuses_a_bad_substep_count(tmp_path):
    path = tmp_path / "ecu.toml"
    path.write_text("[estimator]\nsubsteps_tval = 0\n")
    with pytest.raises(EcuConfigError, match=r"substeps_tval.*1\.\.50"):
        load_config(path)
    path.write_text("[estimator]\nsubsteps = 2.5\n")
    with pytest.raises(EcuConfigError, match=r"substeps.*integer"):
        load_config(path)


def test_the_filter_takes_the_tval_substeps_after_a_tval_cycle():
    params = EstimatorParams(n_particles=200, substeps=1, substeps_tval=4)
    pf = ParticleFilter(MODEL, params)
    state = FilterState.unstarted(np.random.default_rng(0))
    speed = 15.0
    meas = Measurements(speed, (speed / R,) * 4)
    state = pf.initialise(state, meas)
    passive, _ = pf.step(state, meas, 100.0, 700.0, 0.01, "dry", tval_acting=False)
    acting, _ = pf.step(state, meas, 100.0, 700.0, 0.01, "dry", tval_acting=True)
    four = ParticleFilter(MODEL, dataclasses.replace(params, substeps=4))
    same, _ = four.step(state, meas, 100.0, 700.0, 0.01, "dry", tval_acting=False)
    assert not np.array_equal(passive.belief.particles, acting.belief.particles)
    np.testing.assert_array_equal(acting.belief.particles, same.belief.particles)


# --- the body's loads -----------------------------------------------------------------


def test_the_body_at_rest_carries_the_static_loads():
    n_f, n_r = SUSPENSION.axle_loads_n(STATIC, 0.0, 0.0)
    static_f, static_r = VEHICLE.static_axle_loads_n
    assert n_f == pytest.approx(static_f, rel=1e-12)
    assert n_r == pytest.approx(static_r, rel=1e-12)


@pytest.mark.parametrize(("mu_front", "mu_rear"), [(0.15, 0.15), (-0.3, -0.2), (0.0, 0.4)])
def test_the_loads_settle_at_the_textbook_transfer(mu_front, mu_rear):
    # N_f = (m g b - h sum F_x) / l whatever the anti-dive geometry, once the body settles.
    body = STATIC
    for _ in range(1000):
        body = SUSPENSION.advance(body, mu_front, mu_rear, 0.01, 5)
    n_f, n_r = SUSPENSION.axle_loads_n(body, mu_front, mu_rear)
    v = VEHICLE
    fx = mu_front * n_f + mu_rear * n_r
    expected_f = (v.mass_kg * GRAVITY_M_S2 * v.cog_to_rear_axle_m - v.cog_height_m * fx) / (
        v.wheelbase_m
    )
    assert n_f == pytest.approx(expected_f, rel=1e-6)
    assert n_f + n_r == pytest.approx(v.mass_kg * GRAVITY_M_S2, rel=1e-6)


def test_the_loads_follow_the_plants_body_after_a_torque_step():
    # The bench's plant with the same car (the idealised case) and a drive torque step:
    # the model's rear load, driven by the plant's own friction, stays within 0.5 % of
    # the plant's over the transient, where the steady state of the acceleration misses
    # the lag and the overshoot by up to 5 %. (Not in the step's first cycle: a cycle's
    # loads take the jacking of the friction of the cycle before.)
    plant = VehiclePlant(VEHICLE)
    state = plant.initial_state(15.0)
    surface = BUILTIN_SURFACES["dry"].tyre
    torque = np.array([0.0, 0.0, 600.0, 600.0])
    body = STATIC
    mu = (0.0, 0.0)
    worst_model, worst_static = 0.0, 0.0
    accel = 0.0
    for k in range(150):
        # The model's load at the cycle's start against the plant's in its first step.
        _, n_r = SUSPENSION.axle_loads_n(body, *mu)
        first = plant.advance(state, torque, surface, plant.substep_ns)
        true_r = 2.0 * float(first.fz_n[2])
        if k > 0:
            worst_model = max(worst_model, abs(n_r - true_r) / true_r)
        static_r = 2.0 * MODEL.wheel_loads_n(accel)[1]
        worst_static = max(worst_static, abs(static_r - true_r) / true_r)
        out = plant.advance(state, torque, surface, 10_000_000 - plant.substep_ns)
        accel = out.accel_m_s2
        mu = (float(out.mu[:2].mean()), float(out.mu[2:].mean()))
        body = SUSPENSION.advance(body, *mu, 0.01, 5)
    assert worst_model < 0.005
    assert worst_static > 0.04
