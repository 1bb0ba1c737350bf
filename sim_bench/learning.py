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
  :math:`v^2 / (2 g D)` with the road's D, and the published 5 % and 95 % quantiles of
  D (the rows of a campaign's cycle table).
- **Interval coverage**: the share of the ticks above ``MOVING_SPEED_M_S`` with a
  published D and standard deviation at which the true D lies within the central
  68 / 90 / 95 % interval :math:`\hat D \pm z_p \sigma_D` (a calibrated belief: 68, 90 and
  95 %).
- **Interval coverage at cycle ends**: over the cycles that reach :math:`w_1 = 1` and
  have a published standard deviation at their last tick, the share whose cycle-end
  error :math:`|\hat D - D|` is within :math:`z_p \sigma_D` (68 / 90 / 95 %).
- **Optimistic stopping distance**: the share of the ticks above ``MOVING_SPEED_M_S``
  with a published ``STOP_DIST_MIN`` (computed by the ECU from its 5 % quantile of D) at
  which it is below the ideal :math:`v^2 / (2 g D)` with the road's D (a 95 % bound: at
  most 5 %).
- **Quantile bound**: the share of the ticks above ``MOVING_SPEED_M_S`` with a published
  5 % quantile :math:`D_{05}` (``est_peak_mu_p05``) at which the true D is below it (a
  calibrated 5 % quantile: about 5 %; the target is at most 5 %), and the share of those
  with both quantiles published at which :math:`D_{05} \le D \le D_{95}` (about 90 %).
- **Prior edge**: the share of the ticks above ``MOVING_SPEED_M_S`` with a published
  status at which the ECU flags its belief at the prior box's edge
  (``ecu_est_prior_edge``), and the share of the ticks above ``MOVING_SPEED_M_S`` at
  which the road's Magic Formula set (``surface_B`` .. ``surface_E``) has a parameter
  outside the estimator's prior box (:data:`tval_ecu.core.prior.PRIOR_BOX`), where no
  particle can follow it.
