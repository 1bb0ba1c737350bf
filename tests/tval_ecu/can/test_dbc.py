import dataclasses
import math
from typing import Any

import canmatrix.formats
import cantools
import numpy as np
import pytest

from tval_ecu.can import frames
from tval_ecu.can.dbc import (
    DEFAULT_DBC_PATH,
    DbcError,
    EncodeError,
    FrameError,
    FrameFault,
    load_database,
)
from tval_ecu.can.e2e import apply_e2e
from tval_ecu.core.messages import (
    SURFACE_STATES,
    Mode,
    TvalBounds,
    TvalDiagBelief,
    TvalEstimate,
    TvalLearning,
    TvalSafety,
    TvalStatus,
)

DB = load_database()
# Typed as Any: cantools returns a union of database kinds and of decode results.
CANTOOLS: Any = cantools.database.load_file(DEFAULT_DBC_PATH, strict=True)

REQUIRED = {
    "WHEEL_SPEEDS": ("WHEEL_SPEED_FL", "WHEEL_SPEED_FR", "WHEEL_SPEED_RL", "WHEEL_SPEED_RR"),
    "GNSS_SPEED": ("SPEED", "SPEED_VALID"),
    "DRIVER_DEMAND": ("ACCEL_REQUEST", "BRAKE_PEDAL_PRESSED", "ACCEL_PEDAL_POSITION"),
    "RAIN_LIGHT": ("SURFACE_STATE", "RAIN_INTENSITY"),
    "TVAL_TORQUE_CMD": ("TORQUE_FL", "TORQUE_FR", "TORQUE_RL", "TORQUE_RR"),
    "TVAL_STATUS": (
        "MODE",
        "BLEND_WEIGHT",
        "REQ_ENERGY",
        "REQ_STABILITY",
        "REQ_AVAILABILITY",
        "REQ_ACTIVE",
        "FAULT_WHEEL_SPEEDS",
        "EST_PRIOR_EDGE",
        "EST_CHANGE_DETECTED",
    ),
    "TVAL_ESTIMATE": ("MU_FRONT", "MU_REAR", "PEAK_MU", "PEAK_MU_STD", "FMAX_REAR_STD"),
    "TVAL_SAFETY": ("V_CRIT", "K_US", "STOP_DIST_MIN"),
    "TVAL_DIAG": ("STEP_TIME_US", "OVERRUN_COUNT", "ESS", "RX_FAULT_COUNT"),
    "TVAL_BOUNDS": ("BOUNDS_VALID", "PEAK_MU_P05", "PEAK_MU_P95"),
    "TVAL_DIAG_BELIEF": ("PRIOR_EDGE_COUNT", "CHANGE_DETECT_COUNT", "CHANGE_STAT"),
}
CONTROL = ("WHEEL_SPEEDS", "GNSS_SPEED", "DRIVER_DEMAND", "RAIN_LIGHT", "TVAL_TORQUE_CMD")


def test_dbc_loads_strict_with_cantools_and_with_canmatrix():
    matrix = canmatrix.formats.loadp_flat(str(DEFAULT_DBC_PATH))
    assert matrix is not None
    assert {f.name for f in matrix.frames} == set(DB.by_name)
    for frame in matrix.frames:
        assert frame.cycle_time == DB[frame.name].spec.cycle_ns // 1_000_000
    assert CANTOOLS.dbc.attributes["Baudrate"].value == 500_000
    nodes = {n.name for n in CANTOOLS.nodes}
    assert {"TVAL_ECU", "BENCH_WSS", "BENCH_GNSS", "BENCH_DRIVER", "BENCH_RLS"} <= nodes


