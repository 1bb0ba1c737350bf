"""Spoofing: a frame with a wrong CRC or counter never changes a torque, and a frame that
copies a node's layout (valid CRC) with a stale counter is rejected."""

import can

from tests.helpers import DB, P, input_transmitters, received, send_inputs
from tval_ecu.can import frames
from tval_ecu.can.dbc import FrameFault
from tval_ecu.can.e2e import COUNTER_MODULO, read_counter
from tval_ecu.config import default_config, with_particles
from tval_ecu.core.messages import DriverDemand
from tval_ecu.runtime.app import EcuApp
from tval_ecu.runtime.clock import SimulatedClock

CONFIG = with_particles(default_config(), 300)
CMD_ID = DB["TVAL_TORQUE_CMD"].spec.frame_id
DEMAND = DB["DRIVER_DEMAND"]
#: What an attacker would like the car to do: full acceleration.
SPOOF = frames.driver_demand_signals(DriverDemand(6.0, True, False, True, 100.0))


def run(spoof_at, make_spoof, cycles=80):
    """Torque commands of a run, with ``make_spoof(counter, k)`` sent at cycles ``spoof_at``
    right after the legitimate inputs (``counter``: the legitimate frame's); and the ECU's
    monitor of DRIVER_DEMAND."""
    ecu = can.Bus(interface="virtual", channel="spoof", preserve_timestamps=True)
    bench = can.Bus(interface="virtual", channel="spoof", preserve_timestamps=True)
    try:
        app = EcuApp(DB, CONFIG, ecu, SimulatedClock())
        inputs = input_transmitters()
        commands = []
        for k in range(cycles):
            send_inputs(bench, k, inputs)
            if k in spoof_at:
                bench.send(make_spoof((inputs["DRIVER_DEMAND"].counter - 1) % COUNTER_MODULO, k))
            app.cycle(k * P)
            commands += [m.data for m in received(bench) if m.arbitration_id == CMD_ID]
        return commands, app.monitor.by_name["DRIVER_DEMAND"]
    finally:
        ecu.shutdown()
        bench.shutdown()


def frame(data, k):
    return can.Message(
        timestamp=k * P / 1e9, arbitration_id=DEMAND.spec.frame_id, is_extended_id=False, data=data
    )


def test_wrong_crc_or_counter_never_changes_a_torque():
    clean, _ = run(set(), None)
    # One spoof every 4 cycles: at most 2 rejected among any 10 frames, below both
    # debounce rules, so the genuine stream goes on valid (a denser stream of bad frames
    # is an intermittent fault and makes the message invalid: the fault matrix's
    # intermittent_crc and stale_pair).
    spoof_at = set(range(30, 70, 4))

    def bad_crc(counter, k):
        data = bytearray(DEMAND.encode(SPOOF, (counter + 1) % COUNTER_MODULO))
        data[0] ^= 0x5A
        return frame(bytes(data), k)

    def repeated_counter(counter, k):  # a valid CRC, but the counter of the frame just sent
        return frame(DEMAND.encode(SPOOF, counter), k)

    def old_counter(counter, k):  # a valid CRC with a counter from three frames ago
        return frame(DEMAND.encode(SPOOF, (counter - 3) % COUNTER_MODULO), k)

    for make in (bad_crc, repeated_counter, old_counter):
        commands, monitor = run(spoof_at, make)
        assert commands == clean, make.__name__
        assert monitor.stats.rejected_total >= len(spoof_at), make.__name__


def test_a_replayed_frame_from_another_node_is_rejected_as_stale():
    """An attacker records a genuine DRIVER_DEMAND (valid layout, CRC and data ID) and
    plays it back later: its counter is stale, so the receiver refuses it."""
    legit = frames.driver_demand_signals(DriverDemand(0.5, True, False, True, 12.0))
    recorded = DEMAND.encode(legit, 3)  # a genuine frame, counter 3, as sent at cycle 3

    def replay(counter, k):
        assert read_counter(recorded) == 3 and DEMAND.decode(recorded)  # valid CRC, layout
        return frame(recorded, k)

    clean, _ = run(set(), None)
    # The live counter is 5, 8 and 14 there: 3 is behind (a counter 1-2 ahead of the live
    # one would pass; a 4-bit alive counter cannot tell a replay from the sender then).
    commands, monitor = run({21, 40, 62}, replay)
    assert commands == clean
    assert monitor.stats.rejected[FrameFault.COUNTER] == 3
