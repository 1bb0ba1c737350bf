"""The ECU cycle around the step: what it sends and when, and how it survives faults."""

import dataclasses
import os
import subprocess
import sys

import can
import pytest
from threadpoolctl import threadpool_info

from tests.helpers import DB, REPO, P, input_transmitters, received, run_cycles, send_inputs
from tval_ecu.can import frames
from tval_ecu.cli import main as ecu_main
from tval_ecu.config import default_config, with_particles
from tval_ecu.core.step import NORMAL_MODES
from tval_ecu.runtime import app as app_module
from tval_ecu.runtime import process as process_module
from tval_ecu.runtime.app import EcuApp, EcuSetupError
from tval_ecu.runtime.clock import SimulatedClock
from tval_ecu.runtime.process import ProcessNotPreparedError, prepare_process
from tval_ecu.vehicle import default_vehicle_path


def test_messages_go_out_at_their_dbc_cycle_times(buses):
    ecu_bus, bench = buses
    app = EcuApp(DB, with_particles(default_config(), 500), ecu_bus, SimulatedClock())
    inputs = input_transmitters()
    ids_by_cycle = []
    for k in range(40):
        send_inputs(bench, k, inputs)
        app.cycle(k * P)
        ids_by_cycle.append(sorted(m.arbitration_id for m in received(bench)))
    assert ids_by_cycle[0] == [0x100, 0x101, 0x102, 0x103, 0x104, 0x105, 0x106, 0x107, 0x108]
    assert ids_by_cycle[1] == [0x100, 0x101]
    assert ids_by_cycle[2] == [0x100, 0x101, 0x102, 0x103, 0x106, 0x107]
    assert ids_by_cycle[10] == ids_by_cycle[0]
    assert app.counters.frames_sent == 40 * 2 + 20 * 4 + 4 * 3
    # GNSS and rain/light every 100 ms: valid after 3 frames (k = 20), then the normal
    # modes (driver only, or TVAL ramping up on the fresh belief).
    assert app.state.mode in NORMAL_MODES
    assert app.monitor.fault_count == 0


def test_every_message_the_dbc_has_the_ecu_send_has_its_encoder():
    names = [name for name, _ in app_module._TX]
    assert len(set(names)) == len(names)
    assert {DB[name].spec.frame_id for name in names} == DB.ids_sent_by(app_module.ECU_NODE)


def test_a_step_that_raises_sends_nothing_and_the_ecu_keeps_its_cycle(buses, monkeypatch):
    ecu_bus, bench = buses
    app = EcuApp(DB, default_config(), ecu_bus, SimulatedClock())
    inputs = input_transmitters()
    run_cycles(app, bench, inputs, range(3))

    def broken(*args):
        raise ZeroDivisionError("injected")

    monkeypatch.setattr(app_module, "ecu_step", broken)
    send_inputs(bench, 3, inputs)
    assert app.cycle(3 * P) is None
    assert received(bench) == []
    assert app.counters.step_errors == 1
    monkeypatch.undo()
    send_inputs(bench, 4, inputs)
    assert app.cycle(4 * P) is not None
    sent = received(bench)
    assert [m.arbitration_id for m in sent] == [0x100, 0x101, 0x102, 0x103, 0x106, 0x107]
    # The alive counter continues from the last frame actually sent.
    cmd = DB["TVAL_TORQUE_CMD"]
    assert cmd.decode(sent[0].data)[1] == 3


def test_a_frame_that_fails_to_encode_is_withheld_and_shows_as_fault_tx(buses, monkeypatch):
    ecu_bus, bench = buses
    app = EcuApp(DB, with_particles(default_config(), 500), ecu_bus, SimulatedClock())
    inputs = input_transmitters()
    run_cycles(app, bench, inputs, range(3))
    real = frames.torque_cmd_signals
    monkeypatch.setattr(
        frames,
        "torque_cmd_signals",
        lambda msg: {**real(msg), "TORQUE_FL": 4000.0},  # outside the DBC's -2500..1500
    )
    sent = run_cycles(app, bench, inputs, range(3, 5))
    assert 0x100 not in {m.arbitration_id for m in sent}
    assert app.counters.encode_errors == 2
    status = [DB["TVAL_STATUS"].decode(m.data)[0] for m in sent if m.arbitration_id == 0x101]
    assert [s["FAULT_TX"] for s in status] == [0, 1]  # shown in the cycle after


