"""Benchmark: how much of a cycle's tail is the machine's, not the ECU's.

Times a fixed workload of about the ECU cycle's size over and over: one filter
prediction (:meth:`~tval_ecu.core.estimator.model.LongitudinalModel.predict`) of the
same 10,000-particle cloud, reset before every repetition, and one DCEE action
(:func:`~tval_ecu.core.controller.dcee.dcee_action`) on the same belief. The inputs and
the work are identical every time, so the spread of its times (p99.9 against the median)
is what the machine adds: other processes, the hypervisor, caches and clocks. Compare it
with ``tval-ecu timing``'s spread run just before or after: a cycle whose p99.9 / p50
is close to this ratio has no data-dependent tail of its own left.

Run: ``.venv/bin/python benchmarks/machine_noise.py [--repetitions 5000]``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from tval_ecu.core.controller.dcee import dcee_action
from tval_ecu.core.estimator.model import LongitudinalModel, PredictOutput
from tval_ecu.core.prior import PRIOR_BOX
from tval_ecu.vehicle import load_vehicle


def _cloud(n: int, speed_m_s: float, radius_m: float) -> np.ndarray:
    """A diffuse belief at ``speed_m_s``: parameters over the prior box, states near it."""
    rng = np.random.default_rng(0)
    box = np.array(list(PRIOR_BOX.values()))
    x = np.empty((7, n))
    x[0] = speed_m_s + 0.1 * rng.standard_normal(n)
    x[1] = x[0] / radius_m * (1.0 + 0.01 * rng.standard_normal(n))
    x[2] = x[0] / radius_m * (1.0 + 0.03 * rng.standard_normal(n))
    x[3:] = box[3:, 0:1] + (box[3:, 1:2] - box[3:, 0:1]) * rng.random((4, n))
    return x


def main() -> None:
    """Time the fixed workload and print (and optionally write) its percentiles."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repetitions", type=int, default=5000)
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--particles", type=int, default=10_000)
    parser.add_argument("--json", default=None, help="also write the figures here")
    args = parser.parse_args()

    vehicle = load_vehicle()
    model = LongitudinalModel(vehicle)
    n = args.particles
    cloud = _cloud(n, 12.0, model.radius_m)
    weights = np.full(n, 1.0 / n)
    x = cloud.copy()
    out = PredictOutput(np.empty(n), np.empty(n), np.empty(n))
    fz_f, fz_r = model.wheel_loads_n(0.0)
    limits = (-vehicle.max_brake_torque_nm, vehicle.max_drive_torque_nm)
    max_step = vehicle.max_torque_rate_nm_s * 0.01

    def workload() -> None:
        x[:3] = cloud[:3]
        model.predict(x, 200.0, 200.0, fz_f, fz_r, 0.01, out)
        dcee_action(
            cloud, weights, model, 200.0, 0.5, fz_r, 0.04, 0.01,
            (0.0, 1.0, -1.0, 10.0, -10.0, 100.0, -100.0), limits, max_step, 0.05**2,
            1000, 4, 3,
        )  # fmt: skip

    times = np.empty(args.warmup + args.repetitions, dtype=np.int64)
    for k in range(times.size):
        t0 = time.perf_counter_ns()
        workload()
        times[k] = time.perf_counter_ns() - t0
    t_us = times[args.warmup :] / 1e3
    p50, p99, p999 = (float(np.percentile(t_us, q)) for q in (50, 99, 99.9))
    figures = {
        "repetitions": int(t_us.size),
        "p50_us": p50,
        "p99_us": p99,
        "p999_us": p999,
        "max_us": float(t_us.max()),
        "p999_over_p50": p999 / p50,
    }
    print(
        f"fixed workload ({n} particles: one prediction and one DCEE action), "
        f"{t_us.size} repetitions: p50 {p50:.0f} us, p99 {p99:.0f}, p99.9 {p999:.0f}, "
        f"max {t_us.max():.0f}; p99.9 / p50 = {p999 / p50:.2f}"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=2)


if __name__ == "__main__":
    main()
