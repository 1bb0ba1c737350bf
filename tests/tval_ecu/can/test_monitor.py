import itertools

import pytest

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


def test_counter_lost_frame_accepted_repeat_stale_and_jump_rejected():
    mon = MessageMonitor(CODEC, PARAMS)
    feed(mon, [0, 1, 2, 3])
    assert mon.on_frame(frame(5), 4 * PERIOD) is None  # delta 2: one frame lost, accepted
    assert mon.stats.lost == 1
    assert mon.on_frame(frame(5), 5 * PERIOD) is FrameFault.COUNTER  # repeated: stale
    assert mon.update(5 * PERIOD) is RxStatus.OK  # one error does not invalidate
    assert mon.on_frame(frame(6), 6 * PERIOD) is None
    assert mon.on_frame(frame(4), 7 * PERIOD) is FrameFault.COUNTER  # older than 6
    assert mon.on_frame(frame(12), 8 * PERIOD) is FrameFault.COUNTER  # jump of 6
    assert mon.update(8 * PERIOD) is RxStatus.FRAME_ERRORS  # two in a row: invalid
    # The old sequence goes on: accepted, and valid again once three accepted frames
    # follow each other and the 3 errors are no longer all among the last 10 frames.
    assert feed(mon, list(range(7, 14)), start_k=9) == [RxStatus.RECOVERING] * 6 + [RxStatus.OK]
    assert mon.stats.rejected[FrameFault.COUNTER] == 3


def test_a_jump_resynchronises_after_three_frames_in_sequence():
    mon = MessageMonitor(CODEC, PARAMS)
    feed(mon, [0, 1, 2, 3])
    t = 4 * PERIOD
    # The sender jumps to 7 and goes on from there (7, 8, 10: steps within 2).
    assert mon.on_frame(frame(7), t) is FrameFault.COUNTER
    assert mon.on_frame(frame(8), t + PERIOD) is FrameFault.COUNTER
    assert mon.on_frame(frame(10), t + 2 * PERIOD) is None  # third in sequence: followed
    assert mon.on_frame(frame(11), t + 3 * PERIOD) is None
    assert mon.on_frame(frame(9), t + 4 * PERIOD) is FrameFault.COUNTER  # behind 11: stale


def test_a_sequence_that_runs_into_the_counters_behind_never_resynchronises():
    # A candidate that starts 8 ahead of 3 (11) continues with 12 and 13, which are also
    # 7 and 6 behind 3: three of the sender's own frames replayed 6-8 frames late look
    # exactly like that, so they are never taken. Such a sender is followed after the
    # timeout instead (the monitor then forgets its reference).
    mon = MessageMonitor(CODEC, PARAMS)
    feed(mon, [0, 1, 2, 3])
    assert mon.on_frame(frame(11), 4 * PERIOD) is FrameFault.COUNTER
    assert mon.on_frame(frame(12), 5 * PERIOD) is FrameFault.COUNTER
    assert mon.on_frame(frame(13), 5 * PERIOD) is FrameFault.COUNTER
    assert mon.update(5 * PERIOD) is RxStatus.FRAME_ERRORS
    assert mon.update(6 * PERIOD) is RxStatus.TIMEOUT
    assert mon.on_frame(frame(14), 7 * PERIOD) is None


def test_a_candidate_sequence_needs_its_frames_in_a_row():
    mon = MessageMonitor(CODEC, PARAMS)
    feed(mon, [0, 1, 2, 3])
    t = 4 * PERIOD
    assert mon.on_frame(frame(7), t) is FrameFault.COUNTER  # a jump: candidate
    assert mon.on_frame(frame(8), t) is FrameFault.COUNTER
    assert mon.on_frame(frame(2), t) is FrameFault.COUNTER  # behind: drops the candidate
    assert mon.on_frame(frame(8), t) is FrameFault.COUNTER  # starts again
    bad = bytearray(frame(9))
    bad[0] ^= 0xFF
    assert mon.on_frame(bad, t) is FrameFault.CRC  # a broken frame drops it too
    assert mon.on_frame(frame(9), t) is FrameFault.COUNTER
    assert mon.on_frame(frame(10), t) is FrameFault.COUNTER
    assert mon.on_frame(frame(11), t) is None  # three in a row


