"""Replay of logged traces: bit-exact round trips, the reference trace, bad inputs."""

import gzip
import shutil
import time
from pathlib import Path

import can
import pytest

from sim_bench.cli import main as bench_main
from sim_bench.replay import side_file
from tests.helpers import REFERENCE_TRACE
from tval_ecu.can.dbc import load_database
from tval_ecu.can.trace import TraceError, read_trace

DB = load_database()
REFERENCE = REFERENCE_TRACE


def run_bench(tmp_path: Path, log_name: str, seconds: float = 3.0) -> Path:
    out = tmp_path / "run"
    log = out / log_name
    args = ["run", "--scenario", "short-mixed", "--out", str(out), "--log", str(log)]
    args += ["--duration", str(seconds), "--particles", "300", "--no-plots", "--quiet"]
    assert bench_main(args) == 0
    return log


@pytest.fixture(scope="module")
def candump(tmp_path_factory):
    return run_bench(tmp_path_factory.mktemp("replay"), "bus.log")


def lines_of(path: Path) -> list[str]:
    return path.read_text().splitlines(keepends=True)


def copy_with_side_file(src: Path, dst: Path, text: str | None = None) -> Path:
    if text is None:
        shutil.copy(src, dst)
    else:
        dst.write_text(text)
    shutil.copy(side_file(src), side_file(dst))
    return dst


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".trc", ".csv", ".mf4"])
def test_run_log_replay_check_round_trip_is_bit_exact(tmp_path, capsys, suffix):
    log = run_bench(tmp_path, f"bus{suffix}")
    assert side_file(log).is_file()
    # The run's report shows the configuration recorded with its log, whatever its name.
    assert f"ECU configuration (`bus{suffix}.ecu.json`)" in (log.parent / "report.md").read_text()
    out = tmp_path / "replayed"
    assert bench_main(["replay", str(log), "--check", "--out", str(out)]) == 0
    assert "identical" in capsys.readouterr().out
    with can.LogReader(str(out / "replay.log")) as reader:
        replayed = list(reader)
    assert len(replayed) == 300 * 2 + 150 * 4 + 30 * 3  # 3 s of ECU frames
    assert (out / "summary.json").is_file()


def test_the_committed_reference_trace_replays_identically(capsys):
    assert bench_main(["replay", str(REFERENCE), "--check"]) == 0
    assert "identical: 12900 ECU frames match the log" in capsys.readouterr().out


def test_a_changed_ecu_is_reported_at_its_first_divergence(candump, capsys):
    assert bench_main(["replay", str(candump), "--check", "--particles", "301"]) == 1
    out = capsys.readouterr().out
    assert "DIFFERENT" in out and "TVAL_ESTIMATE." in out and "logged" in out


def test_update_ref_writes_a_reference_that_replays_identically(candump, tmp_path, capsys):
    ref = tmp_path / "new_ref.log"
    assert bench_main(["replay", str(candump), "--particles", "301", "--update-ref", str(ref)]) == 0
    assert side_file(ref).is_file()
    assert bench_main(["replay", str(ref), "--check"]) == 0
    assert "identical" in capsys.readouterr().out


def test_foreign_traffic_and_wrong_length_frames_do_not_change_the_outputs(
    candump, tmp_path, capsys
):
    lines = lines_of(candump)
    mixed = []
    for i, line in enumerate(lines):
        mixed.append(line)
        stamp = line.split(")")[0] + ")"
        # About 2,000 foreign frames per second (the log has ~640 frames per second).
        for j in range(3):
            mixed.append(f"{stamp} tval {0x7A0 + j:03X}#DEADBEEF{i % 256:02X} R\n")
        if i % 97 == 0:
            mixed.append(f"{stamp} tval 1A0#0102 R\n")  # WHEEL_SPEEDS with DLC 2
    noisy = copy_with_side_file(candump, tmp_path / "noisy.log", "".join(mixed))
    assert bench_main(["replay", str(noisy), "--check"]) == 0
    out = capsys.readouterr().out
    assert "identical" in out
    trace = read_trace(noisy, DB)
    assert trace.foreign == 3 * len(lines)
    assert trace.dlc_mismatch == len(range(0, len(lines), 97))


def test_timestamps_going_backwards_are_refused_unless_sorted(candump, tmp_path, capsys):
    lines = lines_of(candump)
    i = next(k for k in range(100, len(lines)) if lines[k][:12] != lines[k + 1][:12])
    swapped = [*lines[:i], lines[i + 1], lines[i], *lines[i + 2 :]]
    bad = copy_with_side_file(candump, tmp_path / "back.log", "".join(swapped))
    assert bench_main(["replay", str(bad), "--check"]) == 2
    err = capsys.readouterr().err
    assert "backwards at frame" in err and "--sort" in err
    assert bench_main(["replay", str(bad), "--check", "--sort"]) == 0


def test_missing_and_unknown_files_are_refused(tmp_path, capsys):
    assert bench_main(["replay", str(tmp_path / "missing.log")]) == 2
    assert "no such file" in capsys.readouterr().err
    odd = tmp_path / "trace.txt2"
    odd.write_text("x")
    assert bench_main(["replay", str(odd)]) == 2
    assert "unknown trace format '.txt2'" in capsys.readouterr().err


