"""The bench and the ECU on the bus: closed loop, fallbacks, logs, real time, CLIs."""

import dataclasses
import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time
from typing import Any

import can
import cantools
import numpy as np
import pytest
from can.io.blf import FILE_HEADER_SIZE

from sim_bench.bus_link import BusLink, BusOptions
from sim_bench.buslog import FrameLog, LogFormatError
from sim_bench.cli import main as bench_main
from sim_bench.faults import parse_fault
from sim_bench.figures import BENCH_FIGURES, ECU_FIGURES
from sim_bench.nodes import BenchSetupError
from sim_bench.runner import run_on_bus
from sim_bench.scenario import load_scenario
from tests.helpers import REPO
from tval_ecu.can.dbc import DEFAULT_DBC_PATH, load_database
from tval_ecu.cli import main as ecu_main
from tval_ecu.config import default_config, with_particles, with_policy
from tval_ecu.core.controller.tval import TvalPolicy
from tval_ecu.core.messages import Mode
from tval_ecu.runtime.realtime import EcuRunResult, run_ecu_realtime

DB = load_database()
# Typed as Any: cantools returns a union of database kinds and of decode results.
CANTOOLS: Any = cantools.database.load_file(DEFAULT_DBC_PATH, strict=True)
TICK_S = 0.01


def read_log(path):
    with can.LogReader(str(path)) as reader:
        return list(reader)


#: Particles of the ECU in the bus tests: the closed-loop checks do not depend on N, and
#: 2,000 keep the 400 s runs short (the estimator tests use the default 10,000).
TEST_PARTICLES = 2000


#: The controller's DCEE subsample in the bus tests (the default is 1,000): its cost does
#: not shrink with N, and these tests check the bus, not the learning (test_tval_loop.py).
TEST_DCEE_PARTICLES = 200


def options(policy=TvalPolicy.REGULATED, **kwargs):
    scenario_vehicle = load_scenario("eudc-mixed").vehicle
    config = with_policy(with_particles(default_config(scenario_vehicle), TEST_PARTICLES), policy)
    tuning = dataclasses.replace(config.step.tuning, dcee_particles=TEST_DCEE_PARTICLES)
    config = dataclasses.replace(config, step=dataclasses.replace(config.step, tuning=tuning))
    return BusOptions(ecu_config=config, **kwargs)


@pytest.fixture(scope="module")
def eudc_bus(tmp_path_factory):
    """The whole cycle with the passive ECU: driver only, the estimator running."""
    log = tmp_path_factory.mktemp("eudc") / "bus.log"
    return run_on_bus(load_scenario("eudc-mixed"), options(TvalPolicy.PASSIVE, log_path=log)), log


@pytest.mark.slow
def test_eudc_mixed_driver_only_over_can_tracks_and_the_ecu_answers_every_cycle(eudc_bus):
    result, _ = eudc_bus
    s, bus, ts = result.summary, result.summary["bus"], result.timeseries
    assert s["ecu"] == "internal" and bus["timing"] == "lockstep"
    assert s["speed_error_max_kmh"] < 2.0
    assert bus["ecu_cycles"] == 40_000
    assert bus["mcu_commands_accepted"] == bus["ecu_cycles"]  # one command per cycle, all taken
    assert bus["mcu_command_rejected"] == 0 and bus["ecu_rx_fault_count"] == 0
    assert bus["frames_lost"] == 0
    assert bus["frames_logged"] == bus["frames_sent_bench"] + bus["frames_sent_ecu"]
    # The MCU applies the ECU's torques except while its monitor debounces the first frames.
    fallback = np.flatnonzero(ts["mcu_fallback"])
    assert fallback.tolist() == [0, 1]
    assert bus["mcu_fallback_s"] == pytest.approx(0.02)
    # Driver-only arbitration: after the start-up ramp the ECU passes the driver through,
    # up to the bus's quantisation (request 0.001 m/s^2, torque 0.5 N m).
    settled = np.flatnonzero(ts["ecu_mode"] == Mode.DRIVER_ONLY)
    assert settled[0] < 100 and np.all(ts["ecu_mode"][settled[0] :] == Mode.DRIVER_ONLY)
    later = slice(settled[0] + 1, None)
    np.testing.assert_allclose(ts["torque_nm"][later], ts["torque_driver_nm"][later], atol=0.6)


