import numpy as np
import pytest

from sim_bench.plant import VehiclePlant
from sim_bench.runner import run_offline
from sim_bench.scenario import load_scenario
from sim_bench.surfaces import BUILTIN_SURFACES
from tests.helpers import brake_holding_slip
from tval_ecu.core.tyre import mu_and_slope, peak, slip_ratio
from tval_ecu.core.vehicle import GRAVITY_M_S2
from tval_ecu.vehicle import load_vehicle

VEHICLE = load_vehicle()
DRY = BUILTIN_SURFACES["dry"].tyre


def run_for(plant, state, torque, surface, seconds):
    out = None
    for _ in range(round(seconds / (plant.substep_ns * 1e-9))):
        out = plant.substep(state, np.asarray(torque, dtype=float), surface)
    return out


def test_static_equilibrium_loads_sum_to_weight_and_split_by_cog():
    plant = VehiclePlant(VEHICLE)
    state = plant.initial_state(0.0)
    state.heave_m, state.pitch_rad = 0.03, -0.01  # released from a displaced position
    out = run_for(plant, state, np.zeros(4), DRY, 8.0)
    weight = VEHICLE.mass_kg * GRAVITY_M_S2
    wheelbase, a = VEHICLE.wheelbase_m, VEHICLE.cog_to_front_axle_m
    assert out.fz_n.sum() == pytest.approx(weight, rel=1e-4)
    assert out.fz_n[:2].sum() == pytest.approx(weight * (wheelbase - a) / wheelbase, rel=1e-3)
    assert out.fz_n[2:].sum() == pytest.approx(weight * a / wheelbase, rel=1e-3)
    assert abs(state.heave_m) < 1e-4 and abs(state.pitch_rad) < 1e-4


@pytest.mark.parametrize("torque_nm", [250.0, -250.0])
def test_steady_acceleration_load_transfer_is_m_a_h_over_l(torque_nm):
    plant = VehiclePlant(VEHICLE)
    state = plant.initial_state(6.0)  # low speed: aero drag is < 1 % of m a
    out = run_for(plant, state, [torque_nm] * 4, DRY, 2.5)
    a = out.accel_m_s2
    assert abs(a) > 1.0
    expected = VEHICLE.mass_kg * a * VEHICLE.cog_height_m / VEHICLE.wheelbase_m
    nf0, nr0 = VEHICLE.static_axle_loads_n
    assert nf0 - out.fz_n[:2].sum() == pytest.approx(expected, rel=0.05)
    assert out.fz_n[2:].sum() - nr0 == pytest.approx(expected, rel=0.05)
    # Anti-squat / anti-dive geometry makes the pitch smaller than with plain springs.
    plain = VehiclePlant(
        VEHICLE.with_overrides({"anti_dive_front_frac": 0.0, "anti_squat_rear_frac": 0.0})
    )
    state_plain = plain.initial_state(6.0)
    run_for(plain, state_plain, [torque_nm] * 4, DRY, 2.5)
    assert abs(state.pitch_rad) < abs(state_plain.pitch_rad)
    assert np.sign(state.pitch_rad) == -np.sign(torque_nm)  # nose-down positive


@pytest.mark.parametrize("surface", ["dry", "wet", "snow", "ice"])
def test_braking_at_peak_slip_stops_in_v2_over_2dg(surface):
    # Tyre-only check: aero drag and rolling resistance are switched off, because the
    # textbook distance v^2 / (2 D g) counts the tyre force alone.
    vehicle = VEHICLE.with_overrides({"drag_area_m2": 0.0, "rolling_resistance_coeff": 0.0})
    plant = VehiclePlant(vehicle)
    tyre = BUILTIN_SURFACES[surface].tyre
    kappa_peak = float(peak(*tyre).kappa)
    state = plant.initial_state(20.0)
    distance = brake_holding_slip(plant, state, tyre, -kappa_peak)
    expected = 20.0**2 / (2.0 * tyre.D * GRAVITY_M_S2)
    assert distance == pytest.approx(expected, rel=0.05)


def test_locked_wheels_and_standstill_give_no_nan_and_never_spin_backwards():
    plant = VehiclePlant(VEHICLE)
    ice = BUILTIN_SURFACES["ice"].tyre
    state = plant.initial_state(15.0)
    min_omega = np.inf
    for _ in range(round(30.0 / 0.002)):
        out = plant.substep(state, np.full(4, -3000.0), ice)
        min_omega = min(min_omega, float(state.omega_rad_s.min()))
        assert np.all(np.isfinite(out.fx_n)) and np.isfinite(state.speed_m_s)
    assert min_omega == 0.0  # the wheels locked ...
    assert state.speed_m_s == 0.0  # ... and the car came to rest, not backwards
    assert np.all(state.omega_rad_s == 0.0)
    # Held by the brake at standstill, then driven away from it.
    run_for(plant, state, np.full(4, -1000.0), DRY, 1.0)
    assert state.speed_m_s == 0.0 and np.all(state.omega_rad_s == 0.0)
    out = run_for(plant, state, [400.0, 400.0, 0.0, 0.0], DRY, 2.0)
    assert state.speed_m_s > 1.0 and np.all(np.isfinite(out.slip))


def test_wheel_integrator_is_stable_where_explicit_euler_is_not():
    # At 2 m/s (the scenarios' lowest speed) on dry asphalt the wheel mode is far faster
    # than the 2 ms step.
    plant = VehiclePlant(VEHICLE)
    state = plant.initial_state(2.0)
    state.omega_rad_s = state.omega_rad_s * np.array([1.05, 0.95, 1.02, 0.98])
    kappa = slip_ratio(state.omega_rad_s, state.speed_m_s, VEHICLE.radius_m)
    _, slope = mu_and_slope(kappa, *DRY)
    fz = VEHICLE.static_axle_loads_n[0] / 2
    jac = -(VEHICLE.radius_m**2) * fz * float(slope[0]) / (VEHICLE.inertia_kg_m2 * 2.0)
    assert abs(1.0 + 0.002 * jac) > 1.0  # forward Euler at 2 ms would diverge
    out = run_for(plant, state, np.zeros(4), DRY, 0.05)
    assert np.all(np.abs(out.slip) < 0.005)
    assert np.all(np.isfinite(state.omega_rad_s))


def test_default_step_agrees_with_a_fine_step():
    scenario = load_scenario("short-mixed")
    coarse = run_offline(scenario).timeseries
    fine = run_offline(scenario, substep_ns=250_000).timeseries
    assert np.max(np.abs(coarse["speed_m_s"] - fine["speed_m_s"])) < 1e-3
    assert coarse["power_w"].mean() == pytest.approx(fine["power_w"].mean(), rel=1e-3)
    np.testing.assert_allclose(coarse["fz_n"], fine["fz_n"], rtol=0.01)


def test_advance_rejects_bad_inputs():
    plant = VehiclePlant(VEHICLE)
    state = plant.initial_state(5.0)
    with pytest.raises(ValueError, match="multiple"):
        plant.advance(state, np.zeros(4), DRY, 3_000_000)
    with pytest.raises(ValueError, match="finite"):
        plant.advance(state, np.array([0.0, np.nan, 0.0, 0.0]), DRY, 10_000_000)
    with pytest.raises(ValueError, match="initial speed"):
        plant.initial_state(float("nan"))
