r"""The driver's wheel-torque allocation, shared by the ECU's arbiter and the bench's driver.

The acceleration request becomes a total wheel torque T = (m + 4 I_w / R^2) a_req R.
Driving (T >= 0) is front-wheel drive, half to each front wheel. Braking is split between
the axles by their normal loads under the requested deceleration, N_f / (N_f + N_r) with
N_f = m (g b - a_req h) / l. Each wheel torque is clamped to the vehicle's drive and
brake limits. With the brake pedal pressed no wheel is driven: each torque is
min(T_k, 0), whatever the request (a driver on both pedals brakes).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from tval_ecu.core.vehicle import GRAVITY_M_S2, VehicleParams

FloatArray = npt.NDArray[np.float64]


def driver_wheel_torques(
    accel_request_m_s2: float, params: VehicleParams, brake_pressed: bool = False
) -> FloatArray:
    r"""Driver's wheel torques (N m, FL FR RL RR) for an acceleration request.

    .. math::

        T = (m + 4 I_w / R^2)\, a_{req} R;\quad
        T \ge 0: T_{FL} = T_{FR} = T/2;\quad
        T < 0: T_{f} = \tfrac{T}{2} \frac{N_f}{N_f + N_r},\
               T_{r} = \tfrac{T}{2} \frac{N_r}{N_f + N_r}

    and, with ``brake_pressed``, no drive torque: all four zero when :math:`T \ge 0`.
    """
    if not math.isfinite(accel_request_m_s2):
        raise ValueError(f"acceleration request {accel_request_m_s2!r} must be finite")
    p = params
    m_eff = p.mass_kg + 4.0 * p.inertia_kg_m2 / (p.radius_m * p.radius_m)
    total = m_eff * accel_request_m_s2 * p.radius_m
    if total >= 0.0:
        front = 0.0 if brake_pressed else min(0.5 * total, p.max_drive_torque_nm)
        return np.array((front, front, 0.0, 0.0))
    n_f = p.mass_kg * (GRAVITY_M_S2 * p.cog_to_rear_axle_m - accel_request_m_s2 * p.cog_height_m)
    share_f = min(max(n_f / (p.mass_kg * GRAVITY_M_S2 * p.wheelbase_m), 0.0), 1.0)
    front = max(0.5 * total * share_f, -p.max_brake_torque_nm)
    rear = max(0.5 * total * (1.0 - share_f), -p.max_brake_torque_nm)
    return np.array((front, front, rear, rear))
