"""The one trace reader (tval_ecu.can.trace) and the one feeder (tval_ecu.runtime.feed):
bad and hostile traces, for tval-bench replay and tval-ecu timing alike (issue 29)."""

import gzip
import json
import signal
import struct
import tracemalloc
import zlib
from pathlib import Path

import can
import pytest

import sim_bench.replay as replay_module
import tval_ecu.can.trace as trace_module
from sim_bench.buslog import FrameLog
from sim_bench.cli import main as bench_main
from sim_bench.replay import side_file, write_side_file
from tests.helpers import REFERENCE_TRACE
from tval_ecu.can.dbc import load_database
from tval_ecu.can.trace import (
    MAX_BLF_OBJECT_BYTES,
    TraceError,
    check_blf,
    read_trace,
    timestamp_ns,
)
from tval_ecu.cli import main as ecu_main
from tval_ecu.config import default_config, with_particles
from tval_ecu.runtime.app import EcuApp
from tval_ecu.runtime.feed import MAX_CYCLES, InputFeeder

DB = load_database()
REFERENCE = REFERENCE_TRACE
REF_LINES = gzip.decompress(REFERENCE.read_bytes()).decode().splitlines(keepends=True)
WHEELS = "1A0#05304A288934D123"  # WHEEL_SPEEDS, an ECU input of the DBC's length
CMD = "100#0380381127E2449C"  # TVAL_TORQUE_CMD, an ECU output


def stamp(line: str) -> float:
    return float(line[1 : line.index(")")])


def shifted(lines: list[str], dt_s: float) -> list[str]:
    return [f"({stamp(ln) + dt_s:.6f}){ln[ln.index(')') + 1 :]}" for ln in lines]


def candump(path: Path, rows: list[tuple[float, str]]) -> Path:
    path.write_text("".join(f"({t:.6f}) tval {frame} R\n" for t, frame in rows))
    return path


def with_side_file(path: Path, particles: int = 300) -> Path:
    write_side_file(path, with_particles(default_config(), particles))
    return path


# -- 7: idle gaps, absurd times and spans ------------------------------------------------


def test_a_forward_time_jump_is_refused_by_replay_and_timing_before_any_cycle(tmp_path, capsys):
    jump = tmp_path / "jump.log"
    jump.write_text("".join(REF_LINES[:200] + shifted(REF_LINES[200:400], 3600.0)))
    with_side_file(jump)
    assert bench_main(["replay", str(jump), "--check"]) == 2
    err = capsys.readouterr().err
    assert "3600.000000 s without a frame between frame 200 (t = 0.260000 s) and frame 201" in err
    assert "(t = 3600.260000 s): more than the 60 s allowed (--max-gap-s raises" in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert ecu_main(["timing", "--trace", str(jump), "--particles", "300"]) == 2
    assert "without a frame between frame 200" in capsys.readouterr().err
    # The limit is an option; raised above the gap, the trace is read.
    trace = read_trace(jump, DB, max_gap_s=4000.0)
    assert len(trace.frames) == 400
    assert bench_main(["replay", str(jump), "--max-gap-s", "0"]) == 2
    assert "must be > 0" in capsys.readouterr().err


def test_frames_at_1e8_s_after_frames_at_0_are_a_gap(tmp_path):
    path = candump(tmp_path / "far.log", [(0.0, WHEELS), (0.01, WHEELS), (1e8, WHEELS)])
    with pytest.raises(TraceError, match=r"between frame 2 \(t = 0.010000 s\) and frame 3"):
        read_trace(path, DB)


def test_absurd_timestamps_and_spans_are_refused(tmp_path):
    late = candump(tmp_path / "late.log", [(1e10, WHEELS)])
    with pytest.raises(TraceError, match=r"frame 1 \(line 1\): timestamp 10000000000.0 s is not"):
        read_trace(late, DB)
    # Frames every 50 s (no gap over 60 s) for 7 h: more than a trace may span.
    long = candump(tmp_path / "long.log", [(50.0 * i, WHEELS) for i in range(505)])
    with pytest.raises(TraceError, match="span 25200 s, more than the 21600 s"):
        read_trace(long, DB)


def test_the_cycles_of_a_run_are_bounded(tmp_path):
    # 5 h is a trace's worth, but at 1 kHz it is more cycles than one run goes through.
    path = candump(tmp_path / "5h.log", [(50.0 * i, WHEELS) for i in range(361)])
    trace = read_trace(path, DB)
    assert InputFeeder(trace, DB, 10_000_000).cycles == 1_800_001
    with pytest.raises(TraceError, match=f"more than the {MAX_CYCLES} one run"):
        InputFeeder(trace, DB, 1_000_000)


