"""Issue 8's fault matrix: every fault kind, injected while TVAL learns and while the
driver drives (sim_bench/fault_matrix.py), with the times the ECU must hold."""

import pytest

from sim_bench.fault_matrix import CASES, FLAG, run_case
from tval_ecu.vehicle import load_vehicle

VEHICLE = load_vehicle()
#: Torque step per 10 ms cycle the motor allows, plus the command's 0.5 N m resolution.
STEP_NM = VEHICLE.max_torque_rate_nm_s * 0.01 + 0.5

#: Flagged within (ms): two bad frames or three missed periods of a 10 ms message (plus
#: one cycle); the same in 100 ms messages (GNSS, rain/light) and TVAL_DIAG's period.
DETECT_MS = {
    "drop": 40,
    "delay": 40,
    "stuck_counter": 40,
    "counter_jump": 100,
    "bad_crc": 40,
    "intermittent_crc": 60,
    "stale_pair": 20,
    "wrong_dlc": 40,
    "out_of_range": 200,
    "stuck_value": 40,
    "noise_burst": 100,
    "gnss_outage": 200,
    "wheel_sensor_dead": 40,
    "implausible_wheel": 20,
    "brake_pressed": 20,
    "rain_flapping": 200,
    "cmd_loss_at_mcu": 40,
}
#: Kinds that take an input away: TVAL hands back, on the arbiter's hold (50 ms) and
#: ramp (2,000 N m/s from up to 1.5 kN m), or the motor's rate at the motor controller.
FALLBACK = {
    "drop",
    "delay",
    "stuck_counter",
    "bad_crc",
    "intermittent_crc",
    "stale_pair",
    "wrong_dlc",
    "stuck_value",
    "out_of_range",
    "gnss_outage",
    "wheel_sensor_dead",
    "implausible_wheel",
    "brake_pressed",
    "cmd_loss_at_mcu",
}
RAMP_OUT_MS = 900
#: Back in a normal mode with the flag clear (the estimator's event flags hold 1 s).
RECOVER_MS = 1100


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    out = tmp_path_factory.mktemp("fault-matrix")
    return {kind: run_case(kind, 2000, out) for kind in CASES}


@pytest.mark.parametrize("kind", list(CASES))
def test_fault_is_flagged_handed_back_and_recovered_with_nothing_unsafe(matrix, kind):
    r = matrix[kind]
    learning, driver_only = r["windows"]
    assert learning["w1_at_start"] == 1.0 and driver_only["w1_at_start"] == 0.0
    assert all(n > 0 for n in r["frames_affected"])
    # Nothing raised, every cycle ran, nothing unsafe or malformed went out.
    assert r["ecu_step_errors"] == 0 and r["ecu_cycles"] == 950
    assert r["ecu_frames_failing_dbc"] == 0 and r["ecu_frames_non_finite"] == 0
    assert r["cmd_abs_max_nm"] <= VEHICLE.max_brake_torque_nm
    assert r["applied_abs_max_nm"] <= VEHICLE.max_brake_torque_nm
    assert r["cmd_step_max_nm"] <= STEP_NM
    assert r["frames_logged_equal_sent"]
    # The estimator still knows the road at the end (D within 5 %).
    assert r["d_error_end_pct"] is not None and abs(r["d_error_end_pct"]) <= 5.0
    for w in (learning, driver_only):
        if FLAG[kind] is not None:
            assert w["detected_ms"] is not None and w["detected_ms"] <= DETECT_MS[kind], w
        assert w["recovered_ms"] is not None and w["recovered_ms"] <= RECOVER_MS, w
    if kind in FALLBACK:
        assert learning["ramped_out_ms"] is not None
        assert learning["ramped_out_ms"] <= RAMP_OUT_MS, learning
        assert driver_only["ramped_out_ms"] is not None
        assert driver_only["ramped_out_ms"] <= 20, driver_only
