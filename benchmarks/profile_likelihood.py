"""Diagnostic: which peak frictions D the data of one learning cycle can tell apart.

Reads a bench run's ``timeseries.npz`` (``tval-bench run ... --out DIR``) and, for every
cycle in ``[T0, T1)``, predicts the two axles' wheel speeds one cycle ahead with the
estimator's wheel model (``LongitudinalModel.predict``; quasi-static loads from the
recorded acceleration, not the estimator's body model), started from the plant's true
states at the cycle's start and driven by the torques the plant applied over it. For
each D it searches a grid of (B, C, E) inside the prior box (B step 0.25, C step 0.02, E
step 0.1 from ``--e-min``, -3 by default rather than the box's -12, up to ``--e-max``)
for the smallest sum of squared errors against the plant's true (noise-free) wheel
speeds, and prints it in nats of the filter's likelihood: each axle's mean of two wheel
speeds, noise variance 0.5 (rad/s)^2 per wheel, so 0.25 for the mean; 0 for the best D.

A flat profile over a range of D means that no filter can learn D within that range from
these data, whatever its particles do; a profile whose minimum is not at the truth
shows a mismatch between the estimator's model and the plant. (``docs/controller.md``,
"The prior's E", has the figures of seed 5's 270 s wet cycle of eudc-mixed.)

Run: ``.venv/bin/python benchmarks/profile_likelihood.py DIR T0 T1 [--e-max 2.0]
[--d 0.68,0.70,0.72,0.80,0.90,1.0] [--truth B C D E]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import numpy.typing as npt

from sim_bench.report import read_timeseries
from tval_ecu.core.estimator.model import LongitudinalModel
from tval_ecu.core.prior import PRIOR_BOX
from tval_ecu.vehicle import load_vehicle

FloatArray = npt.NDArray[np.float64]

#: Variance of an axle's mean of two wheel speeds, (rad/s)^2 (the filter's 0.5 per wheel).
AXLE_VARIANCE_RAD2_S2 = 0.25


def sum_squared_errors(
    run: dict[str, FloatArray], cycles: npt.NDArray[np.intp], model: LongitudinalModel,
    b: FloatArray, c: FloatArray, d: FloatArray, e: FloatArray,
) -> FloatArray:  # fmt: skip
    r"""Per parameter set, :math:`\sum_k \sum_{axle} (\hat\omega_{k+1|k} - \omega_{k+1})^2`.

    Row k of the time series holds the state at :math:`t_k`; row k + 1 the torque the
    plant applied over :math:`[t_k, t_{k+1})` and the state at its end.
    """
    n = b.size
    omega = run["omega_rad_s"]
    cost = np.zeros(n)
    for k in cycles:
        x = np.empty((7, n))
        x[0] = run["speed_m_s"][k]
        x[1] = omega[k][:2].mean()
        x[2] = omega[k][2:].mean()
        x[3], x[4], x[5], x[6] = b, c, d, e
        torque = run["torque_nm"][k + 1]
        fz_f, fz_r = model.wheel_loads_n(float(run["accel_m_s2"][k]))
        front, rear = 0.5 * (torque[0] + torque[1]), 0.5 * (torque[2] + torque[3])
        model.predict(x, front, rear, fz_f, fz_r, float(run["t_s"][k + 1] - run["t_s"][k]))
        cost += (x[1] - omega[k + 1][:2].mean()) ** 2 + (x[2] - omega[k + 1][2:].mean()) ** 2
    return cost


def main() -> None:
    """Print the profile over D for the window given on the command line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a bench run's output folder")
    parser.add_argument("t0", type=float, help="first cycle (s)")
    parser.add_argument("t1", type=float, help="end of the window (s)")
    parser.add_argument("--e-min", type=float, default=-3.0)
    parser.add_argument("--e-max", type=float, default=PRIOR_BOX["E"][1])
    parser.add_argument("--d", default="0.68,0.70,0.72,0.74,0.80,0.85,0.90,1.0")
    parser.add_argument("--truth", type=float, nargs=4, metavar=("B", "C", "D", "E"))
    args = parser.parse_args()

    run = read_timeseries(args.run)
    t = run["t_s"]
    cycles = np.flatnonzero((t >= args.t0) & (t < args.t1) & (np.arange(t.size) < t.size - 1))
    model = LongitudinalModel(load_vehicle())
    (b_lo, b_hi), (c_lo, c_hi), e_lo = PRIOR_BOX["B"], PRIOR_BOX["C"], PRIOR_BOX["E"][0]
    grid = np.array(
        np.meshgrid(
            np.arange(b_lo, b_hi + 1e-9, 0.25),
            np.arange(c_lo, c_hi + 1e-9, 0.02),
            np.arange(max(e_lo, args.e_min), args.e_max + 1e-9, 0.1),
            indexing="ij",
        )
    ).reshape(3, -1)
    print(f"{cycles.size} cycles, {grid.shape[1]} (B, C, E) per D, E {args.e_min}..{args.e_max}")
    if args.truth is not None:
        truth = [np.array([v]) for v in args.truth]
        sse = sum_squared_errors(run, cycles, model, *truth)[0]
        print(f"truth {args.truth}: SSE {sse:.4f} (rad/s)^2")
    rows = []
    for d in (float(v) for v in args.d.split(",")):
        sse = sum_squared_errors(
            run, cycles, model, grid[0], grid[1], np.full(grid.shape[1], d), grid[2]
        )
        i = int(np.argmin(sse))
        rows.append((d, float(sse[i]), grid[:, i]))
    best = min(r[1] for r in rows)
    for d, sse, (b, c, e) in rows:
        nats = (sse - best) / (2.0 * AXLE_VARIANCE_RAD2_S2)
        print(f"D {d:.3f}: SSE {sse:.4f}, {nats:+.1f} nats; best B {b:.2f} C {c:.2f} E {e:.2f}")


if __name__ == "__main__":
    main()