- **Silent change**: a surface change at which the rain/light sensor's state of the road
  stays the same and the road's D changes by at least ``SILENT_CHANGE_FRACTION`` of the
  old one. A change with another sensor state is *sensor-visible*; one with the same
  state and a smaller change of D is *minor*. The sensor's state of a road is
  ``surface_rain_sensor`` (per schedule entry) where the run recorded it, else what the
  sensor reported (``rain_sensor``, recorded at each tick's end) at the start of the
  road's last tick. Times here are the ticks' starts (``t_s`` less one tick): a change
  at the scenario's time, a detection when the bench received the status frame.
- **Change detection**: a tick at which ``ecu_est_change_detected`` rises to 1 (the ECU
  holds it 1 s after each detection of a road change the rain sensor did not report).
  Each detection goes to the latest surface change strictly before it if that change is
  less than ``CHANGE_MATCH_S`` earlier and has no detection yet; every other detection is
  a false alarm. A silent change's *delay* is from the change to its detection; one with
  none is *missed* and counts as infinitely late in the median (reported as None where
  the median is infinite). False alarms are also given per 1,000 s of the time above
  ``MOVING_SPEED_M_S`` (targets: a median delay of at most 2 s, at most one false alarm
  per 1,000 s).
- **Acceleration error**: the plant's acceleration minus the one the driver's demand
  gives the car, :math:`a_{ref} - g f_{rr} - c_d v |v| / m` (the driver's torques are
  sized for :math:`a_{ref}` with the wheel inertia; rolling resistance and drag act on
  top). Reported while TVAL acts (:math:`w_1 > 0`) and, as the figure's floor, while it
  does not.
"""

from __future__ import annotations

import bisect
import math
from typing import Any

import numpy as np
import numpy.typing as npt

from tval_ecu.core.prior import PRIOR_BOX, TYRE_PARAMETER_NAMES
from tval_ecu.core.vehicle import GRAVITY_M_S2, VehicleParams

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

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

#: Relative change of the road's D, :math:`|D_{new} - D_{old}| / D_{old}`, from which a
#: change the rain sensor does not see counts as a silent change.
SILENT_CHANGE_FRACTION = 0.25
#: Longest time (s) from a surface change to a detection attributed to it.
CHANGE_MATCH_S = 10.0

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


def _share_pct(mask: BoolArray) -> float | None:
    """Share of True in ``mask`` (%), None for an empty one."""
    return float(100.0 * np.mean(mask)) if mask.size else None


def _true_d(ts: dict[str, npt.NDArray[Any]]) -> FloatArray:
    """The D the ECU's belief is compared with: the rear tyres' peak, else the road's."""
    d: FloatArray = ts["peak_mu_rear"] if "peak_mu_rear" in ts else ts["surface_D"]
    return d


def _flag_set(flag: npt.NDArray[Any]) -> BoolArray:
    """A recorded 0/1 flag as booleans (NaN: not published, counts as clear)."""
    on: BoolArray = np.nan_to_num(flag, nan=0.0) >= 0.5
    return on


def rising_edges(flag: npt.NDArray[Any]) -> npt.NDArray[np.intp]:
    """Tick indices at which a recorded 0/1 flag is set and was not on the tick before.

    NaN (not yet published) counts as clear, so a flag set in the first frame rises there.
    """
    on = _flag_set(flag)
    before = np.concatenate(([False], on[:-1]))
    edges: npt.NDArray[np.intp] = np.flatnonzero(on & ~before)
    return edges


def segments(surface_index: npt.NDArray[Any]) -> list[tuple[int, int]]:
    """(first, last) tick index of each stretch on one schedule entry (``surface_index``)."""
    starts = np.concatenate(([0], np.flatnonzero(np.diff(surface_index)) + 1)).astype(int)
    ends = np.concatenate((starts[1:] - 1, [surface_index.size - 1])).astype(int)
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def segment_rain_sensor(
    ts: dict[str, npt.NDArray[Any]], spans: list[tuple[int, int]]
) -> list[str] | None:
    """The rain/light sensor's state of the road of each segment (module docstring).

    ``ts["surface_rain_sensor"]`` (one state per schedule entry, indexed by
    ``surface_index``) where the run recorded it, else the state the sensor reported at
    the start of the segment's last tick (``rain_sensor`` codes into
    ``rain_sensor_states``, each recorded at its tick's end: the code of the tick before);
    None where the run has neither.
    """
    idx = ts["surface_index"]
    if "surface_rain_sensor" in ts:
        per_entry = ts["surface_rain_sensor"]
        return [str(per_entry[int(idx[first])]) for first, _ in spans]
    if "rain_sensor" in ts and "rain_sensor_states" in ts:
        states, code = ts["rain_sensor_states"], ts["rain_sensor"]
        return [str(states[int(code[max(last - 1, 0)])]) for _, last in spans]
    return None


def _stats(x: FloatArray) -> dict[str, float | None]:
    if x.size == 0:
        return {"rms": None, "peak": None}
    return {"rms": float(np.sqrt(np.mean(x * x))), "peak": float(np.max(np.abs(x)))}


def _outside_prior(ts: dict[str, npt.NDArray[Any]]) -> BoolArray | None:
    """Ticks at which the road's B, C, D or E is outside ``PRIOR_BOX`` (None: not recorded)."""
    keys = [f"surface_{name}" for name in TYRE_PARAMETER_NAMES]
    if any(k not in ts for k in keys):
        return None
    outside = np.zeros(ts[keys[0]].shape, dtype=bool)
    for name, key in zip(TYRE_PARAMETER_NAMES, keys, strict=True):
        lo, hi = PRIOR_BOX[name]
        outside |= (ts[key] < lo) | (ts[key] > hi)
    return outside


def belief_figures(ts: dict[str, npt.NDArray[Any]]) -> dict[str, Any]:
    """Per-tick calibration and bound figures (module docstring), in %.

    Returns
    -------
    dict
        ``d_interval_coverage_pct`` (68 / 90 / 95), ``stop_dist_min_optimistic_pct``,
        ``d_below_p05_pct`` (true D below the published 5 % quantile),
        ``d_quantile_90_coverage_pct`` (true D within [5 %, 95 %] quantiles),
        ``prior_edge_pct`` (belief flagged at the prior box's edge) and
        ``truth_outside_prior_pct`` (the road's Magic Formula outside the prior box), each
        over the ticks above ``MOVING_SPEED_M_S`` where its inputs are published; None
        where there are none (or the run did not record the series).
    """
    v = ts["speed_m_s"]
    moving = v > MOVING_SPEED_M_S
    d_hat, d_std = ts["est_peak_mu"], ts["est_peak_mu_std"]
    d_true = _true_d(ts)
    ok = moving & np.isfinite(d_hat) & np.isfinite(d_std) & (d_std > 0)
    coverage: dict[str, float | None] = {}
    for name, z in COVERAGE_Z.items():
        coverage[name] = _share_pct(np.abs(d_hat[ok] - d_true[ok]) <= z * d_std[ok])
    stop = ts["est_stop_dist_min_m"]
    published = moving & np.isfinite(stop)
    ideal = v[published] ** 2 / (2.0 * GRAVITY_M_S2 * ts["surface_D"][published])
    below_p05 = quantile_90 = None
    if "est_peak_mu_p05" in ts:
        p05 = ts["est_peak_mu_p05"]
        with_p05 = moving & np.isfinite(p05)
        below_p05 = _share_pct(d_true[with_p05] < p05[with_p05])
        if "est_peak_mu_p95" in ts:
            p95 = ts["est_peak_mu_p95"]
            both = with_p05 & np.isfinite(p95)
            quantile_90 = _share_pct((p05[both] <= d_true[both]) & (d_true[both] <= p95[both]))
    edge = None
    if "ecu_est_prior_edge" in ts:
        flag = ts["ecu_est_prior_edge"]
        status = moving & np.isfinite(flag)
        edge = _share_pct(flag[status] >= 0.5)
    outside = _outside_prior(ts)
    return {
        "d_interval_coverage_pct": coverage,
        "stop_dist_min_optimistic_pct": _share_pct(stop[published] < ideal),
        "d_below_p05_pct": below_p05,
        "d_quantile_90_coverage_pct": quantile_90,
        "prior_edge_pct": edge,
        "truth_outside_prior_pct": None if outside is None else _share_pct(outside[moving]),
    }


def change_detection_figures(ts: dict[str, npt.NDArray[Any]]) -> dict[str, Any]:
    """Silent changes, their detection delays and the false alarms (module docstring).

    Returns
    -------
    dict
        ``surface_change_detection``: one entry per surface change (``t_change_s``,
        ``surface_from``/``_to``, ``d_from``/``_to``, ``d_change_pct``,
        ``rain_sensor_from``/``_to``, ``kind``: silent, visible or minor (None where the
        sensor's state is unknown), ``t_detected_s`` and ``delay_s``: the detection
        attributed to it, None if none); ``moving_time_s``; ``silent_change_count``,
        ``silent_change_missed_count``, ``silent_change_delay_median_s`` (missed ones
        infinite; None if there is none or the median is infinite);
        ``change_detection_count`` (rising edges), ``visible_change_detection_count``,
        ``minor_change_detection_count``, ``change_false_alarm_count``,
        ``change_false_alarm_t_s`` and ``change_false_alarms_per_1000_s`` (per 1,000 s of
        moving time). The detection figures are None where the run did not record
        ``ecu_est_change_detected``, the silent-change counts where the sensor's state of
        the roads is unknown.
    """
    t = ts["t_s"]
    names = ts["surface_names"]
    idx = ts["surface_index"]
    d_road = ts["surface_D"]
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    moving_time_s = float(np.sum(ts["speed_m_s"] > MOVING_SPEED_M_S) * dt)
    t_start = t - dt  # the ticks' starts
    spans = segments(idx)
    rain = segment_rain_sensor(ts, spans)
    changes: list[dict[str, Any]] = []
    for i in range(1, len(spans)):
        first, prev_last = spans[i][0], spans[i - 1][1]
        d_old, d_new = float(d_road[prev_last]), float(d_road[first])
        rel = abs(d_new - d_old) / d_old if d_old > 0 else math.inf
        kind = None
        if rain is not None:
            if rain[i] != rain[i - 1]:
                kind = "visible"
            else:
                kind = "silent" if rel >= SILENT_CHANGE_FRACTION else "minor"
        changes.append(
            {
                "t_change_s": float(t_start[first]),
                "surface_from": str(names[int(idx[prev_last])]),
                "surface_to": str(names[int(idx[first])]),
                "d_from": d_old,
                "d_to": d_new,
                "d_change_pct": _finite_or_none(100.0 * (d_new - d_old) / d_old)
                if d_old > 0
                else None,
                "rain_sensor_from": None if rain is None else rain[i - 1],
                "rain_sensor_to": None if rain is None else rain[i],
                "kind": kind,
                "t_detected_s": None,
                "delay_s": None,
            }
        )
    silent = [c for c in changes if c["kind"] == "silent"]
    out: dict[str, Any] = {
        "surface_change_detection": changes,
        "moving_time_s": moving_time_s,
        "silent_change_count": None if rain is None else len(silent),
        "silent_change_missed_count": None,
        "silent_change_delay_median_s": None,
        "change_detection_count": None,
        "visible_change_detection_count": None,
        "minor_change_detection_count": None,
        "change_false_alarm_count": None,
        "change_false_alarm_t_s": None,
        "change_false_alarms_per_1000_s": None,
    }
    if "ecu_est_change_detected" not in ts:
        return out
    t_change = [c["t_change_s"] for c in changes]
    false_alarms: list[float] = []
    edges = rising_edges(ts["ecu_est_change_detected"])
    for j in edges.tolist():
        t_det = float(t_start[j])
        m = bisect.bisect_left(t_change, t_det) - 1  # the latest change strictly before
        if m >= 0 and t_det - t_change[m] < CHANGE_MATCH_S and changes[m]["t_detected_s"] is None:
            changes[m]["t_detected_s"] = t_det
            changes[m]["delay_s"] = t_det - t_change[m]
        else:
            false_alarms.append(t_det)
    detected = [c for c in changes if c["t_detected_s"] is not None]
    out.update(
        change_detection_count=int(edges.size),
        visible_change_detection_count=sum(1 for c in detected if c["kind"] == "visible"),
        minor_change_detection_count=sum(1 for c in detected if c["kind"] == "minor"),
        change_false_alarm_count=len(false_alarms),
        change_false_alarm_t_s=false_alarms,
        change_false_alarms_per_1000_s=(
            1000.0 * len(false_alarms) / moving_time_s if moving_time_s > 0 else None
        ),
    )
    if rain is not None:
        delays = [math.inf if c["delay_s"] is None else c["delay_s"] for c in silent]
        out["silent_change_missed_count"] = sum(1 for c in silent if c["delay_s"] is None)
        out["silent_change_delay_median_s"] = (
            _finite_or_none(float(np.median(delays))) if delays else None
        )
    return out


def learning_figures(ts: dict[str, npt.NDArray[Any]], vehicle: VehicleParams) -> dict[str, Any]:
    """The figures above for one run (empty lists where TVAL never acted)."""
    t = ts["t_s"]
    w = np.nan_to_num(ts["ecu_blend_weight"], nan=0.0)
    d_hat = ts["est_peak_mu"]
    d_true = _true_d(ts)
    names = ts["surface_names"]
    rel = (d_hat - d_true) / d_true
    nan = np.full(t.shape, np.nan)
    p05, p95 = ts.get("est_peak_mu_p05", nan), ts.get("est_peak_mu_p95", nan)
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
                "d_p05_end": _finite_or_none(float(p05[last])),
                "d_p95_end": _finite_or_none(float(p95[last])),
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
    for first, last in segments(ts["surface_index"]):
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
    z_d = np.array(
        [
            c["d_error_over_std_end"]
            for c in out_cycles
            if c["t_full_s"] is not None and c["d_error_over_std_end"] is not None
        ]
    )
    coverage_end = {name: _share_pct(np.abs(z_d) <= zp) for name, zp in COVERAGE_Z.items()}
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
        "d_interval_coverage_cycle_end_pct": coverage_end,
        "d_interval_coverage_cycle_end_count": int(z_d.size),
        "accel_error_active_m_s2": _stats(err[active]),
        "accel_error_inactive_m_s2": _stats(err[~active]),
        "active_time_s": float(np.sum(active) * (t[1] - t[0])) if t.size > 1 else 0.0,
        "stability_inhibitions": inhibit_spans,
        "d_error_after_change": after_change,
        "d_error_after_change_abs_max_pct_by_surface": after_by_surface,
        **belief_figures(ts),
        **change_detection_figures(ts),
    }
