"""The report of a run (`report.md`, the figures, `tval-bench report`) and the run
comparison (`tval-bench compare`)."""

import json
import re

import matplotlib.image

from sim_bench.cli import main as bench_main
from sim_bench.figures import BENCH_FIGURES, ECU_FIGURES
from sim_bench.report_md import fmt


def summary(power, d_errors=None):
    s = {
        "scenario": "eudc-mixed",
        "seed": 1,
        "tval_policy": "regulated",
        "mean_power_kw": power,
        "mean_power_regen_kw": power / 2,
        "energy_kwh": 1.0,
        "energy_regen_kwh": 0.5,
        "speed_error_max_kmh": 0.31,
        "speed_error_rms_kmh": 0.1,
    }
    if d_errors is not None:
        s["tval"] = {
            "active_time_s": 25.0,
            "cycle_count": 10,
            "d_error_end_abs_max_pct_by_surface": d_errors,
            "identified_after_full_median_s": 0.01,
            "fmax_rear_std_reduction_min_pct": 89.8,
            "accel_error_active_m_s2": {"rms": 0.1, "peak": 1.5},
            "stability_inhibitions": [{}, {}],
        }
    return s


def write(folder, data):
    folder.mkdir()
    (folder / "summary.json").write_text(json.dumps(data))
    return str(folder)


def test_compare_prints_both_runs_side_by_side(tmp_path, capsys):
    a = write(tmp_path / "a", summary(13.27, {"dry": 3.6, "wet": 3.9}))
    b = write(tmp_path / "b", summary(9.93))
    assert bench_main(["compare", a, b]) == 0
    out = capsys.readouterr().out.splitlines()
    assert a in out[0] and b in out[0]
    power = next(line for line in out if line.startswith("mean_power_kw"))
    assert power.split()[1:] == ["13.3", "9.93"]
    d = next(line for line in out if line.startswith("d_error_end_abs_max_pct_by_surface"))
    assert "dry 3.6, wet 3.9" in d and d.rstrip().endswith("-")  # the passive run has none
    inhibitions = next(line for line in out if line.startswith("stability_inhibition_count"))
    assert inhibitions.split()[1:] == ["2", "-"]


def test_compare_refuses_missing_and_foreign_summaries(tmp_path, capsys):
    good = write(tmp_path / "good", summary(1.0))
    assert bench_main(["compare", good, str(tmp_path / "none")]) == 2
    assert "summary.json not found" in capsys.readouterr().err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "summary.json").write_text("{not json")
    assert bench_main(["compare", good, str(bad)]) == 2
    assert "not readable JSON" in capsys.readouterr().err
    other = write(tmp_path / "other", {"name": "x"})
    assert bench_main(["compare", good, other]) == 2
    assert "not the summary of a tval-bench run" in capsys.readouterr().err


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def table_rows(markdown, heading):
    """The body rows of the first table under ``## heading``, as lists of cells."""
    lines = markdown.splitlines()
    start = lines.index(f"## {heading}")
    rows = []
    for line in lines[start + 1 :]:
        if line.startswith("## "):
            break
        if line.startswith("| ") and not line.startswith("| ---"):
            rows.append([c.strip() for c in line.strip("|").split(" | ")])
    return rows[1:]  # without the header