def test_required_messages_signals_cycle_times_and_units():
    for name, signals in REQUIRED.items():
        spec = DB[name].spec
        names = {s.name for s in spec.signals}
        assert set(signals) <= names, name
        assert spec.cycle_ns > 0 and spec.cycle_ns % 10_000_000 == 0
    for spec in DB.specs:
        assert spec.dlc <= 8 and spec.frame_id < 0x800
        for s in spec.signals:
            assert s.minimum < s.maximum, (spec.name, s.name)
    units = {
        "WHEEL_SPEED_FL": "rad/s",
        "SPEED": "m/s",
        "ACCEL_REQUEST": "m/s^2",
        "TORQUE_FL": "N.m",
        "V_CRIT": "m/s",
        "STOP_DIST_MIN": "m",
        "FMAX_REAR_STD": "N",
    }
    by_name = {s.name: s for spec in DB.specs for s in spec.signals}
    for sig, unit in units.items():
        assert by_name[sig].unit == unit
    # Resolutions: torque finer than the DCEE's 1 N m step, speeds far below sensor noise.
    assert by_name["TORQUE_FL"].scale <= 0.5
    assert by_name["WHEEL_SPEED_FL"].scale <= 0.05 * math.sqrt(0.5)
    assert by_name["SPEED"].scale <= 0.05 * math.sqrt(0.2)
    # Base period 10 ms for the control messages.
    for name in ("WHEEL_SPEEDS", "DRIVER_DEMAND", "TVAL_TORQUE_CMD", "TVAL_STATUS"):
        assert DB[name].spec.cycle_ns == 10_000_000


def test_the_published_ranges_are_the_dbcs_for_every_published_value():
    ranges = frames.published_ranges(DB)
    by_message = {
        "TVAL_ESTIMATE": (ranges.estimate, TvalEstimate),
        "TVAL_SAFETY": (ranges.safety, TvalSafety),
        "TVAL_LEARNING": (ranges.learning, TvalLearning),
        "TVAL_BOUNDS": (ranges.bounds, TvalBounds),
    }
    for message, (table, cls) in by_message.items():
        signals = DB[message].spec.data_signals
        values = [s for s in signals if not s.name.endswith("_VALID")]
        assert sorted(table.values()) == sorted((s.minimum, s.maximum) for s in values)
        fields = {f.name for f in dataclasses.fields(cls)} - {"valid"}
        assert set(table) == fields  # every published value has its range
    # TVAL_DIAG_BELIEF: the statistic is clipped to its range, the counts saturate.
    stat = next(s for s in DB["TVAL_DIAG_BELIEF"].spec.signals if s.name == "CHANGE_STAT")
    assert ranges.diag_belief == {"change_statistic": (stat.minimum, stat.maximum)}
    assert ranges.safety["stop_dist_min_m"] == (0.0, 100_000.0)
    assert ranges.estimate["mu_front"] == (-2.0, 2.0)
    # The steps of the figures rounded outwards are the DBC's scales.
    scales = {s.name: s.scale for spec in DB.specs for s in spec.signals}
    assert dict(ranges.resolution) == {
        "peak_mu_p05": scales["PEAK_MU_P05"],
        "peak_mu_p95": scales["PEAK_MU_P95"],
        "stop_dist_min_m": scales["STOP_DIST_MIN"],
    }
    assert ranges.resolution["peak_mu_p05"] == 0.001


def test_control_messages_carry_counter_and_crc_with_distinct_data_ids():
    ids = []
    for name in (
        *CONTROL,
        "TVAL_STATUS",
        "TVAL_ESTIMATE",
        "TVAL_SAFETY",
        "TVAL_LEARNING",
        "TVAL_BOUNDS",
        "MCU_STATUS",
    ):
        spec = DB[name].spec
        assert spec.data_id is not None, name
        ids.append(spec.data_id)
    assert len(set(ids)) == len(ids)


def test_value_tables_match_the_typed_enums():
    mode = CANTOOLS.get_message_by_name("TVAL_STATUS").get_signal_by_name("MODE")
    assert {int(k): str(v) for k, v in mode.choices.items()} == {m.value: m.name for m in Mode}
    surface = CANTOOLS.get_message_by_name("RAIN_LIGHT").get_signal_by_name("SURFACE_STATE")
    assert [str(surface.choices[i]) for i in range(3)] == list(SURFACE_STATES)


def _random_values(codec, rng):
    values = {}
    for s in codec.spec.data_signals:
        lo = math.ceil(round((s.minimum - s.offset) / s.scale, 9))
        hi = math.floor(round((s.maximum - s.offset) / s.scale, 9))
        raw = int(rng.integers(lo, hi + 1))
        values[s.name] = s.offset + s.scale * raw
    return values