def test_dropped_torque_commands_make_the_motor_controller_fall_back(tmp_path):
    drop = parse_fault(
        {"kind": "drop", "target": "TVAL_TORQUE_CMD", "start_s": 10.0, "duration_s": 0.5}, "t"
    )
    scenario = dataclasses.replace(load_scenario("short-dry"), duration_s=14.0, faults=(drop,))
    log = tmp_path / "bus.log"
    result = run_on_bus(scenario, options(log_path=log))
    ts, bus = result.timeseries, result.summary["bus"]
    assert bus["frames_dropped_injected"] == 50
    fallback = np.flatnonzero(ts["mcu_fallback"])
    # Last command at 9.99 s: timed out 3 periods later, at 10.02 s, which makes the
    # monitor forget the counter. Commands again from 10.50 s (the counter 51 = 3 (mod
    # 16) on): a new sequence, valid after 3 good frames, at 10.52 s (ticks are 10 ms; 0
    # and 1: start-up).
    expected = [0, 1, *range(1002, 1052)]
    assert fallback.tolist() == expected
    # In fallback the MCU applies the driver's torques it computes itself.
    np.testing.assert_allclose(
        ts["torque_nm"][1002:1052], ts["torque_driver_nm"][1002:1052], atol=0.6
    )
    assert result.summary["speed_error_max_kmh"] < 2.0
    # The MCU's status frames on the bus say so.
    mcu_id = DB["MCU_STATUS"].spec.frame_id
    status = [
        (round(m.timestamp / TICK_S), CANTOOLS.decode_message(mcu_id, m.data)["TORQUE_SOURCE"])
        for m in read_log(log)
        if m.arbitration_id == mcu_id
    ]
    fell_back = [k for k, source in status if source == "DRIVER_FALLBACK"]
    assert fell_back == expected
    assert bus["frames_logged"] == bus["frames_sent_bench"] + bus["frames_sent_ecu"]


@pytest.fixture(scope="module")
def short_logs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("det")
    scenario = load_scenario("short-mixed")
    paths = []
    for name, seed in (("a", scenario.seed), ("b", scenario.seed), ("c", scenario.seed + 1)):
        path = folder / f"{name}.log"
        run_on_bus(dataclasses.replace(scenario, seed=seed), options(log_path=path))
        paths.append(path)
    return paths


def test_two_runs_with_one_seed_give_byte_identical_logs(short_logs):
    a, b, c = (p.read_bytes() for p in short_logs)
    assert a == b
    assert a != c  # another seed changes the sensor noise, hence the frames


def test_the_log_decodes_with_cantools_every_frame_with_good_counters(short_logs):
    frames = read_log(short_logs[0])
    counts: dict[str, int] = {}
    last_counter: dict[str, int] = {}
    last_t = 0.0
    for m in frames:
        msg = CANTOOLS.get_message_by_frame_id(m.arbitration_id)
        decoded = msg.decode(m.data)
        counts[msg.name] = counts.get(msg.name, 0) + 1
        assert m.timestamp >= last_t
        last_t = m.timestamp
        if "COUNTER" in decoded:
            if msg.name in last_counter:
                assert decoded["COUNTER"] == (last_counter[msg.name] + 1) % 16, msg.name
            last_counter[msg.name] = decoded["COUNTER"]
    n = 4000  # 40 s at 10 ms
    assert counts == {
        "WHEEL_SPEEDS": n,
        "DRIVER_DEMAND": n,
        "TVAL_TORQUE_CMD": n,
        "TVAL_STATUS": n,
        "MCU_STATUS": n,
        "TVAL_ESTIMATE": n // 2,
        "TVAL_SAFETY": n // 2,
        "GNSS_SPEED": n // 10,
        "RAIN_LIGHT": n // 10,
        "TVAL_DIAG": n // 10,
        "TVAL_DIAG_EST": n // 10,
        "TVAL_LEARNING": n // 2,
        "TVAL_BOUNDS": n // 2,
        "TVAL_DIAG_BELIEF": n // 10,
    }
    est = [
        CANTOOLS.decode_message(m.arbitration_id, m.data)
        for m in frames
        if m.arbitration_id == 0x102
    ]
    # "Not available" (SNA) until the filter has its first GNSS and wheel speeds, then
    # always valid, never an invented number in between.
    first_valid = next(i for i, e in enumerate(est) if e["ESTIMATE_VALID"] == 1)
    assert 0 < first_valid < 20
    assert all(e["PEAK_MU"] == "SNA" for e in est[:first_valid])
    assert all(isinstance(e["PEAK_MU"], float) for e in est[first_valid:])


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_other_log_formats_are_complete_and_readable(tmp_path, suffix):
    scenario = load_scenario("short-dry")
    log = tmp_path / f"bus{suffix}"
    result = run_on_bus(dataclasses.replace(scenario, duration_s=2.0), BusOptions(log_path=log))
    frames = read_log(log)
    assert len(frames) == result.summary["bus"]["frames_logged"] > 0
    assert {m.arbitration_id for m in frames} == {s.frame_id for s in DB.specs}


