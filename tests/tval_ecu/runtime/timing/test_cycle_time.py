"""The measured cycle (``tval-ecu timing``): the stage stamps, the report, its errors, a
generous regression check, and the budget itself under ``-m timing_strict``."""

import gzip
import json

import numpy as np
import pytest

from tests.helpers import REFERENCE_TRACE
from tval_ecu.can.dbc import load_database
from tval_ecu.can.trace import read_trace
from tval_ecu.cli import main as ecu_main
from tval_ecu.config import default_config, with_particles
from tval_ecu.runtime import app as app_module
from tval_ecu.runtime.app import STAGES
from tval_ecu.runtime.timing import (
    OFF_CPU_NS,
    TimingError,
    TimingResult,
    builtin_trace_path,
    run_timing,
    timing_report,
)

DB = load_database()
REFERENCE = REFERENCE_TRACE
STAT_KEYS = {"p50_us", "p99_us", "p999_us", "max_us"}


def test_the_builtin_trace_has_surface_changes_and_active_learning():
    frames = read_trace(builtin_trace_path(), DB).frames
    assert len(frames) == 32_000 and frames.t_ns[-1] < 100e9
    assert set(frames.can_id.tolist()) <= DB.ids_received_by("TVAL_ECU")


def test_stages_add_up_to_the_cycle_and_the_json_has_the_issues_keys(tmp_path, capsys):
    out = tmp_path / "t.json"
    args = ["timing", "--trace", str(REFERENCE), "--particles", "300", "--cycles", "400"]
    assert ecu_main([*args, "--warmup", "50", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["period_us"] == 10_000 and report["particles"] == 300
    assert report["cycles"] == 400 and report["rss_mb"] > 10
    assert set(report["stages"]) == set(STAGES)
    assert set(report["total"]) >= STAT_KEYS
    for stats in report["stages"].values():
        assert set(stats) >= STAT_KEYS and 0 <= stats["p50_us"] <= stats["max_us"]
    assert report["total"]["max_us"] >= max(s["max_us"] for s in report["stages"].values())
    printed = capsys.readouterr().out
    assert "estimator" in printed and "controller" in printed and "peak RSS" in printed


def test_the_sample_holds_active_learning_and_resampling():
    config = with_particles(default_config(), 300)
    result = run_timing(DB, config, read_trace(REFERENCE, DB), cycles=2000, warmup=0)
    assert result.stage_ns.shape == (2000, len(STAGES))
    assert np.all(result.stage_ns >= 0)
    assert result.active_cycles > 100 and result.resamples > 10


def test_a_step_that_raises_is_timed_as_a_whole(monkeypatch):
    def broken(*args):
        raise FloatingPointError("injected")

    monkeypatch.setattr(app_module, "ecu_step", broken)
    config = with_particles(default_config(), 300)
    result = run_timing(DB, config, read_trace(REFERENCE, DB), cycles=20, warmup=5)
    assert result.stage_ns.shape == (20, len(STAGES)) and np.all(result.stage_ns >= 0)
    assert np.all(result.stage_ns[:, STAGES.index("encode")] < 1_000_000)


def _result(stage_us, cpu_us, call_us):
    stage = np.zeros((len(stage_us), len(STAGES)), dtype=np.int64)
    stage[:, :2] = np.array(stage_us, dtype=np.int64) * 1000  # drain, decode_monitor
    return TimingResult(
        period_ns=10_000_000, particles=300, stage_ns=stage, lateness_ns=None, rss_mb=50.0,
        overruns=0, active_cycles=0, resamples=0,
        cpu_ns=np.array(cpu_us, dtype=np.int64) * 1000,
        call_wall_ns=np.array(call_us, dtype=np.int64) * 1000,
    )  # fmt: skip


def test_repeated_runs_pool_their_cycles_and_keep_each_cycles_shortest_run():
    # Three cycles of two stages (the others zero).
    # Run a totals 100, 500, 300 us; run b 400, 200, 300 us.
    a = _result([[60, 40], [450, 50], [200, 100]], [100, 500, 150], [101, 502, 300])
    b = _result([[300, 100], [150, 50], [250, 50]], [400, 200, 300], [400, 200, 300])
    report = timing_report([a, b])
    assert report["cycles"] == 3 and report["repeat"] == 2
    assert report["total"]["max_us"] == 500.0 and report["stages"]["drain"]["max_us"] == 450.0
    assert [r["max_us"] for r in report["runs"]] == [500.0, 400.0]
    assert report["min_over_runs"]["max_us"] == 300.0  # min(100, 400), min(500, 200), 300
    assert report["min_over_runs"]["p50_us"] == 200.0
    # Off the CPU: wall minus CPU time of the cycle's call, never negative.
    assert report["off_cpu"]["max_us"] == 150.0 and report["cpu"]["max_us"] == 500.0
    assert report["off_cpu_cycles"] == 1 and OFF_CPU_NS == 100_000
    single = timing_report(a)
    assert single["repeat"] == 1 and "min_over_runs" not in single
    with pytest.raises(TimingError, match="different numbers of cycles"):
        timing_report([a, _result([[1, 1]], [2], [2])])
    with pytest.raises(TimingError, match="no timing run"):
        timing_report([])


def test_a_repeated_run_reports_each_run_and_the_cycles_cpu_time(tmp_path, capsys):
    out = tmp_path / "t.json"
    args = ["timing", "--trace", str(REFERENCE), "--particles", "300", "--cycles", "100"]
    assert ecu_main([*args, "--warmup", "20", "--repeat", "2", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["cycles"] == 100 and report["repeat"] == 2 and len(report["runs"]) == 2
    assert report["min_over_runs"]["max_us"] <= min(r["max_us"] for r in report["runs"])
    assert report["cpu"]["p50_us"] > 0 and report["off_cpu"]["p50_us"] >= 0
    assert "min over runs" in capsys.readouterr().out
    assert ecu_main([*args, "--repeat", "0"]) == 2
    assert "--repeat 0 must be >= 1" in capsys.readouterr().err


def test_bad_traces_and_rates_are_refused_with_the_reason(tmp_path, capsys):
    bad = tmp_path / "bad.log"
    bad.write_text("this is no candump line\n")
    assert ecu_main(["timing", "--trace", str(bad)]) == 2
    assert "line 1 is not a candump frame" in capsys.readouterr().err
    assert ecu_main(["timing", "--trace", str(tmp_path / "none.log")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert ecu_main(["timing", "--trace", str(REFERENCE), "--rate-hz", "30"]) == 2
    assert "whole number of ns" in capsys.readouterr().err
    assert ecu_main(["timing", "--trace", str(REFERENCE), "--rate-hz", "50"]) == 2
    assert "not a multiple of the ECU period" in capsys.readouterr().err
    short = tmp_path / "short.log"
    short.write_text(
        "".join(gzip.decompress(REFERENCE.read_bytes()).decode().splitlines(True)[:200])
    )
    with pytest.raises(TimingError, match="warm-up"):
        run_timing(DB, with_particles(default_config(), 300), read_trace(short, DB), warmup=200)


@pytest.mark.timing_strict
def test_p99_stays_below_the_period_at_a_small_configuration():
    """Generous on purpose: catches a gross regression (a cycle that no longer fits its
    period at 300 particles), on the cycle thread's CPU time and on the wall clock (a
    machine busy with other work preempts cycles); a speed figure, so not in the default
    run (``tval-ecu timing`` prints both)."""
    config = with_particles(default_config(), 300)
    result = run_timing(DB, config, read_trace(REFERENCE, DB), cycles=1000)
    report = timing_report(result)
    assert report["cpu"]["p99_us"] < report["period_us"], report["cpu"]
    assert report["total"]["p99_us"] < report["period_us"], report["total"]


@pytest.mark.timing_strict
def test_budget_whole_cycle_at_10000_particles():
    """Issue 10's required column: p99.9 <= 2,000 us, max < 10,000 us (100 Hz, N = 10,000)."""
    result = run_timing(DB, default_config(), read_trace(builtin_trace_path(), DB))
    report = timing_report(result)
    total = report["total"]
    # On failure, also what the thread spent on and off the CPU: a long cycle counted as
    # CPU time is the code's or a stalled virtual CPU's, one off the CPU was preempted.
    seen = {key: report[key] for key in ("total", "cpu", "off_cpu", "off_cpu_cycles")}
    assert total["p999_us"] <= 2000.0, seen
    assert total["max_us"] < 10_000.0, seen


@pytest.mark.timing_strict
def test_budget_scheduler_jitter_in_real_time():
    """Issue 10: start jitter p99 <= 500 us on the fixed-rate scheduler (100 Hz, N = 10,000)."""
    result = run_timing(
        DB, default_config(), read_trace(builtin_trace_path(), DB), cycles=3000, realtime=True
    )
    jitter = timing_report(result)["jitter"]
    assert jitter["p99_us"] <= 500.0, jitter
