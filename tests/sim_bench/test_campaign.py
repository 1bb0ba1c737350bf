"""Campaigns on Dask: the tables, failures, resuming, and a real scheduler and worker."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pytest

from sim_bench.campaign import (
    CYCLE_COLUMNS,
    RUN_COLUMNS,
    WALL_COLUMNS,
    CampaignError,
    load_spec,
    read_tables,
    run_campaign,
)
from sim_bench.cli import main as bench_main
from tests.helpers import REPO

PNG = b"\x89PNG\r\n\x1a\n"


def _spec(folder: Path, body: str, name: str = "spec.toml") -> Path:
    path = folder / name
    path.write_text(body)
    return path


SMALL = """
[campaign]
name = "small"
seeds = [1, 2]
particles = 1000
duration_s = 3.0
policies = ["regulated", "passive"]
[[scenario]]
name = "short-mixed"
"""


def _without_wall(table: pa.Table) -> pa.Table:
    return table.drop_columns([c for c in WALL_COLUMNS if c in table.column_names])


def test_four_runs_on_two_workers_give_the_tables_one_worker_gives(tmp_path):
    spec = load_spec(_spec(tmp_path, SMALL))
    two = run_campaign(spec, tmp_path / "two", workers=2)
    assert two.ran == 4 and not two.interrupted
    runs, cycles = read_tables(tmp_path / "two")
    assert runs.num_rows == 4 and runs.column_names == [c for c, _ in RUN_COLUMNS]
    assert cycles.column_names == [c for c, _ in CYCLE_COLUMNS]
    assert set(runs.column("status").to_pylist()) == {"ok"}
    assert runs.column("id").to_pylist() == sorted(runs.column("id").to_pylist())
    assert cycles.num_rows > 0  # the regulated runs learn on short-mixed's first road
    for name in ("d_error_by_surface_regulated.png", "calibration_regulated.png"):
        assert (tmp_path / "two" / name).read_bytes()[:8] == PNG
    md = (tmp_path / "two" / "campaign.md").read_text()
    assert "# Campaign: small" in md and "Calibration" in md
    assert "Mean power of regulated over the passive filter's run" in md
    # The report is rebuilt from the tables alone.
    (tmp_path / "two" / "campaign.md").unlink()
    assert bench_main(["campaign-report", str(tmp_path / "two")]) == 0
    assert (tmp_path / "two" / "campaign.md").read_text() == md
    assert bench_main(["campaign-report", str(tmp_path / "two"), "--no-plots"]) == 0
    assert "![" not in (tmp_path / "two" / "campaign.md").read_text()
    # pandas reads the tables (other tools do), and the CSV is the same table.
    frame = pd.read_parquet(tmp_path / "two" / "campaign.parquet")
    assert list(frame["seed"]) == runs.column("seed").to_pylist()
    assert len(pd.read_csv(tmp_path / "two" / "cycles.csv")) == cycles.num_rows
    for run_id in runs.column("id").to_pylist():
        folder = tmp_path / "two" / "runs" / run_id
        assert {"summary.json", "timeseries.npz", "bus.log", "report.md"} <= {
            p.name for p in folder.iterdir()
        }
    one = run_campaign(spec, tmp_path / "one", workers=1)
    assert one.ran == 4
    runs_1, cycles_1 = read_tables(tmp_path / "one")
    assert _without_wall(runs_1).equals(_without_wall(runs))
    assert cycles_1.equals(cycles)


def test_a_failing_run_is_a_row_with_its_error_and_the_others_complete(tmp_path):
    _spec(
        tmp_path,
        'name = "no-cycle"\n[cycle]\nfile = "missing.csv"\n[[surface]]\nt_s = 0.0\nname = "dry"\n',
        "bad.toml",
    )
    spec = load_spec(
        _spec(
            tmp_path,
            '[campaign]\nname = "f"\nseeds = [3]\nparticles = 1000\nduration_s = 2.0\n'
            '[[scenario]]\nname = "short-dry"\n[[scenario]]\nfile = "bad.toml"\n',
        )
    )
    result = run_campaign(spec, tmp_path / "out", workers=1)
    rows = {r["scenario"]: r for r in read_tables(tmp_path / "out")[0].to_pylist()}
    assert rows["short-dry"]["status"] == "ok" and rows["short-dry"]["error"] is None
    assert rows["no-cycle"]["status"] == "failed"
    assert "missing.csv" in rows["no-cycle"]["error"] and "not found" in rows["no-cycle"]["error"]
    assert result.ran == 2
    assert "missing.csv" in (tmp_path / "out" / "campaign.md").read_text()


def test_resume_runs_only_the_missing_runs_and_another_spec_is_refused(tmp_path):
    spec_path = _spec(tmp_path, SMALL.replace('["regulated", "passive"]', '["passive"]'))
    spec = load_spec(spec_path)
    out = tmp_path / "out"
    run_campaign(spec, out, workers=1)
    first = read_tables(out)
    # An interrupted campaign: one run's folder lacks its summary (written last).
    victim = spec.jobs[0].id
    (out / "runs" / victim / "summary.json").unlink()
    again = run_campaign(spec, out, workers=1, resume=True)
    assert (again.ran, again.skipped) == (1, 1)
    assert _without_wall(read_tables(out)[0]).equals(_without_wall(first[0]))
    # The same spec again: nothing to do (the default when the folder holds it).
    assert run_campaign(spec, out, workers=1).ran == 0
    other = load_spec(_spec(tmp_path, SMALL.replace("[1, 2]", "[7]"), "other.toml"))
    with pytest.raises(CampaignError, match="holds another campaign"):
        run_campaign(other, out, workers=1)
    with pytest.raises(CampaignError, match="holds no campaign"):
        run_campaign(spec, tmp_path / "empty", workers=1, resume=True)


def test_run_ids_are_stable_and_follow_the_configuration(tmp_path):
    a = load_spec(_spec(tmp_path, SMALL, "a.toml"))
    b = load_spec(_spec(tmp_path, SMALL, "b.toml"))
    assert [j.id for j in a.jobs] == [j.id for j in b.jobs]
    c = load_spec(_spec(tmp_path, SMALL.replace("particles = 1000", "particles = 999"), "c.toml"))
    assert not {j.id for j in a.jobs} & {j.id for j in c.jobs}
    d = load_spec(
        _spec(
            tmp_path, SMALL.replace("seeds = [1, 2]", "seeds = { first = 1, count = 2 }"), "d.toml"
        )
    )
    assert [j.id for j in d.jobs] == [j.id for j in a.jobs]
    # Each part of the configuration is in the id: seed, policy, scenario text.
    assert len({(j.seed, j.policy) for j in a.jobs}) == len({j.id for j in a.jobs}) == 4
    (tmp_path / "s.toml").write_text(
        (REPO / "sim_bench/data/scenarios/short-mixed.toml")
        .read_text()
        .replace("seed = 7", "seed = 8")
    )
    e = load_spec(
        _spec(tmp_path, SMALL.replace('name = "short-mixed"', 'file = "s.toml"'), "e.toml")
    )
    assert not {j.id for j in a.jobs} & {j.id for j in e.jobs}


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("[campaign]\nname = 'x'\nseeds = [1]\n", "no \\[\\[scenario\\]\\] entries"),
        ("[campaign]\nname = 'x'\nseeds = []\n[[scenario]]\nname = 'short-dry'\n", "seeds"),
        (
            "[campaign]\nname = 'x'\nseed = [1]\n[[scenario]]\nname = 'short-dry'\n",
            "unknown key campaign.'seed'",
        ),
        (
            "[campaign]\nname = 'x'\nseeds = [1]\npolicies = ['fast']\n"
            "[[scenario]]\nname = 'short-dry'\n",
            "policies",
        ),
        ("[campaign]\nname = 'x'\nseeds = [1]\n[[scenario]]\nname = 'nowhere'\n", "not a built-in"),
        ("[campaign]\nname = 'x'\nseeds = [1]\n[[scenario]]\nfile = 'nope.toml'\n", "not found"),
        (
            "[campaign]\nname = 'x'\nseeds = [1]\nparticles = 0\n"
            "[[scenario]]\nname = 'short-dry'\n",
            "particles",
        ),
        ("[campaign\n", "not valid TOML"),
        (
            "[campaign]\nname = 'x'\nseeds = [1]\nparticles = 5\n"
            "[[scenario]]\nname = 'short-dry'\n",
            "particles",
        ),
        ("[campaign]\nname = 'x'\nseeds = [1]\n[[scenario]]\nfile = 'typo.toml'\n", "bogus_key"),
        ("[campaign]\nname = 'x'\nseeds = [1, 1]\n[[scenario]]\nname = 'short-dry'\n", "twice"),
        (
            f"[campaign]\nname = 'x'\nseeds = [{2**63}]\n[[scenario]]\nname = 'short-dry'\n",
            r"integers in 0\.\.9223372036854775807",
        ),
        (
            "[campaign]\nname = 'x'\nseeds = { first = 0, count = 1000000000 }\n"
            "[[scenario]]\nname = 'short-dry'\n",
            r"campaign.seeds.count = 1000000000 is more than a campaign's 100000 runs",
        ),
        (
            "[campaign]\nname = 'x'\nseeds = { first = 0, count = 60000 }\n"
            "policies = ['regulated', 'passive']\n[[scenario]]\nname = 'short-dry'\n",
            r"1 scenarios x 60000 seeds x 2 policies = 120000 runs; .* at most 100000",
        ),
        (
            "[campaign]\nname = 'x'\nseeds = [1]\nduration_s = 0.01\n"
            "[[scenario]]\nname = 'short-dry'\n",
            r"campaign.duration_s = 0.01 must be a finite number of seconds in 0.1..3600",
        ),
        ("a = " + "[" * 5000 + "]" * 5000 + "\n", "not valid TOML: nested too deeply"),
        (
            "[campaign]\nname = 'x'\nseeds = [1]\n[[scenario]]\nname = 'short-dry'\n"
            "[[scenario]]\nname = 'short-dry'\n",
            "two ..scenario.. entries",
        ),
    ],
)
def test_bad_specs_are_refused_with_the_key(tmp_path, body, message):
    (tmp_path / "typo.toml").write_text(
        'name = "typo"\nbogus_key = 1\n[cycle]\nname = "EUDC"\n'
        '[[surface]]\nt_s = 0.0\nname = "dry"\n'
    )
    with pytest.raises(CampaignError, match=message):
        load_spec(_spec(tmp_path, body))
    assert bench_main(["campaign", str(tmp_path / "spec.toml"), "--out", str(tmp_path / "o")]) == 2


def _dask(*args: str, **kw) -> subprocess.Popen[bytes]:
    exe = Path(sys.executable).with_name("dask")
    return subprocess.Popen(
        [str(exe), *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, **kw
    )


def test_a_campaign_on_a_separately_started_dask_scheduler_and_worker(tmp_path):
    file = tmp_path / "scheduler.json"
    scheduler = _dask(
        "scheduler",
        "--host",
        "127.0.0.1",
        "--port",
        "0",
        "--no-dashboard",
        "--scheduler-file",
        str(file),
    )
    worker = None
    try:
        deadline = time.monotonic() + 120
        while not file.is_file() and time.monotonic() < deadline and scheduler.poll() is None:
            time.sleep(0.2)
        assert file.is_file(), scheduler.stderr.read().decode()[-2000:] if scheduler.stderr else ""
        address = json.loads(file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = _dask(
            "worker",
            "--scheduler-file",
            str(file),
            "--nthreads",
            "1",
            "--host",
            "127.0.0.1",
            "--no-dashboard",
        )
        spec = _spec(
            tmp_path,
            '[campaign]\nname = "remote"\nseeds = [1, 2]\nparticles = 1000\nduration_s = 2.0\n'
            '[[scenario]]\nname = "short-dry"\n',
        )
        out = tmp_path / "out"
        assert (
            bench_main(
                ["campaign", str(spec), "--out", str(out), "--scheduler", address, "--quiet"]
            )
            == 0
        )
        runs, _ = read_tables(out)
        assert runs.column("status").to_pylist() == ["ok", "ok"]
    finally:
        for proc in (worker, scheduler):
            if proc is not None:
                proc.terminate()
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()


def test_ctrl_c_keeps_the_finished_runs_and_writes_their_tables(tmp_path):
    spec = _spec(tmp_path, SMALL.replace("duration_s = 3.0", "duration_s = 10.0"))
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_bench.cli",
            "campaign",
            str(spec),
            "--out",
            str(out),
            "--workers",
            "1",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    assert proc.stderr is not None
    seen = b""
    try:
        # Off a terminal the campaign prints a line at the start and one as each run
        # ends: interrupt once the first run is reported (the line, not its folder, so
        # that the test does not race the progress printer).
        for line in iter(proc.stderr.readline, b""):
            seen += line
            if b"[1/4] " in line:
                break
        assert b"[1/4] " in seen, seen.decode()[-2000:]
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = seen + err
    assert proc.returncode == 130, err.decode()[-2000:]
    assert b"small: 4 runs to do (0 of 4 complete before)" in err
    runs, _ = read_tables(out)
    statuses = runs.column("status").to_pylist()
    assert statuses.count("ok") >= 1 and "not run" in statuses


def test_the_shipped_holdout_campaign_loads():
    spec = load_spec(REPO / "sim_bench/data/campaigns/holdout.toml")
    assert len(spec.jobs) == 32
    assert {j.scenario for j in spec.jobs} == {
        "eudc-mixed",
        "eudc-mixed-real",
        "holdout-eudc",
        "holdout-wltc",
    }


def test_the_shipped_belief_campaign_loads():
    spec = load_spec(REPO / "sim_bench/data/campaigns/belief.toml")
    assert len(spec.jobs) == 30
    assert {j.scenario for j in spec.jobs} == {
        "eudc-mixed",
        "eudc-mixed-real",
        "nedc-ice",
        "eudc-silent-change",
        "holdout-eudc",
        "holdout-wltc",
    }
    assert {j.particles for j in spec.jobs} == {2000}
    assert {j.seed for j in spec.jobs} == {1, 2, 3, 4, 5}


BELIEF_COLUMNS = {
    "coverage_68_cycle_end_pct": pa.float64(),
    "coverage_90_cycle_end_pct": pa.float64(),
    "coverage_95_cycle_end_pct": pa.float64(),
    "d_below_p05_pct": pa.float64(),
    "quantile_90_coverage_pct": pa.float64(),
    "prior_edge_pct": pa.float64(),
    "truth_outside_prior_pct": pa.float64(),
    "moving_time_s": pa.float64(),
    "silent_changes": pa.int64(),
    "silent_changes_missed": pa.int64(),
    "silent_change_delay_median_s": pa.float64(),
    "change_false_alarms": pa.int64(),
    "change_false_alarms_per_1000_s": pa.float64(),
    "visible_change_detections": pa.int64(),
}


def _belief_outcomes():
    """Three runs of one scenario from the hand-made series: two with a silent change
    missed (their median delay infinite), one with both found (1.35 s), no false alarm."""
    from sim_bench.campaign import RunJob
    from sim_bench.learning import learning_figures
    from sim_bench.scenario import load_scenario
    from tests.sim_bench.belief_series import series

    vehicle = load_scenario("short-dry").vehicle
    jobs, outcomes = [], {}
    for seed, detect_second in ((1, False), (2, False), (3, True)):
        ts = series(detect_second=detect_second)
        if seed == 3:
            ts["ecu_est_change_detected"][5400:5600] = 0.0  # drop the false alarm at 55 s
        job = RunJob(
            f"{seed:016x}", "belief-test", "", "b.toml", "/", seed, "regulated", 1000, None
        )
        summary = {"sim_s": 80.0, "wall_s": 1.0, "tval": learning_figures(ts, vehicle)}
        jobs.append(job)
        outcomes[job.id] = {"id": job.id, "status": "ok", "summary": summary}
    return jobs, outcomes


def test_the_belief_columns_carry_the_runs_figures():
    from sim_bench.campaign import run_row

    names = dict(RUN_COLUMNS)
    for column, kind in BELIEF_COLUMNS.items():
        assert names[column] == kind, column
    assert ("d_p05", pa.float64()) in CYCLE_COLUMNS and ("d_p95", pa.float64()) in CYCLE_COLUMNS
    jobs, outcomes = _belief_outcomes()
    row = run_row(jobs[0], outcomes[jobs[0].id])
    assert row["coverage_90_cycle_end_pct"] == pytest.approx(50.0)
    assert row["coverage_95_cycle_end_pct"] == pytest.approx(75.0)
    assert row["d_below_p05_pct"] == pytest.approx(10.0)
    assert row["quantile_90_coverage_pct"] == pytest.approx(80.0)
    assert row["prior_edge_pct"] == pytest.approx(10.0)
    assert row["truth_outside_prior_pct"] == pytest.approx(100 * 1000 / 7800)
    assert row["moving_time_s"] == pytest.approx(78.0)
    assert (row["silent_changes"], row["silent_changes_missed"]) == (2, 1)
    assert row["silent_change_delay_median_s"] is None  # infinite
    assert row["change_false_alarms"] == 2 and row["visible_change_detections"] == 1
    assert row["change_false_alarms_per_1000_s"] == pytest.approx(2000 / 78)
    third = run_row(jobs[2], outcomes[jobs[2].id])
    assert third["silent_change_delay_median_s"] == pytest.approx(1.35)
    assert third["change_false_alarms"] == 1
    # A run whose summary predates these figures has them null, not zero.
    old = {"id": "x", "status": "ok", "summary": {"tval": {"cycles": []}}}
    row = run_row(jobs[0], old)
    assert all(row[c] is None for c in BELIEF_COLUMNS)


def test_the_campaign_report_shows_the_belief_figures(tmp_path):
    from sim_bench.campaign import CampaignSpec, write_tables
    from sim_bench.campaign_report import write_campaign_report

    jobs, outcomes = _belief_outcomes()
    runs, cycles = write_tables(CampaignSpec("belief-test", "", tuple(jobs)), outcomes, tmp_path)
    assert [c for c, _ in RUN_COLUMNS] == runs.column_names
    assert cycles.column("d_p05").null_count < cycles.num_rows
    write_campaign_report(tmp_path, plots=False)
    md = (tmp_path / "campaign.md").read_text()
    lines = md.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("| scenario | runs"))
    header = [c.strip() for c in lines[head].strip("|").split("|")]
    row = dict(zip(header, [c.strip() for c in lines[head + 2].strip("|").split("|")], strict=True))
    # 4 full cycles per run, two of them within the 90 % interval.
    assert row["90 % coverage at cycle ends (%)"] == "50"
    assert row["D below p05, mean (%)"] == "10.0"
    # (2 + 2 + 1) false alarms in 3 x 78 s.
    assert row["false alarms per 1000 s"] == f"{5000 / 234:.2f}"
    # The runs' medians: infinite, infinite, 1.35 s: the median is infinite.
    assert row["median detection delay (s)"] == "missed"
    assert "Silent changes detected: 4 of 6 over 3 runs" in md
    assert "D below the published 5 % quantile 10.0 (10.0-10.0) %" in md
    assert "D inside its 68 / 90 / 95 % interval at the cycle ends: 25 / 50 / 75 %." in md
