r"""``campaign.md`` and its figures, from a campaign folder's two tables.

``tval-bench campaign-report DIR`` rebuilds them without running anything. What the
report shows, over every run that completed:

- **D error at the end of the learning cycles** that reached full weight, per surface:
  the distribution (``d_error_by_surface.png``), median, 95th percentile and largest.
- **Calibration**: the histogram of :math:`(\hat D - D)/\sigma_D` at those cycle ends
  against N(0, 1) (``calibration.png``), its mean square and the share within the central
  68 / 90 / 95 % intervals of N(0, 1) (0.994, 1.645 and 1.960 std); the runs' coverage of
  those intervals over their moving time.
- **Stopping distance**: how often the published ``STOP_DIST_MIN`` is below the ideal
  :math:`v^2/(2 g D)`, over each run's moving time and at the cycle ends.
- **Conservative bounds**: the share of each run's moving time with the true D below
  the published 5 % quantile (at most 5 % for a calibrated quantile) and within the
  5 % to 95 % quantiles (about 90 %), with the belief flagged at the prior box's edge and
  with the road outside the prior box (means and ranges over the runs); at the cycle
  ends, how often D is below the 5 % quantile.
- **Change detection** (silent changes: the rain sensor's state unchanged, D by 25 % or
  more): the silent changes detected of all; the median over runs of each run's median
  detection delay, a run with a median over missed changes counting as infinite
  ("missed"), as its changes are not in the tables; the false alarms per 1,000 s of
  moving time, pooled (all false alarms over all moving time); the detections at
  sensor-visible changes. Targets: a median delay of at most 2 s, at most one false alarm
  per 1,000 s.
- **Power**: each ``regulated`` or ``always_on`` run's mean power over the ``passive``
  run of the same scenario file and seed, where both ran.

The D-error, calibration and stopping-distance figures are per policy (the passive
filter and torque vectoring always on learn differently from TVAL).
- **Identification time**: from full weight to D within 5 %.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from sim_bench.campaign import read_tables
from sim_bench.learning import COVERAGE_Z


def _f(x: float | None, digits: int = 2) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def write_campaign_report(out: Path, plots: bool = True) -> list[Path]:
    """Write ``campaign.md`` (and its PNGs) into the campaign folder ``out``."""
    runs, cycles = read_tables(out)
    all_runs, all_cycles = runs.to_pylist(), cycles.to_pylist()
    try:
        name = json.loads((out / "campaign.json").read_text("utf-8"))["name"]
    except (OSError, ValueError, KeyError, TypeError):
        name = out.name
    ok_all = [r for r in all_runs if r["status"] == "ok"]
    failed = [r for r in all_runs if r["status"] != "ok"]
    full_all = [c for c in all_cycles if c["full_weight"] and c["d_error_pct"] is not None]
    lines = [
        f"# Campaign: {name}",
        "",
        f"{len(all_runs)} runs: {len(ok_all)} ok, {len(failed)} failed or not run; "
        f"{len(all_cycles)} learning cycles, {len(full_all)} of them at full weight. "
        "Tables: `campaign.parquet` (one row per run), `cycles.parquet` (one row per "
        "learning cycle); `tval-bench campaign-report DIR` rebuilds this page.",
        "",
    ]
    paths: list[Path] = []
    for policy in sorted({r["policy"] for r in ok_all}):
        ok = [r for r in ok_all if r["policy"] == policy]
        full = [c for c in full_all if c["policy"] == policy]
        lines += [f"## Policy {policy}: {len(ok)} runs", ""]
        lines += _scenario_section(full, ok)
        lines += _d_error_section(full)
        lines += _calibration_section(full, ok)
        lines += _stop_section(full, ok)
        lines += _bounds_section(full, ok)
        lines += _change_section(ok)
        lines += _ident_section(full)
        if plots and full:
            figs = _figures(full, out, policy)
            paths += figs
            lines += [f"![{p.stem}]({p.name})" for p in figs] + [""]
    lines += _power_section(ok_all)
    if failed:
        lines += ["## Failed runs", "", "| id | scenario | seed | policy | error |"]
        lines += ["|---|---|---|---|---|"]
        for r in failed:
            error = str(r["error"]).replace("|", "/").replace("\n", " ")
            lines.append(f"| {r['id']} | {r['scenario']} | {r['seed']} | {r['policy']} | {error} |")
        lines.append("")
    md = out / "campaign.md"
    md.write_text("\n".join(lines), "utf-8")
    return [*paths, md]


def _ident_section(full: list[dict[str, Any]]) -> list[str]:
    ident = [c["identified_after_full_s"] for c in full if c["identified_after_full_s"] is not None]
    never = sum(1 for c in full if c["identified_after_full_s"] is None)
    return [
        "### Identification time",
        "",
        f"From full weight to D within 5 %: median {_f(_pct(ident, 50))} s, 95th percentile "
        f"{_f(_pct(ident, 95))} s, largest {_f(max(ident) if ident else None)} s; {never} "
        "cycles never within 5 %.",
        "",
    ]


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def surface_key(cycle: dict[str, Any]) -> str:
    """A cycle's surface as the report groups it (``custom@...`` sets per scenario).

    An explicit Magic Formula set is named by its start time (``custom@T s``), which only
    identifies it within its own scenario.
    """
    surface = str(cycle["surface"])
    return f"{cycle['scenario']}: {surface}" if surface.startswith("custom@") else surface


def _scenario_section(full: list[dict[str, Any]], ok: list[dict[str, Any]]) -> list[str]:
    lines = [
        "### By scenario",
        "",
        "| scenario | runs | cycles at full weight | within 5 % | median / largest abs D "
        "error (%) | mean z^2 at cycle ends | 90 % coverage, mean (%) | STOP_DIST_MIN "
        "optimistic, mean (%) | 90 % coverage at cycle ends (%) | D below p05, mean (%) "
        "| false alarms per 1000 s | median detection delay (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in sorted({r["scenario"] for r in ok}):
        runs = [r for r in ok if r["scenario"] == name]
        cyc = [c for c in full if c["scenario"] == name]
        errs = [abs(c["d_error_pct"]) for c in cyc]
        z = [c["d_error_over_std"] ** 2 for c in cyc if c["d_error_over_std"] is not None]
        cover = [r["coverage_90_pct"] for r in runs if r["coverage_90_pct"] is not None]
        stop = [
            r["stop_dist_optimistic_pct"] for r in runs if r["stop_dist_optimistic_pct"] is not None
        ]
        lines.append(
            f"| {name} | {len(runs)} | {len(cyc)} | {sum(1 for e in errs if e <= 5.0)} | "
            f"{_f(_pct(errs, 50))} / {_f(max(errs) if errs else None)} | "
            f"{_f(float(np.mean(z)) if z else None)} | "
            f"{_f(float(np.mean(cover)) if cover else None, 0)} | "
            f"{_f(float(np.mean(stop)) if stop else None, 1)} | "
            f"{_f(cycle_end_coverage_pct(cyc, '90'), 0)} | "
            f"{_f(_mean(runs, 'd_below_p05_pct'), 1)} | "
            f"{_f(false_alarms_per_1000_s(runs))} | {_delay(runs)} |"
        )
    return [*lines, ""]


def _mean(runs: list[dict[str, Any]], column: str) -> float | None:
    values = [r[column] for r in runs if r.get(column) is not None]
    return float(np.mean(values)) if values else None


def _mean_range(runs: list[dict[str, Any]], column: str, digits: int = 1) -> str:
    """``mean (min-max) %`` of a column over the runs that have it, "-" if none has."""
    values = [r[column] for r in runs if r.get(column) is not None]
    if not values:
        return "-"
    return (
        f"{_f(float(np.mean(values)), digits)} ({_f(min(values), digits)}-"
        f"{_f(max(values), digits)}) %"
    )


def cycle_end_coverage_pct(cycles: list[dict[str, Any]], name: str) -> float | None:
    """Share (%) of the cycles with a D std at their end whose error is within the interval.

    ``name`` is the interval's (``COVERAGE_Z``): ``|d_error_over_std| <= z``.
    """
    z = [abs(c["d_error_over_std"]) for c in cycles if c["d_error_over_std"] is not None]
    return 100.0 * sum(1 for x in z if x <= COVERAGE_Z[name]) / len(z) if z else None


def false_alarms_per_1000_s(runs: list[dict[str, Any]]) -> float | None:
    """All false alarms of the runs per 1,000 s of all their moving time (pooled)."""
    pairs = [
        (r["change_false_alarms"], r["moving_time_s"])
        for r in runs
        if r.get("change_false_alarms") is not None and r.get("moving_time_s") is not None
    ]
    moving = sum(m for _, m in pairs)
    return 1000.0 * sum(n for n, _ in pairs) / moving if moving > 0 else None


def median_delay_s(runs: list[dict[str, Any]]) -> float | None:
    """Median over the runs with silent changes of each run's median detection delay.

    A run whose median is undefined while it has silent changes (its median is over
    missed ones) counts as infinite; None where no run has a silent change.
    """
    delays = [
        math.inf if r["silent_change_delay_median_s"] is None else r["silent_change_delay_median_s"]
        for r in runs
        if (r.get("silent_changes") or 0) > 0 and r.get("silent_changes_missed") is not None
    ]
    return float(np.median(delays)) if delays else None


def _delay(runs: list[dict[str, Any]]) -> str:
    median = median_delay_s(runs)
    return "missed" if median is not None and math.isinf(median) else _f(median)


def _bounds_section(full: list[dict[str, Any]], ok: list[dict[str, Any]]) -> list[str]:
    lines = ["### Conservative bounds and the prior box", ""]
    if any(r.get("d_below_p05_pct") is not None for r in ok):
        lines.append(
            "Share of each run's moving time, mean (range) over the runs: D below the "
            f"published 5 % quantile {_mean_range(ok, 'd_below_p05_pct')} (at most 5 %); "
            f"D within the 5 % to 95 % quantiles {_mean_range(ok, 'quantile_90_coverage_pct')} "
            "(about 90 %)."
        )
    lines.append(
        f"Belief flagged at the prior box's edge {_mean_range(ok, 'prior_edge_pct')} of the "
        f"moving time; the road outside the prior box {_mean_range(ok, 'truth_outside_prior_pct')}."
    )
    ends = [c["d_true"] < c["d_p05"] for c in full if c.get("d_p05") is not None]
    if ends:
        lines.append(
            f"At the cycle ends: D below the 5 % quantile at {sum(ends)} of {len(ends)} "
            f"({100.0 * sum(ends) / len(ends):.0f} %)."
        )
    cover = [cycle_end_coverage_pct(full, name) for name in COVERAGE_Z]
    if cover[0] is not None:
        lines.append(
            "D inside its 68 / 90 / 95 % interval at the cycle ends: "
            + " / ".join(_f(c, 0) for c in cover)
            + " %."
        )
    return [*lines, ""]


def _change_section(ok: list[dict[str, Any]]) -> list[str]:
    # Runs that recorded the detection flag (missed counts) and knew the sensor's states.
    runs = [r for r in ok if r.get("silent_changes_missed") is not None]
    lines = ["### Detection of road changes the rain sensor does not see", ""]
    if not runs:
        return [*lines, "No run recorded the change detection.", ""]
    silent = sum(r["silent_changes"] for r in runs)
    missed = sum(r["silent_changes_missed"] for r in runs)
    alarms = [r["change_false_alarms"] for r in runs if r["change_false_alarms"] is not None]
    visible = sum(r["visible_change_detections"] or 0 for r in runs)
    lines.append(
        f"Silent changes detected: {silent - missed} of {silent} over {len(runs)} runs; "
        f"median detection delay (median of the runs' medians) {_delay(runs)} s (at most "
        f"2 s); {sum(alarms)} false alarms, {_f(false_alarms_per_1000_s(runs))} per 1,000 s "
        f"of moving time (at most 1); {visible} detections at sensor-visible changes."
    )
    return [*lines, ""]


def _d_error_section(full: list[dict[str, Any]]) -> list[str]:
    lines = [
        "### D error at the end of the learning cycles (full weight)",
        "",
        "| surface | cycles | median abs (%) | 95th percentile abs (%) | largest abs (%) "
        "| within 5 % |",
        "|---|---|---|---|---|---|",
    ]
    for surface in sorted({surface_key(c) for c in full}):
        errs = [abs(c["d_error_pct"]) for c in full if surface_key(c) == surface]
        within = sum(1 for e in errs if e <= 5.0)
        lines.append(
            f"| {surface} | {len(errs)} | {_f(_pct(errs, 50))} | {_f(_pct(errs, 95))} | "
            f"{_f(max(errs))} | {within} of {len(errs)} |"
        )
    return [*lines, ""]


def _calibration_section(full: list[dict[str, Any]], ok: list[dict[str, Any]]) -> list[str]:
    z = np.array([c["d_error_over_std"] for c in full if c["d_error_over_std"] is not None])
    lines = ["### Calibration", ""]
    if z.size:
        shares = " / ".join(f"{100.0 * np.mean(np.abs(z) <= k):.0f}" for k in COVERAGE_Z.values())
        lines.append(
            f"(D error) / (D std) at {z.size} cycle ends: mean square {_f(float(np.mean(z * z)))} "
            f"(1 if calibrated), largest |z| {_f(float(np.max(np.abs(z))))}; inside the "
            f"central 68 / 90 / 95 % intervals: {shares} %."
        )
    cover = {
        name: [r[f"coverage_{name}_pct"] for r in ok if r[f"coverage_{name}_pct"] is not None]
        for name in COVERAGE_Z
    }
    if cover["68"]:
        parts = " / ".join(
            f"{_f(float(np.mean(cover[n])), 0)} ({_f(min(cover[n]), 0)}-{_f(max(cover[n]), 0)})"
            for n in COVERAGE_Z
        )
        lines.append(
            f"Share of the moving time with D inside the 68 / 90 / 95 % interval, mean over "
            f"{len(cover['68'])} runs (range): {parts} %."
        )
    return [*lines, ""]


def _stop_section(full: list[dict[str, Any]], ok: list[dict[str, Any]]) -> list[str]:
    shares = [
        r["stop_dist_optimistic_pct"] for r in ok if r["stop_dist_optimistic_pct"] is not None
    ]
    ends = [
        c["stop_dist_published_m"] < c["stop_dist_true_m"]
        for c in full
        if c["stop_dist_published_m"] is not None and c["stop_dist_true_m"] is not None
    ]
    lines = ["### Stopping distance", ""]
    if shares:
        lines.append(
            "Published STOP_DIST_MIN below the ideal v^2 / (2 g D): mean "
            f"{_f(float(np.mean(shares)), 1)} % of the moving time over {len(shares)} runs "
            f"(range {_f(min(shares), 1)}-{_f(max(shares), 1)} %); a 95 % bound would be at "
            "most 5 %."
        )
    if ends:
        lines.append(
            f"At the cycle ends: below it at {sum(ends)} of {len(ends)} "
            f"({100.0 * sum(ends) / len(ends):.0f} %)."
        )
    return [*lines, ""]


def _power_section(ok: list[dict[str, Any]]) -> list[str]:
    passive = {(r["scenario_file"], r["seed"]): r for r in ok if r["policy"] == "passive"}
    lines = ["## Power", ""]
    for policy in ("regulated", "always_on"):
        ratios = [
            r["mean_power_kw"] / passive[(r["scenario_file"], r["seed"])]["mean_power_kw"]
            for r in ok
            if r["policy"] == policy
            and (r["scenario_file"], r["seed"]) in passive
            and r["mean_power_kw"] is not None
            and passive[(r["scenario_file"], r["seed"])]["mean_power_kw"]
        ]
        if ratios:
            lines.append(
                f"Mean power of {policy} over the passive filter's run (same scenario and "
                f"seed), {len(ratios)} pairs: median {_f(_pct(ratios, 50))}, range "
                f"{_f(min(ratios))}-{_f(max(ratios))}."
            )
    if len(lines) == 2:
        lines.append("No scenario and seed ran both the passive policy and another one.")
    return [*lines, ""]


def _figures(full: list[dict[str, Any]], out: Path, policy: str) -> list[Path]:
    # Imported here: matplotlib is slow to import and only the figures need it.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    surfaces = sorted({surface_key(c) for c in full})
    fig, ax = plt.subplots(figsize=(max(6.4, 0.9 * len(surfaces)), 3.6))
    data = [[c["d_error_pct"] for c in full if surface_key(c) == s] for s in surfaces]
    ax.boxplot(data, tick_labels=surfaces, showfliers=True)
    for i, values in enumerate(data, start=1):
        ax.plot(np.full(len(values), i), values, "k.", ms=3, alpha=0.5)
    ax.axhline(5.0, color="r", lw=0.8, ls="--")
    ax.axhline(-5.0, color="r", lw=0.8, ls="--")
    ax.set_ylabel("D error at cycle end (%)")
    ax.grid(True, lw=0.3, alpha=0.5)
    fig.tight_layout()
    paths.append(out / f"d_error_by_surface_{policy}.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    z = np.array([c["d_error_over_std"] for c in full if c["d_error_over_std"] is not None])
    if z.size:
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        lim = max(4.0, float(np.max(np.abs(z))) + 0.5)
        ax.hist(
            z, bins=list(np.linspace(-lim, lim, 41)), density=True, alpha=0.6, label="cycle ends"
        )
        x = np.linspace(-lim, lim, 400)
        ax.plot(x, np.exp(-0.5 * x * x) / math.sqrt(2.0 * math.pi), "k", label="N(0, 1)")
        ax.set_xlabel("(D estimate - D) / D std")
        ax.set_ylabel("density")
        ax.legend()
        ax.grid(True, lw=0.3, alpha=0.5)
        fig.tight_layout()
        paths.append(out / f"calibration_{policy}.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths
