r"""7-DOF straight-line vehicle plant: body speed, heave and pitch, and four wheel spins.

Degrees of freedom (paper sec. 2): body longitudinal speed U, heave z, pitch theta and
the spin omega_j of the wheels FL, FR, RL, RR.

Frames and signs
----------------
The body equations are written in a road-aligned frame whose origin follows the CoG
(x forward, z up, pitch theta positive nose-down, heave z and theta measured from the
static equilibrium). In that frame the body-frame coupling terms of eqs fx, fy and my
(``W q``, ``U q``, ``x_G q^2``, ...) vanish: they only transform between the pitching body
axes and the road, and the reference point is the CoG itself (x_G = z_G = 0). What is
left is the rigid-body balance of the ground forces on the car:

.. math::

    m \dot U &= \sum_j F_{x,j} - \tfrac12 \rho C_d A\, U^2                 \quad (fx)\\
    m \ddot z &= N_f + N_r - m g                                              \quad (fy)\\
    I_{yy} \ddot\theta &= -h \sum_j F_{x,j} - a N_f + b N_r                  \quad (my)

with N_f, N_r the axle normal loads (two wheels each, split equally: there is no roll
degree of freedom). The suspension (eqs sus1, sus2) is a spring and a damper per corner
acting on the corner's compression, c_f = -z + a theta at the front and
c_r = -z - b theta at the rear:

.. math::

    S_f = N_{f,0} + 2 k_f c_f + 2 c_{d,f} \dot c_f, \qquad
    S_r = N_{r,0} + 2 k_r c_r + 2 c_{d,r} \dot c_r

Anti-dive / anti-squat geometry (plant only, as in the paper): the linkage carries the
vertical component F_x tan(beta) of each axle's longitudinal force, so the tyre load is
the spring-damper force plus that jacking force,

.. math::

    N_f = S_f - \tan\beta_f\, F_{x,f}, \qquad N_r = S_r + \tan\beta_r\, F_{x,r},
    \qquad \tan\beta = p\,h / l

where p is the anti-dive (front) or anti-squat (rear) fraction of the vehicle file. With
F_x = mu N this is solved for N in closed form each step. In steady state the axle loads
are the textbook N_f = (m g b - h sum F_x) / l whatever the geometry; the geometry only
changes how much of the transfer the springs see, i.e. the pitch angle.

Wheels (eq. wheeldyn, tforce, magic, slip):

.. math::

    I_w \dot\omega_j = T_j - R F_{x,j} - R f_{rr} F_{z,j} \tanh(\omega_j / \omega_0),
    \qquad F_{x,j} = \mu(\kappa_j) F_{z,j}

Integration
-----------
Fixed step ``substep_ns`` (default 2 ms; ``tests/sim_bench/test_plant.py`` shows the bench figures
agree with a 0.25 ms step). The wheel spin equations are stiff: their time
constant I_w U / (R^2 F_z dmu/dkappa) is about 0.3 ms at 2 m/s on dry asphalt and shorter
still as U falls. They are integrated with a **linearised backward-Euler (Rosenbrock-Euler) step**,

.. math::

    \omega^+ = \omega + h\,\frac{f + (\partial f/\partial U)\,\Delta U}{1 - h J},
    \qquad J = \frac{\partial f}{\partial \omega} = -\frac{R^2 F_z \mu'(\kappa)}{I_w U},
    \qquad \frac{\partial f}{\partial U} = -J\,\frac{1 + \kappa}{R}

which is A- and L-stable on the stable side of the tyre curve. The dU term (the body's
speed change over the same step) makes a steadily accelerating or braking wheel exact;
without it the step lags the moving equilibrium by h d omega/dt, which at 2 ms cost
~3 % of the driving force at 7 m/s. Past the peak (J > 0) J is replaced by 0 and the
step is explicit, which is right there because the physical motion itself diverges
slowly. The body (time constants of hundreds of ms) uses semi-implicit (symplectic)
Euler with the tyre forces of the start of the step.

Brakes and standstill
---------------------
The bench drives forward only. A negative wheel torque is a brake torque: it opposes the
forward rotation and can at most hold the wheel locked, it never spins it backwards (the
spin is clamped at 0 when a brake step would cross it, which is the Coulomb stick of a
friction brake). The body speed is clamped at 0 likewise. The slip's denominator is held
at :data:`sim_bench.tyre.SLIP_SPEED_FLOOR_M_S`, and rolling resistance fades out through
the tanh below omega_0 = 0.5 rad/s, so standstill and a locked wheel produce no division
by zero and no NaN.

The plant's own truth (``[plant]``, :mod:`sim_bench.plant_config`)
--------------------------------------------------------------------
The plant imports nothing from the ECU's core: its tyre is :mod:`sim_bench.tyre` (the
ECU's formula bit for bit with ``tyre = "shared"``; with ``tyre = "own"`` the peak and
the stiffness depend on the wheel load, evaluated at the loads of the step's first
friction pass). Its motors are :mod:`sim_bench.drivetrain`. With a relaxation length
sigma > 0 the force follows a transient slip kappa' instead of the slip itself,

.. math::

    \sigma \dot\kappa' = \max(|U|, U_{min})\,(\kappa - \kappa'), \qquad
    F_{x,j} = \mu(\kappa'_j) F_{z,j},

and each wheel's pair (omega, kappa') takes one linearised backward-Euler step with the
Jacobian

.. math::

    J = \begin{pmatrix} 0 & -R F_z \mu'(\kappa') / I_w \\ R/\sigma & -U/\sigma \end{pmatrix},

the force slope clipped at 0 past the peak as above: the wheel and the tyre carcass
form the 15-25 Hz torsional mode, damped by U / sigma, which the step keeps stable at
any speed. Each wheel's angle is integrated for the encoder (:mod:`sim_bench.sensors`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from sim_bench.drivetrain import Drivetrain
from sim_bench.plant_config import PlantConfig, nominal_wheel_load_n
from sim_bench.tyre import (
    SLIP_SPEED_FLOOR_M_S,
    TyreParams,
    load_scaled,
    mu_and_slope,
    slip_ratio,
)
from tval_ecu import jit
from tval_ecu.core.vehicle import GRAVITY_M_S2, VehicleParams

FloatArray = npt.NDArray[np.float64]

#: Wheel order used for every per-wheel array.
WHEELS = ("FL", "FR", "RL", "RR")
#: Spin (rad/s) over which rolling resistance fades in (tanh).
ROLLING_RESISTANCE_OMEGA_RAD_S = 0.5
#: Default integration step of the plant (ns).
DEFAULT_SUBSTEP_NS = 2_000_000


@dataclass(slots=True)
class PlantState:
    """Continuous state of the plant."""

    position_m: float
    speed_m_s: float
    heave_m: float
    heave_rate_m_s: float
    pitch_rad: float
    pitch_rate_rad_s: float
    omega_rad_s: FloatArray
    slip_state: FloatArray
    """Transient slip kappa' the tyre force follows (the slip itself without relaxation)."""
    wheel_angle_rad: FloatArray
    """Angle each wheel has turned since the start (rad), for the encoder."""
    motor_torque_nm: FloatArray
    """The motors' torques of the last step (the drivetrain's lag state)."""

    def copy(self) -> PlantState:
        """Deep copy (the wheel arrays are copied)."""
        return PlantState(
            self.position_m,
            self.speed_m_s,
            self.heave_m,
            self.heave_rate_m_s,
            self.pitch_rad,
            self.pitch_rate_rad_s,
            self.omega_rad_s.copy(),
            self.slip_state.copy(),
            self.wheel_angle_rad.copy(),
            self.motor_torque_nm.copy(),
        )