def test_report_of_a_short_run_with_baselines_matches_its_summary(tmp_path):
    out = tmp_path / "run"
    args = ["run", "--scenario", "short-mixed", "--duration", "4", "--particles", "1000"]
    assert bench_main([*args, "--baselines", "--out", str(out), "--quiet"]) == 0
    for name in (*BENCH_FIGURES, *ECU_FIGURES):
        data = (out / f"{name}.png").read_bytes()
        assert data.startswith(PNG_SIGNATURE), name
        width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        assert width >= 800 and height >= 300, name
        image = matplotlib.image.imread(out / f"{name}.png")  # decodes: a valid PNG
        assert image.shape[:2] == (height, width)
    for policy in ("passive", "always_on"):
        assert (out / "baselines" / policy / "report.md").is_file()
    summary = json.loads((out / "summary.json").read_text())
    table = summary["comparison"]
    tval = summary["tval"]
    report = (out / "report.md").read_text()

    headline = {row[0]: row[2] for row in table_rows(report, "Headline figures against the paper")}
    for surface, err in tval["d_error_end_abs_max_pct_by_surface"].items():
        assert headline[f"D error at a learning cycle's end, {surface}, max (%)"] == fmt(err)
    key = "w1 = 1 to D within 5 %, median over cycles (s)"
    assert headline[key] == fmt(tval["identified_after_full_median_s"])
    key = "std of the maximum rear force: reduction, smallest over cycles (%)"
    assert headline[key] == fmt(tval["fmax_rear_std_reduction_min_pct"])
    acc = tval["accel_error_active_m_s2"]
    key = "acceleration error while TVAL acts, peak / RMS (m/s^2)"
    assert headline[key] == f"{fmt(acc['peak'])} / {fmt(acc['rms'])}"
    assert headline["stability inhibitions (spans)"] == str(len(tval["stability_inhibitions"]))

    power = {row[0]: row[2] for row in table_rows(report, "Mean power (paper Table power)")}
    assert power["TVAL"] == fmt(table["regulated"]["mean_power_kw"])
    assert power["TV (torque vectoring always on)"] == fmt(table["always_on"]["mean_power_kw"])
    assert power["driver only"] == fmt(table["passive"]["mean_power_kw"])
    assert power["driver with regenerative braking"] == fmt(table["passive"]["mean_power_regen_kw"])
    key = "reduction of mean power against TV always on (%)"
    assert power[key] == fmt(table["regulated"]["power_reduction_vs_always_on_pct"])

    three = {
        row[0]: row[1:]
        for row in table_rows(
            report, "TVAL against the passive filter and torque vectoring always on"
        )
    }
    policies = ("regulated", "passive", "always_on")
    assert three["mean power (kW)"] == [fmt(table[p]["mean_power_kw"]) for p in policies]
    assert three["energy (kWh)"] == [fmt(table[p]["energy_kwh"], 3) for p in policies]
    for surface in tval["d_error_after_change_abs_max_pct_by_surface"]:
        row = three[f"D error 2.5 s after a change to {surface}, max (%)"]
        expected = [
            fmt(table[p]["d_error_after_change_abs_max_pct_by_surface"].get(surface))
            for p in policies
        ]
        assert row == expected

    cycles = table_rows(report, "Learning cycles")
    assert len(cycles) == len(tval["cycles"]) >= 1
    for row, cycle in zip(cycles, tval["cycles"], strict=True):
        assert row[0] == fmt(cycle["t_start_s"]) and row[3] == cycle["surface"]
        assert row[6] == fmt(cycle["d_error_end_pct"])
    assert f"seed {summary['seed']}" in report and '"n_particles": 1000' in report

    # `tval-bench report DIR` rebuilds the same report from the files alone.
    first = report
    (out / "report.md").unlink()
    assert bench_main(["report", str(out), "--no-plots"]) == 0
    assert (out / "report.md").read_text() == first.replace(
        first[first.index("## Figures") : first.index("## Configuration")], ""
    )


def test_report_refuses_a_folder_without_a_run(tmp_path, capsys):
    assert bench_main(["report", str(tmp_path)]) == 2
    assert "summary.json not found" in capsys.readouterr().err
    write(tmp_path / "run", summary(1.0))
    (tmp_path / "run" / "timeseries.npz").write_bytes(b"not an npz")
    assert bench_main(["report", str(tmp_path / "run")]) == 2
    assert "not a readable time-series file" in capsys.readouterr().err


