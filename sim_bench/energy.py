"""Energy accounting at the wheels.

Mechanical power per wheel P_j = T_j omega_j. Two totals are kept:

* without regeneration, ``power_w`` = sum_j max(P_j, 0): driving power costs energy,
  braking power is dissipated and returns nothing;
* with regeneration, ``power_regen_w`` = sum_j (P_j if P_j > 0 else eta P_j): a braking
  wheel returns the fraction eta (vehicle file, 0.7) of its power.

Energies are the time integrals of these (trapezoidal rule over the recording ticks).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def wheel_power_w(torque_nm: FloatArray, omega_rad_s: FloatArray) -> FloatArray:
    """Mechanical power per wheel (W): P = T omega; broadcasts over leading axes."""
    return np.asarray(torque_nm * omega_rad_s)


def total_power_w(
    wheel_power: FloatArray, regen_efficiency: float
) -> tuple[FloatArray, FloatArray]:
    r"""Total power without and with regeneration (W), summed over the last axis.

    .. math::

        P = \sum_j \max(P_j, 0), \qquad
        P_{regen} = \sum_j \big(\max(P_j, 0) + \eta \min(P_j, 0)\big)
    """
    driving = np.maximum(wheel_power, 0.0)
    braking = np.minimum(wheel_power, 0.0)
    return (
        np.asarray(driving.sum(axis=-1)),
        np.asarray((driving + regen_efficiency * braking).sum(axis=-1)),
    )


def cumulative_energy_j(t_s: FloatArray, power_w: FloatArray) -> FloatArray:
    """Cumulative energy (J) of a power trace, trapezoidal rule, starting at 0."""
    if t_s.size == 0:
        return np.zeros(0)
    steps = 0.5 * (power_w[1:] + power_w[:-1]) * np.diff(t_s)
    return np.concatenate(([0.0], np.cumsum(steps)))
