"""``report.md``: a run's headline figures next to the paper's (sec. 6), as Markdown.

Every number comes from the run's ``summary.json`` (and its ``comparison``), formatted
with :func:`fmt`; nothing is recomputed here, so the report and the summary cannot
disagree. The paper's figures (:data:`PAPER`) are quoted from its text and Table power.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sim_bench.learning import CHANGE_MATCH_S, MOVING_SPEED_M_S, SILENT_CHANGE_FRACTION

#: The paper's figures, as its text states them (sec. 6).
PAPER = {
    "d_error": "about 5 % (snow at 65 s: D = 0.284, error 0.016)",
    "ident_s": "0.5",
    "cycle_s": "about 2.5",
    "std_reduction": "more than 99.998 (6.8 N std)",
    "accel_error": "below 0.5 (transient, at road changes and hand-over)",
    "stability": "predicted at 337 s (35.3 m/s on wet)",
    "energy_ratio": "1.5",
    "reduction_vs_tv_pct": "96",
}

#: The paper's Table power (mean power, kW).
PAPER_POWER_KW = {
    "always_on": "247",
    "passive": "6.84",
    "regulated": "10.4",
    "regulated_regen": "1.93",
    "passive_regen": "1.10",
}

POLICY_LABELS = {
    "regulated": "TVAL (regulated)",
    "passive": "driver only (passive estimator)",
    "always_on": "torque vectoring always on",
}

#: Figures listed in the report, with their captions.
FIGURE_CAPTIONS = {
    "setup": "Road surfaces along the drive cycle (paper Fig. setup)",
    "kineeudc": "Speed, acceleration and torque requests (paper Fig. kineeudc)",
    "tyreforce": "Tyre forces with the TVAL weight w1 and the maximum forces (Fig. tyreforce)",
    "paramd": "D estimate, its +-1 sigma band, the true D and w1 (Fig. paramd)",
    "frontfrict": "Front current friction, estimate vs truth (Fig. frontfrict)",
    "rearfrict": "Rear current friction, estimate vs truth (Fig. rearfrict)",
    "maxF": "Uncertainty of the maximum rear force, log scale (Fig. maxF)",
    "critvel": "Critical speed against the vehicle's speed (Fig. critvel)",
    "power": "Power of TVAL and the baselines (Fig. power)",
    "energy": "Cumulative energy of TVAL and the baselines (Fig. energy)",
    "slip": "Wheel slips",
}

#: Most stability-inhibition spans listed (all are in summary.json).
MAX_SPANS = 20


def fmt(value: Any, digits: int = 2) -> str:
    """A number as the report prints it: fixed ``digits`` decimals, "-" for None."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return [_row(header), _row(["---"] * len(header)), *(_row(r) for r in rows), ""]


def _headline(summary: dict[str, Any]) -> list[str]:
    tval = summary.get("tval")
    if tval is None:
        return ["No ECU was in the loop: only the bench's figures.", ""]
    rows: list[list[str]] = []
    for surface, err in sorted(tval["d_error_end_abs_max_pct_by_surface"].items()):
        rows.append([f"D error at a learning cycle's end, {surface}, max (%)", PAPER["d_error"]])
        rows[-1].append(fmt(err))
    rows.append(
        [
            "w1 = 1 to D within 5 %, median over cycles (s)",
            PAPER["ident_s"],
            fmt(tval["identified_after_full_median_s"]),
        ]
    )
    full = [c for c in tval["cycles"] if c["t_full_s"] is not None]
    lengths = [c["t_end_s"] - c["t_start_s"] for c in full]
    rows.append(
        [
            "learning cycle, driver to driver (s)",
            PAPER["cycle_s"],
            f"{fmt(min(lengths))} to {fmt(max(lengths))}" if lengths else "-",
        ]
    )
    rows.append(
        [
            "std of the maximum rear force: reduction, smallest over cycles (%)",
            PAPER["std_reduction"],
            fmt(tval["fmax_rear_std_reduction_min_pct"]),
        ]
    )
    var = [c["fmax_rear_var_reduction_pct"] for c in full]
    rows.append(
        ["its variance: reduction, smallest over cycles (%)", "-", fmt(min(var) if var else None)]
    )
    rows.append(
        [
            "mean square of error / std at the cycle ends (1 if calibrated), largest |z|",
            "-",
            f"{fmt(tval.get('fmax_rear_error_over_std_mean_square'))} "
            f"({fmt(tval.get('fmax_rear_error_over_std_abs_max'))})",
        ]
    )
    cover = tval.get("d_interval_coverage_pct") or {}
    rows.append(
        [
            "D within its 68 / 90 / 95 % interval, share of the time above 5 m/s (%)",
            "-",
            " / ".join(fmt(cover.get(k), 1) for k in ("68", "90", "95")),
        ]
    )
    rows.append(
        [
            "STOP_DIST_MIN below the ideal v^2 / (2 g D), share of that time (%)",
            "-",
            fmt(tval.get("stop_dist_min_optimistic_pct"), 1),
        ]
    )
    acc = tval["accel_error_active_m_s2"]
    rows.append(
        [
            "acceleration error while TVAL acts, peak / RMS (m/s^2)",
            PAPER["accel_error"],
            f"{fmt(acc['peak'])} / {fmt(acc['rms'])}",
        ]
    )
    spans = tval["stability_inhibitions"]
    rows.append(["stability inhibitions (spans)", PAPER["stability"], str(len(spans))])
    rows.append(["time with TVAL acting, w1 > 0 (s)", "-", fmt(tval["active_time_s"])])
    rows.append(
        [
            "learning cycles (reaching w1 = 1)",
            "one per road change",
            f"{tval['cycle_count']} ({tval['cycles_reaching_full_weight']})",
        ]
    )
    return _table(["figure", "paper", "this run"], rows)