# -- 8: one reader, one feeder -----------------------------------------------------------


def blf_file(objects: bytes) -> bytes:
    header = b"LOGG" + (144).to_bytes(4, "little") + bytes(136)
    return header + objects


def container(inner: bytes, method: int = 2) -> bytes:
    body = method.to_bytes(2, "little") + bytes(14) + (zlib.compress(inner) if method else inner)
    size = 16 + len(body)
    head = b"LOBJ" + (16).to_bytes(2, "little") + (1).to_bytes(2, "little")
    return head + size.to_bytes(4, "little") + (10).to_bytes(4, "little") + body + bytes(size % 4)


def inner_object(size: int) -> bytes:
    """An object python-can skips (type 0), ``size`` bytes long."""
    head = b"LOBJ" + (16).to_bytes(2, "little") + (1).to_bytes(2, "little")
    return head + size.to_bytes(4, "little") + bytes(4) + bytes(size - 16)


def test_timing_runs_the_blf_checks_too(tmp_path, capsys):
    zero = tmp_path / "zero.blf"
    zero.write_bytes(blf_file(container((b"LOBJ" + bytes(12)) * 4)))
    assert ecu_main(["timing", "--trace", str(zero)]) == 2
    assert "corrupt inner object (size 0" in capsys.readouterr().err
    bad_signature = tmp_path / "sig.blf"
    bad_signature.write_bytes(blf_file(b"XOBJ" + bytes(28)))
    assert ecu_main(["timing", "--trace", str(bad_signature)]) == 2
    assert "corrupt object at byte 144" in capsys.readouterr().err
    bad_inner = tmp_path / "inner.blf"
    bad_inner.write_bytes(blf_file(container(b"XOBJ" + bytes(60))))
    for main in (ecu_main, bench_main):
        args = (
            ["timing", "--trace", str(bad_inner)]
            if main is ecu_main
            else ["replay", str(bad_inner)]
        )
        assert main(args) == 2
        err = capsys.readouterr().err
        assert "no object where one should start" in err and "Traceback" not in err
    unknown = tmp_path / "method.blf"
    unknown.write_bytes(blf_file(container(inner_object(32), method=7)))
    with pytest.raises(TraceError, match="unknown compression method 7"):
        read_trace(unknown, DB)


def test_timing_and_replay_share_the_candump_checks(tmp_path, capsys):
    bad = candump(tmp_path / "odd.log", [(0.0, WHEELS), (0.01, "1A0#ABC")])
    assert ecu_main(["timing", "--trace", str(bad)]) == 2
    timing_err = capsys.readouterr().err
    assert bench_main(["replay", str(bad)]) == 2
    replay_err = capsys.readouterr().err
    assert "line 2: odd number of hex digits in the data 'ABC'" in timing_err
    assert timing_err.split("error: ")[1] == replay_err.split("error: ")[1]


def test_the_feeder_orders_equal_times_as_the_lock_step_run_did(tmp_path):
    # Input A, then the ECU's output, then input B, all at 0; input C at 10 ms.
    rows = [(0.0, WHEELS), (0.0, CMD), (0.0, "1B0#82103914"), (0.01, "120#AB10008000")]
    trace = read_trace(candump(tmp_path / "order.log", rows), DB)
    feeder = InputFeeder(trace, DB, 10_000_000)
    assert feeder.cycles == 2 and feeder.inputs == 3
    assert [m.arbitration_id for m in feeder.due(0)] == [0x1A0]
    assert [m.arbitration_id for m in feeder.due(10_000_000)] == [0x1B0, 0x120]
    assert feeder.fed == 3
    # Without the ECU's output in the log both inputs stamped 0 reach the cycle at 0.
    no_out = read_trace(candump(tmp_path / "in.log", [rows[0], rows[2], rows[3]]), DB)
    assert [m.arbitration_id for m in InputFeeder(no_out, DB, 10_000_000).due(0)] == [
        0x1A0,
        0x1B0,
    ]


# -- 9: BLF bombs and the memory bound ---------------------------------------------------