def test_a_garbage_candump_line_is_reported_with_its_line_number(candump, tmp_path, capsys):
    lines = lines_of(candump)
    lines.insert(41, "this is not a frame\n")
    bad = copy_with_side_file(candump, tmp_path / "garbage.log", "".join(lines))
    assert bench_main(["replay", str(bad)]) == 2
    assert "line 42 is not a candump frame" in capsys.readouterr().err


def test_a_log_without_ecu_inputs_says_so(candump, tmp_path, capsys):
    only_outputs = [ln for ln in lines_of(candump) if ln.split()[2][:3] in ("100", "101", "104")]
    bad = copy_with_side_file(candump, tmp_path / "outputs.log", "".join(only_outputs))
    assert bench_main(["replay", str(bad)]) == 2
    assert "no ECU input messages" in capsys.readouterr().err


@pytest.fixture(scope="module")
def blf(tmp_path_factory):
    return run_bench(tmp_path_factory.mktemp("blf"), "bus.blf", seconds=2.0)


def test_a_truncated_blf_is_refused(blf, tmp_path, capsys):
    data = blf.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: len(data) // 2])
    assert bench_main(["replay", str(cut)]) == 2
    assert "truncated" in capsys.readouterr().err


def test_zeroed_blf_object_headers_are_refused_instead_of_looping(blf, tmp_path, capsys):
    data = bytearray(blf.read_bytes())
    header_size = int.from_bytes(data[4:8], "little")
    # Zero the first object's size field (the reader would loop forever on it).
    data[header_size + 8 : header_size + 12] = bytes(4)
    bad = tmp_path / "zero.blf"
    bad.write_bytes(bytes(data))
    with pytest.raises(TraceError, match="corrupt object"):
        read_trace(bad, DB)
    # Zeroed inner objects: rebuild an uncompressed container of zero-size objects.
    inner = b"LOBJ" + bytes(12)
    container = b"LOBJ" + (16).to_bytes(2, "little") + (1).to_bytes(2, "little")
    body = (2).to_bytes(2, "little") + bytes(14) + __import__("zlib").compress(inner * 4)
    container += (16 + len(body)).to_bytes(4, "little") + (10).to_bytes(4, "little") + body
    forged = tmp_path / "inner.blf"
    forged.write_bytes(bytes(data[:header_size]) + container)
    with pytest.raises(TraceError, match="corrupt inner object"):
        read_trace(forged, DB)
    assert bench_main(["replay", str(forged)]) == 2
    assert "corrupt" in capsys.readouterr().err


def test_an_asc_file_without_its_header_is_read(tmp_path, capsys):
    log = run_bench(tmp_path, "bus.asc", seconds=1.0)
    body = [ln for ln in log.read_text().splitlines(keepends=True) if ln[:1] in " 0123456789"]
    assert not body[0].startswith("date")
    headless = copy_with_side_file(log, tmp_path / "headless.asc", "".join(body))
    assert bench_main(["replay", str(headless), "--check"]) == 0
    assert "identical" in capsys.readouterr().out


def test_gzip_traces_are_read(candump, tmp_path, capsys):
    gz = tmp_path / "bus.log.gz"
    gz.write_bytes(gzip.compress(candump.read_bytes()))
    shutil.copy(side_file(candump), side_file(gz))
    assert bench_main(["replay", str(gz), "--check"]) == 0


def test_realtime_replay_plays_the_inputs_to_an_ecu_on_the_bus(tmp_path, capsys):
    import threading

    from tval_ecu.config import default_config, with_particles
    from tval_ecu.runtime.realtime import run_ecu_realtime

    log = run_bench(tmp_path, "bus.log", seconds=1.5)
    channel = "tval-replay-rt"
    stop = threading.Event()
    ready = threading.Event()
    results = []
    config = with_particles(default_config(), 300)
    ecu = threading.Thread(
        target=lambda: results.append(
            run_ecu_realtime(DB, config, "virtual", channel, stop, ready=ready)
        )
    )
    ecu.start()
    try:
        assert ready.wait(120), "the ECU did not start"
        out = tmp_path / "rt"
        args = ["replay", str(log), "--realtime", "--channel", channel, "--out", str(out)]
        t0_ns = time.monotonic_ns()
        assert bench_main(args) == 0
        t1_ns = time.monotonic_ns()
        assert t1_ns - t0_ns >= 1.4e9  # recorded pace, not as fast as possible
    finally:
        stop.set()
        ecu.join(timeout=5)
    assert "played" in capsys.readouterr().out
    with can.LogReader(str(out / "replay.log")) as reader:
        ids = [m.arbitration_id for m in reader]
    # The ECU answered throughout the replay (one command per cycle it ran, however slow
    # the machine) and received every input frame the replay played.
    assert results and results[0].counters.frames_received >= 400
    loop = results[0].loop
    assert loop.start_ns <= t0_ns and loop.stop_ns >= t1_ns
    assert 1 <= loop.cycles + loop.missed_deadlines <= (loop.stop_ns - loop.start_ns) / 1e7 + 1
    assert 0 < ids.count(DB["TVAL_TORQUE_CMD"].spec.frame_id) <= loop.cycles
    assert bench_main(["replay", str(log), "--realtime", "--check"]) == 2
