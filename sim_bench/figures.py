"""The PNG figures of a bench run, named after the paper's figures (sec. 6).

Every run writes the bench's figures; a run with the ECU in the loop adds what the ECU
published against the bench's truth; with baselines (``--baselines``) the power and energy
figures show the paper's five curves. File names (``DIR/NAME.png``):

===============  ======================================================================
``setup``        the surfaces along the cycle: reference speed and acceleration, true D
``kineeudc``     speed vs the cycle, acceleration vs the driver's request, wheel torques
``tyreforce``    front and rear tyre forces and maximum forces, w1 as a colour map
``slip``         the four wheel slips
``power``        power (TVAL, TVAL with regeneration, always-on, driver-only +- regen)
``energy``       cumulative energy, the same curves
``paramd``       D estimate with its +-1 sigma band, the true D and w1 (ECU runs)
``frontfrict``   front current friction, estimate vs truth (ECU runs)
``rearfrict``    rear current friction, estimate vs truth (ECU runs)
``maxF``         standard deviation of the maximum rear force, log scale (ECU runs)
``critvel``      critical speed v_crit against the vehicle's speed (ECU runs)
===============  ======================================================================

The paper swaps the captions of its front and rear friction figures; ours follow the file
names. Surfaces are shaded in the paper's colours (dry red, wet yellow, snow blue).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from sim_bench.cycles import KMH_PER_M_S

TimeSeries = Mapping[str, npt.NDArray[Any]]

#: Written for every run.
BENCH_FIGURES = ("setup", "kineeudc", "tyreforce", "slip", "power", "energy")
#: Written too when an ECU was in the loop.
ECU_FIGURES = ("paramd", "frontfrict", "rearfrict", "maxF", "critvel")

SURFACE_COLOURS = {"dry": "#d62728", "wet": "#f2c12e", "snow": "#1f77b4", "ice": "#9edae5"}
_OTHER_COLOUR = "#bbbbbb"
#: Curves of the power and energy figures: (run, with regeneration?, label, colour, width).
_POWER_CURVES: tuple[tuple[str, bool, str, str, float], ...] = (
    ("regulated", False, "TVAL", "#1f77b4", 1.0),
    ("regulated", True, "TVAL with regeneration", "#2ca02c", 1.0),
    ("always_on", False, "torque vectoring always on", "#e377c2", 0.8),
    ("passive", False, "driver only", "k", 0.9),
    ("passive", True, "driver only with regeneration", "#7f7f7f", 0.9),
)


def _surface_spans(ts: TimeSeries) -> list[tuple[float, float, str]]:
    """(start s, end s, surface name) of each stretch on one surface."""
    t = ts["t_s"]
    idx = ts["surface_index"]
    names = ts["surface_names"]
    cuts = np.flatnonzero(np.diff(idx)) + 1
    starts = np.concatenate(([0], cuts))
    ends = np.concatenate((cuts, [t.size]))
    t0 = float(t[0] - (t[1] - t[0])) if t.size > 1 else 0.0
    spans = []
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        left = t0 if a == 0 else float(t[a - 1])
        spans.append((left, float(t[b - 1]), str(names[int(idx[a])])))
    return spans


def _shade(ax: Any, spans: list[tuple[float, float, str]], alpha: float = 0.12) -> None:
    for left, right, name in spans:
        ax.axvspan(left, right, color=SURFACE_COLOURS.get(name, _OTHER_COLOUR), alpha=alpha, lw=0)


def _surface_legend(ax: Any, spans: list[tuple[float, float, str]]) -> None:
    from matplotlib.patches import Patch

    seen = dict.fromkeys(name for _, _, name in spans)
    handles = [
        Patch(color=SURFACE_COLOURS.get(n, _OTHER_COLOUR), alpha=0.35, label=n) for n in seen
    ]
    ax.legend(handles=handles, loc="upper left", fontsize="small", title="surface", ncol=len(seen))


def write_figures(
    ts: TimeSeries,
    out_dir: Path,
    policy: str | None = None,
    baselines: Mapping[str, TimeSeries] | None = None,
) -> list[Path]:
    """Write the figures of the module docstring into ``out_dir``; return their paths.

    Parameters
    ----------
    ts
        The run's time series (``timeseries.npz``, :mod:`sim_bench.report`).
    out_dir
        Existing folder to write into.
    policy
        The run's TVAL policy (``summary.json["tval_policy"]``); None without an ECU.
    baselines
        Time series of the other policies' runs keyed by policy name (``passive``,
        ``always_on``, ``regulated``), for the power and energy figures.
    """
    # Imported here: matplotlib takes a quarter of a second to import (seconds under
    # emulation) and only plotting needs it.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = ts["t_s"]
    spans = _surface_spans(ts)
    has_ecu = "est_peak_mu" in ts
    w1 = np.nan_to_num(ts["ecu_blend_weight"], nan=0.0) if has_ecu else np.zeros_like(t)
    paths: list[Path] = []

    def save(fig: Any, name: str, axes: list[Any] | None = None, tight: bool = True) -> None:
        # ``axes``: those to grid, the last one labelled with the time (default: all but a
        # colour bar); a colour bar's layout is not one tight_layout can keep.
        if axes is None:
            axes = [a for a in fig.axes if a.get_label() != "<colorbar>"]
        for a in axes:
            a.grid(True, lw=0.3, alpha=0.5)
        axes[-1].set_xlabel("time (s)")
        if tight:
            fig.tight_layout()
        path = out_dir / f"{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    # setup: the surfaces along the cycle (paper Fig. setup).
    fig, ax = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    accel_ref = np.gradient(ts["speed_ref_m_s"], t) if t.size > 1 else np.zeros_like(t)
    for a in ax:
        _shade(a, spans, alpha=0.25)
    ax[0].plot(t, ts["speed_ref_m_s"] * KMH_PER_M_S, "k", lw=1)
    ax[0].set_ylabel("reference speed (km/h)")
    _surface_legend(ax[0], spans)
    ax[1].plot(t, accel_ref, "k", lw=0.8)
    ax[1].set_ylabel("reference accel. (m/s$^2$)")
    ax[2].step(t, ts["peak_mu"], "k", where="post", lw=1)
    ax[2].set_ylabel("peak friction D (-)")
    ax[2].set_ylim(0.0, max(1.0, float(np.max(ts["peak_mu"])) * 1.1))
    fig.suptitle("Scenario: road surfaces along the drive cycle")
    save(fig, "setup")

    # kineeudc: speed, acceleration and the wheel torques (paper Fig. kineeudc).
    fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for a in ax:
        _shade(a, spans)
    ax[0].plot(t, ts["speed_ref_m_s"] * KMH_PER_M_S, "k--", lw=1, label="cycle (reference)")
    ax[0].plot(t, ts["speed_m_s"] * KMH_PER_M_S, lw=1, label="vehicle")
    ax[0].set_ylabel("speed (km/h)")
    ax[0].legend(loc="upper left", fontsize="small")
    ax[1].plot(t, ts["accel_request_m_s2"], "k", lw=0.8, label="driver's request")
    ax[1].plot(t, ts["accel_m_s2"], lw=0.8, alpha=0.8, label="vehicle")
    ax[1].set_ylabel("acceleration (m/s$^2$)")
    ax[1].legend(loc="upper left", fontsize="small")
    torque = ts["torque_nm"]
    driver = ts.get("torque_driver_nm")
    if driver is not None:
        ax[2].plot(t, driver[:, :2].sum(axis=1), "k:", lw=0.8, label="driver, front axle")
    ax[2].plot(t, torque[:, :2].sum(axis=1), lw=0.8, label="front axle (sent)")
    ax[2].plot(t, torque[:, 2:].sum(axis=1), lw=0.8, label="rear axle, tau_r (sent)")
    ax[2].set_ylabel("wheel torque (N m)")
    ax[2].legend(loc="upper left", fontsize="small", ncol=3)
    fig.suptitle("Kinematics: speed, acceleration and the torque requests")
    save(fig, "kineeudc")

    # tyreforce: axle forces, their maxima and w1 as a colour map (paper Fig. tyreforce).
    fig, ax = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    fx, fz = ts["fx_n"], ts["fz_n"]
    image = None
    for row, (axle, cols) in enumerate((("front", slice(0, 2)), ("rear", slice(2, 4)))):
        force = fx[:, cols].sum(axis=1)
        fmax = ts["peak_mu"] * fz[:, cols].sum(axis=1)
        a = ax[row]
        a.plot(t, force, "k", lw=0.7, label=f"{axle} axle force")
        a.plot(t, fmax, "r--", lw=0.8, label="maximum force D Fz (truth)")
        a.plot(t, -fmax, "r--", lw=0.8)
        if has_ecu and axle == "rear":
            a.plot(t, 2.0 * ts["est_fmax_rear_n"], "m", lw=0.7, label="maximum force (estimate)")
        lim = 1.1 * float(np.nanmax(np.abs(fmax)))
        a.set_ylim(-lim, lim)
        if has_ecu:
            image = a.imshow(
                w1[np.newaxis, :],
                aspect="auto",
                cmap="Blues",
                vmin=0.0,
                vmax=1.0,
                extent=(float(t[0]), float(t[-1]), -lim, lim),
                origin="lower",
                alpha=0.8,
                zorder=0,
            )
        a.set_ylabel(f"{axle} longitudinal force (N)")
        a.legend(loc="upper left", fontsize="small", ncol=3)
    if image is not None:
        fig.colorbar(image, ax=list(ax), label="TVAL weight $w_1$ (-)", pad=0.01)
        fig.suptitle("Tyre forces with the TVAL weight $w_1$ (white: driver only)")
    save(fig, "tyreforce", list(ax), tight=image is None)

    fig, ax = plt.subplots(figsize=(10, 4))
    _shade(ax, spans)
    for j, name in enumerate(("FL", "FR", "RL", "RR")):
        ax.plot(t, ts["slip"][:, j], lw=0.7, label=name)
    ax.set_ylabel("slip ratio (-)")
    ax.legend(ncol=4, loc="upper left", fontsize="small")
    save(fig, "slip")

    # power and energy (paper Figs. power and energy); a run without ECU is driver-only.
    runs: dict[str, TimeSeries] = dict(baselines or {})
    runs[policy if has_ecu and policy is not None else "passive"] = ts
    curves = [c for c in _POWER_CURVES if c[0] in runs]
    for name, unit, linthresh in (
        ("power", "power (kW)", 1.0),
        ("energy", "cumulative energy (kWh)", 0.01),
    ):
        fig, ax = plt.subplots(figsize=(10, 4.5))
        _shade(ax, spans)
        for run, regen, label, colour, width in curves:
            series = runs[run]
            if name == "power":
                y = series["power_regen_w" if regen else "power_w"] / 1e3
            else:
                y = series["energy_regen_j" if regen else "energy_j"] / 3.6e6
            ax.plot(series["t_s"], y, label=label, color=colour, lw=width)
        ax.set_yscale("symlog", linthresh=linthresh)
        ax.set_ylabel(f"{unit}, symmetric log")
        ax.legend(loc="upper left", fontsize="small", ncol=2)
        save(fig, name)

    if not has_ecu:
        return paths

    d, sd = ts["est_peak_mu"], ts["est_peak_mu_std"]
    fig, ax = plt.subplots(figsize=(10, 4.5))
    _shade(ax, spans)
    ax.fill_between(t, d - sd, d + sd, color="#ff7fbf", alpha=0.5, lw=0, label="+-1 std")
    ax.plot(t, d, color="#c2185b", lw=0.9, label="D estimate")
    ax.step(t, ts["peak_mu"], "k--", where="post", lw=1, label="D (truth)")
    ax.set_ylabel("peak friction D (-)")
    ax.set_ylim(0.0, 1.2)
    ax2 = ax.twinx()
    ax2.plot(t, w1, color="#1f4fb4", lw=0.8, label="$w_1$")
    ax2.set_ylim(0.0, 1.05)
    ax2.set_ylabel("TVAL weight $w_1$ (-)", color="#1f4fb4")
    ax.legend(loc="upper left", fontsize="small", ncol=3)
    save(fig, "paramd", [ax])

    for axle in ("front", "rear"):
        fig, ax = plt.subplots(figsize=(10, 4))
        _shade(ax, spans)
        ax.plot(t, ts[f"mu_{axle}"], "k", lw=0.9, label=f"{axle} friction used (truth)")
        ax.plot(t, ts[f"est_mu_{axle}"], "m", lw=0.7, alpha=0.85, label="estimate")
        ax.set_ylabel(f"{axle} friction coefficient (-)")
        ax.legend(loc="upper left", fontsize="small", ncol=2)
        save(fig, f"{axle}frict")

    fig, ax = plt.subplots(figsize=(10, 4))
    _shade(ax, spans)
    # FMAX_REAR_STD_FINE has a 0.01 N resolution: plot it no lower than that.
    ax.plot(t, np.maximum(ts["est_fmax_rear_std_fine_n"], 0.01), lw=0.8)
    ax.set_yscale("log")
    ax.set_ylabel("std of max. rear force (N)")
    save(fig, "maxF")

    fig, ax = plt.subplots(figsize=(10, 4))
    _shade(ax, spans)
    speed = ts["speed_m_s"]
    ax.plot(t, ts["est_v_crit_m_s"], "r", lw=0.9, label="critical speed $v_{crit}$ (estimate)")
    ax.plot(t, speed, "k", lw=0.9, label="vehicle speed")
    stab = (np.nan_to_num(ts["ecu_req_stability"], nan=1.0) < 0.5) & np.isfinite(ts["est_k_us"])
    if stab.any():
        ax.fill_between(
            t, 0, 1, where=stab, transform=ax.get_xaxis_transform(), color="k", alpha=0.15,
            lw=0, label="TVAL inhibited (stability)",
        )  # fmt: skip
    ax.set_ylim(0.0, 2.0 * float(np.max(speed)) + 1.0)
    ax.set_ylabel("speed (m/s)")
    ax.legend(loc="upper left", fontsize="small", ncol=3)
    save(fig, "critvel")
    return paths
