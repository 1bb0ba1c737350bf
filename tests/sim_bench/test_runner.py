import dataclasses
import io
import json
import re

import numpy as np
import pytest

from sim_bench.cli import main as bench_main
from sim_bench.energy import cumulative_energy_j, total_power_w
from sim_bench.figures import BENCH_FIGURES
from sim_bench.runner import run_offline
from sim_bench.scenario import load_scenario
from tval_ecu.core.allocation import driver_wheel_torques
from tval_ecu.core.vehicle import GRAVITY_M_S2
from tval_ecu.vehicle import load_vehicle

VEHICLE = load_vehicle()
TRUE_STATE_KEYS = ("speed_m_s", "omega_rad_s", "fz_n", "fx_n", "torque_nm", "power_w")


@pytest.fixture(scope="module")
def eudc_mixed():
    return run_offline(load_scenario("eudc-mixed"))


@pytest.mark.slow
def test_driver_only_eudc_dry_tracks_within_2_kmh():
    result = run_offline(load_scenario("eudc-dry"))
    assert result.summary["speed_error_max_kmh"] < 2.0
    assert result.summary["distance_m"] == pytest.approx(6955 + 400 * 2.0, rel=0.002)


@pytest.mark.slow
def test_driver_only_eudc_mixed_tracks_within_2_kmh(eudc_mixed):
    s = eudc_mixed.summary
    assert s["speed_error_max_kmh"] < 2.0
    assert s["sim_s"] == pytest.approx(400.0)
    ts = eudc_mixed.timeseries
    # Driver-only is front-wheel drive: the rear wheels only ever brake.
    assert np.all(ts["torque_nm"][:, 2:] <= 0.0)
    # The true friction used never exceeds the surface's peak.
    assert np.all(np.abs(ts["mu"]) <= ts["peak_mu"][:, None] + 1e-12)
    assert set(np.unique(ts["surface_index"])) == set(range(10))


def test_same_seed_same_arrays_other_seed_changes_noise_only():
    scenario = load_scenario("short-mixed")
    a = run_offline(scenario).timeseries
    b = run_offline(scenario).timeseries
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    other = run_offline(dataclasses.replace(scenario, seed=scenario.seed + 1)).timeseries
    for key in TRUE_STATE_KEYS:
        np.testing.assert_array_equal(a[key], other[key], err_msg=key)
    assert not np.array_equal(a["gnss_speed_m_s"], other["gnss_speed_m_s"])
    assert not np.array_equal(a["wheel_speed_rad_s"], other["wheel_speed_rad_s"])


def test_sensor_rates_and_noise_variances(eudc_mixed):
    ts = eudc_mixed.timeseries
    np.testing.assert_allclose(np.diff(ts["gnss_t_s"]), 0.1, atol=1e-12)
    np.testing.assert_allclose(np.diff(ts["wheel_speed_t_s"]), 0.01, atol=1e-12)
    assert ts["gnss_t_s"].size == 4000 and ts["wheel_speed_t_s"].size == 40000
    # Truth at the sample times: the recording's rows are tick ends, so shift by one.
    t = ts["t_s"]
    speed_at = np.interp(
        ts["gnss_t_s"], np.concatenate(([0.0], t)), np.concatenate(([2.0], ts["speed_m_s"]))
    )
    gnss_err = ts["gnss_speed_m_s"] - speed_at
    assert gnss_err.var() == pytest.approx(0.2, rel=0.1)
    assert abs(gnss_err.mean()) < 0.03
    omega = np.vstack((np.full(4, 2.0 / VEHICLE.radius_m), ts["omega_rad_s"][:-1]))
    wheel_err = ts["wheel_speed_rad_s"] - omega
    np.testing.assert_allclose(wheel_err.var(axis=0), 0.5, rtol=0.05)


def test_energy_accounting(eudc_mixed):
    ts = eudc_mixed.timeseries
    np.testing.assert_allclose(
        ts["wheel_power_w"], ts["torque_nm"] * ts["omega_rad_s"], rtol=0.05, atol=50.0
    )
    assert np.all(ts["power_w"] >= ts["power_regen_w"])
    braking = ts["wheel_power_w"].sum(axis=1) < 0
    assert braking.any()
    s = eudc_mixed.summary
    assert s["mean_power_kw"] > s["mean_power_regen_kw"] > 0
    assert s["energy_kwh"] == pytest.approx(s["mean_power_kw"] * 400 / 3600, rel=1e-9)
    p, pr = total_power_w(np.array([[1000.0, -500.0, 0.0, -100.0]]), 0.7)
    assert p[0] == 1000.0 and pr[0] == pytest.approx(1000.0 - 0.7 * 600.0)
    e = cumulative_energy_j(np.array([0.0, 1.0, 3.0]), np.array([10.0, 10.0, 20.0]))
    np.testing.assert_allclose(e, [0.0, 10.0, 40.0])


