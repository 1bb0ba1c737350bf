r"""Driver model: the paper's PI driver and the driver's wheel-torque allocation.

Reading of the paper's PI driver (kP = 0.01, kI = 15, sec. 6): the paper says the driver
"tracks the reference acceleration profile" that the drive cycle provides, so the PI acts
on the acceleration-tracking error e_a = a_ref - a:

.. math::

    a_{req} = k_P\, e_a + k_I \int_0^t e_a\, dt
            = k_P (a_{ref} - a) + k_I \big[(v_{ref} - v) - (v_{ref,0} - v_0)\big]

The integral of the acceleration error is the speed error (less its initial value), and
it is evaluated that way, exactly, rather than by summing sampled accelerations (which
would drift). With the paper's gains this is a stiff speed controller with a 1/kI = 67 ms
time constant and a negligible acceleration term; it follows EUDC inside +-0.1 m/s on
every built-in surface whose peak friction covers the cycle's accelerations. So the
paper's gains are kept as the default. (The other reading, a PI on the speed error with
kI = 15 1/s^2, has a damping ratio of kP / (2 sqrt(kI)) = 0.0013 and rings: it does not
track.)

Wheel torques: the driver's request is turned into wheel torques by the ECU's allocation,
:func:`tval_ecu.core.allocation.driver_wheel_torques` (front-wheel drive, load-split
braking), which the bench applies directly with ``--ecu none`` and the motor controller
uses for its own fallback. Regeneration (efficiency in the vehicle file, 0.7) changes the
energy account only (:mod:`sim_bench.energy`), not the torques.
"""

from __future__ import annotations

from dataclasses import dataclass

from sim_bench.cycles import DriveCycle

#: Period of the driver model (ns): the ECU's default base period, 10 ms.
DRIVER_PERIOD_NS = 10_000_000


@dataclass(frozen=True, slots=True)
class DriverGains:
    """PI gains of the driver and the range of accelerations a driver asks for."""

    kp: float = 0.01
    ki_1_s: float = 15.0
    accel_min_m_s2: float = -10.0
    accel_max_m_s2: float = 4.0


class PIDriver:
    """The PI driver (see the module docstring for the law).

    Parameters
    ----------
    cycle
        Reference speed trace (offset included).
    gains
        PI gains and request limits.
    initial_speed_m_s
        Speed of the car at t = 0, for the integral's initial value.
    """

    def __init__(self, cycle: DriveCycle, gains: DriverGains, initial_speed_m_s: float) -> None:
        self.cycle = cycle
        self.gains = gains
        self._e0 = cycle.speed_at(0.0) - initial_speed_m_s

    def accel_request(self, t_s: float, speed_m_s: float, accel_m_s2: float) -> float:
        """Acceleration the driver asks for (m/s^2) at ``t_s`` given the perceived motion."""
        g = self.gains
        e_a = self.cycle.accel_at(t_s) - accel_m_s2
        integral = (self.cycle.speed_at(t_s) - speed_m_s) - self._e0
        a_req = g.kp * e_a + g.ki_1_s * integral
        return min(max(a_req, g.accel_min_m_s2), g.accel_max_m_s2)
