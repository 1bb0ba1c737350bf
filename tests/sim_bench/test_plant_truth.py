"""The plant's own truth (``[plant]``): each key changes what it names, by what it should.

Every test measures the effect on the plant, the sensors or the bus against the figure
the physics gives; a ``[plant]`` table that sets nothing runs exactly as no table.
"""

from __future__ import annotations

import ast
import dataclasses
import itertools
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sim_bench.bus_link import BusOptions
from sim_bench.drivetrain import Drivetrain
from sim_bench.plant import VehiclePlant
from sim_bench.plant_config import PlantConfig, PlantConfigError, nominal_wheel_load_n
from sim_bench.runner import CommandDelay, run_offline, run_on_bus
from sim_bench.scenario import ScenarioError, load_scenario, parse_scenario
from sim_bench.sensors import SensorConfig, SensorModel
from sim_bench.surfaces import BUILTIN_SURFACES
from sim_bench.tyre import load_scaled
from sim_bench.tyre import mu_and_slope as bench_mu_and_slope
from tests.helpers import REPO
from tval_ecu.config import default_config, with_particles
from tval_ecu.core.tyre import MagicFormula
from tval_ecu.core.tyre import mu_and_slope as ecu_mu_and_slope
from tval_ecu.vehicle import load_vehicle

VEHICLE = load_vehicle()
DRY = BUILTIN_SURFACES["dry"].tyre
ICE = BUILTIN_SURFACES["ice"].tyre
STEP_NS = 2_000_000
H_S = STEP_NS * 1e-9


def _plant(config: PlantConfig, vehicle=VEHICLE, step_ns: int = STEP_NS) -> VehiclePlant:
    return VehiclePlant(vehicle, step_ns, config)


def _run(plant: VehiclePlant, speed: float, torque: float, steps: int, surface=DRY):
    state = plant.initial_state(speed)
    outs = [plant.substep(state, np.full(4, torque), surface) for _ in range(steps)]
    return state, outs


# -- independence and identity ----------------------------------------------------------


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


#: What the plant may take from the ECU's core: the vehicle's data (the dataclass of the
#: vehicle file both read, and g), none of the ECU's models.
PLANT_MAY_IMPORT = {"tval_ecu.core.vehicle"}


def test_the_plant_imports_nothing_from_the_ecu_core_but_the_vehicle_data():
    # The plant and everything of sim_bench it imports, followed to the end.
    todo, seen = ["sim_bench.plant", "sim_bench.sensors"], set()
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        imported = _imports(REPO / (mod.replace(".", "/") + ".py"))
        core = {m for m in imported if m.startswith("tval_ecu.core")} - PLANT_MAY_IMPORT
        assert not core, (mod, imported)
        if "tval_ecu.core.vehicle" in imported:  # data only: no model in it
            assert _imports(REPO / "tval_ecu/core/vehicle.py") <= {
                "__future__",
                "dataclasses",
                "math",
                "typing",
                "collections.abc",
            }
        todo.extend(m for m in imported if m.startswith("sim_bench."))
    assert {"sim_bench.tyre", "sim_bench.drivetrain", "sim_bench.plant_config"} <= seen


def test_the_shared_tyre_is_the_ecus_formula_bit_for_bit():
    kappa = np.random.default_rng(3).uniform(-1.0, 1.0, 20_000)
    for surface in BUILTIN_SURFACES.values():
        t = surface.tyre
        bench = bench_mu_and_slope(kappa, t.B, t.C, t.D, t.E)
        ecu = ecu_mu_and_slope(kappa, t.B, t.C, t.D, t.E)
        assert np.array_equal(bench[0], ecu[0]) and np.array_equal(bench[1], ecu[1])


def test_an_empty_plant_table_runs_exactly_as_no_table(tmp_path):
    base = dataclasses.replace(load_scenario("short-mixed"), duration_s=2.0)
    text = (REPO / "sim_bench/data/scenarios/short-mixed.toml").read_text()
    data = tomllib.loads(text)
    data["plant"] = {"mass_scale": 1.0, "tyre": "shared", "can_delay_ms": 0.0}
    same = dataclasses.replace(parse_scenario(data, "x.toml", tmp_path), duration_s=2.0)
    a, b = run_offline(base).timeseries, run_offline(same).timeseries
    assert a.keys() == b.keys()
    for key in a:
        assert np.array_equal(a[key], b[key]), key


