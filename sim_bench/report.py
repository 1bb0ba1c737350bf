"""Files a bench run writes: ``timeseries.npz``, ``summary.json``, ``report.md`` and PNGs.

Other tools read these, so the names are a public interface. ``timeseries.npz`` holds at
least the 1-D arrays ``t_s``, ``speed_m_s``, ``speed_ref_m_s``, ``accel_m_s2``,
``accel_request_m_s2``, ``peak_mu`` (the true D under the car), ``mu_front``, ``mu_rear``
(true friction used, axle means), ``power_w`` (mechanical power at the wheels, without
regeneration) and ``power_regen_w`` (with it), plus per-wheel (n, 4) arrays in the order
FL, FR, RL, RR and the sensor samples. ``summary.json`` holds at least ``wall_s``,
``sim_s``, ``speed_error_max_kmh``, ``mean_power_kw`` and ``mean_power_regen_kw``.
``report.md`` lays the headline figures next to the paper's and links the figures of
:mod:`sim_bench.figures`. A run with ``--baselines`` keeps the other policies' runs in
``baselines/POLICY/``; ``tval-bench report DIR`` rebuilds the report and figures of a run
folder from these files alone.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from sim_bench.figures import write_figures
from sim_bench.replay import side_file
from sim_bench.report_md import render_report
from sim_bench.runner import RunResult
from tval_ecu.version import version_info


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON has no NaN or inf)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


#: Figures of a run that ``summary.json["comparison"]`` lays side by side.
COMPARISON_KEYS = (
    "mean_power_kw",
    "mean_power_regen_kw",
    "energy_kwh",
    "energy_regen_kwh",
    "speed_error_max_kmh",
    "speed_error_rms_kmh",
)


def headline(summary: dict[str, Any]) -> dict[str, Any]:
    """The figures of one run that the comparison shows."""
    out: dict[str, Any] = {k: summary.get(k) for k in COMPARISON_KEYS}
    tval = summary.get("tval")
    if tval is not None:
        out["active_time_s"] = tval["active_time_s"]
        out["cycle_count"] = tval["cycle_count"]
        out["d_error_end_abs_max_pct_by_surface"] = tval["d_error_end_abs_max_pct_by_surface"]
        out["identified_after_full_median_s"] = tval["identified_after_full_median_s"]
        out["fmax_rear_std_reduction_min_pct"] = tval["fmax_rear_std_reduction_min_pct"]
        out["accel_error_active_m_s2"] = tval["accel_error_active_m_s2"]
        out["stability_inhibition_count"] = len(tval["stability_inhibitions"])
        out["d_error_after_change_abs_max_pct_by_surface"] = tval.get(
            "d_error_after_change_abs_max_pct_by_surface"
        )
    return out


class SummaryError(ValueError):
    """A run folder whose summary.json is missing or is not a run's summary."""


def read_summary(run_dir: Path) -> dict[str, Any]:
    """The summary.json of a run folder (clear errors for a missing or corrupt file)."""
    path = run_dir / "summary.json"
    try:
        data = json.loads(path.read_text("utf-8"))
    except FileNotFoundError as exc:
        raise SummaryError(f"{path} not found: is {run_dir} a tval-bench run folder?") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SummaryError(f"{path} is not readable JSON: {exc}") from exc
    except RecursionError as exc:
        raise SummaryError(f"{path} is not readable JSON: nested too deeply") from exc
    if not isinstance(data, dict) or "scenario" not in data or "mean_power_kw" not in data:
        raise SummaryError(f"{path} is not the summary of a tval-bench run")
    return data


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"
    if isinstance(value, dict):
        return ", ".join(f"{k} {_cell(v)}" for k, v in value.items()) or "-"
    return str(value)


def compare_table(summaries: list[dict[str, Any]], names: list[str]) -> str:
    """The headline figures of several runs as a plain-text table, one column per run."""
    rows = [("scenario", [s.get("scenario") for s in summaries])]
    rows += [("seed", [s.get("seed") for s in summaries])]
    rows += [("tval_policy", [s.get("tval_policy") for s in summaries])]
    heads = [headline(s) for s in summaries]
    for key in heads[0]:
        rows.append((key, [h.get(key) for h in heads]))
    width = max(len(k) for k, _ in rows)
    cells = [[_cell(v) for v in values] for _, values in rows]
    col = [max(len(names[i]), *(len(c[i]) for c in cells)) for i in range(len(names))]
    lines = [" " * width + "  " + "  ".join(n.ljust(col[i]) for i, n in enumerate(names))]
    for (key, _), row in zip(rows, cells, strict=True):
        lines.append(
            key.ljust(width) + "  " + "  ".join(c.ljust(col[i]) for i, c in enumerate(row))
        )
    return "\n".join(line.rstrip() for line in lines)


