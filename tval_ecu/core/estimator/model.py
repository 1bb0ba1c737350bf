r"""The estimator's 3-DOF longitudinal model (paper sec. 4.1), with a stable step.

State per particle: body speed v and the front and rear axle wheel spins
:math:`\omega_f, \omega_r` (both wheels of an axle behave alike: no lateral load
transfer); parameters :math:`\Theta = [B, C, D, E]`, one Magic Formula for all tyres.
Per wheel, with the tyre force :math:`F_j = \mu(\kappa_j; \Theta) F_{z,j}`:

.. math::

    m \dot v = 2 (F_f + F_r) - c_d v |v|, \qquad
    I_w \dot\omega_j = u_j - R F_j - f_{rr} R F_{z,j}

This is the paper's model with its typo fixed (the body sums F_f + F_r; the paper prints
F_l) and with the two known resistances of the vehicle file added (aerodynamic drag
:math:`c_d = \tfrac12 \rho C_d A`, rolling-resistance moment), which the bench's plant
has; without them the filter would have to explain them as tyre force. u_j is the mean
torque of the axle's two wheels, as commanded by the ECU in the previous cycle.

Normal loads are known a priori (paper): static plus longitudinal load transfer from the
estimated acceleration :math:`\hat a` of the previous step (the weighted mean of the
particles' body accelerations),
:math:`F_{z,f} = m (g b - \hat a h) / (2l)`, :math:`F_{z,r} = m (g a + \hat a h) / (2l)`.

Step: the paper's forward Euler is unstable at the ECU's 10 ms period (the wheel's time
constant :math:`I_w v / (R^2 F_z \mu')` is about 2.5 ms at 20 m/s on dry road, 60 us at
0.5 m/s), so the step is linearly implicit (Rosenbrock-Euler / W-method); the Magic Formula is
evaluated in float32 (mu to within 1e-6, six times faster), everything else in float64:

.. math::

    (I - \Delta t\, J)\, \Delta x = \Delta t\, f(x_k), \qquad x_{k+1} = x_k + \Delta x

with J the Jacobian of f in which the tyre slope :math:`\mu'` is replaced by
:math:`\max(\mu', 0)` (its stable part; past the peak the force is treated as constant over
the step). A wheel whose slip this step reduces (being unloaded) uses the chord
:math:`\max(\mu', \mu/\kappa)` instead: on the concave Magic Formula the tangent there
underestimates the chord to the equilibrium and the step would overshoot it (at 2 m/s
the wheel's time constant is 40 times shorter than the step), while the chord from the
origin bounds it, so the wheel approaches its equilibrium without crossing it. The 3x3
solve is done in closed form per particle (J is an arrow matrix).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from tval_ecu.core.tyre import SLIP_SPEED_FLOOR_M_S, mu_and_slope
from tval_ecu.vehicle import GRAVITY_M_S2, VehicleParams

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class PredictOutput:
    """What one prediction step computed per particle (shape (N,) each)."""

    mu_front: FloatArray
    mu_rear: FloatArray
    accel_m_s2: FloatArray


class LongitudinalModel:
    """The model above for one vehicle (see the module docstring)."""

    def __init__(self, vehicle: VehicleParams) -> None:
        self.vehicle = vehicle
        v = vehicle
        self.mass_kg = v.mass_kg
        self.radius_m = v.radius_m
        self.inertia_kg_m2 = v.inertia_kg_m2
        self.drag_k = 0.5 * v.air_density_kg_m3 * v.drag_area_m2
        self.rolling = v.rolling_resistance_coeff

    def wheel_loads_n(self, accel_m_s2: float) -> tuple[float, float]:
        r"""Normal load per wheel (front, rear) for a longitudinal acceleration (N).

        .. math::

            F_{z,f} = \frac{m (g b - a h)}{2 l}, \qquad F_{z,r} = \frac{m (g a_f + a h)}{2 l}

        with a_f the CoG-to-front-axle distance; both loads are kept >= 0.
        """
        v = self.vehicle
        w = v.mass_kg / (2.0 * v.wheelbase_m)
        transfer = accel_m_s2 * v.cog_height_m
        front = w * (GRAVITY_M_S2 * v.cog_to_rear_axle_m - transfer)
        rear = w * (GRAVITY_M_S2 * v.cog_to_front_axle_m + transfer)
        return max(front, 0.0), max(rear, 0.0)

    def predict(
        self,
        particles: FloatArray,
        torque_front_nm: float | FloatArray,
        torque_rear_nm: float | FloatArray,
        fz_front_n: float,
        fz_rear_n: float,
        dt_s: float,
    ) -> PredictOutput:
        """Advance the states of ``particles`` (7, N) in place by one step of ``dt_s``.

        Rows 0..2 are v, omega_f, omega_r (changed); rows 3..6 are B, C, D, E (read).
        The torques are scalars or one value per particle (the DCEE's candidates).
        Returns the friction each particle used over the step and its body acceleration.
        """
        v, wf, wr = particles[0], particles[1], particles[2]
        # The Magic Formula in float32: its transcendental functions are about 6 times
        # faster than in float64 here, and mu differs by less than 1e-6.
        B, C, D, E = particles[3:7].astype(np.float32)
        R = self.radius_m
        m = self.mass_kg
        iw = self.inertia_kg_m2
        floor = SLIP_SPEED_FLOOR_M_S

        av = np.abs(v)
        den = np.maximum(av, floor)
        inv_den = 1.0 / den
        above = av > floor
        kappa_f = (wf * R - v) * inv_den
        kappa_r = (wr * R - v) * inv_den
        mu_f, s_f = mu_and_slope(kappa_f.astype(np.float32), B, C, D, E)
        mu_r, s_r = mu_and_slope(kappa_r.astype(np.float32), B, C, D, E)
        force_f = mu_f * fz_front_n
        force_r = mu_r * fz_rear_n
        drag = self.drag_k * v * av
        h = dt_s
        f_v = (2.0 * (force_f + force_r) - drag) / m
        hf_v = h * f_v
        hf_wf = h * (torque_front_nm - R * force_f - self.rolling * R * fz_front_n) / iw
        hf_wr = h * (torque_rear_nm - R * force_r - self.rolling * R * fz_rear_n) / iw
        # d kappa / d v: -omega R / v^2 above the floor, -1 / floor below it.
        dk_dv_f = np.where(above, -wf * R * inv_den * inv_den, -inv_den)
        dk_dv_r = np.where(above, -wr * R * inv_den * inv_den, -inv_den)
        d_drag = h * 2.0 * self.drag_k * av / m

        def solve(
            slope_f: FloatArray, slope_r: FloatArray
        ) -> tuple[FloatArray, FloatArray, FloatArray]:
            # (I - h J) dx = h f with the arrow-shaped J, eliminated in closed form:
            # J12 = 2 b_f / m, J21 = -R a_f / I, J22 = -R b_f / I (rear alike), with
            # a = dF/dv = Fz s dkappa/dv <= 0 and b = dF/domega = Fz s R / den >= 0.
            g_f = fz_front_n * slope_f
            g_r = fz_rear_n * slope_r
            a_f, a_r = g_f * dk_dv_f, g_r * dk_dv_r
            b_f, b_r = g_f * (R * inv_den), g_r * (R * inv_den)
            dfw = 1.0 + (h * R / iw) * b_f
            drw = 1.0 + (h * R / iw) * b_r
            c12f, c12r = (h * 2.0 / m) * b_f, (h * 2.0 / m) * b_r
            c21f, c21r = (-h * R / iw) * a_f, (-h * R / iw) * a_r
            lhs = 1.0 - (h * 2.0 / m) * (a_f + a_r) + d_drag
            lhs -= c12f * c21f / dfw + c12r * c21r / drw
            dv = (hf_v + c12f * hf_wf / dfw + c12r * hf_wr / drw) / lhs
            return dv, (hf_wf + c21f * dv) / dfw, (hf_wr + c21r * dv) / drw

        # First with the tangent slope's stable part (exact for small steps, and right
        # when a wheel is being loaded towards and past its peak).
        np.maximum(s_f, 0.0, out=s_f)
        np.maximum(s_r, 0.0, out=s_r)
        dv, dwf, dwr = solve(s_f, s_r)
        # A wheel being unloaded (|slip| falling, or slip crossing zero) would overshoot
        # its equilibrium with the tangent, which underestimates the chord of the concave
        # curve: there use the chord from the origin, mu / kappa (B C D at zero slip),
        # which bounds it.
        new_inv = 1.0 / np.maximum(np.abs(v + dv), floor)
        new_f = ((wf + dwf) * R - v - dv) * new_inv
        new_r = ((wr + dwr) * R - v - dv) * new_inv
        unload_f = new_f * kappa_f < kappa_f * kappa_f
        unload_r = new_r * kappa_r < kappa_r * kappa_r
        if unload_f.any() or unload_r.any():
            bcd = B * C * D
            small_f, small_r = np.abs(kappa_f) < 1e-9, np.abs(kappa_r) < 1e-9
            chord_f = np.where(small_f, bcd, mu_f / np.where(small_f, 1.0, kappa_f))
            chord_r = np.where(small_r, bcd, mu_r / np.where(small_r, 1.0, kappa_r))
            s_f = np.where(unload_f, np.maximum(s_f, chord_f), s_f)
            s_r = np.where(unload_r, np.maximum(s_r, chord_r), s_r)
            dv, dwf, dwr = solve(s_f, s_r)
        particles[0] += dv
        particles[1] += dwf
        particles[2] += dwr
        return PredictOutput(mu_f, mu_r, f_v)
