from tval_ecu.can import frames
from tval_ecu.can.dbc import FrameFault, load_database
from tval_ecu.can.monitor import MessageMonitor, MonitorParams, ReceiveMonitor
from tval_ecu.core.messages import RxStatus

DB = load_database()
CODEC = DB["WHEEL_SPEEDS"]
PERIOD = CODEC.spec.cycle_ns
PARAMS = MonitorParams(
    timeout_periods=3, max_counter_delta=2, errors_to_invalid=2, frames_to_recover=3
)


def frame(counter, omega=5.0):
    return CODEC.encode({f"WHEEL_SPEED_{w}": omega for w in frames.WHEELS}, counter % 16)


def feed(mon, counters, start_k=0):
    """One frame per period with the given counters; returns the statuses after each."""
    out = []
    for i, c in enumerate(counters):
        t = (start_k + i) * PERIOD
        if c is not None:
            mon.on_frame(frame(c), t)
        out.append(mon.update(t))
    return out


def test_valid_after_the_recovery_debounce_and_never_received_before():
    mon = MessageMonitor(CODEC, PARAMS)
    assert mon.update(0) is RxStatus.NEVER_RECEIVED
    assert feed(mon, [0, 1, 2, 3]) == [
        RxStatus.RECOVERING,
        RxStatus.RECOVERING,
        RxStatus.OK,
        RxStatus.OK,
    ]
    assert mon.signals is not None and mon.signals["WHEEL_SPEED_RL"] == 5.0


def test_timeout_at_exactly_three_periods_and_recovery_needs_fresh_frames():
    mon = MessageMonitor(CODEC, PARAMS)
    feed(mon, [0, 1, 2])  # valid at k = 2, last frame at 2 * PERIOD
    last = 2 * PERIOD
    assert mon.update(last + 3 * PERIOD - 1) is RxStatus.OK
    assert mon.update(last + 3 * PERIOD) is RxStatus.TIMEOUT
    assert mon.stats.timeouts == 1
    assert mon.update(last + 10 * PERIOD) is RxStatus.TIMEOUT
    assert mon.stats.timeouts == 1  # one event, however long it lasts
    k = 2 + 10
    assert feed(mon, [3, 4, 5], start_k=k) == [
        RxStatus.RECOVERING,
        RxStatus.RECOVERING,
        RxStatus.OK,
    ]


def test_counter_hysteresis_lost_frame_accepted_repeat_and_jump_rejected_then_resync():
    mon = MessageMonitor(CODEC, PARAMS)
    feed(mon, [0, 1, 2, 3])
    assert mon.on_frame(frame(5), 4 * PERIOD) is None  # delta 2: one frame lost, accepted
    assert mon.stats.lost == 1
    assert mon.on_frame(frame(5), 5 * PERIOD) is FrameFault.COUNTER  # repeated: stale
    assert mon.update(5 * PERIOD) is RxStatus.OK  # one error does not invalidate
    assert mon.on_frame(frame(6), 6 * PERIOD) is None
    assert mon.on_frame(frame(12), 7 * PERIOD) is FrameFault.COUNTER  # jump of 6
    assert mon.on_frame(frame(2), 8 * PERIOD) is FrameFault.COUNTER  # another jump
    assert mon.update(8 * PERIOD) is RxStatus.FRAME_ERRORS  # two in a row: invalid
    # The rejected jump re-synchronised the reference: 3 follows 2.
    assert feed(mon, [3, 4, 5], start_k=9) == [
        RxStatus.RECOVERING,
        RxStatus.RECOVERING,
        RxStatus.OK,
    ]
    assert mon.stats.rejected[FrameFault.COUNTER] == 3


def test_counter_wraps_modulo_16():
    mon = MessageMonitor(CODEC, PARAMS)
    statuses = feed(mon, list(range(40)))
    assert statuses[-1] is RxStatus.OK
    assert mon.stats.rejected_total == 0 and mon.stats.lost == 0


def test_crc_dlc_and_range_errors_invalidate_after_two_in_a_row():
    mon = MessageMonitor(CODEC, PARAMS)
    feed(mon, [0, 1, 2])
    bad = bytearray(frame(3))
    bad[4] ^= 1
    assert mon.on_frame(bad, 3 * PERIOD) is FrameFault.CRC
    assert mon.update(3 * PERIOD) is RxStatus.OK
    assert mon.on_frame(frame(3)[:6], 4 * PERIOD) is FrameFault.DLC
    assert mon.update(4 * PERIOD) is RxStatus.FRAME_ERRORS
    # The good content of the last accepted frame is kept, but it is not valid.
    assert mon.signals is not None
    assert mon.stats.rejected[FrameFault.CRC] == 1 and mon.stats.rejected[FrameFault.DLC] == 1


def test_receive_monitor_counts_unknown_and_foreign_frames_and_faults():
    rx = ReceiveMonitor(DB, "TVAL_ECU", PARAMS)
    assert set(rx.by_name) == {
        "WHEEL_SPEEDS",
        "GNSS_SPEED",
        "DRIVER_DEMAND",
        "RAIN_LIGHT",
        "MCU_STATUS",
    }
    rx.on_frame(0x7FF, b"\x00", 0)
    rx.on_frame(CODEC.spec.frame_id, frame(0), 0, is_extended=True)
    rx.on_frame(CODEC.spec.frame_id, frame(0), 0, is_special=True)
    assert rx.unknown_frames == 3
    rx.on_frame(DB["TVAL_TORQUE_CMD"].spec.frame_id, bytes(8), 0)  # the ECU's own message
    assert rx.foreign_frames == 1
    assert rx.on_frame(CODEC.spec.frame_id, bytes(8), 0) is FrameFault.CRC
    rx.update(0)
    assert rx.fault_count == 1
    rx.update(10 * DB["GNSS_SPEED"].spec.cycle_ns)  # nothing ever received: no timeout event
    assert rx.fault_count == 1