def test_driver_torque_allocation():
    drive = driver_wheel_torques(1.0, VEHICLE)
    assert drive[2] == drive[3] == 0.0 and drive[0] == drive[1] > 0
    m_eff = VEHICLE.mass_kg + 4 * VEHICLE.inertia_kg_m2 / VEHICLE.radius_m**2
    assert drive.sum() == pytest.approx(m_eff * 1.0 * VEHICLE.radius_m)
    brake = driver_wheel_torques(-5.0, VEHICLE)
    n_f = VEHICLE.mass_kg * (GRAVITY_M_S2 * VEHICLE.cog_to_rear_axle_m + 5.0 * VEHICLE.cog_height_m)
    share = n_f / (VEHICLE.mass_kg * GRAVITY_M_S2 * VEHICLE.wheelbase_m)
    assert brake[:2].sum() / brake.sum() == pytest.approx(share)
    assert np.all(driver_wheel_torques(-30.0, VEHICLE) >= -VEHICLE.max_brake_torque_nm)
    assert np.all(driver_wheel_torques(30.0, VEHICLE) <= VEHICLE.max_drive_torque_nm)
    with pytest.raises(ValueError, match="finite"):
        driver_wheel_torques(float("nan"), VEHICLE)


def test_cli_run_writes_the_documented_files(tmp_path, capsys):
    out = tmp_path / "run"
    assert bench_main(["run", "--scenario", "short-dry", "--ecu", "none", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("wall_s", "sim_s", "speed_error_max_kmh", "mean_power_kw", "mean_power_regen_kw"):
        assert isinstance(summary[key], float)
    assert summary["sim_s"] == pytest.approx(30.0)
    with np.load(out / "timeseries.npz") as ts:
        n = ts["t_s"].size
        for key in (
            "t_s",
            "speed_m_s",
            "speed_ref_m_s",
            "accel_m_s2",
            "accel_request_m_s2",
            "peak_mu",
            "mu_front",
            "mu_rear",
            "power_w",
            "power_regen_w",
        ):
            assert ts[key].shape == (n,), key
        assert ts["slip"].shape == (n, 4) and ts["rain_sensor"].shape == (n,)
    for name in BENCH_FIGURES:
        assert (out / f"{name}.png").stat().st_size > 10_000
    assert not (out / "paramd.png").exists()  # no ECU, no estimate figures
    assert "No ECU was in the loop" in (out / "report.md").read_text()
    assert "short-dry" in capsys.readouterr().out


def test_cli_refuses_a_bad_scenario(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[cycle]\nname = "EUDC"\n[[surface]]\nt_s = 0.0\nname = "mud"\n')
    assert bench_main(["run", "--scenario", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "'mud' is not a built-in surface" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_progress_lines_mark_each_tenth_of_the_simulated_time():
    """Off a terminal (a pipe, CI) a run prints a plain line at each tenth of its ticks,
    from the simulated time: the same lines on any machine but for their wall time."""
    stream = io.StringIO()
    scenario = dataclasses.replace(load_scenario("short-dry"), duration_s=1.0)
    run_offline(scenario, progress_lines=stream)
    lines = stream.getvalue().splitlines()
    assert [re.sub(r", [0-9.]+ s wall\)$", ")", line) for line in lines] == [
        f"short-dry: {10 * i:3d} % ({i / 10:.1f} of 1.0 s simulated)" for i in range(1, 11)
    ]
    # Fewer ticks than lines: one line a tick, never two for the same tick.
    stream = io.StringIO()
    run_offline(dataclasses.replace(scenario, duration_s=0.05), progress_lines=stream)
    assert len(stream.getvalue().splitlines()) == 5


def test_cli_prints_progress_lines_when_stderr_is_not_a_terminal(tmp_path, capsys):
    args = ["run", "--scenario", "short-dry", "--ecu", "none", "--duration", "1", "--no-plots"]
    assert bench_main([*args, "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err  # pytest's capture is not a terminal
    assert err.count("s simulated") == 10 and "100 % (1.0 of 1.0 s simulated" in err
    assert bench_main([*args, "--out", str(tmp_path / "b"), "--quiet"]) == 0
    assert capsys.readouterr().err == ""
