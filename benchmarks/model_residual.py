"""Diagnostic: the estimator's one-step model error on a bench run, with the true tyre.

Reads a bench run's ``timeseries.npz`` (``tval-bench run ... --out DIR``) and, for every
10 ms cycle, predicts the axles' mean wheel speeds one cycle ahead with the estimator's
model (``LongitudinalModel.predict``), started from the plant's true states at the
cycle's start, with the road's true Magic Formula and the torques the ECU commanded
over the cycle. The residual, predicted minus true (noise-free) wheel speed, is model
error alone: the filter's likelihood treats it as part of the sensors' white noise
(0.5 (rad/s)^2 per wheel, sd 0.5 rad/s for an axle's mean), so a residual with a mean,
or correlated from cycle to cycle, biases D and makes the belief overconfident.

Variants, each printed as the residual's mean, sd and lag-1 autocorrelation and its
integrated autocorrelation time (cycles), over the moving cycles (v > 5 m/s) and over
those in which TVAL acted (blend weight > 0):

- ``1 step, quasi-static``: one 10 ms step, the loads the steady state of the true
  acceleration of the previous cycle;
- ``1 step, body model``: the loads of :mod:`tval_ecu.core.estimator.loads`, driven
  along the run by the friction the prediction used (the estimator's default);
- ``N sub-steps, quasi-static``;
- ``N sub-steps, body model``: the same in N sub-steps (``[estimator] substeps_tval``);
- ``N sub-steps, true loads``: the plant's loads, the mean of the cycle's two ends.

Run: ``.venv/bin/python benchmarks/model_residual.py DIR [--substeps 5]``.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt

from sim_bench.report import read_timeseries
from tval_ecu.core.estimator.filter import BODY_SUBSTEPS
from tval_ecu.core.estimator.loads import STATIC, SuspensionModel
from tval_ecu.core.estimator.model import LongitudinalModel
from tval_ecu.vehicle import load_vehicle

FloatArray = npt.NDArray[np.float64]
#: Loads (front, rear per wheel, N) for cycle k from the run, given the previous
#: cycle's predicted friction (front, rear).
Loads = Callable[[int, tuple[float, float]], tuple[float, float]]


def residuals(
    run: dict[str, FloatArray], model: LongitudinalModel, loads: Loads, substeps: int
) -> FloatArray:
    """Per cycle k, the predicted minus true axle wheel speeds at k + 1, (n - 1, 2).

    Row k of the time series holds the state at t_k; row k + 1 the torque over
    [t_k, t_{k+1}) and the state at its end.
    """
    omega = run["omega_rad_s"]
    torque = run["torque_cmd_nm"]
    t = run["t_s"]
    surface = np.stack([run[f"surface_{p}"] for p in "BCDE"])
    n = t.size
    out = np.empty((n - 1, 2))
    x = np.empty((7, 1))
    mu = (0.0, 0.0)
    for k in range(n - 1):
        x[0, 0] = run["speed_m_s"][k]
        x[1, 0] = omega[k, :2].mean()
        x[2, 0] = omega[k, 2:].mean()
        x[3:, 0] = surface[:, k + 1]
        u = torque[k + 1]
        fz_f, fz_r = loads(k, mu)
        pred = model.predict(
            x, 0.5 * (u[0] + u[1]), 0.5 * (u[2] + u[3]), fz_f, fz_r,
            float(t[k + 1] - t[k]), substeps=substeps,
        )  # fmt: skip
        mu = (float(pred.mu_front[0]), float(pred.mu_rear[0]))
        out[k, 0] = x[1, 0] - omega[k + 1, :2].mean()
        out[k, 1] = x[2, 0] - omega[k + 1, 2:].mean()
    return out


def autocorrelation_time(r: FloatArray, max_lag: int = 200) -> tuple[float, float]:
    """Lag-1 autocorrelation and the integrated autocorrelation time 1 + 2 sum rho_k.

    The sum stops at the first negative rho_k (Geyer's initial positive sequence, in its
    simplest form) or at ``max_lag``.
    """
    d = r - r.mean()
    var = float(d @ d) / d.size
    if var == 0.0:
        return 0.0, 1.0
    rho = [float(d[:-k] @ d[k:]) / d.size / var for k in range(1, max_lag + 1)]
    tau = 1.0
    for value in rho:
        if value < 0.0:
            break
        tau += 2.0 * value
    return rho[0], tau


def main() -> None:
    """Print the residual's figures for each variant."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a bench run's output folder")
    parser.add_argument("--substeps", type=int, default=5)
    args = parser.parse_args()
    run = read_timeseries(args.run)
    vehicle = load_vehicle()
    model = LongitudinalModel(vehicle)
    suspension = SuspensionModel(vehicle)
    accel, fz = run["accel_m_s2"], run["fz_n"]
    dt_s = float(run["t_s"][1] - run["t_s"][0])

    def quasi_static(k: int, _mu: tuple[float, float]) -> tuple[float, float]:
        return model.wheel_loads_n(float(accel[k]))

    def true_loads(k: int, _mu: tuple[float, float]) -> tuple[float, float]:
        return float(fz[k : k + 2, 0].mean()), float(fz[k : k + 2, 2].mean())

    body = [STATIC]

    def body_model(k: int, mu: tuple[float, float]) -> tuple[float, float]:
        if k == 0:
            body[0] = STATIC
        # The previous cycle's friction moves the body, whose loads carry this cycle.
        body[0] = suspension.advance(body[0], *mu, dt_s, BODY_SUBSTEPS)
        n_f, n_r = suspension.axle_loads_n(body[0], *mu)
        return 0.5 * n_f, 0.5 * n_r

    speed = run["speed_m_s"][:-1]
    moving = speed > 5.0
    tval = moving & (np.nan_to_num(run.get("ecu_blend_weight", np.zeros(speed.size + 1)))[1:] > 0)
    variants: list[tuple[str, Loads, int]] = [
        ("1 step, quasi-static", quasi_static, 1),
        ("1 step, body model", body_model, 1),
        (f"{args.substeps} sub-steps, quasi-static", quasi_static, args.substeps),
        (f"{args.substeps} sub-steps, body model", body_model, args.substeps),
        (f"{args.substeps} sub-steps, true loads", true_loads, args.substeps),
    ]
    print(f"{args.run}: {int(moving.sum())} moving cycles, {int(tval.sum())} with TVAL acting")
    print("residual (rad/s), predicted - true; mean, sd, lag-1 rho, tau (cycles)")
    for name, loads, substeps in variants:
        r = residuals(run, model, loads, substeps)
        for axle, column in (("front", 0), ("rear", 1)):
            parts = []
            for label, mask in (("moving", moving), ("TVAL", tval)):
                values = r[mask, column]
                if values.size < 10:
                    parts.append(f"{label}: -")
                    continue
                rho1, tau = autocorrelation_time(values)
                parts.append(
                    f"{label}: {values.mean():+.4f} sd {values.std():.4f} "
                    f"rho1 {rho1:+.2f} tau {tau:.1f}"
                )
            print(f"{name:32s} {axle:5s} " + " | ".join(parts))


if __name__ == "__main__":
    main()