def test_unknown_log_suffix_and_missing_mf4_writer_are_clear_errors(tmp_path):
    with pytest.raises(LogFormatError, match="unknown suffix"):
        FrameLog(tmp_path / "bus.txt2")
    if importlib.util.find_spec("asammdf") is None:
        with pytest.raises(LogFormatError, match="asammdf"):
            FrameLog(tmp_path / "bus.mf4")


def test_realtime_mode_starts_and_stops_cleanly(tmp_path):
    scenario = dataclasses.replace(load_scenario("short-dry"), duration_s=1.5)
    log = tmp_path / "rt.log"
    t0 = time.monotonic()
    result = run_on_bus(scenario, options(realtime=True, channel="tval-rt-test", log_path=log))
    wall = time.monotonic() - t0
    bus = result.summary["bus"]
    assert bus["timing"] == "realtime"
    assert wall >= 1.5
    assert not any(t.name == "tval-ecu" for t in threading.enumerate())
    # The ECU ran on its own wall clock from before the bench's first tick to after the
    # start of its last (149 ticks of 10 ms later: the stop is set once that tick is
    # done, which on a loaded machine is at once), and the deadlines it met or skipped
    # follow that clock: a cycle longer than the period skips deadlines instead of
    # stretching time, however slow the machine, and none are run twice to catch up.
    assert 1.49 <= bus["ecu_run_s"] <= wall
    deadlines = bus["ecu_cycles"] + bus["ecu_missed_deadlines"]
    assert 1 <= deadlines <= bus["ecu_run_s"] / 0.010 + 1
    assert bus["ecu_cycles"] > 0
    # Every command of the ECU's cycles reached the motor controller and was taken, apart
    # from those of the cycle that ran as the bench stopped.
    assert bus["ecu_cycles"] - 2 <= bus["mcu_commands_accepted"] <= bus["ecu_cycles"]
    assert bus["frames_lost"] == 0
    assert len(read_log(log)) == bus["frames_logged"]
    assert result.summary["speed_error_max_kmh"] < 2.0


def test_external_ecu_mode_talks_to_a_separately_started_ecu(tmp_path):
    # The ECU as `tval-ecu` runs it (its own bus, wall clock), here in a thread because
    # python-can's virtual bus does not cross processes; the vcan tier has its own tests.
    channel = "tval-external-test"
    stop = threading.Event()
    ready = threading.Event()
    results: list[EcuRunResult] = []
    config = with_particles(default_config(), TEST_PARTICLES)
    ecu = threading.Thread(
        target=lambda: results.append(
            run_ecu_realtime(DB, config, "virtual", channel, stop, ready=ready)
        )
    )
    ecu.start()
    try:
        assert ready.wait(120), "the ECU did not start"
        scenario = dataclasses.replace(load_scenario("short-dry"), duration_s=1.5)
        opts = BusOptions(
            ecu="external", realtime=True, channel=channel, log_path=tmp_path / "x.log"
        )
        t0_ns = time.monotonic_ns()
        result = run_on_bus(scenario, opts)
        t1_ns = time.monotonic_ns()
    finally:
        stop.set()
        ecu.join(timeout=5)
    bus = result.summary["bus"]
    assert result.summary["ecu"] == "external"
    assert "ecu_cycles" not in bus  # the bench cannot see inside an external ECU
    assert results and results[0].counters.frames_received > 0
    # The ECU was up before the bench's first tick and after its last, its deadlines (met
    # or skipped, however slow the machine) follow its clock, and the motor controller
    # took commands throughout (at most one per ECU cycle).
    loop = results[0].loop
    assert loop.start_ns <= t0_ns and loop.stop_ns >= t1_ns
    assert 1 <= loop.cycles + loop.missed_deadlines <= (loop.stop_ns - loop.start_ns) / 1e7 + 1
    assert 0 < bus["mcu_commands_accepted"] <= loop.cycles
    ecu_ids = {DB[n].spec.frame_id for n in ("TVAL_TORQUE_CMD", "TVAL_STATUS", "TVAL_DIAG")}
    assert ecu_ids <= {m.arbitration_id for m in read_log(tmp_path / "x.log")}


