r"""Active-learning figures of a bench run with the ECU (the controller issue's acceptance).

Everything here is computed from a run's time series (:mod:`sim_bench.runner`): the
bench's truth (true D, speed, acceleration, tyre loads) against what the ECU published on
the bus (``TVAL_STATUS``, ``TVAL_ESTIMATE``, ``TVAL_SAFETY``, ``TVAL_LEARNING``).

Definitions:

- **Active-learning cycle**: a maximal stretch of ticks with the blend weight
  :math:`w_1 > 0`, from the tick it leaves 0 to the tick it is back at 0. All are
  listed; the per-surface D errors, the identification times and the uncertainty
  reduction count only the cycles in which :math:`w_1` reached 1 (a request that
  flickers for a cycle or two moves :math:`w_1` to 0.01 and back, which is not a
  learning cycle).
- **D error at cycle end**: :math:`(\hat D - D)/D` at the cycle's last tick, D the rear
  tyres' peak at their load (``peak_mu_rear``: the road's D unless the plant's own tyre
  is load-sensitive, ``[plant]``), the peak the ECU learns on the rear wheels.
- **Identification time**: from the first tick with :math:`w_1 = 1` to the first tick
  at or after it with :math:`|\hat D - D| \le 0.05 D` (0 if it already is); cycles in
  which :math:`w_1` never reaches 1 have none, and their time from the cycle start is
  reported instead.
- **Uncertainty reduction**: :math:`1 - \sigma_{F,end} / \sigma_{F,prior}` with
  :math:`\sigma_{F,end}` the published standard deviation of the maximum rear force
  (``FMAX_REAR_STD_FINE``) and :math:`\sigma_{F,prior} = \sigma_{D,prior} F_{z,r}` the
  prior's (D uniform on the prior box, :math:`F_{z,r} = F^*_r / \hat D` at the same
  tick); the variance reduction is reported too, as the paper's -99.998 % reads as one.
- **Calibration at cycle end**: the maximum rear force's error
  :math:`(\hat D - D) F_{z,r}` over its published standard deviation
  :math:`\sigma_{F,end}`. Over many cycles a calibrated belief gives a mean square of
  1 and few cycles beyond 2 or 3 in absolute value; a larger figure means a belief more
  confident than its errors (``docs/controller.md``, "The standard-deviation row").
- **D error after a change**: :math:`(\hat D - D)/D` at ``AFTER_CHANGE_S`` after the
  start and after each surface change (or at the segment's last tick if it is shorter),
  for every policy: it compares TVAL with the passive filter and torque vectoring always on.
- **At a cycle's end** also: the speed, the published D's standard deviation and
  :math:`(\hat D - D)/\sigma_D`, the published ``STOP_DIST_MIN`` and the ideal
  :math:`v^2 / (2 g D)` with the road's D (the rows of a campaign's cycle table).
- **Interval coverage**: the share of the ticks above ``MOVING_SPEED_M_S`` with a
  published D and standard deviation at which the true D lies within the central
  68 / 90 / 95 % interval :math:`\hat D \pm z_p \sigma_D` (a calibrated belief: 68, 90 and
  95 %).
- **Optimistic stopping distance**: the share of those ticks at which the published
  ``STOP_DIST_MIN`` is below the ideal :math:`v^2 / (2 g D)` with the road's D (a 95 %
  bound: at most 5 %).
- **Acceleration error**: the plant's acceleration minus the one the driver's demand
  gives the car, :math:`a_{ref} - g f_{rr} - c_d v |v| / m` (the driver's torques are
  sized for :math:`a_{ref}` with the wheel inertia; rolling resistance and drag act on
  top). Reported while TVAL acts (:math:`w_1 > 0`) and, as the figure's floor, while it
  does not.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from tval_ecu.core.prior import PRIOR_BOX
from tval_ecu.core.vehicle import GRAVITY_M_S2, VehicleParams

FloatArray = npt.NDArray[np.float64]

#: Relative D error within which the road counts as identified.
IDENTIFIED_FRACTION = 0.05
#: Time after the start and after each surface change at which the D error of every
#: policy is compared (the length of one learning cycle, driver to driver, in the paper).
AFTER_CHANGE_S = 2.5

#: Speed (m/s) above which the interval and stopping-distance figures are taken (TVAL's
#: own lowest speed: below it the car is at rest or pulling away).
MOVING_SPEED_M_S = 5.0
#: Central intervals of the belief checked for coverage: name and half-width in std.
COVERAGE_Z = {"68": 0.994457883209753, "90": 1.6448536269514722, "95": 1.959963984540054}

_D_LO, _D_HI = PRIOR_BOX["D"]
PRIOR_D_STD = (_D_HI - _D_LO) / math.sqrt(12.0)


def cycles(weight: FloatArray) -> list[tuple[int, int]]:
    """(first, last) tick index of each stretch with w1 > 0 (NaN counts as 0)."""
    on = np.nan_to_num(weight, nan=0.0) > 0.0
    edges = np.diff(on.astype(np.int8), prepend=0, append=0)
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def expected_accel_m_s2(ts: dict[str, npt.NDArray[Any]], vehicle: VehicleParams) -> FloatArray:
    """Acceleration the driver's demand gives the car (module docstring)."""
    v = ts["speed_m_s"]
    drag = 0.5 * vehicle.air_density_kg_m3 * vehicle.drag_area_m2 * v * np.abs(v)
    result: FloatArray = (
        ts["accel_request_m_s2"]
        - GRAVITY_M_S2 * vehicle.rolling_resistance_coeff
        - drag / vehicle.mass_kg
    )
    return result


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _stats(x: FloatArray) -> dict[str, float | None]:
    if x.size == 0:
        return {"rms": None, "peak": None}
    return {"rms": float(np.sqrt(np.mean(x * x))), "peak": float(np.max(np.abs(x)))}