def _on_a_terminal(args):
    """Run tval-bench in a pseudo-terminal (160 columns); return what it printed."""
    import fcntl
    import os
    import pty
    import struct
    import subprocess
    import sys
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 160, 0, 0))
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bench.cli", *args], stdout=slave, stderr=slave
    )
    os.close(slave)
    out = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        out += chunk
    os.close(master)
    assert proc.wait(timeout=120) == 0
    return out.decode(errors="replace").replace("\r", "\n")


def test_progress_bar_shows_simulated_time_and_the_ecu_mode_unless_quiet(tmp_path):
    # Long enough (about 1.7 s here; 3 s of drive took 0.5 s, and then the bar was
    # sometimes never redrawn) for tqdm's 0.5 s refresh to draw the bar at least once.
    args = ["run", "--scenario", "short-mixed", "--duration", "10", "--particles", "5000"]
    args += ["--out", str(tmp_path / "o"), "--no-plots"]
    shown = _on_a_terminal(args)
    bars = [line for line in shown.splitlines() if "tick/s" in line]
    assert any(re.search(r"/1000 .*, t=\d+\.\d s, ECU [A-Z_]+", bar) for bar in bars), bars
    assert "tick/s" not in _on_a_terminal([*args, "--quiet"])


def test_report_shows_the_belief_section_from_the_summary():
    from sim_bench.learning import learning_figures
    from sim_bench.report_md import render_report
    from sim_bench.scenario import load_scenario
    from tests.sim_bench.belief_series import series

    base = summary(1.0) | {"sim_s": 80.0, "wall_s": 1.0}
    tval = learning_figures(series(), load_scenario("short-dry").vehicle)
    report = render_report(base | {"tval": tval}, None, [], None)
    heading = "Belief: calibration, bounds and change detection"
    rows = table_rows(report, heading)
    split = next(i for i, r in enumerate(rows) if r[0] == "change (s)")
    figures = {r[0]: (r[1], r[2]) for r in rows[:split]}
    cover = tval["d_interval_coverage_cycle_end_pct"]
    key = "D within its 68 / 90 / 95 % interval at the ends of the cycles reaching w1 = 1 (%)"
    assert figures[key] == ("68 / 90 / 95", "25.0 / 50.0 / 75.0 (4 cycles)")
    assert cover == {"68": 25.0, "90": 50.0, "95": 75.0}
    key = "D below its published 5 % quantile, share of the time above 5 m/s (%)"
    assert figures[key][1] == fmt(tval["d_below_p05_pct"], 1) == "10.0"
    key = "D within its published 5 % to 95 % quantiles, share of that time (%)"
    assert figures[key][1] == "80.0"
    assert figures["belief flagged at the prior box's edge, share of that time (%)"][1] == "10.0"
    assert figures["silent road changes: detected / all"][1] == "1 / 2"
    # One of the two silent changes missed: the median is infinite.
    key = "detection delay after a silent change, median, missed ones infinite (s)"
    assert figures[key] == ("at most 2", "missed")
    assert figures["false alarms (detections not attributed to a road change)"][1] == "2"
    assert figures["false alarms per 1,000 s above 5 m/s"] == ("at most 1", "25.64")
    assert figures["detections attributed to sensor-visible / minor road changes"][1] == "1 / 1"
    changes = rows[split + 1 :]
    assert [r[0] for r in changes] == ["10.00", "20.00", "30.00", "40.00", "60.00"]
    assert changes[0][1] == "dry -> gravel" and changes[0][5] == "silent"
    assert changes[0][7] == "1.20" and changes[2][7] == "missed"
    assert changes[4][7] == "-"  # a visible change with no detection is not "missed"

    # All detected: the median is a number.
    tval = learning_figures(series(detect_second=True), load_scenario("short-dry").vehicle)
    report = render_report(base | {"tval": tval}, None, [], None)
    medians = {r[0]: r[2] for r in table_rows(report, heading)}
    key = "detection delay after a silent change, median, missed ones infinite (s)"
    assert medians[key] == "1.35"
