"""The belief's figures of a run (sim_bench/learning.py): coverage at the cycle ends, the
quantile bound, the prior box's edge and the detection of silent road changes."""

import math

import numpy as np
import pytest

from sim_bench.learning import (
    CHANGE_MATCH_S,
    belief_figures,
    change_detection_figures,
    learning_figures,
    rising_edges,
)
from sim_bench.scenario import load_scenario
from tests.sim_bench.belief_series import MOVING_TIME_S, series, tick

VEHICLE = load_scenario("short-dry").vehicle


def test_detections_are_attributed_to_the_latest_change_within_the_window():
    fig = change_detection_figures(series())
    changes = {round(c["t_change_s"]): c for c in fig["surface_change_detection"]}
    assert [c["kind"] for c in changes.values()] == [
        "silent",
        "visible",
        "silent",
        "minor",
        "visible",
    ]
    # The silent change at 10 s, detected at 11.2 s.
    assert changes[10]["t_detected_s"] == pytest.approx(11.2)
    assert changes[10]["delay_s"] == pytest.approx(1.2)
    assert changes[10]["d_change_pct"] == pytest.approx(-100 * 0.5 / 1.1)
    # The sensor-visible change at 20 s is detected too: counted apart, no false alarm.
    assert changes[20]["delay_s"] == pytest.approx(0.5)
    assert fig["visible_change_detection_count"] == 1
    # The minor change at 40 s (D -11 %, same sensor state) takes the one at 41 s.
    assert changes[40]["delay_s"] == pytest.approx(1.0)
    assert fig["minor_change_detection_count"] == 1
    # 30 s is missed; nothing detects the visible change at 60 s.
    assert changes[30]["delay_s"] is None and changes[60]["t_detected_s"] is None
    assert fig["silent_change_count"] == 2 and fig["silent_change_missed_count"] == 1
    # The median over 1.2 s and a missed (infinite) change is infinite: None.
    assert fig["silent_change_delay_median_s"] is None
    # 13 s: the 10 s change has its detection already; 55 s: 15 s after the latest change.
    assert fig["change_false_alarm_t_s"] == pytest.approx([13.0, 55.0])
    assert fig["change_detection_count"] == 5 and fig["change_false_alarm_count"] == 2
    assert fig["moving_time_s"] == pytest.approx(MOVING_TIME_S)
    assert fig["change_false_alarms_per_1000_s"] == pytest.approx(2000.0 / MOVING_TIME_S)


def test_median_delay_over_detected_silent_changes():
    fig = change_detection_figures(series(detect_second=True))
    assert fig["silent_change_missed_count"] == 0
    assert fig["silent_change_delay_median_s"] == pytest.approx((1.2 + 1.5) / 2)
    assert fig["change_false_alarm_count"] == 2


def test_a_detection_at_or_beyond_the_window_or_before_any_change_is_a_false_alarm():
    ts = series()
    flag = np.zeros(ts["t_s"].size)
    # At the change's own first tick (not after it), 10 s after it (not less), and
    # 9.9 s after the change at 40 s.
    for t_det in (10.0, 20.0 + CHANGE_MATCH_S, 40.0 + CHANGE_MATCH_S - 0.1):
        flag[tick(t_det) : tick(t_det) + 5] = 1.0
    ts["ecu_est_change_detected"] = flag
    fig = change_detection_figures(ts)
    assert fig["change_false_alarm_t_s"] == pytest.approx([10.0, 30.0])
    changes = {round(c["t_change_s"]): c for c in fig["surface_change_detection"]}
    assert changes[40]["delay_s"] == pytest.approx(CHANGE_MATCH_S - 0.1)
    assert changes[30]["delay_s"] is None  # 30.0 is that change's own first tick


