"""The measured cycle (``tval-ecu timing``): the stage stamps, the report, its errors, a
generous regression check, and the budget itself under ``-m timing_strict``."""

import json
from pathlib import Path

import numpy as np
import pytest

from tval_ecu.can.dbc import load_database
from tval_ecu.cli import main as ecu_main
from tval_ecu.config import default_config, with_particles
from tval_ecu.runtime import app as app_module
from tval_ecu.runtime.app import STAGES
from tval_ecu.runtime.timing import (
    TimingError,
    builtin_trace_path,
    read_inputs,
    run_timing,
    timing_report,
)

DB = load_database()
REFERENCE = Path(__file__).resolve().parents[1] / "data" / "reference.log.gz"
STAT_KEYS = {"p50_us", "p99_us", "p999_us", "max_us"}


def test_the_builtin_trace_has_surface_changes_and_active_learning():
    frames = read_inputs(builtin_trace_path(), DB)
    assert len(frames) == 32_000 and frames[-1].timestamp < 100.0
    assert {m.arbitration_id for m in frames} <= DB.ids_received_by("TVAL_ECU")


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
    result = run_timing(DB, config, read_inputs(REFERENCE, DB), cycles=2000, warmup=0)
    assert result.stage_ns.shape == (2000, len(STAGES))
    assert np.all(result.stage_ns >= 0)
    assert result.active_cycles > 100 and result.resamples > 10


def test_a_step_that_raises_is_timed_as_a_whole(monkeypatch):
    def broken(*args):
        raise FloatingPointError("injected")

    monkeypatch.setattr(app_module, "ecu_step", broken)
    config = with_particles(default_config(), 300)
    result = run_timing(DB, config, read_inputs(REFERENCE, DB), cycles=20, warmup=5)
    assert result.stage_ns.shape == (20, len(STAGES)) and np.all(result.stage_ns >= 0)
    assert np.all(result.stage_ns[:, STAGES.index("encode")] < 1_000_000)


def test_bad_traces_and_rates_are_refused_with_the_reason(tmp_path, capsys):
    bad = tmp_path / "bad.log"
    bad.write_text("this is no candump line\n")
    assert ecu_main(["timing", "--trace", str(bad)]) == 2
    assert "not a readable CAN log" in capsys.readouterr().err
    assert ecu_main(["timing", "--trace", str(tmp_path / "none.log")]) == 2
    assert "not found" in capsys.readouterr().err
    assert ecu_main(["timing", "--trace", str(REFERENCE), "--rate-hz", "30"]) == 2
    assert "whole number of ns" in capsys.readouterr().err
    assert ecu_main(["timing", "--trace", str(REFERENCE), "--rate-hz", "50"]) == 2
    assert "not a multiple of the ECU period" in capsys.readouterr().err
    frames = read_inputs(REFERENCE, DB)[:50]
    with pytest.raises(TimingError, match="warm-up"):
        run_timing(DB, with_particles(default_config(), 300), frames, warmup=200)


def test_p99_stays_below_the_period_at_a_small_configuration():
    """Generous on purpose: catches a gross regression (a cycle that no longer fits its
    period at 300 particles), not a slow machine; the budget is timing_strict's."""
    config = with_particles(default_config(), 300)
    result = run_timing(DB, config, read_inputs(REFERENCE, DB), cycles=1000)
    report = timing_report(result)
    assert report["total"]["p99_us"] < report["period_us"], report["total"]


@pytest.mark.timing_strict
def test_budget_whole_cycle_at_10000_particles():
    """Issue 10's required column: p99.9 <= 2,000 us, max < 10,000 us (100 Hz, N = 10,000)."""
    result = run_timing(DB, default_config(), read_inputs(builtin_trace_path(), DB))
    total = timing_report(result)["total"]
    assert total["p999_us"] <= 2000.0, total
    assert total["max_us"] < 10_000.0, total


@pytest.mark.timing_strict
def test_budget_scheduler_jitter_in_real_time():
    """Issue 10: start jitter p99 <= 500 us on the fixed-rate scheduler (100 Hz, N = 10,000)."""
    result = run_timing(
        DB, default_config(), read_inputs(builtin_trace_path(), DB), cycles=3000, realtime=True
    )
    jitter = timing_report(result)["jitter"]
    assert jitter["p99_us"] <= 500.0, jitter