def test_bus_options_refuse_combinations_that_cannot_work():
    with pytest.raises(BenchSetupError, match="needs --realtime"):
        BusOptions(ecu="external")
    with pytest.raises(BenchSetupError, match="virtual interface"):
        BusOptions(interface="socketcan", channel="vcan0")
    drop = parse_fault(
        {"kind": "drop", "target": "TVAL_TORQUE_CMD", "start_s": 0.0, "duration_s": 1.0}, "t"
    )
    scenario = dataclasses.replace(load_scenario("short-dry"), faults=(drop,))
    with pytest.raises(BenchSetupError, match="lock-step with the internal ECU"):
        BusLink(scenario, DB, BusOptions(realtime=True), 10_000_000)


def test_bench_cli_default_is_the_internal_ecu_with_a_bus_log(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["run", "--scenario", "short-dry", "--out", str(out), "--duration", "1", "--no-plots"]
    args += ["--particles", "1000"]
    assert bench_main([*args, "--seed", "3"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ecu"] == "internal" and summary["seed"] == 3
    assert summary["sim_s"] == pytest.approx(1.0)
    assert summary["bus"]["log"] == str(out / "bus.log")
    assert (out / "bus.log.ecu.json").is_file()
    assert len(read_log(out / "bus.log")) == summary["bus"]["frames_logged"]
    assert "frames logged" in capsys.readouterr().out
    assert bench_main([*args, "--ecu", "external"]) == 2
    assert bench_main([*args, "--interface", "socketcan"]) == 2
    assert bench_main([*args, "--ecu", "none", "--log", str(tmp_path / "x.log")]) == 2
    assert bench_main([*args, "--log", str(tmp_path / "x.csv2")]) == 2
    assert "error" in capsys.readouterr().err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_leaves_a_complete_readable_log(tmp_path, sig):
    log = tmp_path / "bus.blf"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "sim_bench.cli", "run", "--scenario", "eudc-mixed"]
    cmd += ["--particles", "1000"]
    proc = subprocess.Popen(
        [*cmd, "--out", str(tmp_path / "out"), "--log", str(log), "--quiet", "--no-plots"],
        cwd=REPO,
        env=env,
        stderr=subprocess.PIPE,
        text=True,
    )
    # Stop once the writer has put its first container after the file header, 128 KiB of
    # frame objects (about 2,700 frames): a point in the run's own progress, where a
    # fixed sleep would log more or fewer frames with the machine's speed. The deadline
    # only turns a hang into a failure.
    deadline = time.monotonic() + 300
    while not (log.exists() and log.stat().st_size > FILE_HEADER_SIZE):
        assert time.monotonic() < deadline and proc.poll() is None, "nothing logged"
        time.sleep(0.1)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted after" in err
    frames = read_log(log)
    assert len(frames) > 1000
    assert frames[-1].timestamp > frames[0].timestamp
    # The run so far is written and says so; nothing sent was lost from the log.
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["interrupted"] is True and 0 < summary["sim_s"] < 400
    bus = summary["bus"]
    assert bus["frames_logged"] == len(frames) and bus["frames_lost"] == 0


def test_ecu_cli_runs_on_a_bus_and_refuses_bad_input(tmp_path, capsys):
    args = ["--interface", "virtual", "--channel", "ecu-cli-test", "--particles", "1000"]
    assert ecu_main([*args, "--duration", "0.2"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["cycles"] == 20 and report["frames_sent"] > 0
    # The stop was seen at the deadline after the last cycle, met or skipped ones included.
    assert report["run_s"] >= (report["cycles"] + report["missed_deadlines"]) * 0.010 - 1e-9
    assert ecu_main(["--interface", "no-such-interface", "--duration", "0.1"]) == 3
    bad = tmp_path / "ecu.toml"
    bad.write_text("[fallback]\nhold_ms = 50\nramp = 3\n")
    assert ecu_main(["--config", str(bad), "--duration", "0.1"]) == 2
    assert "ramp" in capsys.readouterr().err
    assert ecu_main(["params"]) == 0
    assert ecu_main(["--particles", "3", "--duration", "0.1"]) == 2


def test_python_dash_m_tval_ecu_explains_its_options():
    out = subprocess.run(
        [sys.executable, "-m", "tval_ecu", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    for option in ("--interface", "--channel", "--config", "--duration", "params"):
        assert option in out


@pytest.mark.slow
def test_passive_driving_tracks_current_friction_but_leaves_the_peak_unidentified(eudc_bus):
    """Driver-only eudc-mixed (paper Fig. passive): mu per axle tracked, D not identified."""
    result, _ = eudc_bus
    ts = result.timeseries
    est_f, est_r = ts["est_mu_front"][1:], ts["est_mu_rear"][1:]
    # The estimate received at tick k is the friction used over tick k - 1.
    true_f, true_r = ts["mu_front"][:-1], ts["mu_rear"][:-1]
    surface = ts["surface_index"][:-1]
    names = ts["surface_names"]
    valid = np.isfinite(est_f)
    assert valid.mean() > 0.99
    lines = []
    for idx in np.unique(surface):
        m = valid & (surface == idx)
        rmse_f = float(np.sqrt(np.mean((est_f[m] - true_f[m]) ** 2)))
        rmse_r = float(np.sqrt(np.mean((est_r[m] - true_r[m]) ** 2)))
        lines.append(f"surface {idx} ({names[idx]}): mu RMSE front {rmse_f:.4f} rear {rmse_r:.4f}")
        assert rmse_f < 0.03 and rmse_r < 0.03, lines[-1]
    print("\n".join(lines))
    # Where the tyres stay in their linear region (|mu| below a quarter of the peak) the
    # passive filter does not identify D: measured, its median error there is 29 %.
    # Its standard deviation is smaller than that error (median 0.09, down to 0.03): the
    # belief is overconfident in passive driving (docs/estimator.md, known issue).
    std = ts["est_peak_mu_std"][1:]
    err = np.abs(ts["est_peak_mu"][1:] / ts["peak_mu"][:-1] - 1.0)
    linear = valid & (np.abs(true_f) < 0.25 * ts["peak_mu"][:-1])
    linear &= np.abs(true_r) < 0.25 * ts["peak_mu"][:-1]
    print(
        f"D where linear: error median {np.median(err[linear]):.3f}; std min "
        f"{std[linear].min():.3f}, median {np.median(std[linear]):.3f}"
    )
    assert np.median(err[linear]) > 0.1
    assert np.mean(err[linear] > 0.05) > 0.5


def test_a_run_with_an_ecu_plots_its_estimates(tmp_path):
    out = tmp_path / "plots"
    args = ["run", "--scenario", "short-dry", "--out", str(out), "--duration", "2"]
    assert bench_main([*args, "--particles", "300", "--quiet"]) == 0
    for name in (*BENCH_FIGURES, *ECU_FIGURES):
        assert (out / f"{name}.png").stat().st_size > 10_000, name
    with np.load(out / "timeseries.npz") as ts:
        valid = np.isfinite(ts["est_peak_mu"])
        assert valid[-100:].all() and not valid[0]  # not available before the first data
        assert np.all(ts["est_peak_mu_std"][valid] >= 0)
        # D's bounds (TVAL_BOUNDS) are valid exactly with the estimate, on 0.001 steps.
        p05, p95 = ts["est_peak_mu_p05"], ts["est_peak_mu_p95"]
        both = np.isfinite(p05) & np.isfinite(p95)
        assert valid[-100:].all() and both[-100:].all() and not both[0]
        assert np.all(p05[both] <= p95[both])
        np.testing.assert_allclose(p05[both] * 1000, np.round(p05[both] * 1000), atol=1e-6)
        # The belief's status flags and counts, as received (NaN before the first frame).
        for key in ("ecu_est_prior_edge", "ecu_est_change_detected"):
            assert set(np.unique(ts[key][-100:])) <= {0.0, 1.0}, key
        for key in ("ecu_prior_edge_count", "ecu_change_detect_count"):
            counts = ts[key][np.isfinite(ts[key])]
            assert counts.size > 0 and np.all(np.diff(counts) >= 0), key
