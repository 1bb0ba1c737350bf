r"""The estimator's normal loads: the car's heave and pitch, driven by the tyre forces.

The wheel model (:mod:`.model`) needs each axle's normal load. Its steady-state value is
the textbook one, :math:`N_f = (m g b - h \sum F_x) / l`, but the body reaches it through
its suspension: after a torque step the load transfer lags by the pitch mode's period
(about 0.6 s for the default car, damped), and overshoots. A load taken as the steady
state of the estimated acceleration is wrong by several per cent for a few tenths of a
second after every change of torque (4.8 % of the rear load after a 600 N m step of the
rear drive torque at 15 m/s on the default car), which the wheel model, seeing less or
more force than the tyre makes, turns into a wheel-speed residual with a mean
(``benchmarks/model_residual.py``). The loads are therefore those of the vehicle
file's heave-and-pitch model, driven by the axles' estimated longitudinal forces:

.. math::

    m \ddot z &= N_f + N_r - m g \\
    I_{yy} \ddot\theta &= -h (F_{x,f} + F_{x,r}) - a N_f + b N_r \\
    S_f &= N_{f,0} + 2 k_f c_f + 2 d_f \dot c_f, \quad c_f = -z + a \theta \\
    S_r &= N_{r,0} + 2 k_r c_r + 2 d_r \dot c_r, \quad c_r = -z - b \theta \\
    N_f &= \frac{S_f}{1 + \tan\beta_f\, \mu_f}, \quad
    N_r = \frac{S_r}{1 - \tan\beta_r\, \mu_r}, \quad \tan\beta = p\, h / l

(z the heave, up; :math:`\theta` the pitch, nose down; :math:`F_{x} = \mu N` per axle, both
wheels alike; :math:`p` the anti-dive or anti-squat fraction, whose jacking force
carries part of the transfer past the springs). These are the vehicle file's own data;
the car's true mass, springs or CoG height differ from them, and what the model then
gets wrong is model error like any other. The state is integrated with semi-implicit
(symplectic) Euler in ``substeps`` steps per cycle, the forces held; the body modes
(1-2 Hz) are slow against the 2 ms sub-step.
"""

from __future__ import annotations

from typing import NamedTuple

from tval_ecu.core.vehicle import GRAVITY_M_S2, VehicleParams


class BodyState(NamedTuple):
    """Heave and pitch of the body, from the static equilibrium."""

    heave_m: float = 0.0
    heave_rate_m_s: float = 0.0
    pitch_rad: float = 0.0
    """Positive nose down."""
    pitch_rate_rad_s: float = 0.0


#: The body at its static equilibrium.
STATIC = BodyState()


class SuspensionModel:
    """The module's heave-and-pitch model of one vehicle."""

    def __init__(self, vehicle: VehicleParams) -> None:
        v = vehicle
        self._m = v.mass_kg
        self._iyy = v.pitch_inertia_kg_m2
        self._a = v.cog_to_front_axle_m
        self._b = v.cog_to_rear_axle_m
        self._h = v.cog_height_m
        self._nf0, self._nr0 = v.static_axle_loads_n
        self._kf, self._kr = 2.0 * v.spring_front_n_m, 2.0 * v.spring_rear_n_m
        self._df, self._dr = 2.0 * v.damper_front_n_s_m, 2.0 * v.damper_rear_n_s_m
        self._tan_f = v.anti_dive_front_frac * v.cog_height_m / v.wheelbase_m
        self._tan_r = v.anti_squat_rear_frac * v.cog_height_m / v.wheelbase_m

    def axle_loads_n(self, body: BodyState, mu_front: float, mu_rear: float) -> tuple[float, float]:
        r"""The axles' normal loads (front, rear) in N, each >= 0 (module docstring).

        ``mu_front`` and ``mu_rear`` are the friction the axles use (signed: driving
        positive), which sets the jacking forces.
        """
        return self._loads(*body, self._jacking(mu_front, mu_rear))

    def _jacking(self, mu_front: float, mu_rear: float) -> tuple[float, float]:
        """The denominators 1 + tan(beta_f) mu_f and 1 - tan(beta_r) mu_r of the loads."""
        # They stay positive for |mu| < l / (p h), far beyond any tyre's.
        return max(1.0 + self._tan_f * mu_front, 1e-3), max(1.0 - self._tan_r * mu_rear, 1e-3)

    def _loads(
        self, z: float, z_dot: float, theta: float, theta_dot: float, jacking: tuple[float, float]
    ) -> tuple[float, float]:
        """:meth:`axle_loads_n` of the body's four states, the jacking's denominators given."""
        a, b = self._a, self._b
        s_f = self._nf0 + self._kf * (-z + a * theta) + self._df * (-z_dot + a * theta_dot)
        s_r = self._nr0 + self._kr * (-z - b * theta) + self._dr * (-z_dot - b * theta_dot)
        return max(s_f / jacking[0], 0.0), max(s_r / jacking[1], 0.0)

    def advance(
        self, body: BodyState, mu_front: float, mu_rear: float, dt_s: float, substeps: int
    ) -> BodyState:
        r"""The body after ``dt_s`` with the axles' friction held (module docstring).

        Each axle's longitudinal force is :math:`F_x = \mu N` at the sub-step's loads;
        ``substeps`` >= 1 steps of semi-implicit Euler: the rates from the accelerations
        at the sub-step's start, the positions from the new rates.
        """
        if substeps < 1:
            raise ValueError(f"substeps = {substeps} must be >= 1")
        h = dt_s / substeps
        z, z_dot, theta, theta_dot = body
        weight = self._m * GRAVITY_M_S2
        jacking = self._jacking(mu_front, mu_rear)
        for _ in range(substeps):
            n_f, n_r = self._loads(z, z_dot, theta, theta_dot, jacking)
            fx = mu_front * n_f + mu_rear * n_r
            z_dot += h * (n_f + n_r - weight) / self._m
            theta_dot += h * (-self._h * fx - self._a * n_f + self._b * n_r) / self._iyy
            z += h * z_dot
            theta += h * theta_dot
        return BodyState(z, z_dot, theta, theta_dot)
