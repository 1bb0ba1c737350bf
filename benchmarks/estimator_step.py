"""Benchmark: the estimator's step at N particles, with and without resampling.

Feeds the filter the sensor data of a bench run (``--ecu none``, so the data do not
depend on the estimator) and times every step with ``perf_counter_ns``. Prints the
median, p99, p99.9 and maximum in microseconds for the steps that resampled and those
that did not, over a natural run (resampling when N_eff < K_o N) and over a run forced
to resample every step (K_o = 1).

Run: ``.venv/bin/python benchmarks/estimator_step.py [--particles 10000]``. Figures depend
on the machine and on what else runs on it; compare only numbers from one run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from sim_bench.runner import run_offline
from sim_bench.scenario import load_scenario
from tval_ecu.core.estimator.filter import (
    EstimatorParams,
    FilterState,
    Measurements,
    ParticleFilter,
)
from tval_ecu.core.estimator.model import LongitudinalModel


def _stream(scenario: str) -> tuple[list[Measurements], np.ndarray, list[str], Any]:
    sc = load_scenario(scenario)
    ts = run_offline(sc).timeseries
    gnss = {round(t * 100): y for t, y in zip(ts["gnss_t_s"], ts["gnss_speed_m_s"], strict=True)}
    wheels: dict[int, tuple[float, float, float, float]] = {
        round(t * 100): (float(y[0]), float(y[1]), float(y[2]), float(y[3]))
        for t, y in zip(ts["wheel_speed_t_s"], ts["wheel_speed_rad_s"], strict=True)
    }
    n = ts["t_s"].size
    meas = [Measurements(gnss.get(k), wheels.get(k)) for k in range(n)]
    rain = [str(ts["rain_sensor_states"][i]) for i in ts["rain_sensor"]]
    return meas, ts["torque_nm"], rain, sc.vehicle


def _run(params: EstimatorParams, stream: Any, steps: int) -> tuple[np.ndarray, np.ndarray]:
    meas, torque, rain, vehicle = stream
    rng = np.random.Generator(np.random.SFC64(0))  # as the ECU's EcuState.initial
    pf = ParticleFilter(LongitudinalModel(vehicle), params)
    state = pf.initialise(FilterState.unstarted(rng), meas[0])
    times, resampled = [], []
    for k in range(1, min(steps, len(meas))):
        u = torque[k - 1]
        t0 = time.perf_counter_ns()
        front_nm, rear_nm = 0.5 * (u[0] + u[1]), 0.5 * (u[2] + u[3])
        est, state = pf.step(state, meas[k], front_nm, rear_nm, 0.01, rain[k - 1])
        times.append(time.perf_counter_ns() - t0)
        resampled.append(est.resampled)
    return np.array(times[50:]) / 1e3, np.array(resampled[50:])


def _stats(t_us: np.ndarray) -> dict[str, float]:
    if t_us.size == 0:
        return {"count": 0}
    return {
        "count": int(t_us.size),
        "median_us": float(np.median(t_us)),
        "p99_us": float(np.percentile(t_us, 99)),
        "p99_9_us": float(np.percentile(t_us, 99.9)),
        "max_us": float(t_us.max()),
    }


def main() -> int:
    """Run the benchmark and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=10_000)
    parser.add_argument("--scenario", default="eudc-mixed")
    parser.add_argument("--steps", type=int, default=6000, help="steps of the natural run")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    stream = _stream(args.scenario)
    natural_t, natural_r = _run(EstimatorParams(n_particles=args.particles), stream, args.steps)
    forced_t, _ = _run(
        EstimatorParams(n_particles=args.particles, resample_threshold=1.0), stream, 2000
    )
    figures = {
        "particles": args.particles,
        "scenario": args.scenario,
        "natural_resampling_fraction": float(natural_r.mean()),
        "natural_no_resampling": _stats(natural_t[~natural_r]),
        "natural_resampling": _stats(natural_t[natural_r]),
        "forced_resampling_every_step": _stats(forced_t),
    }
    print(f"estimator step, N = {args.particles} ({args.scenario} sensor data), microseconds:")
    for key in ("natural_no_resampling", "natural_resampling", "forced_resampling_every_step"):
        s = figures[key]
        if s["count"]:
            print(
                f"  {key:30s} n={s['count']:5d}  median {s['median_us']:7.0f}  p99 "
                f"{s['p99_us']:7.0f}  p99.9 {s['p99_9_us']:7.0f}  max {s['max_us']:7.0f}"
            )
    print(f"  resampled in {100 * figures['natural_resampling_fraction']:.1f} % of natural steps")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