def _power(summary: dict[str, Any], table: dict[str, Any] | None) -> list[str]:
    runs = table or {}
    policy = summary.get("tval_policy")
    mine = {policy: summary} if policy is not None else {"passive": summary}

    def power(name: str, regen: bool) -> str:
        key = "mean_power_regen_kw" if regen else "mean_power_kw"
        if name in runs:
            return fmt(runs[name][key])
        if name in mine:
            return fmt(mine[name][key])
        return "not run"

    paper = PAPER_POWER_KW
    rows = [
        ["TV (torque vectoring always on)", paper["always_on"], power("always_on", False)],
        ["driver only", paper["passive"], power("passive", False)],
        ["TVAL", paper["regulated"], power("regulated", False)],
        ["TVAL with regenerative braking", paper["regulated_regen"], power("regulated", True)],
        ["driver with regenerative braking", paper["passive_regen"], power("passive", True)],
    ]
    reg = runs.get("regulated", {})
    rows.append(
        [
            "ratio of mean power, TVAL / driver only",
            PAPER["energy_ratio"],
            fmt(reg.get("power_ratio_vs_passive")),
        ]
    )
    rows.append(
        [
            "TVAL with regeneration / driver only without it",
            "0.28 (1.93 / 6.84)",
            fmt(reg.get("regen_power_ratio_vs_passive_no_regen")),
        ]
    )
    rows.append(
        [
            "reduction of mean power against TV always on (%)",
            PAPER["reduction_vs_tv_pct"],
            fmt(reg.get("power_reduction_vs_always_on_pct")),
        ]
    )
    return _table(["method (mean power, kW)", "paper", "this run"], rows)


def _comparison(table: dict[str, Any]) -> list[str]:
    names: list[str] = [n for n in ("regulated", "passive", "always_on") if n in table]
    names += [n for n in table if n not in names]
    surfaces = sorted(
        {
            s
            for n in names
            for s in (table[n].get("d_error_after_change_abs_max_pct_by_surface") or {})
        }
    )
    rows: list[list[str]] = []

    def add(label: str, get: Any, digits: int = 2) -> None:
        rows.append([label, *(fmt(get(table[n]), digits) for n in names)])

    for surface in surfaces:
        add(
            f"D error 2.5 s after a change to {surface}, max (%)",
            lambda r, s=surface: (r.get("d_error_after_change_abs_max_pct_by_surface") or {}).get(
                s
            ),
        )
    add("mean power (kW)", lambda r: r["mean_power_kw"])
    add("mean power with regeneration (kW)", lambda r: r["mean_power_regen_kw"])
    add("energy (kWh)", lambda r: r["energy_kwh"], 3)
    add("energy with regeneration (kWh)", lambda r: r["energy_regen_kwh"], 3)
    add("mean power / driver only", lambda r: r.get("power_ratio_vs_passive"))
    add("time with TVAL acting (s)", lambda r: r.get("active_time_s"))
    add("speed error, max (km/h)", lambda r: r["speed_error_max_kmh"])
    add(
        "acceleration error while acting, peak (m/s^2)",
        lambda r: (r.get("accel_error_active_m_s2") or {}).get("peak"),
    )
    add("stability inhibitions (spans)", lambda r: r.get("stability_inhibition_count"))
    header = ["figure", *(POLICY_LABELS.get(n, n) for n in names)]
    return _table(header, rows)


#: Targets of the belief section (issue 28), as the report quotes them.
BELIEF_TARGETS = {
    "coverage": "68 / 90 / 95",
    "below_p05": "at most 5 (about 5 if calibrated)",
    "quantile_90": "about 90",
    "silent_detected": "all",
    "delay_median_s": "at most 2",
    "false_alarms_per_1000_s": "at most 1",
}


def _delay_median(tval: dict[str, Any]) -> str:
    """The median detection delay: a number, "missed" if infinite, "-" if undefined."""
    median = tval.get("silent_change_delay_median_s")
    if median is None and (tval.get("silent_change_missed_count") or 0) > 0:
        return "missed"
    return fmt(median)


def _belief(tval: dict[str, Any]) -> list[str]:
    """The belief's calibration, conservative bounds and change detection (learning.py)."""
    cover = tval.get("d_interval_coverage_cycle_end_pct") or {}
    n_end = tval.get("d_interval_coverage_cycle_end_count")
    silent = tval.get("silent_change_count")
    missed = tval.get("silent_change_missed_count")
    detected = None if silent is None or missed is None else silent - missed
    rows = [
        [
            "D within its 68 / 90 / 95 % interval at the ends of the cycles reaching w1 = 1 (%)",
            BELIEF_TARGETS["coverage"],
            " / ".join(fmt(cover.get(k), 1) for k in ("68", "90", "95"))
            + (f" ({n_end} cycles)" if n_end is not None else ""),
        ],
        [
            f"D below its published 5 % quantile, share of the time above {MOVING_SPEED_M_S:g}"
            " m/s (%)",
            BELIEF_TARGETS["below_p05"],
            fmt(tval.get("d_below_p05_pct"), 1),
        ],
        [
            "D within its published 5 % to 95 % quantiles, share of that time (%)",
            BELIEF_TARGETS["quantile_90"],
            fmt(tval.get("d_quantile_90_coverage_pct"), 1),
        ],
        [
            "belief flagged at the prior box's edge, share of that time (%)",
            "-",
            fmt(tval.get("prior_edge_pct"), 1),
        ],
        [
            "road's Magic Formula outside the prior box, share of that time (%)",
            "-",
            fmt(tval.get("truth_outside_prior_pct"), 1),
        ],
        [
            "silent road changes: detected / all",
            BELIEF_TARGETS["silent_detected"],
            f"{fmt(detected)} / {fmt(silent)}",
        ],
        [
            "detection delay after a silent change, median, missed ones infinite (s)",
            BELIEF_TARGETS["delay_median_s"],
            _delay_median(tval),
        ],
        [
            "false alarms (detections not attributed to a road change)",
            "-",
            fmt(tval.get("change_false_alarm_count")),
        ],
        [
            f"false alarms per 1,000 s above {MOVING_SPEED_M_S:g} m/s",
            BELIEF_TARGETS["false_alarms_per_1000_s"],
            fmt(tval.get("change_false_alarms_per_1000_s")),
        ],
        [
            "detections attributed to sensor-visible / minor road changes",
            "-",
            f"{fmt(tval.get('visible_change_detection_count'))} / "
            f"{fmt(tval.get('minor_change_detection_count'))}",
        ],
    ]
    lines = [
        f"Over the time above {MOVING_SPEED_M_S:g} m/s where the ECU published the figure "
        "(definitions: `sim_bench/learning.py`). A silent change keeps the rain sensor's "
        f"state and changes D by {100 * SILENT_CHANGE_FRACTION:g} % or more; a detection "
        "(EST_CHANGE_DETECTED rising) goes to the latest road change before it if that is "
        f"less than {CHANGE_MATCH_S:g} s earlier and has none yet, else it is a false alarm.",
        "",
        *_table(["figure", "target", "this run"], rows),
    ]
    changes = tval.get("surface_change_detection") or []
    if changes:
        change_rows = [
            [
                fmt(c["t_change_s"]),
                f"{c['surface_from']} -> {c['surface_to']}",
                f"{fmt(c['d_from'], 3)} -> {fmt(c['d_to'], 3)}",
                fmt(c["d_change_pct"], 1),
                f"{fmt(c['rain_sensor_from'])} -> {fmt(c['rain_sensor_to'])}",
                fmt(c["kind"]),
                fmt(c["t_detected_s"]),
                (
                    "missed"
                    if c["delay_s"] is None
                    and c["kind"] == "silent"
                    and tval.get("change_detection_count") is not None
                    else fmt(c["delay_s"])
                ),
            ]
            for c in changes
        ]
        header = [
            "change (s)",
            "surface",
            "D",
            "D change (%)",
            "rain sensor",
            "kind",
            "detected (s)",
            "delay (s)",
        ]
        lines += _table(header, change_rows)
    return lines