def test_plant_table_errors_name_the_key_and_its_range(tmp_path):
    base = {
        "name": "x",
        "duration_s": 5.0,
        "cycle": {"name": "EUDC"},
        "surface": [{"t_s": 0.0, "name": "dry"}],
    }
    cases = [
        ({"mass_scale": 3.0}, r"plant.mass_scale = 3 is outside its range \[0.7, 1.5\]"),
        ({"masss_scale": 1.0}, "unknown key plant.'masss_scale'"),
        ({"tyre": "pacejka"}, "plant.tyre = 'pacejka'; allowed: shared, own"),
        ({"load_sensitivity": 0.1}, 'load_sensitivity need tyre = "own"'),
        ({"wheel_encoder_teeth": 2.5}, "must be an integer"),
        ({"wheel_encoder_teeth": 2}, "must be 0 .* or at least 4"),
        ({"can_delay_ms": float("nan")}, "must be finite"),
        ({"slip_limit": "high"}, "must be a number"),
    ]
    for table, message in cases:
        with pytest.raises(ScenarioError, match=message):
            parse_scenario({**base, "plant": table}, "x.toml", tmp_path)
    with pytest.raises(PlantConfigError, match="wheel_speed_bias_pct"):
        PlantConfig(wheel_speed_bias_pct=-1.0)
    odd = dataclasses.replace(load_scenario("short-dry"), plant=PlantConfig(can_delay_ms=3.0))
    with pytest.raises(ValueError, match="can_delay_ms = 3 is not a whole number of plant steps"):
        run_offline(odd)
    late = dataclasses.replace(load_scenario("short-dry"), plant=PlantConfig(gnss_latency_ms=15.0))
    with pytest.raises(ValueError, match="gnss_latency_ms = 15 is not a whole number"):
        run_offline(late)


# -- the car's scales -------------------------------------------------------------------


def test_mass_scale_changes_the_acceleration_for_the_same_torque_by_the_mass_ratio():
    car = VEHICLE.with_overrides({"drag_area_m2": 0.0, "rolling_resistance_coeff": 0.0})
    accel = {}
    for scale in (1.0, 1.08):
        _, outs = _run(_plant(PlantConfig(mass_scale=scale), car), 20.0, 150.0, 500)
        accel[scale] = outs[-1].accel_m_s2
    # The wheels' inertia takes the same share in both: a = (sum T / R) / (m + 4 I / R^2).
    r, i_w = car.radius_m, car.inertia_kg_m2
    expected = (car.mass_kg + 4 * i_w / r**2) / (1.08 * car.mass_kg + 4 * i_w / r**2)
    assert accel[1.08] / accel[1.0] == pytest.approx(expected, rel=2e-3)


def test_inertia_scale_scales_pitch_and_wheel_inertia():
    rates, spin = {}, {}
    for scale in (1.0, 1.1):
        plant = _plant(PlantConfig(inertia_scale=scale))
        state = plant.initial_state(20.0)
        state.pitch_rad = 0.01  # the springs push back; no tyre force at zero slip
        plant.substep(state, np.zeros(4), DRY)
        rates[scale] = state.pitch_rate_rad_s
        # A wheel on ice past its peak (the step is explicit there): d omega = h T' / I_w.
        state = plant.initial_state(20.0)
        state.omega_rad_s = np.full(4, 20.0 * 1.5 / VEHICLE.radius_m)
        state.slip_state = state.omega_rad_s * 0.0 + 0.5
        before = state.omega_rad_s.copy()
        out = plant.substep(state, np.full(4, 500.0), ICE)
        net = 500.0 - plant.params.radius_m * out.fx_n - plant.rolling_moment_nm(before, out.fz_n)
        spin[scale] = (state.omega_rad_s - before) / (H_S * net)
    assert rates[1.1] / rates[1.0] == pytest.approx(1 / 1.1, rel=1e-9)
    assert spin[1.0] == pytest.approx(np.full(4, 1 / VEHICLE.inertia_kg_m2), rel=1e-9)
    assert spin[1.1] == pytest.approx(np.full(4, 1 / (1.1 * VEHICLE.inertia_kg_m2)), rel=1e-9)
    # wheel_inertia_scale sets the wheels' apart from the pitch inertia.
    apart = _plant(PlantConfig(inertia_scale=1.1, wheel_inertia_scale=0.9)).params
    assert apart.pitch_inertia_kg_m2 == pytest.approx(1.1 * VEHICLE.pitch_inertia_kg_m2)
    assert apart.inertia_kg_m2 == pytest.approx(0.9 * VEHICLE.inertia_kg_m2)


