"""The ECU cycle around the step: what it sends and when, and how it survives faults."""

import can
import pytest

from tval_ecu.can import frames
from tval_ecu.can.dbc import load_database
from tval_ecu.config import default_config, with_particles
from tval_ecu.core.messages import DriverDemand, GnssSpeed, RainLight, WheelSpeeds
from tval_ecu.core.step import NORMAL_MODES
from tval_ecu.runtime import app as app_module
from tval_ecu.runtime.app import EcuApp
from tval_ecu.runtime.clock import SimulatedClock

DB = load_database()
P = 10_000_000


@pytest.fixture
def buses():
    ecu = can.Bus(interface="virtual", channel="app-test", preserve_timestamps=True)
    bench = can.Bus(interface="virtual", channel="app-test", preserve_timestamps=True)
    yield ecu, bench
    ecu.shutdown()
    bench.shutdown()


def send_inputs(bus, k, counters):
    def tx(name, signals):
        data = DB[name].encode(signals, counters.get(name, 0))
        counters[name] = (counters.get(name, 0) + 1) % 16
        bus.send(
            can.Message(
                timestamp=k * P / 1e9,
                arbitration_id=DB[name].spec.frame_id,
                is_extended_id=False,
                data=data,
            )
        )

    tx("WHEEL_SPEEDS", frames.wheel_speeds_signals(WheelSpeeds((20.0, 20.0, 20.0, 20.0))))
    tx("DRIVER_DEMAND", frames.driver_demand_signals(DriverDemand(0.5, True, False, True, 12.0)))
    if k % 10 == 0:
        tx("GNSS_SPEED", frames.gnss_signals(GnssSpeed(6.6, True)))
        tx("RAIN_LIGHT", frames.rain_light_signals(RainLight("rain", 60.0)))


def received(bus):
    out = []
    while (m := bus.recv(timeout=0.0)) is not None:
        out.append(m)
    return out


def test_messages_go_out_at_their_dbc_cycle_times(buses):
    ecu_bus, bench = buses
    app = EcuApp(DB, with_particles(default_config(), 500), ecu_bus, SimulatedClock())
    counters: dict[str, int] = {}
    ids_by_cycle = []
    for k in range(40):
        send_inputs(bench, k, counters)
        app.cycle(k * P)
        ids_by_cycle.append(sorted(m.arbitration_id for m in received(bench)))
    assert ids_by_cycle[0] == [0x100, 0x101, 0x102, 0x103, 0x104, 0x105, 0x106]
    assert ids_by_cycle[1] == [0x100, 0x101]
    assert ids_by_cycle[2] == [0x100, 0x101, 0x102, 0x103, 0x106]
    assert ids_by_cycle[10] == ids_by_cycle[0]
    assert app.counters.frames_sent == 40 * 2 + 20 * 3 + 4 * 2
    # GNSS and rain/light every 100 ms: valid after 3 frames (k = 20), then the normal
    # modes (driver only, or TVAL ramping up on the fresh belief).
    assert app.state.mode in NORMAL_MODES
    assert app.monitor.fault_count == 0


def test_a_step_that_raises_sends_nothing_and_the_ecu_keeps_its_cycle(buses, monkeypatch):
    ecu_bus, bench = buses
    app = EcuApp(DB, default_config(), ecu_bus, SimulatedClock())
    counters: dict[str, int] = {}
    for k in range(3):
        send_inputs(bench, k, counters)
        app.cycle(k * P)
    received(bench)

    def broken(*args):
        raise ZeroDivisionError("injected")

    monkeypatch.setattr(app_module, "ecu_step", broken)
    send_inputs(bench, 3, counters)
    assert app.cycle(3 * P) is None
    assert received(bench) == []
    assert app.counters.step_errors == 1
    monkeypatch.undo()
    send_inputs(bench, 4, counters)
    assert app.cycle(4 * P) is not None
    sent = received(bench)
    assert [m.arbitration_id for m in sent] == [0x100, 0x101, 0x102, 0x103, 0x106]
    # The alive counter continues from the last frame actually sent.
    cmd = DB["TVAL_TORQUE_CMD"]
    assert cmd.decode(sent[0].data)[1] == 3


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


class SteppingClock(SimulatedClock):
    """Each reading of the clock moves it on by 1.234 ms: every cycle then 'takes' that."""

    def now_ns(self) -> int:
        self.advance_ns(1_234_000)
        return super().now_ns()


def test_overruns_and_step_time_reach_status_and_diag(buses):
    ecu_bus, bench = buses
    app = EcuApp(DB, default_config(), ecu_bus, SteppingClock())
    counters: dict[str, int] = {}
    for k in range(10):
        send_inputs(bench, k, counters)
        app.cycle(k * P)
    received(bench)
    app.note_overrun(3)
    send_inputs(bench, 10, counters)
    app.cycle(10 * P)
    sent = {m.arbitration_id: m for m in received(bench)}
    status = frames.status_from(DB["TVAL_STATUS"].decode(sent[0x101].data)[0])
    diag = frames.diag_from(DB["TVAL_DIAG"].decode(sent[0x104].data)[0])
    assert status.fault_overrun
    assert diag.overrun_count == 3 and diag.step_time_us == 1234 and diag.ess is None
    send_inputs(bench, 11, counters)
    app.cycle(11 * P)
    sent = {m.arbitration_id: m for m in received(bench)}
    assert not frames.status_from(DB["TVAL_STATUS"].decode(sent[0x101].data)[0]).fault_overrun


def test_three_overruns_in_a_row_keep_the_fault_set_until_the_recovery(buses):
    ecu_bus, bench = buses
    app = EcuApp(DB, default_config(), ecu_bus, SteppingClock())
    counters: dict[str, int] = {}

    def cycle(k):
        send_inputs(bench, k, counters)
        app.cycle(k * P)
        sent = {m.arbitration_id: m for m in received(bench)}
        return frames.status_from(DB["TVAL_STATUS"].decode(sent[0x101].data)[0])

    for k in range(10):
        cycle(k)
    for k in range(10, 13):  # the scheduler reports an overrun before each of 3 cycles
        app.note_overrun(k - 9)
        assert cycle(k).fault_overrun
    assert app.state.degraded
    recover = app.config.step.overrun_recover_cycles
    for k in range(13, 13 + recover - 1):
        assert cycle(k).fault_overrun  # degraded: still flagged
    assert not cycle(13 + recover - 1).fault_overrun and not app.state.degraded
