r"""The car's motors between the motor controller's torque command and the wheels.

Per wheel, each plant step, in this order (what an inverter does):

1. **Limits.** The command is clipped to the vehicle's drive and brake torque, and a
   driving torque to the motor's power, :math:`T \le P_{max} / \omega` (``[plant]
   motor_max_power_kw``; braking beyond the motor comes from the friction brake at the
   same wheel, so the brake torque has no power limit).
2. **Wheel-slip limiter** (``slip_limit`` :math:`\kappa_{lim} > 0`): the motor
   controller's own traction control, as every production EV has. The torque may not
   exceed what brings the slip to :math:`\pm\kappa_{lim}` in :math:`\tau_{slip}`
   (:data:`SLIP_LIMITER_TIME_S`),

   .. math::

       T \le R F_x + M_{rr} + \frac{I_w U}{R\,\tau_{slip}}\,(\kappa_{lim} - \kappa)
       \quad\text{(driving)}, \qquad
       T \ge R F_x + M_{rr} - \frac{I_w U}{R\,\tau_{slip}}\,(\kappa_{lim} + \kappa)
       \quad\text{(braking)},

   the torque the tyre force balances plus what accelerates the wheel towards the limit
   (so, applied at every step, the slip approaches the limit with that time constant
   and does not cross it). Far from the limit the bound is far above any command
   (848 N m above the balance at 20 m/s and zero slip); it acts where a wheel would run
   away. It cuts a command, never reverses it: a driving torque stays >= 0, a braking
   one <= 0. The limiter reads the wheel's tyre force and the body speed from the plant:
   an idealised wheel-acceleration observer and the ESC's speed reference.
3. **Torque response** (``motor_time_constant_ms`` :math:`\tau_m > 0`): a first-order lag,
   integrated with backward Euler, :math:`T^+ = T + \frac{h}{\tau_m + h}(T_{target} - T)`
   (no exponential, so no libm), for the whole wheel torque (the friction brake's share
   too: a simplification), held in the plant's state (``PlantState.motor_torque_nm``).

With the defaults (no power limit, no limiter, no lag) the wheel gets the command as
the motor controller clipped it, as in the paper's idealised case.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from sim_bench.plant_config import PlantConfig
from sim_bench.tyre import SLIP_SPEED_FLOOR_M_S
from tval_ecu.core.vehicle import VehicleParams

FloatArray = npt.NDArray[np.float64]

#: Time (s) in which the slip limiter brings a wheel's slip back to its limit.
SLIP_LIMITER_TIME_S = 0.02
#: Spin (rad/s) below which the power limit does not act (P / omega is unbounded there).
POWER_LIMIT_MIN_OMEGA_RAD_S = 1.0


class Drivetrain:
    """The four motors (module docstring); stateless: the lagged torque is the plant's.

    Parameters
    ----------
    config
        The scenario's ``[plant]`` table.
    vehicle
        The plant's car (torque limits, radius, wheel inertia).
    step_s
        The plant's integration step (s).
    """

    def __init__(self, config: PlantConfig, vehicle: VehicleParams, step_s: float) -> None:
        self._v = vehicle
        self._power_w = (
            None if config.motor_max_power_kw is None else 1e3 * config.motor_max_power_kw
        )
        self._slip_limit = config.slip_limit
        tau_s = config.motor_time_constant_ms * 1e-3
        self._lag = step_s / (tau_s + step_s) if tau_s > 0.0 else 1.0

    @property
    def idealised(self) -> bool:
        """Whether the wheels get the command unchanged (no limit, limiter or lag)."""
        return self._power_w is None and self._slip_limit == 0.0 and self._lag == 1.0

    def torque_nm(
        self,
        command_nm: FloatArray,
        motor_nm: FloatArray,
        omega_rad_s: FloatArray,
        speed_m_s: float,
        kappa: FloatArray,
        fx_n: FloatArray,
        rolling_nm: FloatArray,
    ) -> FloatArray:
        """The torque each motor puts on its wheel over the next step (N m, FL FR RL RR).

        Parameters
        ----------
        command_nm
            The motor controller's torques.
        motor_nm
            The motors' torques of the step before (the lag's state).
        omega_rad_s, speed_m_s, kappa, fx_n, rolling_nm
            Wheel spins, body speed, slips, tyre forces and rolling-resistance moments
            at the start of the step.
        """
        v = self._v
        target = np.asarray(command_nm, dtype=np.float64)
        if self._slip_limit > 0.0:
            gain = (
                v.inertia_kg_m2
                * max(abs(speed_m_s), SLIP_SPEED_FLOOR_M_S)
                / (v.radius_m * SLIP_LIMITER_TIME_S)
            )
            balance = v.radius_m * fx_n + rolling_nm
            lim = self._slip_limit
            drive_cap = np.maximum(balance + gain * (lim - kappa), 0.0)
            brake_cap = np.minimum(balance - gain * (lim + kappa), 0.0)
            target = np.where(target > 0.0, np.minimum(target, drive_cap), target)
            target = np.where(target < 0.0, np.maximum(target, brake_cap), target)
        target = np.clip(target, -v.max_brake_torque_nm, v.max_drive_torque_nm)
        if self._power_w is not None:
            spin = np.maximum(omega_rad_s, POWER_LIMIT_MIN_OMEGA_RAD_S)
            target = np.where(target > 0.0, np.minimum(target, self._power_w / spin), target)
        if self._lag == 1.0:
            return np.asarray(target)
        return np.asarray(motor_nm + self._lag * (target - motor_nm))