@pytest.mark.parametrize("name", sorted(DB.by_name))
def test_every_message_round_trips_and_agrees_with_cantools(name):
    codec = DB[name]
    msg = CANTOOLS.get_message_by_name(name)
    rng = np.random.default_rng(sum(map(ord, name)))
    limits = [
        {s.name: s.minimum for s in codec.spec.data_signals},
        {s.name: s.maximum for s in codec.spec.data_signals},
    ]
    for i, values in enumerate(limits + [_random_values(codec, rng) for _ in range(200)]):
        counter = i % 16
        data = codec.encode(values, counter)
        assert len(data) == codec.spec.dlc
        decoded, got_counter = codec.decode(data)
        theirs = msg.decode(data, decode_choices=False)
        for key, value in values.items():
            assert decoded[key] == pytest.approx(value, abs=1e-9), key
            assert theirs[key] == pytest.approx(value, abs=1e-9), key
        if codec.spec.data_id is not None:
            assert got_counter == counter == theirs["COUNTER"]
            # cantools' encoder, then our E2E, gives the same bytes.
            raw = bytearray(msg.encode({**values, "COUNTER": counter, "CRC": 0}, strict=True))
            apply_e2e(raw, counter, codec.spec.data_id)
            assert bytes(raw) == data


def test_out_of_range_nan_missing_and_unknown_signals_raise_naming_them():
    codec = DB["TVAL_TORQUE_CMD"]
    ok = {"TORQUE_FL": 0.0, "TORQUE_FR": 0.0, "TORQUE_RL": 0.0, "TORQUE_RR": 0.0}
    codec.encode(ok)
    for bad, pattern in (
        ({**ok, "TORQUE_RL": 1500.6}, "TORQUE_RL of message TVAL_TORQUE_CMD"),
        ({**ok, "TORQUE_FR": -2501.0}, "TORQUE_FR"),
        ({**ok, "TORQUE_FL": float("nan")}, "TORQUE_FL"),
        ({k: v for k, v in ok.items() if k != "TORQUE_RR"}, "TORQUE_RR .* has no value"),
        ({**ok, "TORQUE_XX": 1.0}, "unknown signal"),
        ({**ok, "TORQUE_FL": None}, "no SNA value"),
    ):
        with pytest.raises(EncodeError, match=pattern):
            codec.encode(bad)


def test_not_available_estimates_go_out_as_sna_and_decode_to_none():
    est = DB["TVAL_ESTIMATE"]
    data = est.encode(frames.estimate_signals(TvalEstimate.not_available()), 3)
    back = frames.estimate_from(est.decode(data)[0])
    assert back == TvalEstimate.not_available()
    saf = DB["TVAL_SAFETY"]
    back_s = frames.safety_from(
        saf.decode(saf.encode(frames.safety_signals(TvalSafety.not_available())))[0]
    )
    assert back_s == TvalSafety.not_available()
    unlimited = TvalSafety(True, math.inf, 0.002, 41.5)
    back_u = frames.safety_from(saf.decode(saf.encode(frames.safety_signals(unlimited)))[0])
    assert back_u.v_crit_m_s == math.inf
    assert back_u.stop_dist_min_m == pytest.approx(41.5)
    assert CANTOOLS.get_message_by_name("TVAL_ESTIMATE").decode(data)["PEAK_MU"] == "SNA"
    bnd = DB["TVAL_BOUNDS"]
    data = bnd.encode(frames.bounds_signals(TvalBounds.not_available()), 5)
    assert frames.bounds_from(bnd.decode(data)[0]) == TvalBounds.not_available()
    theirs = CANTOOLS.get_message_by_name("TVAL_BOUNDS").decode(data)
    assert theirs["PEAK_MU_P05"] == theirs["PEAK_MU_P95"] == "SNA"
    belief = DB["TVAL_DIAG_BELIEF"]
    no_estimate = TvalDiagBelief(0, 0, None)
    data = belief.encode(frames.diag_belief_signals(no_estimate))
    assert frames.diag_belief_from(belief.decode(data)[0]) == no_estimate
    assert CANTOOLS.get_message_by_name("TVAL_DIAG_BELIEF").decode(data)["CHANGE_STAT"] == "SNA"


