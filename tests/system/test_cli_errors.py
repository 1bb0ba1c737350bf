"""Bad input on both command lines: one line naming the input, exit 2, before any work.

Every case fails in the argument and file checks, before a simulation, replay or timing
run starts, so each takes well under a second (the replay cases read a 200-frame trace).
"""

import gzip
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from sim_bench import cli as bench_cli
from sim_bench.cli import main as bench_main
from tests.helpers import REFERENCE_TRACE, REPO
from tval_ecu.cli import main as ecu_main
from tval_ecu.cli_args import EXIT_BROKEN_PIPE, ArgumentError, check_output_dir, check_output_file
from tval_ecu.config import config_to_dict, default_config

REFERENCE = REFERENCE_TRACE
DEEP_TOML = "a = " + "[" * 5000 + "]" * 5000 + "\n"
DEEP_JSON = "[" * 5000 + "]" * 5000
TOO_MANY = r"2000000000 must be in 10\.\.1000000 \(at most 100 times the default"


@pytest.fixture(scope="module")
def bad(tmp_path_factory):
    """Bad files of every kind, by name."""
    d = tmp_path_factory.mktemp("bad")
    files = {
        "utf8": d / "utf8.toml",
        "deep": d / "deep.toml",
        "many": d / "many.toml",
        "binary": d / "binary.toml",
        "folder": d / "folder",
        "file": d / "file",
        "deep_run": d / "deep_run",
    }
    files["utf8"].write_bytes(b"[estimator]\nparticles = 100\n# \xff\xfe\n")
    files["deep"].write_text(DEEP_TOML)
    files["many"].write_text("[estimator]\nparticles = 2000000000\n")
    files["binary"].write_bytes(bytes(range(256)) * 4)
    files["folder"].mkdir()
    files["file"].write_text("not a folder\n")
    files["deep_run"].mkdir()
    (files["deep_run"] / "summary.json").write_text(DEEP_JSON)
    return files


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    """The reference trace's first 200 frames, as a candump log (no side file yet)."""
    log = tmp_path_factory.mktemp("log") / "bus.log"
    lines = gzip.decompress(REFERENCE.read_bytes()).decode().splitlines(keepends=True)
    log.write_text("".join(lines[:200]))
    return log


def error_line(capsys, prog: str) -> str:
    """The one line a CLI printed on stderr, checked to be its error and alone."""
    err: str = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{prog}: error: "), err
    return lines[0]


def run_args(out: Path, *extra: str) -> list[str]:
    args = ["run", "--scenario", "short-dry", "--duration", "0.5", "--particles", "100"]
    return [*args, "--no-plots", "--quiet", "--out", str(out), *extra]


@pytest.mark.parametrize(
    ("key", "message"),
    [
        ("utf8", r"ECU configuration '.*utf8.toml' is not UTF-8 text: 'utf-8' codec"),
        ("deep", r"ECU configuration '.*deep.toml' is not valid TOML: nested too deeply"),
        ("many", r"many.toml: \[estimator\].particles = " + TOO_MANY),
        ("binary", r"ECU configuration '.*binary.toml' is not UTF-8 text"),
        ("folder", r"ECU configuration '.*folder' is a folder, not a file"),
    ],
)
def test_bad_ecu_config_files_are_one_line_on_all_clis(
    tmp_path, capsys, bad, short_log, key, message
):
    out = tmp_path / "out"
    assert bench_main(run_args(out, "--ecu-config", str(bad[key]))) == 2
    assert re.search(message, error_line(capsys, "tval-bench"))
    assert not out.exists()
    assert ecu_main(["--config", str(bad[key]), "--duration", "0.1"]) == 2
    assert re.search(message, error_line(capsys, "tval-ecu"))
    assert bench_main(["replay", str(short_log), "--ecu-config", str(bad[key])]) == 2
    assert re.search(message, error_line(capsys, "tval-bench"))


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--seed", "-1"], r"--seed -1 must be an integer in 0\.\.9223372036854775807"),
        (["--seed", str(2**64)], r"--seed 18446744073709551616 must be an integer in 0\.\."),
        (["--duration", "inf"], r"--duration inf must be a finite number of seconds in 0.1..3600"),
        (["--duration", "nan"], r"--duration nan must be a finite number"),
        (["--duration", "1e300"], r"--duration 1e\+300 must be a finite number"),
        (["--duration", "0.001"], r"--duration 0.001 must be .* in 0.1..3600 \(at least ten 10 ms"),
        (["--duration", "3601"], r"--duration 3601.0 must be .* at most an hour"),
        (["--particles", "2000000000"], r"--particles " + TOO_MANY),
        (["--particles", "2000000000", "--ecu", "none"], r"--particles " + TOO_MANY),
    ],
)
def test_bad_run_values_are_refused_before_the_run(tmp_path, capsys, extra, message):
    out = tmp_path / "out"
    assert bench_main(run_args(out, *extra)) == 2
    assert re.search(message, error_line(capsys, "tval-bench"))
    assert not out.exists()