def belief_figures(ts: dict[str, npt.NDArray[Any]]) -> dict[str, Any]:
    """Interval coverage and optimistic stopping distance (module docstring), in %."""
    v = ts["speed_m_s"]
    d_hat, d_std = ts["est_peak_mu"], ts["est_peak_mu_std"]
    d_true = ts["peak_mu_rear"] if "peak_mu_rear" in ts else ts["surface_D"]
    ok = (v > MOVING_SPEED_M_S) & np.isfinite(d_hat) & np.isfinite(d_std) & (d_std > 0)
    coverage: dict[str, float | None] = {}
    for name, z in COVERAGE_Z.items():
        inside = np.abs(d_hat[ok] - d_true[ok]) <= z * d_std[ok]
        coverage[name] = float(100.0 * inside.mean()) if inside.size else None
    stop = ts["est_stop_dist_min_m"]
    moving = (v > MOVING_SPEED_M_S) & np.isfinite(stop)
    ideal = v[moving] ** 2 / (2.0 * GRAVITY_M_S2 * ts["surface_D"][moving])
    optimistic = stop[moving] < ideal
    return {
        "d_interval_coverage_pct": coverage,
        "stop_dist_min_optimistic_pct": (
            float(100.0 * optimistic.mean()) if optimistic.size else None
        ),
    }