def test_the_rain_sensor_state_of_a_road_from_the_per_tick_sensor_when_not_recorded():
    # The sensor, recorded at each tick's end, at once (its state on the road's last row
    # is the next road's) or 0.5 s late: its state at the start of each road's last tick.
    per_entry = change_detection_figures(series())
    for lag_s in (0.0, 0.5):
        per_tick = change_detection_figures(series(rain_per_entry=False, lag_s=lag_s))
        assert per_tick["surface_change_detection"] == per_entry["surface_change_detection"]
    # Without any sensor record the kinds are unknown, the silent-change figures None.
    ts = series(rain_per_entry=False)
    del ts["rain_sensor"]
    fig = change_detection_figures(ts)
    assert {c["kind"] for c in fig["surface_change_detection"]} == {None}
    assert fig["silent_change_count"] is None and fig["silent_change_delay_median_s"] is None
    assert fig["change_false_alarm_count"] == 2  # the attribution needs no sensor state


def test_without_the_detection_flag_the_detection_figures_are_none():
    ts = series()
    del ts["ecu_est_change_detected"]
    fig = change_detection_figures(ts)
    assert fig["silent_change_count"] == 2
    assert fig["change_false_alarm_count"] is None
    assert fig["silent_change_missed_count"] is None


def test_rising_edges_count_nan_as_clear():
    flag = np.array([np.nan, 1.0, 1.0, 0.0, np.nan, 1.0, 0.0, 1.0])
    assert rising_edges(flag).tolist() == [1, 5, 7]


def test_quantile_bound_prior_edge_and_truth_outside_the_prior_over_moving_time():
    fig = belief_figures(series())
    # Every tenth tick has D below p05: 10 % of the moving ticks with a published p05
    # (the slow ticks, all below it, and the unpublished ones do not count).
    assert fig["d_below_p05_pct"] == pytest.approx(10.0)
    # Another tenth above p95: 80 % within [p05, p95].
    assert fig["d_quantile_90_coverage_pct"] == pytest.approx(80.0)
    assert fig["prior_edge_pct"] == pytest.approx(10.0)
    # The gravel (10-20 s) has its C above the prior box's: 1,000 of 7,800 moving ticks.
    assert fig["truth_outside_prior_pct"] == pytest.approx(100.0 * 1000 / 7800)
    # A run that does not record them has None.
    ts = series()
    for key in ("est_peak_mu_p05", "ecu_est_prior_edge", "surface_C"):
        del ts[key]
    fig = belief_figures(ts)
    assert fig["d_below_p05_pct"] is None and fig["d_quantile_90_coverage_pct"] is None
    assert fig["prior_edge_pct"] is None and fig["truth_outside_prior_pct"] is None


def test_stopping_distance_counts_every_moving_tick_with_a_published_value():
    ts = series()
    ideal = ts["speed_m_s"] ** 2 / (2 * 9.81 * ts["surface_D"])
    n = ts["t_s"].size
    stop = np.where(np.arange(n) % 4 == 0, 0.9, 1.1) * ideal
    stop[:200] = 0.5 * ideal[:200]  # slow: not counted
    stop[4000:6000] = np.nan  # not published: not counted
    ts["est_stop_dist_min_m"] = stop
    assert belief_figures(ts)["stop_dist_min_optimistic_pct"] == pytest.approx(25.0)


def test_interval_coverage_at_the_ends_of_the_cycles_reaching_full_weight():
    fig = learning_figures(series(), VEHICLE)
    assert fig["cycles_reaching_full_weight"] == 4
    assert fig["d_interval_coverage_cycle_end_count"] == 4
    # |z| at the ends 0.5, 1.2, 1.8, 2.5; the fifth cycle (w1 never 1, z = 0) not counted.
    assert fig["d_interval_coverage_cycle_end_pct"] == {
        "68": pytest.approx(25.0),
        "90": pytest.approx(50.0),
        "95": pytest.approx(75.0),
    }
    ends = [c for c in fig["cycles"] if c["t_full_s"] is not None]
    assert all(math.isfinite(c["d_p05_end"]) and c["d_p95_end"] > c["d_p05_end"] for c in ends)
    # learning_figures carries the per-tick and the change figures too.
    assert fig["d_below_p05_pct"] == pytest.approx(10.0)
    assert fig["change_false_alarm_count"] == 2