@pytest.mark.parametrize("ecu", ["none", "internal"])
def test_an_output_that_cannot_be_written_is_refused_before_simulating(tmp_path, capsys, ecu):
    file = tmp_path / "file"
    file.write_text("keep me\n")
    assert bench_main(run_args(file, "--ecu", ecu)) == 2
    assert (
        error_line(capsys, "tval-bench")
        == f"tval-bench: error: --out {file} is a file, not a folder"
    )
    assert bench_main(run_args(file / "sub", "--ecu", ecu)) == 2
    assert error_line(capsys, "tval-bench").endswith(
        f"--out {file / 'sub'}: {file} is not a folder"
    )
    assert file.read_text() == "keep me\n"
    if ecu == "internal":
        assert bench_main(run_args(tmp_path / "out", "--log", str(tmp_path))) == 2
        assert f"--log {tmp_path} is a folder, not a file" in error_line(capsys, "tval-bench")


def test_output_checks_name_the_option_and_the_path(tmp_path):
    file = tmp_path / "file"
    file.write_text("")
    check_output_dir(tmp_path / "new" / "deeper", "--out")  # created later: fine
    check_output_file(tmp_path / "new" / "x.json", "--json")
    with pytest.raises(ArgumentError, match=r"--out .*file is a file, not a folder"):
        check_output_dir(file, "--out")
    with pytest.raises(ArgumentError, match=r"--json .* is a folder, not a file"):
        check_output_file(tmp_path, "--json")
    with pytest.raises(ArgumentError, match=r"--json .*x.json: folder .*new does not exist"):
        check_output_file(tmp_path / "new" / "x.json", "--json", parents_created=False)
    with pytest.raises(ArgumentError, match=r"--log .*file/x.log: .*file is not a folder"):
        check_output_file(file / "x.log", "--log")


@pytest.mark.parametrize(
    ("record", "message"),
    [
        (b'{"a": "\xff"}', r"bus.log.ecu.json: not a readable ECU configuration record: 'utf-8'"),
        (DEEP_JSON.encode(), r"bus.log.ecu.json: not a readable .* maximum recursion depth"),
        ("many", r"bus.log.ecu.json: estimator.n_particles = " + TOO_MANY),
    ],
)
def test_bad_side_files_are_one_line(tmp_path, capsys, short_log, record, message):
    log = tmp_path / "bus.log"
    log.write_bytes(short_log.read_bytes())
    if record == "many":
        data = config_to_dict(default_config())
        data["estimator"]["n_particles"] = 2_000_000_000
        record = json.dumps(data).encode()
    (tmp_path / "bus.log.ecu.json").write_bytes(record)
    assert bench_main(["replay", str(log)]) == 2
    assert re.search(message, error_line(capsys, "tval-bench"))


def test_bad_replay_values_are_refused_before_the_replay(tmp_path, capsys, bad):
    file = bad["file"]
    assert bench_main(["replay", str(REFERENCE), "--out", str(file)]) == 2
    assert f"--out {file} is a file, not a folder" in error_line(capsys, "tval-bench")
    folder = bad["folder"]
    assert bench_main(["replay", str(REFERENCE), "--update-ref", str(folder)]) == 2
    assert f"--update-ref {folder} is a folder, not a file" in error_line(capsys, "tval-bench")
    assert bench_main(["replay", str(REFERENCE), "--particles", "2000000000"]) == 2
    assert re.search(r"--particles " + TOO_MANY, error_line(capsys, "tval-bench"))