def learning_figures(ts: dict[str, npt.NDArray[Any]], vehicle: VehicleParams) -> dict[str, Any]:
    """The figures above for one run (empty lists where TVAL never acted)."""
    t = ts["t_s"]
    w = np.nan_to_num(ts["ecu_blend_weight"], nan=0.0)
    d_hat = ts["est_peak_mu"]
    d_true = ts["peak_mu_rear"] if "peak_mu_rear" in ts else ts["surface_D"]
    names = ts["surface_names"]
    rel = (d_hat - d_true) / d_true
    out_cycles: list[dict[str, Any]] = []
    for first, last in cycles(w):
        full = np.flatnonzero(w[first : last + 1] >= 1.0)
        ok = np.abs(rel[first : last + 1]) <= IDENTIFIED_FRACTION
        ident_from_full = None
        if full.size:
            after = np.flatnonzero(ok[full[0] :])
            if after.size:
                ident_from_full = float(t[first + full[0] + after[0]] - t[first + full[0]])
        hits = np.flatnonzero(ok)
        fstd = float(ts["est_fmax_rear_std_fine_n"][last])
        fmax = float(ts["est_fmax_rear_n"][last])
        fz = fmax / float(d_hat[last]) if d_hat[last] > 0 else math.nan
        prior_std = PRIOR_D_STD * fz
        reduction = 1.0 - fstd / prior_std if prior_std > 0 else math.nan
        error_n = float(d_hat[last] - d_true[last]) * fz
        speed = float(ts["speed_m_s"][last])
        d_std = float(ts["est_peak_mu_std"][last])
        road_d = float(ts["surface_D"][last])
        out_cycles.append(
            {
                "t_start_s": float(t[first]),
                "t_full_s": float(t[first + full[0]]) if full.size else None,
                "t_end_s": float(t[last]),
                "surface": str(names[int(ts["surface_index"][last])]),
                "d_true": float(d_true[last]),
                "d_end": float(d_hat[last]),
                "d_error_end_pct": float(100.0 * rel[last]),
                "identified_after_full_s": ident_from_full,
                "identified_after_start_s": (
                    float(t[first + hits[0]] - t[first]) if hits.size else None
                ),
                "fmax_rear_std_end_n": fstd,
                "fmax_rear_std_prior_n": prior_std,
                "fmax_rear_std_reduction_pct": float(100.0 * reduction),
                "fmax_rear_var_reduction_pct": float(100.0 * (1.0 - (1.0 - reduction) ** 2)),
                "fmax_rear_error_n": _finite_or_none(error_n),
                "fmax_rear_error_over_std": (_finite_or_none(error_n / fstd) if fstd > 0 else None),
                "speed_end_m_s": speed,
                "d_std_end": _finite_or_none(d_std),
                "d_error_over_std_end": (
                    _finite_or_none(float(d_hat[last] - d_true[last]) / d_std)
                    if d_std > 0
                    else None
                ),
                "stop_dist_min_end_m": _finite_or_none(float(ts["est_stop_dist_min_m"][last])),
                "stop_dist_true_end_m": speed * speed / (2.0 * GRAVITY_M_S2 * road_d),
            }
        )
    err = ts["accel_m_s2"] - expected_accel_m_s2(ts, vehicle)
    active = w > 0.0
    # Inhibited by stability: the check ran (K_us published) and said no.
    stab = (np.nan_to_num(ts["ecu_req_stability"], nan=1.0) < 0.5) & np.isfinite(ts["est_k_us"])
    inhibit_spans = []
    for first, last in cycles(stab.astype(np.float64)):
        inhibit_spans.append(
            {
                "t_start_s": float(t[first]),
                "t_end_s": float(t[last]),
                "surface": str(names[int(ts["surface_index"][first])]),
                "speed_max_m_s": float(np.max(ts["speed_m_s"][first : last + 1])),
                "v_crit_min_m_s": float(np.nanmin(ts["est_v_crit_m_s"][first : last + 1])),
            }
        )
    after_change: list[dict[str, Any]] = []
    after_by_surface: dict[str, float] = {}
    starts = np.concatenate(([0], np.flatnonzero(np.diff(ts["surface_index"])) + 1))
    seg_ends = np.concatenate((starts[1:] - 1, [t.size - 1]))
    for first, last in zip(starts.tolist(), seg_ends.tolist(), strict=True):
        k = min(last, int(np.searchsorted(t, t[first] + AFTER_CHANGE_S - 1e-9)))
        surface = str(names[int(ts["surface_index"][first])])
        err_pct = _finite_or_none(float(100.0 * rel[k]))
        after_change.append(
            {
                "t_change_s": float(t[first]),
                "t_s": float(t[k]),
                "surface": surface,
                "d_error_pct": err_pct,
            }
        )
        if err_pct is not None:
            after_by_surface[surface] = max(after_by_surface.get(surface, 0.0), abs(err_pct))
    by_surface: dict[str, list[float]] = {}
    for c in out_cycles:
        if c["t_full_s"] is not None:
            by_surface.setdefault(c["surface"], []).append(abs(c["d_error_end_pct"]))
    z = np.array(
        [
            c["fmax_rear_error_over_std"]
            for c in out_cycles
            if c["t_full_s"] is not None and c["fmax_rear_error_over_std"] is not None
        ]
    )
    # Cycles that reach w1 = 1 but never identify D count as infinitely slow.
    full_times = [
        math.inf if c["identified_after_full_s"] is None else c["identified_after_full_s"]
        for c in out_cycles
        if c["t_full_s"] is not None
    ]
    return {
        "cycles": out_cycles,
        "cycle_count": len(out_cycles),
        "d_error_end_abs_max_pct_by_surface": {k: max(v) for k, v in by_surface.items()},
        "identified_after_full_median_s": _finite_or_none(
            float(np.median(full_times)) if full_times else math.nan
        ),
        "cycles_reaching_full_weight": len(full_times),
        "fmax_rear_std_reduction_min_pct": min(
            (c["fmax_rear_std_reduction_pct"] for c in out_cycles if c["t_full_s"] is not None),
            default=None,
        ),
        "fmax_rear_error_over_std_abs_max": float(np.max(np.abs(z))) if z.size else None,
        "fmax_rear_error_over_std_mean_square": float(np.mean(z * z)) if z.size else None,
        "accel_error_active_m_s2": _stats(err[active]),
        "accel_error_inactive_m_s2": _stats(err[~active]),
        "active_time_s": float(np.sum(active) * (t[1] - t[0])) if t.size > 1 else 0.0,
        "stability_inhibitions": inhibit_spans,
        "d_error_after_change": after_change,
        "d_error_after_change_abs_max_pct_by_surface": after_by_surface,
        **belief_figures(ts),
    }