def test_stale_pairs_are_never_accepted_and_sent_every_cycle_invalidate_the_message():
    # After the genuine frame c, a frame with c-1 (or c-2) then one with c: the second is
    # a repeat and the first is older than c; neither is ever taken.
    for lag in (1, 2):
        mon = MessageMonitor(CODEC, PARAMS)
        statuses = []
        for k in range(60):
            t = k * PERIOD
            assert mon.on_frame(frame(k), t) is None
            assert mon.on_frame(frame(k - lag, omega=100.0), t + 1000) is FrameFault.COUNTER
            assert mon.on_frame(frame(k, omega=100.0), t + 2000) is FrameFault.COUNTER
            statuses.append(mon.update(t + 3000))
            assert mon.signals is not None and mon.signals["WHEEL_SPEED_FL"] == 5.0
        assert set(statuses) == {RxStatus.FRAME_ERRORS}
        assert mon.stats.accepted == 60 and mon.stats.rejected[FrameFault.COUNTER] == 120


_FRAMES = {c: frame(c) for c in range(16)}


def _orderings(length):
    """Every sequence of ``length`` counter offsets from the last accepted counter."""
    offsets = (-7, -2, -1, 0, 1, 2, 3, 4, 6, 8)
    return itertools.product(offsets, repeat=length)


@pytest.mark.parametrize("start", [0, 14, 15])
def test_every_ordering_of_stale_repeated_jumped_and_wrapped_counters(start):
    """The E2E rules hold for every sequence of 4 frames, counters wrapping at 16.

    Each offset is taken from the counter the monitor accepted last. A frame is accepted
    iff it is 1..2 ahead of the last accepted, or it completes three frames in a row that
    are each a jump ahead (3..8) and follow the one before (1..2); a repeat or one of the
    7 counters behind is never accepted and ends such a run.
    """
    for offsets in _orderings(4):
        mon = MessageMonitor(CODEC, PARAMS)
        mon.on_frame(frame(start), 0)
        last = start
        run: list[int] = []  # candidate sequence since the last accepted frame
        for k, off in enumerate(offsets, start=1):
            c = (last + off) % 16
            follows = bool(run) and 1 <= (c - run[-1]) % 16 <= 2
            if 1 <= off <= 2:
                expect, run = True, []
            elif off <= 0:
                expect, run = False, []
            elif follows:
                run.append(c)
                expect = len(run) >= 3
            else:
                run = [c]
                expect = False
            got = mon.on_frame(_FRAMES[c], k * PERIOD)
            assert (got is None) == expect, (start, offsets, k)
            if expect:
                last, run = c, []
            assert off != 0 or got is FrameFault.COUNTER  # a repeat is never new data


def test_a_timeout_forgets_the_reference_counter():
    mon = MessageMonitor(CODEC, PARAMS)
    feed(mon, [0, 1, 2, 3, 4, 5])
    t = 5 * PERIOD + 3 * PERIOD
    assert mon.update(t) is RxStatus.TIMEOUT
    # The sender restarted at 0: behind 5, but after a timeout it is a new sequence.
    assert feed(mon, [0, 1, 2], start_k=9) == [
        RxStatus.RECOVERING,
        RxStatus.RECOVERING,
        RxStatus.OK,
    ]


def test_intermittent_crc_errors_invalidate_by_the_error_rate_window():
    mon = MessageMonitor(CODEC, PARAMS)
    feed(mon, [0, 1, 2, 3])
    statuses = []
    for k in range(4, 84):  # 50 % bad CRCs, alternating, for 800 ms
        data = bytearray(frame(k))
        if k % 2 == 0:
            data[0] ^= 0xFF
        mon.on_frame(data, k * PERIOD)
        statuses.append(mon.update(k * PERIOD))
    assert mon._bad_in_row <= 1  # never two in a row ...
    first_invalid = next(i for i, s in enumerate(statuses) if s is not RxStatus.OK)
    assert first_invalid == 4  # ... but the third bad frame among the last 10 (k = 8)
    assert RxStatus.OK not in statuses[first_invalid:]
    # Clean from k = 83: three good frames in a row are not enough while the last 10
    # frames hold 3 errors (those of k = 78, 80, 82 until k = 87).
    after = feed(mon, list(range(84, 100)), start_k=84)
    assert after[:4] == [RxStatus.RECOVERING] * 4
    assert set(after[4:]) == {RxStatus.OK}


def test_monitor_params_are_checked():
    with pytest.raises(ValueError, match=r"max_counter_delta = 9 must be in 1\.\.8"):
        MonitorParams(max_counter_delta=9)
    with pytest.raises(ValueError, match="error_window = 2 must be in errors_in_window"):
        MonitorParams(error_window=2, errors_in_window=3)
    with pytest.raises(ValueError, match="resync_frames = 1 must be >= 2"):
        MonitorParams(resync_frames=1)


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
