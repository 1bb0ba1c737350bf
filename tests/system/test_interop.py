"""Interoperability with CAN tools nobody here wrote: cantools' CLI, canmatrix, can-utils."""

import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import canmatrix.formats
import pytest

from sim_bench.cli import main as bench_main
from tval_ecu.can.dbc import DEFAULT_DBC_PATH, load_database

DB = load_database()
CANTOOLS = [sys.executable, "-m", "cantools"]


@pytest.fixture(scope="module")
def bench_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("interop")
    args = ["run", "--scenario", "short-mixed", "--out", str(out), "--duration", "2"]
    assert bench_main([*args, "--particles", "300", "--no-plots", "--quiet"]) == 0
    return out / "bus.log"


def frames_of(path: Path) -> list[tuple[int, int, bytes]]:
    """(time in us from the first frame, ID, data) of every frame python-can reads."""
    with can.LogReader(str(path)) as reader:
        frames = list(reader)
    t0 = frames[0].timestamp
    return [(round((m.timestamp - t0) * 1e6), m.arbitration_id, bytes(m.data)) for m in frames]


def test_cantools_dump_lists_every_message():
    out = subprocess.run(
        [*CANTOOLS, "dump", str(DEFAULT_DBC_PATH)], capture_output=True, text=True, check=True
    ).stdout
    for spec in DB.specs:
        assert f"Name:           {spec.name}" in out
        assert f"Cycle time:     {spec.cycle_ns // 1_000_000} ms" in out


def test_cantools_decode_reads_every_frame_of_a_bench_log(bench_log):
    text = bench_log.read_text()
    out = subprocess.run(
        [*CANTOOLS, "decode", str(DEFAULT_DBC_PATH)],
        input=text,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    n = len(text.splitlines())
    assert out.count(" ::\n") == n
    assert "Unknown frame id" not in out
    assert out.count("TVAL_TORQUE_CMD(") == 200


def load_matrix(path: Path) -> Any:
    matrix = canmatrix.formats.loadp_flat(str(path))
    assert matrix is not None, path
    return matrix


def test_canmatrix_round_trips_the_dbc_through_sym_without_loss(tmp_path):
    original = load_matrix(DEFAULT_DBC_PATH)
    path = tmp_path / "tval.sym"
    canmatrix.formats.dumpp({"": original}, str(path))
    back = load_matrix(path)
    attrs = ("start_bit", "size", "is_little_endian", "is_signed", "factor", "offset", "min", "max")
    assert {f.name for f in back.frames} == {f.name for f in original.frames}
    for frame in original.frames:
        other = back.frame_by_name(frame.name)
        assert other.arbitration_id.id == frame.arbitration_id.id
        assert other.size == frame.size and other.cycle_time == frame.cycle_time
        for sig in frame.signals:
            twin = other.signal_by_name(sig.name)
            assert twin is not None, f"{frame.name}.{sig.name}"
            for attr in attrs:
                assert float(getattr(twin, attr)) == float(getattr(sig, attr)), (sig.name, attr)
            assert twin.unit == sig.unit and dict(twin.values) == dict(sig.values)


def test_canmatrix_json_export_is_lossy_in_known_ways(tmp_path):
    # canmatrix's JSON writer keeps layout and scaling but not cycle times, units, or the
    # signals' DBC ranges (it writes the raw range): its limit, not the DBC's.
    original = load_matrix(DEFAULT_DBC_PATH)
    path = tmp_path / "tval.json"
    canmatrix.formats.dumpp({"": original}, str(path))
    back = load_matrix(path)
    lost = set()
    for frame in original.frames:
        other = back.frame_by_name(frame.name)
        if other.cycle_time != frame.cycle_time:
            lost.add("cycle_time")
        for sig in frame.signals:
            twin = other.signal_by_name(sig.name)
            for attr in ("start_bit", "size", "factor", "offset"):
                assert float(getattr(twin, attr)) == float(getattr(sig, attr))
            lost |= {a for a in ("unit", "max") if getattr(twin, a) != getattr(sig, a)}
    assert lost == {"cycle_time", "unit", "max"}


needs_can_utils = pytest.mark.skipif(
    shutil.which("log2asc") is None or shutil.which("asc2log") is None,
    reason="can-utils (log2asc, asc2log) not installed; scripts/bootstrap dev installs it",
)


@needs_can_utils
def test_can_utils_convert_a_bench_log_and_python_can_reads_it_back(bench_log, tmp_path):
    # log2asc treats a log that starts at time 0.000000 as having no start time and writes
    # a header per frame with every time 0 (can-utils' quirk). Lock-step logs start at 0,
    # so shift this one by 1 s first, as a wall-clock log would be.
    lines = []
    for line in bench_log.read_text().splitlines():
        stamp, rest = line[1:].split(")", 1)
        lines.append(f"({float(stamp) + 1.0:.6f}){rest}\n")
    shifted = tmp_path / "shifted.log"
    shifted.write_text("".join(lines))
    asc = tmp_path / "bus.asc"
    subprocess.run(["log2asc", "-I", str(shifted), "-O", str(asc), "tval"], check=True)
    assert frames_of(asc) == frames_of(bench_log)
    back = tmp_path / "back.log"
    subprocess.run(["asc2log", "-I", str(asc), "-O", str(back)], check=True, capture_output=True)
    assert frames_of(back) == frames_of(bench_log)
