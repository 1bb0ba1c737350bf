"""Report helpers: the run comparison (`tval-bench compare`)."""

import json

from sim_bench.cli import main as bench_main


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