def test_a_blf_bomb_is_walked_in_bounded_memory(tmp_path, monkeypatch):
    # 60 containers of 8 MiB of 16 KiB objects each: 0.6 MB that inflate to 480 MiB.
    one = container(inner_object(16384) * 512)
    bomb = tmp_path / "bomb.blf"
    bomb.write_bytes(blf_file(one * 60))
    assert bomb.stat().st_size < 1_000_000
    tracemalloc.start()
    try:
        check_blf(bomb)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 40 * 2**20, peak
    monkeypatch.setattr(trace_module, "MAX_BLF_INFLATED_BYTES", 100 * 2**20)
    with pytest.raises(TraceError, match="inflates to more than 104857600 bytes"):
        check_blf(bomb)


def test_one_container_or_object_that_inflates_past_the_bound_is_refused(tmp_path):
    big = tmp_path / "big.blf"
    big.write_bytes(blf_file(container(inner_object(1024) * (MAX_BLF_OBJECT_BYTES // 1024 + 1))))
    with pytest.raises(TraceError, match="container at byte 144 inflates to more than 16777216"):
        check_blf(big)
    huge = tmp_path / "huge.blf"
    huge.write_bytes(blf_file(container(inner_object(MAX_BLF_OBJECT_BYTES + 16)[:1000])))
    with pytest.raises(TraceError, match="inner object of 16777232 bytes"):
        check_blf(huge)


def test_frames_are_kept_compactly(tmp_path):
    trace = read_trace(REFERENCE, DB)
    f = trace.frames
    row_bytes = sum(a.itemsize * (a.size // len(f)) for a in (f.t_ns, f.can_id, f.length))
    row_bytes += f.payload.shape[1] + f.flags.itemsize + f.channel.itemsize + f.number.itemsize
    assert row_bytes == trace_module.BYTES_PER_FRAME
    assert trace_module.BYTES_PER_FRAME * trace_module.MAX_FRAMES < 0.6e9
    m = f.message(4)
    assert (m.arbitration_id, bytes(m.data).hex().upper(), m.is_rx, m.channel) == (
        0x100,
        "0380381127E2449C",
        True,
        "tval-replay",  # the reference's ECU frames are a replay's (--update-ref)
    )


# -- 10: gzip, non-finite and huge timestamps, Ctrl-C --------------------------------------


def test_not_gzip_and_truncated_gzip_traces_are_one_line_errors(tmp_path, capsys):
    plain = tmp_path / "plain.log.gz"
    plain.write_text("".join(REF_LINES[:50]))
    cut = tmp_path / "cut.log.gz"
    cut.write_bytes(gzip.compress("".join(REF_LINES[:2000]).encode())[:3000])
    for path, message in ((plain, "not a gzip file"), (cut, "truncated: the compressed data")):
        assert bench_main(["replay", str(path)]) == 2
        err = capsys.readouterr().err
        assert f"{path}: {message}" in err and err.count("\n") == 1
        assert ecu_main(["timing", "--trace", str(path)]) == 2
        assert message in capsys.readouterr().err


def test_nan_inf_and_400_digit_timestamps_are_refused(tmp_path, capsys):
    digits = tmp_path / "digits.log"
    digits.write_text(f"(0.000000) tval {WHEELS} R\n({'1' * 400}.000000) tval {WHEELS} R\n")
    assert bench_main(["replay", str(digits)]) == 2
    err = capsys.readouterr().err
    assert "frame 2 (line 2): timestamp inf s is not a time from 0 to 4102444800 s" in err
    nan = tmp_path / "nan.log"
    nan.write_text(f"(nan) tval {WHEELS} R\n")
    assert ecu_main(["timing", "--trace", str(nan)]) == 2
    assert "line 1 is not a candump frame: '(nan)" in capsys.readouterr().err
    csv = tmp_path / "t.csv"
    csv.write_text(
        "timestamp,arbitration_id,extended,remote,error,dlc,data\n"
        "0.0,0x1A0,0,0,0,8,BTBKKIk00SM=\ninf,0x1A0,0,0,0,8,BTBKKIk00SM=\n"
        "nan,0x1A0,0,0,0,8,BTBKKIk00SM=\n"
    )
    with pytest.raises(TraceError, match=r"frame 2 \(line 3\): timestamp inf s"):
        read_trace(csv, DB)


def test_ctrl_c_during_replay_keeps_what_was_replayed(tmp_path, capsys, monkeypatch):
    class InterruptedApp(EcuApp):
        def cycle(self, t_ns):
            out = super().cycle(t_ns)
            if self.counters.cycles == 30:
                signal.raise_signal(signal.SIGINT)
            return out

    monkeypatch.setattr(replay_module, "EcuApp", InterruptedApp)
    log = tmp_path / "part.log"
    log.write_text("".join(REF_LINES[:2000]))
    with_side_file(log, particles=500)  # the reference's configuration: identical so far
    out = tmp_path / "out"
    assert bench_main(["replay", str(log), "--check", "--out", str(out)]) == 130
    captured = capsys.readouterr()
    assert "interrupted at t = 0.290000 s" in captured.err and "Traceback" not in captured.err
    assert "in 30 ECU cycles" in captured.out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["ecu_cycles"] == 30
    assert summary["replayed_until_s"] == 0.29
    logged = summary["logged_output_frames_compared"]
    assert 0 < logged < summary["logged_output_frames"]
    assert summary["differing_frames"] == 0 and summary["first_divergence"] is None
    with can.LogReader(str(out / "replay.log")) as reader:
        assert len(list(reader)) == summary["output_frames"] > 0
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


# -- 11: skipped and odd lines ------------------------------------------------------------


def asc_trace(tmp_path: Path, name: str = "bus.asc") -> Path:
    path = tmp_path / name
    with FrameLog(path) as log, can.LogReader(str(REFERENCE)) as reader:
        for i, msg in enumerate(reader):
            if i == 700:
                break
            log.write(msg)
    return path


def test_garbage_asc_lines_are_counted_and_reported(tmp_path, capsys):
    clean = asc_trace(tmp_path)
    lines = clean.read_text().splitlines(keepends=True)
    first = next(i for i, ln in enumerate(lines) if "Rx" in ln or "Tx" in ln)
    lines.insert(first + 3, "this is garbage\n")
    lines.insert(first + 10, "   0.010000 1  Statistic: D 0 R 0 XD 0 XR 0 E 0 O 0 B 0.00%\n")
    noisy = tmp_path / "noisy.asc"
    noisy.write_text("".join(lines))
    with_side_file(noisy)
    trace = read_trace(noisy, DB)
    assert trace.frames_read == 700 and read_trace(clean, DB).skipped_lines == 0
    assert trace.skipped_lines == 2
    assert trace.skipped_line_numbers == (first + 4, first + 11)
    out = tmp_path / "out"
    assert bench_main(["replay", str(noisy), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert f"2 lines hold no frame that can be read and were skipped (lines {first + 4}" in (
        captured.err
    )
    assert "2 lines skipped" in captured.out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped_lines"] == 2
    assert summary["skipped_line_numbers"] == [first + 4, first + 11]


def test_a_headerless_asc_keeps_its_first_frame(tmp_path):
    clean = asc_trace(tmp_path)
    body = [ln for ln in clean.read_text().splitlines(keepends=True) if ln[:1] in " 0123456789"]
    headless = tmp_path / "headless.asc"
    headless.write_text("".join(body))
    trace = read_trace(headless, DB)
    assert trace.frames_read == 700 and trace.skipped_lines == 0


def test_over_long_lines_are_refused(tmp_path):
    path = tmp_path / "long.log"
    path.write_text(f"(0.000000) tval {WHEELS} R\n" + "(" + "9" * 5000 + "\n")
    with pytest.raises(TraceError, match="line 2 is longer than 4096 characters"):
        read_trace(path, DB)


# -- 12: MF4 timestamps --------------------------------------------------------------------


def test_mf4_times_are_rounded_to_the_microsecond_once():
    assert trace_module.RESOLUTION_NS[".mf4"] == 1000
    assert timestamp_ns(0.41000011, 1000) == 410_000_000
    assert timestamp_ns(0.40999989, 1000) == 410_000_000
    assert timestamp_ns(0.41000011) == 410_000_110


# -- 13: the configuration replayed with ------------------------------------------------


def test_a_replay_without_side_file_says_which_configuration_it_used(tmp_path, capsys):
    log = tmp_path / "bare.log"
    log.write_text("".join(REF_LINES[:300]))
    out = tmp_path / "out"
    assert bench_main(["replay", str(log), "--particles", "300", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "has no bare.log.ecu.json beside it: replaying with the built-in ECU" in captured.err
    assert "ECU configuration: built-in default (no bare.log.ecu.json), --particles 300" in (
        captured.out
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ecu_config"].startswith("built-in default")
    write_side_file(log, with_particles(default_config(), 300))
    assert bench_main(["replay", str(log), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "warning" not in captured.err
    assert f"ECU configuration: {side_file(log)}" in captured.out


def test_blf_header_size_is_checked(tmp_path):
    path = tmp_path / "hdr.blf"
    path.write_bytes(b"LOGG" + struct.pack("<I", 10**9) + bytes(136))
    with pytest.raises(TraceError, match="corrupt file header"):
        read_trace(path, DB)
