"""Files a bench run writes: ``timeseries.npz``, ``summary.json`` and PNG plots.

Other tools read these, so the names are a public interface. ``timeseries.npz`` holds at
least the 1-D arrays ``t_s``, ``speed_m_s``, ``speed_ref_m_s``, ``accel_m_s2``,
``accel_request_m_s2``, ``peak_mu`` (the true D under the car), ``mu_front``, ``mu_rear``
(true friction used, axle means), ``power_w`` (mechanical power at the wheels, without
regeneration) and ``power_regen_w`` (with it), plus per-wheel (n, 4) arrays in the order
FL, FR, RL, RR and the sensor samples. ``summary.json`` holds at least ``wall_s``,
``sim_s``, ``speed_error_max_kmh``, ``mean_power_kw`` and ``mean_power_regen_kw``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from sim_bench.cycles import KMH_PER_M_S
from sim_bench.runner import RunResult

PLOTS = ("speed", "acceleration", "slip", "tyre_forces", "surface", "power")
#: Written too when an ECU was in the loop (its published estimates against the truth).
ECU_PLOTS = ("estimate",)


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


def comparison(main: RunResult, baselines: dict[str, RunResult]) -> dict[str, Any]:
    """Headline figures of the main run and its baselines, keyed by TVAL policy.

    With a passive (driver-only) run among them, the ratios of mean power against it are
    added (``power_ratio_vs_passive``, and ``regen_power_ratio_vs_passive_no_regen``:
    with regeneration against the driver-only run without it, the paper's 1.93 vs 6.84).
    """
    runs = {main.summary["tval_policy"]: main.summary}
    runs.update({name: r.summary for name, r in baselines.items()})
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
    return out


def write_run(result: RunResult, out_dir: Path, plots: bool = True) -> list[Path]:
    """Write a run's files into ``out_dir`` (created if needed); return their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [out_dir / "timeseries.npz", out_dir / "summary.json"]
    np.savez_compressed(written[0], **result.timeseries)  # type: ignore[arg-type]
    written[1].write_text(
        json.dumps(json_safe(result.summary), indent=2, sort_keys=True, allow_nan=False) + "\n",
        "utf-8",
    )
    if plots:
        written += write_plots(result.timeseries, out_dir)
    return written


def write_plots(ts: dict[str, npt.NDArray[Any]], out_dir: Path) -> list[Path]:
    """PNG plots: speed vs reference, acceleration, slips, tyre forces, surface, power."""
    # Imported here: matplotlib takes a quarter of a second to import (seconds under
    # emulation) and only plotting needs it.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = ts["t_s"]
    paths: list[Path] = []

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        path = out_dir / f"{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax[0].plot(t, ts["speed_ref_m_s"] * KMH_PER_M_S, "k--", lw=1, label="reference")
    ax[0].plot(t, ts["speed_m_s"] * KMH_PER_M_S, lw=1, label="vehicle")
    ax[0].set_ylabel("speed (km/h)")
    ax[0].legend()
    ax[1].plot(t, (ts["speed_m_s"] - ts["speed_ref_m_s"]) * KMH_PER_M_S, lw=0.8)
    ax[1].axhline(2.0, color="r", lw=0.8, ls=":")
    ax[1].axhline(-2.0, color="r", lw=0.8, ls=":")
    ax[1].set_ylabel("error (km/h)")
    ax[1].set_xlabel("time (s)")
    save(fig, "speed")

    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot(t, ts["accel_request_m_s2"], lw=0.8, label="driver request")
    ax.plot(t, ts["accel_m_s2"], lw=0.8, alpha=0.8, label="vehicle")
    ax.set_ylabel("acceleration (m/s$^2$)")
    ax.set_xlabel("time (s)")
    ax.legend()
    save(fig, "acceleration")

    fig, ax = plt.subplots(figsize=(10, 4))
    for j, name in enumerate(("FL", "FR", "RL", "RR")):
        ax.plot(t, ts["slip"][:, j], lw=0.7, label=name)
    ax.set_ylabel("slip ratio (-)")
    ax.set_xlabel("time (s)")
    ax.legend(ncol=4)
    save(fig, "slip")

    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    fx, fz = ts["fx_n"], ts["fz_n"]
    ax[0].plot(t, fx[:, :2].sum(axis=1), lw=0.8, label="front axle")
    ax[0].plot(t, fx[:, 2:].sum(axis=1), lw=0.8, label="rear axle")
    ax[0].plot(t, ts["peak_mu"] * fz[:, :2].sum(axis=1), "k:", lw=0.8, label="front max D Fz")
    ax[0].plot(t, -ts["peak_mu"] * fz[:, :2].sum(axis=1), "k:", lw=0.8)
    ax[0].set_ylabel("longitudinal force (N)")
    ax[0].legend(ncol=3)
    ax[1].plot(t, fz[:, :2].sum(axis=1), lw=0.8, label="front axle")
    ax[1].plot(t, fz[:, 2:].sum(axis=1), lw=0.8, label="rear axle")
    ax[1].set_ylabel("normal load (N)")
    ax[1].set_xlabel("time (s)")
    ax[1].legend()
    save(fig, "tyre_forces")

    fig, ax = plt.subplots(figsize=(10, 3.5))
    ax.step(t, ts["peak_mu"], where="post", label="peak friction D (truth)")
    ax.plot(t, ts["mu_front"], lw=0.6, label="front mu used")
    ax.plot(t, ts["mu_rear"], lw=0.6, label="rear mu used")
    ax2 = ax.twinx()
    ax2.step(t, ts["rain_sensor"], where="post", color="grey", lw=0.8, ls="--")
    ax2.set_yticks(range(len(ts["rain_sensor_states"])), [str(s) for s in ts["rain_sensor_states"]])
    ax2.set_ylabel("rain/light sensor")
    ax.set_ylabel("friction (-)")
    ax.set_xlabel("time (s)")
    ax.legend(loc="upper right", fontsize="small")
    save(fig, "surface")

    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax[0].plot(t, ts["power_w"] / 1e3, lw=0.8, label="without regeneration")
    ax[0].plot(t, ts["power_regen_w"] / 1e3, lw=0.8, label="with regeneration")
    ax[0].set_ylabel("power (kW)")
    ax[0].legend()
    ax[1].plot(t, ts["energy_j"] / 3.6e6, lw=1, label="without regeneration")
    ax[1].plot(t, ts["energy_regen_j"] / 3.6e6, lw=1, label="with regeneration")
    ax[1].set_ylabel("energy (kWh)")
    ax[1].set_xlabel("time (s)")
    ax[1].legend()
    save(fig, "power")

    if "est_peak_mu" in ts:
        # With an ECU in the loop: what it published, against the bench's truth.
        fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
        d, sd = ts["est_peak_mu"], ts["est_peak_mu_std"]
        ax[0].step(t, ts["peak_mu"], where="post", color="k", lw=1, label="D (truth)")
        ax[0].plot(t, d, lw=0.8, label="D estimate")
        ax[0].fill_between(t, d - 2 * sd, d + 2 * sd, alpha=0.25, label="+- 2 std")
        ax[0].set_ylabel("peak friction D (-)")
        ax[0].legend(loc="upper right", fontsize="small")
        for row, axle in ((1, "front"), (2, "rear")):
            ax[row].plot(t, ts[f"mu_{axle}"], color="k", lw=0.8, label=f"{axle} mu (truth)")
            ax[row].plot(t, ts[f"est_mu_{axle}"], lw=0.6, label=f"{axle} mu estimate")
            ax[row].set_ylabel(f"{axle} friction (-)")
            ax[row].legend(loc="upper right", fontsize="small")
        ax[2].set_xlabel("time (s)")
        save(fig, "estimate")
    return paths