def test_deeply_nested_summaries_and_specs_are_one_line(tmp_path, capsys, bad):
    run = bad["deep_run"]
    assert bench_main(["report", str(run), "--no-plots"]) == 2
    assert "summary.json is not readable JSON: nested too deeply" in error_line(
        capsys, "tval-bench"
    )
    assert bench_main(["compare", str(run), str(run)]) == 2
    assert "summary.json is not readable JSON: nested too deeply" in error_line(
        capsys, "tval-bench"
    )
    assert bench_main(["campaign", str(bad["deep"]), "--out", str(tmp_path / "c")]) == 2
    assert "deep.toml: not valid TOML: nested too deeply" in error_line(capsys, "tval-bench")
    spec = tmp_path / "spec.toml"
    spec.write_text('[campaign]\nname = "x"\nseeds = [1]\n[[scenario]]\nname = "short-dry"\n')
    assert bench_main(["campaign", str(spec), "--out", str(bad["file"])]) == 2
    assert f"--out {bad['file']} is a file, not a folder" in error_line(capsys, "tval-bench")
    out = tmp_path / "c"
    assert bench_main(["campaign", str(spec), "--out", str(out), "--workers", "1000000"]) == 2
    line = error_line(capsys, "tval-bench")
    assert re.search(r"--workers 1000000 must be in 1\.\.\d+ \(at most four per core", line)
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--duration", "inf"], r"--duration inf must be a finite number of seconds$"),
        (["--duration", "nan"], r"--duration nan must be a finite number of seconds$"),
        (["--duration", "1e300"], r"--duration 1e\+300 must be a finite number of seconds$"),
        (["--duration", "0.001"], r"--duration 0.001 must be at least one ECU period \(0.01 s\)"),
        (["--duration", "-1"], r"--duration -1.0 must be at least one ECU period"),
        (["--particles", "2000000000", "--duration", "0.1"], r"--particles " + TOO_MANY),
        (["timing", "--particles", "2000000000"], r"--particles " + TOO_MANY),
    ],
)
def test_bad_ecu_values_are_one_line(capsys, args, message):
    assert ecu_main(args) == 2
    assert re.search(message, error_line(capsys, "tval-ecu"))


def test_bad_ecu_files_and_outputs_are_one_line(capsys, bad):
    assert ecu_main(["params", "--vehicle", str(bad["folder"])]) == 2
    assert "vehicle file" in error_line(capsys, "tval-ecu")
    assert ecu_main(["params", "--vehicle", str(bad["utf8"])]) == 2
    assert "is not UTF-8 text" in error_line(capsys, "tval-ecu")
    folder = bad["folder"]
    assert ecu_main(["timing", "--particles", "100", "--json", str(folder)]) == 2
    assert f"--json {folder} is a folder, not a file" in error_line(capsys, "tval-ecu")


def test_an_unavailable_bus_is_one_line_naming_it(capsys):
    args = ["--interface", "no-such-interface", "--channel", "nowhere", "--duration", "0.1"]
    assert ecu_main([*args, "--particles", "100"]) == 3
    line = error_line(capsys, "tval-ecu")
    assert "interface='no-such-interface' channel='nowhere'" in line
    assert "running on" not in line


def test_a_closed_stdout_ends_quietly(monkeypatch, capsys):
    # tval-ecu params | head: the reader went away before the JSON was written.
    proc = subprocess.Popen(
        [sys.executable, "-m", "tval_ecu", "params"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == EXIT_BROKEN_PIPE, err
    assert err == ""
    # tval-bench shares the handling: in-process, where stdout has no descriptor.

    def broken(argv):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(bench_cli, "_main", broken)
    assert bench_main(["scenarios"]) == EXIT_BROKEN_PIPE
    assert capsys.readouterr().err == ""
