"""Benchmark: how much of a cycle's tail is the machine's, not the ECU's.

Times a fixed workload of about the ECU cycle's size over and over: one filter
prediction (:meth:`~tval_ecu.core.estimator.model.LongitudinalModel.predict`) of the
same 10,000-particle cloud, reset before every repetition, and one DCEE action
(:func:`~tval_ecu.core.controller.dcee.dcee_action`) on the same belief. The inputs and
the work are identical every time, so the spread of its times (p99.9 against the median)
is what the machine adds: other processes, the hypervisor, caches and clocks. Compare it
with ``tval-ecu timing``'s spread run just before or after: a cycle whose p99.9 / p50
is close to this ratio has no data-dependent tail of its own left.

``--clock-gaps S`` also spins for S seconds doing nothing but read the clock, and
counts the gaps between successive reads: how long the machine takes a running thread
away (another thread on its core, interrupts, or on a VM the host descheduling the
virtual CPU, which the guest may not account as steal time). No cycle can promise a
maximum below the largest gap. Run it alone, and again while something else keeps the
other cores busy: a host that shares the VM's cores shows it there.

Run: ``.venv/bin/python benchmarks/machine_noise.py [--repetitions 5000] [--clock-gaps 60]``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from tval_ecu.core.controller.dcee import DceeInput, dcee_action
from tval_ecu.core.controller.tuning import TvalTuning
from tval_ecu.core.estimator.belief import Belief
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


#: Gaps between clock reads (ns) counted by ``--clock-gaps``.
GAP_THRESHOLDS_NS = (100_000, 1_000_000, 5_000_000, 10_000_000)


def clock_gaps(seconds: float) -> dict[str, float | int]:
    """Spin for ``seconds`` reading ``perf_counter_ns``; count and size the gaps."""
    now = time.perf_counter_ns
    end = now() + round(seconds * 1e9)
    floor = GAP_THRESHOLDS_NS[0]
    gaps: list[int] = []
    reads = 0
    prev = now()
    while prev < end:
        t = now()
        if t - prev > floor:
            gaps.append(t - prev)
        prev = t
        reads += 1
    figures: dict[str, float | int] = {"seconds": seconds, "reads": reads}
    for threshold in GAP_THRESHOLDS_NS:
        figures[f"gaps_over_{threshold // 1000}_us"] = sum(g > threshold for g in gaps)
    figures["largest_gap_us"] = max(gaps, default=0) / 1e3
    return figures


def main() -> None:
    """Time the fixed workload and print (and optionally write) its percentiles."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repetitions", type=int, default=5000)
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--particles", type=int, default=10_000)
    parser.add_argument(
        "--clock-gaps",
        type=float,
        default=0.0,
        metavar="S",
        help="also spin S seconds reading the clock and report its gaps (module docstring)",
    )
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

    belief = Belief(cloud, weights, cloud @ weights)
    dcee_input = DceeInput(200.0, 0.5, fz_r, 0.04, 0.01, limits, max_step, 0.05**2)
    # The default tuning: increments 0, +-1, +-10, +-100 N m, 1000 particles, 4 / 3 steps.
    tuning = TvalTuning()

    def workload() -> None:
        x[:3] = cloud[:3]
        model.predict(x, 200.0, 200.0, fz_f, fz_r, 0.01, out)
        dcee_action(belief, dcee_input, tuning, model)

    times = np.empty(args.warmup + args.repetitions, dtype=np.int64)
    for k in range(times.size):
        t0 = time.perf_counter_ns()
        workload()
        times[k] = time.perf_counter_ns() - t0
    t_us = times[args.warmup :] / 1e3
    p50, p99, p999 = (float(np.percentile(t_us, q)) for q in (50, 99, 99.9))
    figures: dict[str, object] = {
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
    if args.clock_gaps > 0.0:
        gaps = clock_gaps(args.clock_gaps)
        figures["clock_gaps"] = gaps
        counts = ", ".join(
            f"{gaps[f'gaps_over_{t // 1000}_us']} over {t / 1e6:g} ms" for t in GAP_THRESHOLDS_NS
        )
        print(
            f"clock reads for {args.clock_gaps:g} s: {gaps['reads']} reads, gaps {counts}; "
            f"largest {gaps['largest_gap_us']:.0f} us"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=2)


if __name__ == "__main__":
    main()