def _cycles(tval: dict[str, Any]) -> list[str]:
    rows = [
        [
            fmt(c["t_start_s"]),
            fmt(c["t_full_s"]),
            fmt(c["t_end_s"]),
            c["surface"],
            fmt(c["d_true"], 3),
            fmt(c["d_end"], 3),
            fmt(c["d_error_end_pct"]),
            fmt(c["identified_after_full_s"]),
            fmt(c["fmax_rear_std_end_n"]),
            fmt(c["fmax_rear_std_reduction_pct"]),
            fmt(c.get("fmax_rear_error_over_std")),
        ]
        for c in tval["cycles"]
    ]
    header = [
        "start (s)",
        "w1 = 1 (s)",
        "end (s)",
        "surface",
        "D true",
        "D at end",
        "error (%)",
        "identified after (s)",
        "std F*_r at end (N)",
        "std reduction (%)",
        "F*_r error / std",
    ]
    return _table(header, rows) if rows else ["No learning cycle.", ""]


def _spans(tval: dict[str, Any]) -> list[str]:
    spans = tval["stability_inhibitions"]
    if not spans:
        return ["None.", ""]
    longest = sorted(spans, key=lambda s: s["t_end_s"] - s["t_start_s"], reverse=True)
    shown = sorted(longest[:MAX_SPANS], key=lambda s: s["t_start_s"])
    rows = [
        [
            fmt(s["t_start_s"]),
            fmt(s["t_end_s"]),
            s["surface"],
            fmt(s["speed_max_m_s"]),
            fmt(s["v_crit_min_m_s"]),
        ]
        for s in shown
    ]
    lines = _table(["start (s)", "end (s)", "surface", "speed max (m/s)", "v_crit min (m/s)"], rows)
    if len(spans) > MAX_SPANS:
        lines.insert(0, f"The {MAX_SPANS} longest of {len(spans)} (all in summary.json):\n")
    return lines


def render_report(
    summary: dict[str, Any],
    table: dict[str, Any] | None,
    figures: Sequence[str],
    config_json: str | None,
    config_name: str = "bus.log.ecu.json",
) -> str:
    """The text of ``report.md`` for a run (module docstring).

    Parameters
    ----------
    summary
        The run's ``summary.json``.
    table
        Headline figures per policy (:func:`sim_bench.report.comparison`), or None.
    figures
        File names of the figures written next to the report.
    config_json
        The ECU configuration recorded with the bus log (``LOG.ecu.json``), or None.
    config_name
        The name of that record's file.
    """
    title = f"# tval-bench report: {summary['scenario']}"
    policy = summary.get("tval_policy")
    lines = [title, ""]
    bus = summary.get("bus") or {}
    lines += [
        f"Scenario `{summary['scenario']}` ({summary.get('source', '-')}), seed "
        f"{summary.get('seed')}, ECU {summary.get('ecu')}, TVAL policy {policy or '-'}, "
        f"timing {bus.get('timing', '-')} on bus {bus.get('interface', '-')}. "
        f"{fmt(summary['sim_s'])} s simulated in {fmt(summary['wall_s'])} s"
        f"{' (INTERRUPTED)' if summary.get('interrupted') else ''}. Vehicle: "
        f"{summary.get('vehicle', '-')}.",
        "",
        f"Speed error max {fmt(summary['speed_error_max_kmh'])} km/h, RMS "
        f"{fmt(summary['speed_error_rms_kmh'])} km/h; mean power "
        f"{fmt(summary['mean_power_kw'])} kW ({fmt(summary['mean_power_regen_kw'])} kW with "
        "regeneration).",
        "",
        "## Headline figures against the paper",
        "",
        *_headline(summary),
        "## Mean power (paper Table power)",
        "",
        *_power(summary, table),
    ]
    if table:
        lines += [
            "## TVAL against the passive filter and torque vectoring always on",
            "",
            "Same scenario and seed; each column is one run (`--baselines`).",
            "",
            *_comparison(table),
        ]
    tval = summary.get("tval")
    if tval is not None:
        lines += ["## Belief: calibration, bounds and change detection", "", *_belief(tval)]
        lines += ["## Learning cycles", "", *_cycles(tval)]
        lines += ["## Stability inhibitions", "", *_spans(tval)]
    if figures:
        lines += ["## Figures", ""]
        for name in figures:
            stem = name.rsplit(".", 1)[0]
            caption = FIGURE_CAPTIONS.get(stem, stem)
            lines += [f"### {caption}", "", f"![{caption}]({name})", ""]
    lines += ["## Configuration", ""]
    if config_json is not None:
        lines += [f"ECU configuration (`{config_name}`):", "", "```json", config_json.strip()]
        lines += ["```", ""]
    else:
        lines += ["No ECU configuration recorded (no internal ECU).", ""]
    return "\n".join(lines).rstrip() + "\n"