def test_cog_height_scale_scales_the_steady_load_transfer():
    car = VEHICLE.with_overrides({"drag_area_m2": 0.0})
    transfer = {}
    for scale in (1.0, 1.1):
        plant = _plant(PlantConfig(cog_height_scale=scale), car)
        _, outs = _run(plant, 15.0, 300.0, 1500)  # 3 s: the body has settled
        out = outs[-1]
        rear_gain = 2 * out.fz_n[2] - plant.params.static_axle_loads_n[1]
        transfer[scale] = rear_gain / out.fx_n.sum()
    # Steady state: the rear axle gains h sum(F_x) / l.
    assert transfer[1.0] == pytest.approx(car.cog_height_m / car.wheelbase_m, rel=0.02)
    assert transfer[1.1] / transfer[1.0] == pytest.approx(1.1, rel=0.01)


def test_wheel_radius_scale_is_the_plants_rolling_radius():
    plant = _plant(PlantConfig(wheel_radius_scale=1.004))
    state, outs = _run(plant, 20.0, 0.0, 250)
    # A free-rolling wheel turns at U / R_plant; the ECU, with its own R, reads 0.4 % slow.
    assert state.omega_rad_s * 1.004 * VEHICLE.radius_m == pytest.approx(
        np.full(4, state.speed_m_s), rel=1e-3
    )
    assert abs(outs[-1].slip).max() < 2e-3


# -- the plant's own tyre ---------------------------------------------------------------


def test_load_sensitivity_lowers_the_peak_of_a_loaded_tyre():
    config = PlantConfig(tyre="own", load_sensitivity=0.15)
    plant = _plant(config)
    _, outs = _run(plant, 15.0, 600.0, 500)
    out = outs[-1]
    fz0 = nominal_wheel_load_n(VEHICLE)
    assert out.peak_mu == pytest.approx(DRY.D * (1.0 - 0.15 * (out.fz_n - fz0) / fz0), rel=1e-12)
    assert out.fz_n[2] > fz0 > out.fz_n[0] and out.peak_mu[2] < DRY.D < out.peak_mu[0]
    # The shared tyre's peak is D whatever the load.
    _, shared = _run(_plant(PlantConfig()), 15.0, 600.0, 500)
    assert np.all(shared[-1].peak_mu == DRY.D)


def test_stiffness_load_sensitivity_scales_the_slip_stiffness_per_load():
    fz0 = 4000.0
    fz = np.array([2000.0, 4000.0, 6000.0, 8000.0])
    b, d = load_scaled(DRY, fz, fz0, 0.1, 0.2)
    _, slope = bench_mu_and_slope(np.zeros(4), b, DRY.C, d, DRY.E)
    dfz = (fz - fz0) / fz0
    assert slope == pytest.approx(DRY.B * DRY.C * DRY.D * (1.0 + 0.2 * dfz), rel=1e-9)
    assert d == pytest.approx(DRY.D * (1.0 - 0.1 * dfz), rel=1e-12)


def test_relaxation_length_makes_the_force_follow_the_slip_after_sigma_over_speed():
    speed, sigma, kappa = 10.0, 0.4, 0.05
    # A wheel too heavy to move in 0.2 s on a road too slippery to move the car holds its
    # slip: the carcass's lag alone shows.
    heavy = VEHICLE.with_overrides({"inertia_kg_m2": 1e7, "drag_area_m2": 0.0})
    glaze = MagicFormula(DRY.B, DRY.C, 0.001, DRY.E)

    def forces(config: PlantConfig) -> tuple[list[float], list[float]]:
        plant = _plant(config, heavy)
        state = plant.initial_state(speed)
        state.omega_rad_s = np.full(4, (1.0 + kappa) * speed / heavy.radius_m)
        transient, force = [], []
        for _ in range(100):
            out = plant.substep(state, np.zeros(4), glaze)
            transient.append(state.slip_state[2])
            force.append(out.fx_n[2])
        return transient, force

    transient, force = forces(PlantConfig(tyre="own", relaxation_length_m=sigma))
    tau_steps = round(sigma / speed / H_S)  # 20 steps of 2 ms
    assert transient[tau_steps - 1] / kappa == pytest.approx(1.0 - math.exp(-1.0), abs=0.02)
    assert transient[-1] / kappa == pytest.approx(1.0 - math.exp(-5.0), abs=0.01)
    # Without relaxation the force is there at once; with it, it builds up over sigma / U.
    _, instant = forces(PlantConfig(tyre="own"))
    assert force[0] < 0.1 * instant[0]
    assert force[-1] == pytest.approx(instant[-1], rel=0.02)


