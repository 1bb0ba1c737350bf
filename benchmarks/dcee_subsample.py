"""Benchmark: what the DCEE's particle subsample changes, on the beliefs of a real run.

Runs a scenario in the closed loop (ECU internal, lock-step, 10,000 particles by
default). Every cycle the controller's DCEE is evaluated on the configured subsample
(tuning ``[dcee].particles``) as usual, and, for comparison only, also on subsamples of
other sizes and on the whole belief; the run itself uses the configured one, so the
comparison sees the beliefs TVAL really met. Prints, per size: how often the chosen
increment differs from the whole belief's, the median and p99 relative difference of the
energy ratio S2_k / S2_{k+1|k} and of the predicted rear force, how often the energy
switch's thresholds (k_s1, k_s2) would be judged differently, and the time per call.

Run: ``.venv/bin/python benchmarks/dcee_subsample.py [--scenario short-mixed]
[--duration 20] [--sizes 250 500 1000 2000]``. Figures depend on the machine; compare
only numbers from one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from typing import Any
from unittest import mock

import numpy as np

import tval_ecu.core.controller.tval as tval_module
from sim_bench.bus_link import BusOptions
from sim_bench.runner import run_on_bus
from sim_bench.scenario import load_scenario
from tval_ecu.config import default_config, with_particles
from tval_ecu.core.controller.dcee import DceeInput, DceeResult, dcee_action
from tval_ecu.core.controller.tuning import TvalTuning
from tval_ecu.core.estimator.belief import Belief
from tval_ecu.core.estimator.model import LongitudinalModel


def _ratio(r: DceeResult) -> float:
    return r.s2_now_n2 / r.s2_pred_n2 if r.s2_pred_n2 > 0.0 else np.inf


def _side(rho: np.ndarray, tuning: Any) -> np.ndarray:
    """+1 above k_s2 (switch on), -1 below k_s1 (off), 0 in the hysteresis band."""
    return np.where(rho > tuning.k_s2, 1, np.where(rho < tuning.k_s1, -1, 0))


def main() -> None:
    """Run the comparison and print its table (module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="short-mixed")
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--particles", type=int, default=10_000)
    parser.add_argument("--sizes", type=int, nargs="+", default=[250, 500, 1000, 2000])
    parser.add_argument("--json", default=None, help="also write the figures here")
    args = parser.parse_args()

    config = with_particles(default_config(), args.particles)
    tuning = config.step.tuning
    sizes = sorted({*args.sizes, args.particles, tuning.dcee_particles})
    records: dict[int, list[DceeResult]] = {m: [] for m in sizes}
    times: dict[int, list[int]] = {m: [] for m in sizes}

    def compared(
        belief: Belief, inputs: DceeInput, used_tuning: TvalTuning, model: LongitudinalModel
    ) -> DceeResult:
        used = None
        for m in sizes:
            sized = dataclasses.replace(used_tuning, dcee_particles=m)
            t0 = time.perf_counter_ns()
            result = dcee_action(belief, inputs, sized, model)
            times[m].append(time.perf_counter_ns() - t0)
            records[m].append(result)
            if m == used_tuning.dcee_particles:
                used = result
        return used if used is not None else dcee_action(belief, inputs, used_tuning, model)

    scenario = dataclasses.replace(load_scenario(args.scenario), duration_s=args.duration)
    with mock.patch.object(tval_module, "dcee_action", compared):
        run_on_bus(scenario, BusOptions(ecu_config=config))

    full = records[args.particles]
    inc_full = np.array([r.increment_nm for r in full])
    rho_full = np.array([_ratio(r) for r in full])
    force_full = np.array([r.rear_force_n for r in full])
    finite = np.isfinite(rho_full)
    out: dict[str, Any] = {
        "scenario": args.scenario,
        "duration_s": args.duration,
        "particles": args.particles,
        "cycles": len(full),
        "sizes": {},
    }
    print(f"{len(full)} DCEE calls on {args.scenario} ({args.duration} s, N = {args.particles})")
    print(
        "   M  incr. differs  rho rel. diff p50/p99   force rel. diff p50/p99  "
        "switch differs  time p50 us"
    )
    for m in sizes:
        rs = records[m]
        inc = np.array([r.increment_nm for r in rs])
        rho = np.array([_ratio(r) for r in rs])
        force = np.array([r.rear_force_n for r in rs])
        both = finite & np.isfinite(rho)
        rho_rel = np.abs(rho[both] / rho_full[both] - 1.0)
        f_rel = np.abs(force - force_full) / np.maximum(np.abs(force_full), 1.0)
        switch = float(np.mean(_side(rho, tuning) != _side(rho_full, tuning)))
        fig = {
            "increment_differs": float(np.mean(inc != inc_full)),
            "rho_rel_diff_p50": float(np.median(rho_rel)),
            "rho_rel_diff_p99": float(np.percentile(rho_rel, 99)),
            "force_rel_diff_p50": float(np.median(f_rel)),
            "force_rel_diff_p99": float(np.percentile(f_rel, 99)),
            "switch_side_differs": switch,
            "time_p50_us": float(np.median(times[m]) / 1e3),
        }
        out["sizes"][str(m)] = fig
        print(
            f"{m:5d}  {100 * fig['increment_differs']:12.1f}%  "
            f"{100 * fig['rho_rel_diff_p50']:9.2f}% / {100 * fig['rho_rel_diff_p99']:6.1f}%   "
            f"{100 * fig['force_rel_diff_p50']:9.2f}% / {100 * fig['force_rel_diff_p99']:6.1f}%  "
            f"{100 * switch:12.1f}%  {fig['time_p50_us']:10.0f}"
        )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
