"""A hand-made time series of a run with the ECU, for the belief's figures (learning.py).

80 s at 10 ms ticks, recorded as the runner does: ``t_s`` the ticks' ends, the road of
the tick's start, the rain sensor at the tick's end, the ECU's status received at the
tick's start. 20 m/s but for the first 2 s at 2 m/s (78 s of moving time), over six
roads (times: the ticks' starts):

====  ========  =====  ===========  ========================================
t_s   road      D      rain sensor  kind of the change
====  ========  =====  ===========  ========================================
0     dry       1.10   dry          (first road)
10    gravel    0.60   dry          silent (-45 %), detected at 11.2 s
20    wet       0.70   rain         sensor-visible, detected at 20.5 s
30    polished  0.45   rain         silent (-36 %), missed (or detected: option)
40    worn      0.40   rain         minor (-11 %), detected at 41 s
60    dry       1.10   dry          sensor-visible, not detected
====  ========  =====  ===========  ========================================

and two false alarms: at 13 s (the 10 s change already has its detection) and at 55 s
(15 s after the latest change). The gravel's C is outside the prior box. The quantiles,
the prior-edge flag and the learning cycles are laid out so that each figure has a round
answer (see the constants below).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tval_ecu.core.prior import PRIOR_BOX

DT_S = 0.01
N = 8000
#: Roads: start (s), name, B, C, D, E, rain sensor.
ROADS = (
    (0.0, "dry", 15.0, 1.6, 1.10, 0.4, "dry"),
    (10.0, "gravel", 10.0, PRIOR_BOX["C"][1] + 0.1, 0.60, 0.6, "dry"),
    (20.0, "wet", 16.0, 1.55, 0.70, 0.2, "rain"),
    (30.0, "polished", 12.0, 1.5, 0.45, 0.1, "rain"),
    (40.0, "worn", 12.0, 1.5, 0.40, 0.1, "rain"),
    (60.0, "dry", 15.0, 1.6, 1.10, 0.4, "dry"),
)
#: Rising edges of the change-detection flag (s); 31.5 only with ``detect_second=True``.
DETECTIONS_S = (11.2, 13.0, 20.5, 41.0, 55.0)
MOVING_TIME_S = 78.0
#: The learning cycles: (first, last) tick with w1 > 0; the last one never reaches 1.
CYCLES = ((2100, 2300), (3100, 3300), (4100, 4300), (5100, 5300), (6100, 6150))
#: (D estimate - D) / D std at the four full cycles' ends: inside the 68 % interval
#: once, the 90 % twice, the 95 % three times. The partial cycle ends at 0 (not counted).
Z_END = (0.5, 1.2, 1.8, 2.5)


def tick(t_s: float) -> int:
    """The index of the tick that starts at ``t_s``."""
    return round(t_s / DT_S)


def series(
    detect_second: bool = False,
    rain_per_entry: bool = True,
    lag_s: float = 0.0,
) -> dict[str, Any]:
    """The time series (module docstring).

    ``detect_second``: the silent change at 30 s detected at 31.5 s. ``rain_per_entry``:
    record ``surface_rain_sensor``; otherwise only the sensor's per-tick ``rain_sensor``,
    which follows each change ``lag_s`` late.
    """
    t = (np.arange(N) + 1) * DT_S
    k = np.arange(N)
    idx = np.zeros(N, dtype=np.int16)
    for i, road in enumerate(ROADS):
        idx[t > road[0] + 1e-9] = i  # the tick starting at the road's start is its first
    params = np.array([road[2:6] for road in ROADS])[idx]
    d_true = params[:, 2]
    speed = np.where(t <= 2.0 + 1e-9, 2.0, 20.0)
    std = np.full(N, 0.02)
    z = np.zeros(N)
    w = np.zeros(N)
    for n_cycle, (first, last) in enumerate(CYCLES):
        full = n_cycle < len(Z_END)
        w[first : last + 1] = 1.0 if full else 0.01
        w[first] = 0.5
        z[last] = Z_END[n_cycle] if full else 0.0
    d_hat = d_true + z * std
    # p05: D above it (a violation) at every tenth tick; p95: D above it at ticks 5 mod
    # 10; neither published at ticks 1000-1499; the slow first 200 ticks all violations.
    p05 = np.where(k % 10 == 0, d_true + 0.01, d_true - 0.05)
    p95 = np.where(k % 10 == 5, d_true - 0.01, d_true + 0.05)
    p05[:200] = d_true[:200] + 0.01
    p05[1000:1500] = np.nan
    p95[1000:1500] = np.nan
    edge = np.zeros(N)
    edge[2000:2780] = 1.0  # 780 of the 7,800 moving ticks: 10 %
    edge[100:200] = 1.0  # slow: not counted
    edge[:50] = np.nan
    flag = np.zeros(N)
    for t_det in (*DETECTIONS_S, *((31.5,) if detect_second else ())):
        flag[tick(t_det) : tick(t_det) + 100] = 1.0  # held 1 s
    flag[:50] = np.nan
    ts: dict[str, Any] = {
        "t_s": t,
        "speed_m_s": speed,
        "ecu_blend_weight": w,
        "est_peak_mu": d_hat,
        "est_peak_mu_std": std,
        "est_peak_mu_p05": p05,
        "est_peak_mu_p95": p95,
        "est_stop_dist_min_m": np.full(N, np.nan),
        "ecu_est_prior_edge": edge,
        "ecu_est_change_detected": flag,
        "surface_B": params[:, 0],
        "surface_C": params[:, 1],
        "surface_D": d_true,
        "surface_E": params[:, 3],
        "surface_names": np.array([road[1] for road in ROADS]),
        "surface_index": idx,
        "est_fmax_rear_std_fine_n": np.full(N, 10.0),
        "est_fmax_rear_n": d_hat * 4000.0,
        "accel_m_s2": np.zeros(N),
        "accel_request_m_s2": np.zeros(N),
        "ecu_req_stability": np.ones(N),
        "est_k_us": np.zeros(N),
        "est_v_crit_m_s": np.full(N, np.inf),
    }
    states = ("dry", "rain", "snow")
    if rain_per_entry:
        ts["surface_rain_sensor"] = np.array([road[6] for road in ROADS])
    else:
        code = np.zeros(N, dtype=np.int8)
        for road in ROADS:
            code[t >= road[0] + lag_s - 1e-9] = states.index(road[6])  # at the tick's end
        ts["rain_sensor"] = code
        ts["rain_sensor_states"] = np.array(states)
    return ts