def test_the_relaxed_wheel_step_agrees_with_a_fine_step_on_dry_road():
    # A normal wheel on dry road: the coupled (omega, kappa') step, its signs and its
    # coupling terms, against the same plant at a 20 times finer step.
    config = PlantConfig(tyre="own", relaxation_length_m=0.3, load_sensitivity=0.05)

    def trace(step_ns: int, cfg: PlantConfig) -> np.ndarray:
        plant = _plant(cfg, step_ns=step_ns)
        state = plant.initial_state(15.0)
        out = []
        for k in range(100):  # 0.2 s: a 400 N m step at 20 ms
            torque = np.full(4, 400.0 if k >= 10 else 0.0)
            res = plant.advance(state, torque, DRY, STEP_NS)
            out.append((res.fx_n[2], state.omega_rad_s[2]))
        return np.array(out)

    coarse, fine = trace(STEP_NS, config), trace(STEP_NS // 20, config)
    # The settled force (the fine step still rings in the 15-25 Hz wheel-carcass mode,
    # which the 2 ms backward-Euler step damps: compare its mean over the last 40 ms).
    assert coarse[-20:, 0].mean() == pytest.approx(fine[-20:, 0].mean(), rel=0.01)
    spin_error = np.max(np.abs(coarse[:, 1] - fine[:, 1]) / fine[:, 1])
    assert spin_error < 0.012  # the spin all along (0.86 % at the torque step)
    assert np.max(np.abs(coarse[:, 0] - fine[:, 0])) < 0.25 * np.max(fine[:, 0])
    # The carcass matters: the model without it is three times further off.
    rigid = trace(STEP_NS, PlantConfig(tyre="own", load_sensitivity=0.05))
    assert np.max(np.abs(rigid[:, 1] - fine[:, 1]) / fine[:, 1]) > 2 * spin_error


# -- the motors -------------------------------------------------------------------------


def test_motor_power_limits_the_drive_torque_at_speed():
    plant = _plant(PlantConfig(motor_max_power_kw=50.0))
    state, outs = _run(plant, 30.0, 1400.0, 5)
    omega = state.omega_rad_s
    assert np.all(outs[-1].torque_nm <= 50e3 / omega * 1.02)
    assert np.all(outs[-1].torque_nm < 1400.0)
    _, braking = _run(plant, 30.0, -1400.0, 5)  # braking: the friction brake adds the rest
    assert np.all(braking[-1].torque_nm == -1400.0)


def test_motor_time_constant_is_a_first_order_torque_response():
    tau_ms = 10.0
    dt = Drivetrain(PlantConfig(motor_time_constant_ms=tau_ms), VEHICLE, H_S)
    zeros = np.zeros(4)
    motor = zeros
    torques = []
    for _ in range(50):
        motor = dt.torque_nm(zeros + 100.0, motor, zeros + 50.0, 15.0, zeros, zeros, zeros)
        torques.append(motor[0])
    keep = (tau_ms * 1e-3) / (tau_ms * 1e-3 + H_S)
    expected = 100.0 * (1.0 - keep ** np.arange(1, 51))
    assert np.allclose(torques, expected, rtol=1e-12)
    # After tau the response is near 1 - 1/e (backward Euler at h = tau / 5: within 0.04).
    assert torques[4] / 100.0 == pytest.approx(1.0 - math.exp(-1.0), abs=0.04)


@pytest.mark.parametrize("relaxation_m", [0.0, 0.25])
@pytest.mark.parametrize("command_nm", [1000.0, -2500.0])
def test_slip_limit_holds_a_wheel_on_ice_without_reversing_the_torque(command_nm, relaxation_m):
    tyre = "own" if relaxation_m else "shared"
    free = _plant(PlantConfig(tyre=tyre, relaxation_length_m=relaxation_m))
    held = _plant(PlantConfig(tyre=tyre, relaxation_length_m=relaxation_m, slip_limit=0.2))
    _, free_out = _run(free, 8.0, command_nm, 500, ICE)
    _, held_out = _run(held, 8.0, command_nm, 500, ICE)
    slips = np.array([o.slip for o in held_out[100:]])
    torques = np.array([o.torque_nm for o in held_out])
    if command_nm > 0:
        assert max(o.slip.max() for o in free_out[-50:]) > 3.0  # spinning away
        assert slips.max() <= 0.2 + 1e-3
        assert np.all(torques >= 0.0) and np.all(torques <= command_nm)
    else:
        assert min(o.slip.min() for o in free_out[-50:]) == -1.0  # locked
        assert slips.min() >= -0.2 - 1e-3
        assert np.all(torques <= 0.0) and np.all(torques >= command_nm)
    # Held at the limit, not far inside it (it is a limiter, not a torque cut).
    assert np.abs(slips[-100:]).mean() == pytest.approx(0.2, abs=0.03)


# -- sensors ----------------------------------------------------------------------------


def _sensors(config: PlantConfig, seed: int = 1, **sensor) -> SensorModel:
    rngs = np.random.SeedSequence(seed).spawn(3)
    gens = [np.random.default_rng(r) for r in rngs]
    return SensorModel(SensorConfig(**sensor), gens[0], gens[1], config, gens[2])


def test_the_encoder_counts_teeth_in_steps_of_2pi_over_teeth_times_period():
    teeth, period = 48, 0.01
    sensors = _sensors(PlantConfig(wheel_encoder_teeth=teeth), wheel_speed_variance_rad2_s2=0.0)
    omega = np.array([60.1, 60.7, 61.3, 30.05])
    quantum = 2 * math.pi / (teeth * period)
    readings = []
    for k in range(1, 200):
        readings.append(sensors.wheel_speeds(omega, omega * k * period, k * 10_000_000))
    steps = np.array(readings) / quantum
    assert np.allclose(steps, np.round(steps), atol=1e-9)
    assert np.mean(readings, axis=0) == pytest.approx(omega, rel=0.01)
    assert np.mean(readings, axis=0) == pytest.approx(omega, rel=0.01)


def test_edge_timing_times_the_teeth_and_holds_a_slow_wheel():
    teeth, period_ns = 48, 10_000_000
    tooth = 2 * math.pi / teeth
    sensors = _sensors(
        PlantConfig(wheel_encoder_teeth=teeth, wheel_encoder_method="edge_timing"),
        wheel_speed_variance_rad2_s2=0.0,
    )
    # A wheel accelerating at 50 rad/s^2 from 40 rad/s: each window's reading is the
    # angle between its first and last edge over their time, within the 1 us timer.
    alpha, omega0 = 50.0, 40.0
    prev = 0.0
    for k in range(1, 100):
        t = k * period_ns / 1e9
        angle = np.full(4, omega0 * t + 0.5 * alpha * t * t)
        omega = np.full(4, omega0 + alpha * t)
        reading = sensors.wheel_speeds(omega, angle, k * period_ns)
        if k > 1:
            mean_spin = (angle[0] - prev) / (period_ns / 1e9)
            assert reading == pytest.approx(np.full(4, mean_spin), rel=2e-3)
        prev = angle[0]
    # A slow wheel (2 rad/s: one edge per 13 samples) reads one tooth over the time
    # between its last two edges, held between edges (the bound of one tooth over the
    # time since the last edge stays above a steady spin until the next edge is due).
    slow = _sensors(
        PlantConfig(wheel_encoder_teeth=teeth, wheel_encoder_method="edge_timing"),
        wheel_speed_variance_rad2_s2=0.0,
    )
    readings = []
    for k in range(1, 300):
        t = k * period_ns / 1e9
        readings.append(slow.wheel_speeds(np.full(4, 2.0), np.full(4, 2.0 * t), k * period_ns)[0])
    settled = np.array(readings[100:])
    assert settled == pytest.approx(np.full(settled.size, 2.0), rel=1e-3)
    assert readings[0] == 0.0  # no edge yet
    # Stopped: the reading decays as one tooth over the time since the last edge.
    still = [
        slow.wheel_speeds(np.zeros(4), np.full(4, 2.0 * 3.0), (300 + k) * period_ns)[0]
        for k in range(200)
    ]
    assert still[-1] < tooth / 1.9 and all(np.diff(still) <= 0)


def test_the_wheel_bias_is_a_fixed_scale_error_per_wheel():
    biases = np.array(
        [
            _sensors(
                PlantConfig(wheel_speed_bias_pct=0.3), seed, wheel_speed_variance_rad2_s2=0.0
            ).wheel_speeds(np.full(4, 50.0))
            / 50.0
            - 1.0
            for seed in range(200)
        ]
    )
    assert biases.std() == pytest.approx(0.003, rel=0.1)
    sensors = _sensors(PlantConfig(wheel_speed_bias_pct=0.3), 4, wheel_speed_variance_rad2_s2=0.0)
    first = sensors.wheel_speeds(np.full(4, 50.0))
    assert np.array_equal(sensors.wheel_speeds(np.full(4, 50.0)), first)  # fixed in time


@pytest.mark.parametrize("which", ["wheel", "gnss"])
def test_coloured_noise_has_the_variance_and_the_correlation_time(which):
    corr_s = 0.2
    config = (
        PlantConfig(wheel_speed_noise_corr_s=corr_s)
        if which == "wheel"
        else PlantConfig(gnss_noise_corr_s=corr_s)
    )
    sensors = _sensors(config)
    if which == "wheel":
        noise = np.array([sensors.wheel_speeds(np.zeros(4))[0] for _ in range(40_000)])
        period, var = 0.01, 0.5
    else:
        noise = np.array([sensors.gnss_speed(0.0) for _ in range(40_000)])
        period, var = 0.1, 0.2
    lag1 = np.corrcoef(noise[:-1], noise[1:])[0, 1]
    assert lag1 == pytest.approx(math.exp(-period / corr_s), abs=0.02)
    assert noise.var() == pytest.approx(var, rel=0.1)


def test_gnss_latency_reports_the_speed_of_that_long_ago():
    sensors = _sensors(PlantConfig(gnss_latency_ms=100.0), gnss_variance_m2_s2=0.0)
    sensors.use_tick(10_000_000)
    speeds = 10.0 + 0.01 * np.arange(300)
    reported = {}
    for k, v in enumerate(speeds):
        sensors.observe_speed(float(v))
        if k % 10 == 0:
            reported[k] = sensors.gnss_speed(float(v))
    for k, value in reported.items():
        assert value == speeds[max(k - 10, 0)]


# -- the bus ----------------------------------------------------------------------------


def test_can_delay_shifts_the_commands_effect_by_that_delay():
    car = VEHICLE.with_overrides({"drag_area_m2": 0.0, "rolling_resistance_coeff": 0.0})
    tick_ns, delay_ms = 10_000_000, 4.0

    def spins(config: PlantConfig) -> np.ndarray:
        plant = _plant(config, car)
        state = plant.initial_state(15.0)
        delay = CommandDelay(config.can_delay_ms, 0.0, STEP_NS, np.random.default_rng(0))
        out = []
        for k in range(10):
            delay.push(k * tick_ns, np.full(4, 300.0 if k >= 2 else 0.0))
            for dt_ns, torque in delay.segments(k * tick_ns, tick_ns):
                for _ in range(dt_ns // STEP_NS):
                    plant.substep(state, torque, DRY)
                    out.append(state.omega_rad_s[2])
        return np.array(out)

    now, later = spins(PlantConfig()), spins(PlantConfig(can_delay_ms=delay_ms))
    shift = round(delay_ms * 1e6 / STEP_NS)
    assert np.all(later[: 10 + shift] == now[0])  # nothing moves before the command arrives
    assert np.allclose(later[shift:], now[:-shift], rtol=1e-12, atol=1e-12)


def test_can_jitter_draws_each_delay_from_the_seed_and_keeps_the_order():
    def arrivals(seed: int, jitter_ms: float) -> list[int]:
        delay = CommandDelay(2.0, jitter_ms, STEP_NS, np.random.default_rng(seed))
        for k in range(200):
            delay.push(k * 10_000_000, np.full(4, float(k)))
        return [at for at, _ in delay._pending]

    first = arrivals(5, 6.0)
    assert first == arrivals(5, 6.0) and first != arrivals(6, 6.0)
    delays = {at - k * 10_000_000 for k, at in enumerate(first)}
    assert delays == {2_000_000, 4_000_000, 6_000_000, 8_000_000}
    # A jitter longer than the period: a later command never overtakes an earlier one.
    late = arrivals(5, 30.0)
    assert all(b >= a for a, b in itertools.pairwise(late))
    assert {at - k * 10_000_000 for k, at in enumerate(late)} - {
        2_000_000 + 2_000_000 * j for j in range(16)
    } == set()


# -- the built-in scenarios -------------------------------------------------------------


def test_nedc_ice_driver_only_keeps_the_wheels_and_the_power_bounded():
    # The first 100 s: take-off on ice at 47 s (the cycle's 0.83-0.94 m/s^2 is beyond the
    # grip of the two driven front wheels), 32 km/h cruise, stop.
    ice = dataclasses.replace(load_scenario("nedc-ice"), duration_s=100.0)
    dry_schedule = type(ice.surfaces)(
        [dataclasses.replace(c, surface=BUILTIN_SURFACES["dry"]) for c in ice.surfaces.changes]
    )
    dry = dataclasses.replace(ice, surfaces=dry_schedule)
    r_ice, r_dry = run_offline(ice), run_offline(dry)
    ts = r_ice.timeseries
    radius = ice.plant.vehicle(ice.vehicle).radius_m
    ratio = ts["omega_rad_s"] * radius / np.maximum(ts["speed_m_s"], 0.5)[:, None]
    over = np.any(ratio > 1.3, axis=1)
    longest = max((len(run) for run in "".join("x" if o else " " for o in over).split()), default=0)
    assert longest * 0.01 <= 0.5
    # Wherever the car is more than 2 km/h off the cycle, it is behind it on ice with its
    # driven wheels at the ice's grip (past its peak slip 0.087): the road, not the bench.
    err_kmh = (ts["speed_m_s"] - ts["speed_ref_m_s"]) * 3.6
    off = np.abs(err_kmh) > 2.0
    on_ice = ts["surface_D"] == ICE.D
    assert np.all(on_ice[off]) and np.all(err_kmh[off] < 0.0)
    assert np.all(ts["slip_front"][off] > 0.087)
    assert np.max(np.abs(err_kmh[~on_ice])) < 2.0
    power = r_ice.summary["mean_power_kw"]
    assert math.isfinite(power) and power < 1.5 * r_dry.summary["mean_power_kw"]


def test_the_realistic_scenarios_load_and_differ_from_the_ideal_car():
    real = load_scenario("eudc-mixed-real")
    ideal = load_scenario("eudc-mixed")
    assert real.vehicle == ideal.vehicle  # the ECU's car is the same
    assert real.plant != PlantConfig() and real.plant.tyre == "own"
    assert real.surfaces.changes == ideal.surfaces.changes
    assert real.plant.vehicle(real.vehicle).mass_kg == pytest.approx(1.09 * ideal.vehicle.mass_kg)


def test_the_issues_plant_table_runs_end_to_end_with_the_ecu(tmp_path):
    data = tomllib.loads((REPO / "sim_bench/data/scenarios/short-mixed.toml").read_text())
    data["plant"] = {
        "mass_scale": 1.08,
        "inertia_scale": 1.1,
        "cog_height_scale": 1.1,
        "wheel_radius_scale": 1.004,
        "tyre": "own",
        "load_sensitivity": 0.15,
        "relaxation_length_m": 0.4,
        "wheel_encoder_teeth": 48,
        "can_delay_ms": 2.0,
    }
    scenario = dataclasses.replace(parse_scenario(data, "x.toml", tmp_path), duration_s=4.0)
    config = with_particles(default_config(scenario.vehicle), 1000)
    result = run_on_bus(scenario, BusOptions(log_path=tmp_path / "bus.log", ecu_config=config))
    bus = result.summary["bus"]
    assert bus["ecu_step_errors"] == 0 and bus["frames_lost"] == 0
    assert bus["mcu_commands_accepted"] == bus["ecu_cycles"] == 400
    assert result.summary["plant"]["mass_scale"] == 1.08
    assert result.summary["speed_error_max_kmh"] < 2.0
    # The ECU was handed its own vehicle file, not the plant's car.
    side = json.loads((tmp_path / "bus.log.ecu.json").read_text())
    assert side["vehicle"]["mass_kg"] == scenario.vehicle.mass_kg == 1700.0