def test_vehicle_torque_limits_wider_than_the_dbc_are_refused_at_start(buses):
    ecu_bus, _ = buses
    config = default_config()
    for drive, brake, name in ((4000.0, 2500.0, "TORQUE_FL"), (1500.0, 6000.0, "TORQUE_FL")):
        vehicle = dataclasses.replace(
            config.step.vehicle, max_drive_torque_nm=drive, max_brake_torque_nm=brake
        )
        wide = dataclasses.replace(config, step=dataclasses.replace(config.step, vehicle=vehicle))
        with pytest.raises(EcuSetupError) as err:
            EcuApp(DB, wide, ecu_bus, SimulatedClock())
        message = str(err.value)
        assert f"[-{brake:g}, {drive:g}] N m" in message
        assert f"TVAL_TORQUE_CMD.{name}'s DBC range [-2500, 1500] N m" in message


def test_an_ecu_is_built_only_in_a_prepared_process(buses, monkeypatch):
    """EcuApp sets no process state: it refuses a process the entry point did not
    prepare (heap and BLAS settings, runtime.process)."""
    ecu_bus, _ = buses
    monkeypatch.setattr(process_module, "_setup", None)
    with pytest.raises(ProcessNotPreparedError, match="prepare_process"):
        EcuApp(DB, default_config(), ecu_bus, SimulatedClock())
    prepare_process()
    EcuApp(DB, default_config(), ecu_bus, SimulatedClock())


def test_a_flood_is_taken_in_bounded_slices(buses):
    ecu_bus, bench = buses
    app = EcuApp(DB, default_config(), ecu_bus, SimulatedClock())
    for _ in range(200):
        bench.send(can.Message(arbitration_id=0x7AB, is_extended_id=False, data=b"\x00"))
    app.cycle(0)
    assert app.counters.frames_received == 64 and app.counters.rx_backlog_cycles == 1
    app.cycle(P)
    app.cycle(2 * P)
    app.cycle(3 * P)
    assert app.counters.frames_received == 200
    assert app.monitor.unknown_frames == 200


_BLAS_SCRIPT = """
import hashlib
import can
from tests.helpers import DB, P, input_transmitters, received, send_inputs
from tval_ecu.config import default_config, with_particles
from tval_ecu.runtime.app import EcuApp
from tval_ecu.runtime.clock import SimulatedClock
from tval_ecu.runtime.process import prepare_process
prepare_process()
ecu = can.Bus(interface="virtual", channel="blas", preserve_timestamps=True)
bench = can.Bus(interface="virtual", channel="blas", preserve_timestamps=True)
app = EcuApp(DB, with_particles(default_config(), 20_000), ecu, SimulatedClock())
inputs = input_transmitters()
h = hashlib.sha256()
for k in range(60):
    send_inputs(bench, k, inputs)
    app.cycle(k * P)
    for m in received(bench):
        h.update(bytes(m.data))
h.update(app.state.estimator.particles.tobytes())
h.update(app.state.estimator.weights.tobytes())
ecu.shutdown()
bench.shutdown()
print(app.state.estimator.counters.steps, h.hexdigest())
"""


def test_outputs_do_not_depend_on_the_number_of_blas_threads():
    """The process set-up runs numpy's BLAS on one thread (runtime.process): at 20,000
    particles the filter's weighted means are dot products that OpenBLAS would split over
    its threads, and their sums (so the frames and the belief) would depend on the
    machine's cores."""
    results = []
    root = REPO
    for threads in ("1", "2"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": threads, "PYTHONPATH": str(root)}
        done = subprocess.run(
            [sys.executable, "-c", _BLAS_SCRIPT],
            env=env,
            cwd=root,
            capture_output=True,
            text=True,
            timeout=300,
            check=True,
        )
        results.append(done.stdout.split())
    assert int(results[0][0]) > 30  # the filter ran
    assert results[0] == results[1]
    assert prepare_process().blas_single_threaded
    assert all(i["num_threads"] == 1 for i in threadpool_info() if i["user_api"] == "blas")


def test_the_ecu_cli_refuses_torque_limits_outside_the_dbc(tmp_path, capsys):
    text = default_vehicle_path().read_text()
    assert "max_drive_torque_nm = 1500.0" in text
    (tmp_path / "car.toml").write_text(
        text.replace("max_drive_torque_nm = 1500.0", "max_drive_torque_nm = 4000.0")
    )
    (tmp_path / "ecu.toml").write_text('vehicle = "car.toml"\n')
    args = ["--config", str(tmp_path / "ecu.toml"), "--interface", "virtual", "--duration", "0.1"]
    assert ecu_main([*args, "--channel", "limits"]) == 2
    err = capsys.readouterr().err
    assert "vehicle torque limits [-2500, 4000] N m" in err and "[-2500, 1500]" in err
