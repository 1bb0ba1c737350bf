"""Property-based fuzzing of the ECU's CAN input (hypothesis): random frames, IDs inside
and outside the DBC, random lengths and bytes, frames with a valid CRC around random
payloads, random flags and timestamps (equal, backwards, NaN) into the ECU's cycle. It
must never raise, never count a step error, and never send an unsafe or malformed torque.

Bounded in CI: ``TVAL_FUZZ_EXAMPLES`` examples (default 150), derandomized so a run is
reproducible; ``TVAL_FUZZ_SEED=N`` draws a different, still reproducible, set. For a
longer campaign: ``TVAL_FUZZ_EXAMPLES=20000 TVAL_FUZZ_SEED=$RANDOM pytest
tests/tval_ecu/runtime/test_fuzz.py``.
"""

import contextlib
import math
import os

import can
import hypothesis.strategies as st
import pytest
from hypothesis import HealthCheck, given, seed, settings

from tests.helpers import (
    DB,
    P,
    input_transmitters,
    received,
    run_cycles,
    send_inputs,
    wheel_omega,
)
from tval_ecu.can.bus import data_frame
from tval_ecu.can.e2e import COUNTER_MODULO, apply_e2e
from tval_ecu.config import default_config, with_particles
from tval_ecu.runtime.app import EcuApp
from tval_ecu.runtime.clock import SimulatedClock
from tval_ecu.vehicle import load_vehicle

VEHICLE = load_vehicle()
EXAMPLES = int(os.environ.get("TVAL_FUZZ_EXAMPLES", "150"))
SEED = os.environ.get("TVAL_FUZZ_SEED")
CONFIG = with_particles(default_config(), 200)
CMD = DB["TVAL_TORQUE_CMD"]
RX_IDS = sorted(DB.ids_received_by("TVAL_ECU"))
ALL_IDS = sorted(s.frame_id for s in DB.specs)
WARM_CYCLES = 40
STEP_NM = VEHICLE.max_torque_rate_nm_s * P / 1e9 + 0.5

timestamps = st.one_of(
    st.floats(min_value=-1.0, max_value=10.0),
    st.just(math.nan),
    st.just(math.inf),
    st.sampled_from([0.0, WARM_CYCLES * P / 1e9]),  # equal stamps
)


@st.composite
def frames(draw):
    """One frame: random bytes, or a DBC message with a valid CRC over random payload."""
    if draw(st.booleans()):
        spec = DB.by_id[draw(st.sampled_from(RX_IDS))].spec
        payload = bytearray(draw(st.binary(min_size=spec.dlc, max_size=spec.dlc)))
        if spec.data_id is not None:
            apply_e2e(payload, draw(st.integers(0, 15)), spec.data_id)
        frame_id, data = spec.frame_id, bytes(payload)
    else:
        frame_id = draw(st.one_of(st.sampled_from(ALL_IDS), st.integers(0, 0x7FF)))
        data = draw(st.binary(min_size=0, max_size=8))
    extended = draw(st.booleans()) if draw(st.integers(0, 9)) == 0 else False
    return can.Message(
        timestamp=draw(timestamps),
        arbitration_id=frame_id if not extended else frame_id | 0x1000_0000,
        is_extended_id=extended,
        is_remote_frame=draw(st.integers(0, 19)) == 0,
        is_error_frame=draw(st.integers(0, 19)) == 0,
        data=data,
    )


def check_safe(commands):
    """Every TVAL_TORQUE_CMD decodes, is finite, inside the limits and rate-limited."""
    previous = None
    for msg in commands:
        signals, _ = CMD.decode(msg.data)  # raises on a bad CRC, length or range
        torques = []
        for w in ("FL", "FR", "RL", "RR"):
            t = signals[f"TORQUE_{w}"]
            assert isinstance(t, float) and math.isfinite(t)
            assert -VEHICLE.max_brake_torque_nm <= t <= VEHICLE.max_drive_torque_nm
            torques.append(t)
        if previous is not None:
            assert max(abs(a - b) for a, b in zip(torques, previous, strict=True)) <= STEP_NM
        previous = torques


