"""Test helpers: drive the plant directly."""

from __future__ import annotations

import numpy as np

from sim_bench.plant import PlantState, VehiclePlant
from tval_ecu.core.tyre import MagicFormula


def brake_holding_slip(
    plant: VehiclePlant,
    state: PlantState,
    surface: MagicFormula,
    kappa: float,
    stop_speed_m_s: float = 0.05,
    max_s: float = 60.0,
) -> float:
    """Brake all four wheels at slip ``kappa`` (< 0) until the car stops; return the distance.

    Deadbeat slip holding: the torque that makes the plant's own linearly implicit wheel
    step land on omega* = U (1 + kappa) / R, clamped to braking torques.
    """
    p = plant.params
    h = plant.substep_ns * 1e-9
    x0 = state.position_m
    for _ in range(round(max_s / h)):
        if state.speed_m_s <= stop_speed_m_s:
            return state.position_m - x0
        _, mu_w, slope, fz = plant.tyre_state(state, surface)
        jac = plant.wheel_jacobian(state, slope, fz)
        omega_target = state.speed_m_s * (1.0 + kappa) / p.radius_m
        rolling = plant.rolling_moment_nm(state.omega_rad_s, fz)
        torque = (
            p.inertia_kg_m2 * (omega_target - state.omega_rad_s) * (1.0 - h * jac) / h
            + p.radius_m * mu_w * fz
            + rolling
        )
        plant.substep(state, np.minimum(torque, 0.0), surface)
    raise AssertionError("the car did not stop")