@dataclass(frozen=True, slots=True)
class PlantOutputs:
    """Quantities of the last integration step, for sensors, the driver and recording."""

    accel_m_s2: float
    """Body longitudinal acceleration dU/dt (m/s^2)."""
    slip: FloatArray
    """Slip ratio per wheel (-), shape (4,)."""
    mu: FloatArray
    """Friction used per wheel (-), shape (4,)."""
    fx_n: FloatArray
    """Longitudinal tyre force per wheel (N), shape (4,)."""
    fz_n: FloatArray
    """Normal load per wheel (N), shape (4,)."""
    torque_nm: FloatArray
    """Torque the motors put on the wheels (N m), shape (4,)."""
    peak_mu: FloatArray
    """Peak friction D of each tyre at its load (-), shape (4,)."""
    wheel_power_w: FloatArray
    """Mean power of the motors on the wheels over the call's steps (W), shape (4,)."""


class VehiclePlant:
    """The 7-DOF plant (see the module docstring for equations and integrator).

    Parameters
    ----------
    vehicle
        The car's data sheet (the vehicle file the ECU reads).
    substep_ns
        Integration step (ns); calls to :meth:`advance` must be whole multiples of it.
    config
        The scenario's ``[plant]`` table (default: the idealised case): the plant's car is
        ``vehicle`` as the table scales it (:attr:`params`), its tyres' nominal load that
        of ``vehicle`` (:func:`~sim_bench.plant_config.nominal_wheel_load_n`).
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        substep_ns: int = DEFAULT_SUBSTEP_NS,
        config: PlantConfig | None = None,
    ) -> None:
        if substep_ns <= 0:
            raise ValueError(f"substep_ns = {substep_ns} must be > 0")
        self.config = config if config is not None else PlantConfig()
        c = self.config
        #: The plant's car.
        self.params = params = c.vehicle(vehicle)
        self.substep_ns = substep_ns
        self._h = substep_ns * 1e-9
        self._fz0 = nominal_wheel_load_n(vehicle)
        self._load_sensitive = c.load_sensitivity != 0.0 or c.stiffness_load_sensitivity != 0.0
        self._sigma = c.relaxation_length_m
        self.drivetrain = Drivetrain(c, params, self._h)
        p = params
        self._a = p.cog_to_front_axle_m
        self._b = p.cog_to_rear_axle_m
        self._nf0, self._nr0 = p.static_axle_loads_n
        self._tan_f = p.anti_dive_front_frac * p.cog_height_m / p.wheelbase_m
        self._tan_r = p.anti_squat_rear_frac * p.cog_height_m / p.wheelbase_m
        self._drag_k = 0.5 * p.air_density_kg_m3 * p.drag_area_m2

    def initial_state(self, speed_m_s: float) -> PlantState:
        """Return the static equilibrium at ``speed_m_s``, wheels rolling freely (zero slip)."""
        if not (math.isfinite(speed_m_s) and speed_m_s >= 0.0):
            raise ValueError(f"initial speed {speed_m_s!r} m/s must be finite and >= 0")
        omega = np.full(4, speed_m_s / self.params.radius_m)
        return PlantState(
            0.0, float(speed_m_s), 0.0, 0.0, 0.0, 0.0, omega, np.zeros(4), np.zeros(4), np.zeros(4)
        )

    def axle_loads(self, state: PlantState, mu_wheels: FloatArray) -> tuple[float, float]:
        r"""Axle normal loads (N) from suspension state and jacking (closed-form solve).

        .. math::

            N_f = \max\Big(0, \frac{S_f}{1 + \tan\beta_f \bar\mu_f}\Big), \quad
            N_r = \max\Big(0, \frac{S_r}{1 - \tan\beta_r \bar\mu_r}\Big)

        where the bar is the mean of the axle's two wheels (F_x,axle = mu-bar N_axle).
        """
        p = self.params
        a, b = self._a, self._b
        cf = -state.heave_m + a * state.pitch_rad
        cr = -state.heave_m - b * state.pitch_rad
        cf_dot = -state.heave_rate_m_s + a * state.pitch_rate_rad_s
        cr_dot = -state.heave_rate_m_s - b * state.pitch_rate_rad_s
        s_f = self._nf0 + 2.0 * (p.spring_front_n_m * cf + p.damper_front_n_s_m * cf_dot)
        s_r = self._nr0 + 2.0 * (p.spring_rear_n_m * cr + p.damper_rear_n_s_m * cr_dot)
        mu_f = 0.5 * float(mu_wheels[0] + mu_wheels[1])
        mu_r = 0.5 * float(mu_wheels[2] + mu_wheels[3])
        n_f = max(0.0, s_f / (1.0 + self._tan_f * mu_f))
        n_r = max(0.0, s_r / (1.0 - self._tan_r * mu_r))
        return n_f, n_r

    def tyre_state(
        self, state: PlantState, surface: TyreParams
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Slip, friction, friction slope and normal load per wheel at ``state``.

        The force follows the transient slip ``state.slip_state`` when the tyre relaxes,
        the slip itself otherwise; with load sensitivity the friction is evaluated again
        at the loads the first pass gives.

        Returns
        -------
        tuple of numpy.ndarray
            (kappa, mu, d mu / d kappa', F_z in N), each shape (4,).
        """
        kappa, mu_w, slope, fz, _ = self._tyre(state, surface)
        return kappa, mu_w, slope, fz

    def _tyre(
        self, state: PlantState, surface: TyreParams
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        # tyre_state, and the peak friction per wheel.
        kappa = slip_ratio(state.omega_rad_s, state.speed_m_s, self.params.radius_m)
        force_slip = state.slip_state if self._sigma > 0.0 else kappa
        mu_w, slope = mu_and_slope(force_slip, surface.B, surface.C, surface.D, surface.E)
        n_f, n_r = self.axle_loads(state, mu_w)
        fz = np.array((0.5 * n_f, 0.5 * n_f, 0.5 * n_r, 0.5 * n_r))
        if not self._load_sensitive:
            return kappa, mu_w, slope, fz, np.full(4, float(surface.D))
        c = self.config
        b_w, d_w = load_scaled(
            surface, fz, self._fz0, c.load_sensitivity, c.stiffness_load_sensitivity
        )
        mu_w, slope = mu_and_slope(force_slip, b_w, surface.C, d_w, surface.E)
        return kappa, mu_w, slope, fz, d_w

    def warm_up(self, state: PlantState, surface: TyreParams) -> None:
        """Call the plant's compiled kernels once, changing nothing.

        numba compiles them, or loads them from its cache, at their first call (seconds
        under emulation); a real-time run calls this before its first tick so that no
        tick waits for it.
        """
        _, _, _, fz = self.tyre_state(state, surface)
        self.rolling_moment_nm(state.omega_rad_s, fz)

    def rolling_moment_nm(self, omega_rad_s: FloatArray, fz_n: FloatArray) -> FloatArray:
        """Rolling-resistance moment per wheel (N m): R f_rr F_z tanh(omega / omega_0)."""
        p = self.params
        fade = np.empty(omega_rad_s.shape[0])
        _tanh_kernel(np.ascontiguousarray(omega_rad_s) / ROLLING_RESISTANCE_OMEGA_RAD_S, fade)
        return np.asarray(p.rolling_resistance_coeff * p.radius_m * fz_n * fade)

    def wheel_jacobian(self, state: PlantState, slope: FloatArray, fz: FloatArray) -> FloatArray:
        """Stable part of d(d omega/dt)/d omega per wheel: min(0, -R^2 F_z mu' / (I_w U))."""
        p = self.params
        denom_speed = max(abs(state.speed_m_s), SLIP_SPEED_FLOOR_M_S)
        gain = p.radius_m * p.radius_m / (p.inertia_kg_m2 * denom_speed)
        return np.asarray(np.minimum(-gain * fz * slope, 0.0))

    def substep(
        self, state: PlantState, torque_nm: FloatArray, surface: TyreParams
    ) -> PlantOutputs:
        """Advance ``state`` in place by one integration step; return that step's outputs.

        ``torque_nm`` is the motor controller's command; the drivetrain
        (:mod:`sim_bench.drivetrain`) turns it into the motors' torques.
        """
        p = self.params
        h = self._h
        radius = p.radius_m
        speed = state.speed_m_s
        omega = state.omega_rad_s
        kappa, mu_w, slope, fz, peak_mu = self._tyre(state, surface)
        n_f, n_r = 2.0 * float(fz[0]), 2.0 * float(fz[2])
        fx = mu_w * fz
        rolling = self.rolling_moment_nm(omega, fz)
        if not self.drivetrain.idealised:
            torque_nm = self.drivetrain.torque_nm(
                torque_nm, state.motor_torque_nm, omega, speed, kappa, fx, rolling
            )
            state.motor_torque_nm = torque_nm

        # Body: semi-implicit Euler with the tyre forces of the start of the step.
        fx_total = float(fx.sum())
        accel = (fx_total - self._drag_k * speed * speed) / p.mass_kg
        heave_acc = (n_f + n_r - p.mass_kg * GRAVITY_M_S2) / p.mass_kg
        pitch_acc = (
            -p.cog_height_m * fx_total - self._a * n_f + self._b * n_r
        ) / p.pitch_inertia_kg_m2
        new_speed = speed + h * accel

        # Wheels: linearised backward Euler on I_w dw/dt = T - R Fx - M_rr, including the
        # step's known change of U (df/dU = -J (1 + kappa) / R above the slip floor,
        # -J / R below it), so that a steadily accelerating wheel is tracked without lag.
        f = (torque_nm - radius * fx - rolling) / p.inertia_kg_m2
        above_floor = 1.0 if abs(speed) > SLIP_SPEED_FLOOR_M_S else 0.0
        if self._sigma > 0.0:
            omega_new = self._relaxed_wheels(state, f, slope, fz, new_speed, above_floor)
        else:
            jac = self.wheel_jacobian(state, slope, fz)
            df_du = -jac * (1.0 + above_floor * kappa) / radius
            omega_new = omega + h * (f + df_du * (new_speed - speed)) / (1.0 - h * jac)
        # Forward-only bench: a brake holds a wheel at 0 at most, never reverses it.
        omega_new[omega_new < 1e-9] = 0.0
        state.wheel_angle_rad += h * omega_new

        # At rest is exactly 0: below the slip floor the last millimetres decay
        # exponentially, and subnormal speeds would only cost time.
        state.speed_m_s = new_speed if new_speed > 1e-9 else 0.0
        state.position_m += h * state.speed_m_s
        state.heave_rate_m_s += h * heave_acc
        state.heave_m += h * state.heave_rate_m_s
        state.pitch_rate_rad_s += h * pitch_acc
        state.pitch_rad += h * state.pitch_rate_rad_s
        state.omega_rad_s = omega_new
        if self._sigma == 0.0:
            state.slip_state = kappa
        power = torque_nm * (0.5 * (omega + omega_new))
        return PlantOutputs(accel, kappa, mu_w, fx, fz, torque_nm, peak_mu, power)

    def _relaxed_wheels(
        self,
        state: PlantState,
        f: FloatArray,
        slope: FloatArray,
        fz: FloatArray,
        new_speed: float,
        above_floor: float,
    ) -> FloatArray:
        r"""One linearised backward-Euler step of (omega, kappa') per wheel; returns omega+.

        With x = (omega, kappa'), :math:`(I - hJ)\,\Delta x = h\,(f + f_U \Delta U)`
        (module docstring), solved in closed form: det = 1 - h J_22 - h^2 J_12 J_21 > 0.
        Updates ``state.slip_state``.
        """
        p = self.params
        h = self._h
        sigma = self._sigma
        speed = state.speed_m_s
        u_eff = max(abs(speed), SLIP_SPEED_FLOOR_M_S)
        kappa = slip_ratio(state.omega_rad_s, speed, p.radius_m)
        ks = state.slip_state
        j12 = -p.radius_m * fz * np.maximum(slope, 0.0) / p.inertia_kg_m2
        j21 = p.radius_m / sigma
        j22 = -u_eff / sigma
        f2 = u_eff * (kappa - ks) / sigma
        f2_u = -(1.0 + above_floor * ks) / sigma
        r1 = h * f
        r2 = h * (f2 + f2_u * (new_speed - speed))
        det = (1.0 - h * j22) - h * h * j12 * j21
        d_omega = ((1.0 - h * j22) * r1 + h * j12 * r2) / det
        d_slip = (h * j21 * r1 + r2) / det
        state.slip_state = ks + d_slip
        return np.asarray(state.omega_rad_s + d_omega)

    def advance(
        self, state: PlantState, torque_nm: FloatArray, surface: TyreParams, dt_ns: int
    ) -> PlantOutputs:
        """Hold ``torque_nm`` (N m per wheel, FL FR RL RR) for ``dt_ns`` and integrate.

        Parameters
        ----------
        state
            Plant state, advanced in place.
        torque_nm
            Wheel torques, shape (4,); positive drives, negative brakes.
        surface
            Magic Formula parameters of the road under the car.
        dt_ns
            Interval (ns), a whole multiple of ``substep_ns``.

        Returns
        -------
        PlantOutputs
            Outputs of the last integration step.
        """
        n, rem = divmod(dt_ns, self.substep_ns)
        if rem or n <= 0:
            raise ValueError(
                f"dt_ns = {dt_ns} must be a positive multiple of substep_ns = {self.substep_ns}"
            )
        torque = np.asarray(torque_nm, dtype=np.float64)
        if torque.shape != (4,) or not np.all(np.isfinite(torque)):
            raise ValueError(f"torque_nm must be 4 finite values, got {torque_nm!r}")
        out = self.substep(state, torque, surface)
        if n == 1:
            return out
        power = out.wheel_power_w.copy()
        for _ in range(n - 1):
            out = self.substep(state, torque, surface)
            power += out.wheel_power_w
        return dataclasses.replace(out, wheel_power_w=power / n)


@jit.kernel
def _tanh_kernel(x: FloatArray, out: FloatArray) -> None:
    # tanh from arithmetic alone (jit.tanh): numpy's takes other SIMD paths on other CPUs.
    for i in range(x.shape[0]):
        out[i] = jit.tanh(x[i])