def comparison(main: dict[str, Any], baselines: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Headline figures of the main run and its baselines, keyed by TVAL policy.

    ``main`` and ``baselines`` are run summaries. With a passive (driver-only) run among
    them, the ratios of mean power against it are added (``power_ratio_vs_passive``, and
    ``regen_power_ratio_vs_passive_no_regen``: with regeneration against the driver-only
    run without it, the paper's 1.93 vs 6.84); with an always-on run, the reduction of
    mean power against it (``power_reduction_vs_always_on_pct``, the paper's 96 %).
    """
    runs = {main["tval_policy"]: main}
    runs.update(baselines)
    out = {name: headline(summary) for name, summary in runs.items()}
    passive = runs.get("passive")
    if passive is not None and passive["mean_power_kw"] > 0:
        for name, summary in runs.items():
            out[name]["power_ratio_vs_passive"] = (
                summary["mean_power_kw"] / passive["mean_power_kw"]
            )
            out[name]["regen_power_ratio_vs_passive_no_regen"] = (
                summary["mean_power_regen_kw"] / passive["mean_power_kw"]
            )
    always = runs.get("always_on")
    if always is not None and always["mean_power_kw"] > 0:
        for name, summary in runs.items():
            out[name]["power_reduction_vs_always_on_pct"] = 100.0 * (
                1.0 - summary["mean_power_kw"] / always["mean_power_kw"]
            )
    return out


def write_run(result: RunResult, out_dir: Path) -> list[Path]:
    """Write a run's ``timeseries.npz`` and ``summary.json`` into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [out_dir / "timeseries.npz", out_dir / "summary.json"]
    np.savez_compressed(written[0], **result.timeseries)  # type: ignore[arg-type]
    write_summary(written[1], result.summary)
    return written


def write_summary(path: Path, summary: dict[str, Any]) -> None:
    """Write a ``summary.json`` with the running code's version under ``tval_version``.

    The version is :func:`tval_ecu.version.version_info`'s; NaN and inf become null.
    """
    record = {**summary, "tval_version": version_info()}
    path.write_text(
        json.dumps(json_safe(record), indent=2, sort_keys=True, allow_nan=False) + "\n", "utf-8"
    )


def read_timeseries(run_dir: Path) -> dict[str, npt.NDArray[Any]]:
    """The ``timeseries.npz`` of a run folder (clear errors for a missing or corrupt file)."""
    path = run_dir / "timeseries.npz"
    try:
        # allow_pickle=False: nothing in a run folder is evaluated as code.
        with np.load(path, allow_pickle=False) as data:
            ts = {k: data[k] for k in data.files}
    except FileNotFoundError as exc:
        raise SummaryError(f"{path} not found: is {run_dir} a tval-bench run folder?") from exc
    except (OSError, ValueError, EOFError) as exc:
        raise SummaryError(f"{path} is not a readable time-series file: {exc}") from exc
    missing = [k for k in ("t_s", "speed_m_s", "surface_index", "power_w") if k not in ts]
    if missing:
        raise SummaryError(f"{path} lacks {', '.join(missing)}: not a tval-bench time series")
    return ts


def baseline_dirs(run_dir: Path) -> dict[str, Path]:
    """The baseline runs of a run folder (``baselines/POLICY/`` with a summary)."""
    root = run_dir / "baselines"
    if not root.is_dir():
        return {}
    return {p.name: p for p in sorted(root.iterdir()) if (p / "summary.json").is_file()}


def write_report(
    run_dir: Path,
    ts: dict[str, npt.NDArray[Any]],
    summary: dict[str, Any],
    baselines: dict[str, tuple[dict[str, npt.NDArray[Any]], dict[str, Any]]] | None = None,
    plots: bool = True,
) -> list[Path]:
    """Write the figures and ``report.md`` of a run into ``run_dir``; return their paths.

    ``baselines`` holds the time series and summary of the other policies' runs, keyed by
    policy; their power and energy go into the power and energy figures, their headline
    figures into the comparison (``summary["comparison"]`` when the run has one).
    """
    baselines = baselines or {}
    paths: list[Path] = []
    if plots:
        paths = write_figures(
            ts, run_dir, summary.get("tval_policy"), {k: v[0] for k, v in baselines.items()}
        )
    table = summary.get("comparison")
    if baselines and summary.get("tval_policy") is not None:
        # The same figures as summary["comparison"] of a fresh run, from the baselines'
        # own summaries (a rebuilt report of an older run gets the newer keys too).
        table = comparison(summary, {k: v[1] for k, v in baselines.items()})
    side = run_side_file(run_dir, summary)
    config = None if side is None else side.read_text("utf-8")
    name = "bus.log.ecu.json" if side is None else side.name
    md = run_dir / "report.md"
    md.write_text(render_report(summary, table, [p.name for p in paths], config, name), "utf-8")
    return [*paths, md]


def run_side_file(run_dir: Path, summary: dict[str, Any]) -> Path | None:
    """The ECU configuration record (``LOG.ecu.json``) of a run's bus log, if there is one.

    The log is the one the summary names (``bus.log``, any name ``--log`` gave): its side
    file is looked for in the run folder, then beside the log's recorded path; a summary
    without a log falls back on ``bus.log.ecu.json`` in the run folder.
    """
    bus = summary.get("bus")
    log = bus.get("log") if isinstance(bus, dict) else None
    candidates: list[Path] = []
    if isinstance(log, str) and log:
        recorded = Path(log)
        candidates += [run_dir / side_file(recorded).name, side_file(recorded)]
    candidates.append(run_dir / "bus.log.ecu.json")
    return next((path for path in candidates if path.is_file()), None)


def report_from_dir(run_dir: Path, plots: bool = True) -> list[Path]:
    """Rebuild the report and figures of an existing run folder (``tval-bench report``)."""
    summary = read_summary(run_dir)
    ts = read_timeseries(run_dir)
    baselines = {
        name: (read_timeseries(path), read_summary(path))
        for name, path in baseline_dirs(run_dir).items()
    }
    return write_report(run_dir, ts, summary, baselines, plots)