def test_the_new_belief_figures_round_trip_through_their_frames():
    bnd = DB["TVAL_BOUNDS"]
    bounds = TvalBounds(True, 0.123, 1.087)
    back = frames.bounds_from(bnd.decode(bnd.encode(frames.bounds_signals(bounds), 7))[0])
    assert back.valid and back.peak_mu_p05 == pytest.approx(0.123, abs=1e-12)
    assert back.peak_mu_p95 == pytest.approx(1.087, abs=1e-12)
    belief = DB["TVAL_DIAG_BELIEF"]
    msg = TvalDiagBelief(prior_edge_count=12, change_detect_count=3, change_statistic=4.57)
    data = belief.encode(frames.diag_belief_signals(msg))
    back_b = frames.diag_belief_from(belief.decode(data)[0])
    assert (back_b.prior_edge_count, back_b.change_detect_count) == (12, 3)
    assert back_b.change_statistic == pytest.approx(4.57, abs=1e-9)
    # Counts saturate at the 16-bit maximum.
    many = TvalDiagBelief(70_000, 1 << 20, 0.0)
    signals = frames.diag_belief_signals(many)
    assert signals["PRIOR_EDGE_COUNT"] == signals["CHANGE_DETECT_COUNT"] == 0xFFFF
    belief.encode(signals)
    # A stop distance beyond the old 800 m limit goes out whole.
    saf = DB["TVAL_SAFETY"]
    far = TvalSafety(True, 30.0, -0.01, 1270.0)
    back_s = frames.safety_from(saf.decode(saf.encode(frames.safety_signals(far)))[0])
    assert back_s.stop_dist_min_m == pytest.approx(1270.0)


@pytest.mark.parametrize("flag", ["est_prior_edge", "est_change_detected"])
def test_the_belief_status_flags_round_trip_at_their_bits(flag):
    status = DB["TVAL_STATUS"]
    off = {f.name: False for f in dataclasses.fields(TvalStatus) if f.type == "bool"}
    msg = TvalStatus(mode=Mode.TVAL_ACTIVE, blend_weight=1.0, **{**off, flag: True})
    data = status.encode(frames.status_signals(msg), 2)
    assert frames.status_from(status.decode(data)[0]) == msg
    bit = {"est_prior_edge": 41, "est_change_detected": 42}[flag]
    assert int.from_bytes(data, "little") >> 41 & 0b11 == 1 << (bit - 41)
    theirs = CANTOOLS.get_message_by_name("TVAL_STATUS").decode(data)
    assert theirs[flag.upper()] == 1


def test_decode_rejects_wrong_dlc_bad_crc_and_out_of_range_whole():
    codec = DB["WHEEL_SPEEDS"]
    good = codec.encode({f"WHEEL_SPEED_{w}": 10.0 for w in frames.WHEELS}, 1)
    with pytest.raises(FrameError) as err:
        codec.decode(good[:7])
    assert err.value.fault is FrameFault.DLC
    bad = bytearray(good)
    bad[5] ^= 0x10
    with pytest.raises(FrameError) as err:
        codec.decode(bad)
    assert err.value.fault is FrameFault.CRC
    # All-ones raw wheel speed is 194.775 rad/s, above the DBC maximum of 190.
    assert codec.spec.data_id is not None
    raw = bytearray(b"\x00\x01" + b"\xff" * 6)
    apply_e2e(raw, 1, codec.spec.data_id)
    with pytest.raises(FrameError) as err:
        codec.decode(raw)
    assert err.value.fault is FrameFault.RANGE
    # An undefined mode (raw 9) is out of range too.
    status = DB["TVAL_STATUS"]
    assert status.spec.data_id is not None
    raw = bytearray(8)
    raw[1] = 0x90
    apply_e2e(raw, 0, status.spec.data_id)
    with pytest.raises(FrameError, match="MODE"):
        status.decode(raw)


def test_bad_dbc_files_are_refused_with_a_reason(tmp_path):
    with pytest.raises(DbcError, match="not found"):
        load_database(tmp_path / "missing.dbc")
    text = DEFAULT_DBC_PATH.read_text()
    broken = tmp_path / "overlap.dbc"
    broken.write_text(text.replace("SG_ TORQUE_FR : 25|13@1+", "SG_ TORQUE_FR : 24|13@1+"))
    with pytest.raises(DbcError, match="cannot load"):
        load_database(broken)
    motorola = tmp_path / "motorola.dbc"
    motorola.write_text(text.replace("SG_ SPEED : 16|16@1+", "SG_ SPEED : 23|16@0+"))
    with pytest.raises(DbcError, match="big-endian"):
        load_database(motorola)
    no_cycle = tmp_path / "nocycle.dbc"
    no_cycle.write_text(text.replace('BA_ "GenMsgCycleTime" BO_ 432 100;\n', ""))
    with pytest.raises(DbcError, match="GNSS_SPEED has no GenMsgCycleTime"):
        load_database(no_cycle)