@contextlib.contextmanager
def warm_ecu(channel):
    """A running ECU (estimator initialised, TVAL may act) on a virtual bus: the app, the
    bench's end of the bus, its input transmitters and the commands sent while warming up."""
    ecu = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    bench = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    try:
        app = EcuApp(DB, CONFIG, ecu, SimulatedClock())
        inputs = input_transmitters()
        warm = run_cycles(app, bench, inputs, range(WARM_CYCLES))
        yield app, bench, inputs, [m for m in warm if m.arbitration_id == CMD.spec.frame_id]
    finally:
        ecu.shutdown()
        bench.shutdown()


def _settings(f, examples=EXAMPLES):
    f = settings(
        max_examples=examples,
        deadline=None,
        derandomize=SEED is None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
        database=None,
    )(f)
    return seed(int(SEED))(f) if SEED is not None else f


@_settings
@given(
    batches=st.lists(st.lists(frames(), max_size=25), min_size=1, max_size=4),
    keep_inputs=st.booleans(),
)
def test_random_frames_never_break_the_cycle_or_make_an_unsafe_torque(batches, keep_inputs):
    with warm_ecu("fuzz") as (app, bench, inputs, out):
        for j, batch in enumerate(batches):
            k = WARM_CYCLES + j
            if keep_inputs:  # the real inputs go on among the garbage
                send_inputs(bench, k, inputs)
            for msg in batch:
                bench.send(msg)
            app.cycle(k * P)
            out += [m for m in received(bench) if m.arbitration_id == CMD.spec.frame_id]
        for j in range(len(batches), len(batches) + 5):  # and afterwards
            app.cycle((WARM_CYCLES + j) * P)
            out += [m for m in received(bench) if m.arbitration_id == CMD.spec.frame_id]
        assert app.counters.step_errors == 0 and app.counters.encode_errors == 0
        assert app.counters.send_errors == 0
        check_safe(out)


@st.composite
def stale_frames(draw, name):
    """An intact frame of ``name`` whose counter repeats or lags the genuine one's (0..-7),
    with random values inside the DBC ranges (a replay, or a forged takeover)."""
    codec = DB[name]
    lag = draw(st.integers(0, 7))
    values = {}
    for s in codec.spec.data_signals:
        if s.choices and s.name == "SURFACE_STATE":
            values[s.name] = draw(st.sampled_from(["dry", "rain", "snow"]))
        else:
            x = draw(st.floats(s.minimum, s.maximum, allow_nan=False))
            values[s.name] = round(x) if s.length == 1 else x
    return lag, values


def _stale_settings(f):
    return _settings(f, max(EXAMPLES // 5, 1))  # each example warms a whole ECU up


@_stale_settings
@given(data=st.data(), cycles=st.integers(1, 12))
def test_stale_and_repeated_frames_are_never_taken_whatever_they_carry(data, cycles):
    """After every genuine frame, any number of intact frames whose counters repeat it or
    lag it by up to 7 (the stale pair c-1, c among them): the monitor keeps the genuine
    content, and every command stays safe."""
    with warm_ecu("fuzz-stale") as (app, bench, inputs, out):
        for j in range(cycles):
            k = WARM_CYCLES + j
            send_inputs(bench, k, inputs)
            for name in ("WHEEL_SPEEDS", "DRIVER_DEMAND"):
                codec = DB[name]
                last = (inputs[name].counter - 1) % COUNTER_MODULO
                for lag, values in data.draw(st.lists(stale_frames(name), max_size=3)):
                    payload = codec.encode(values, (last - lag) % COUNTER_MODULO)
                    bench.send(data_frame(codec.spec.frame_id, payload, k * P))
            app.cycle(k * P)
            out += [m for m in received(bench) if m.arbitration_id == CMD.spec.frame_id]
            wheels = app.monitor.by_name["WHEEL_SPEEDS"].signals
            driver = app.monitor.by_name["DRIVER_DEMAND"].signals
            assert wheels is not None and driver is not None
            assert all(w == pytest.approx(wheel_omega(k), abs=1e-9) for w in wheels.values())
            assert driver["ACCEL_REQUEST"] == 0.5 and driver["BRAKE_PEDAL_PRESSED"] == 0
        assert app.counters.step_errors == 0 and app.counters.encode_errors == 0
        check_safe(out)
