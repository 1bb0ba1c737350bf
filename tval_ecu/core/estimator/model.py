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

Normal loads are known a priori (paper): the filter takes those of the body's heave and
pitch (:mod:`.loads`) and holds them over the step. :meth:`LongitudinalModel.wheel_loads_n`
gives their steady state for an acceleration :math:`a`,
:math:`F_{z,f} = m (g b - a h) / (2l)`, :math:`F_{z,r} = m (g a_f + a h) / (2l)`.

Step: the paper's forward Euler is unstable at the ECU's 10 ms period (the wheel's time
constant :math:`I_w v / (R^2 F_z \mu')` is about 2.5 ms at 20 m/s on dry road, 60 us at
0.5 m/s), so the step is linearly implicit (Rosenbrock-Euler / W-method), in float64, one
compiled loop over the particles (:mod:`tval_ecu.jit`, with the Magic Formula of
:func:`~tval_ecu.core.tyre.mu_and_slope_1`):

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
from typing import Any, NamedTuple, cast

import numpy as np
import numpy.typing as npt

from tval_ecu import jit
from tval_ecu.core.tyre import SLIP_SPEED_FLOOR_M_S, mu_and_slope_1, mu_and_slope_2
from tval_ecu.core.vehicle import GRAVITY_M_S2, VehicleParams

FloatArray = npt.NDArray[np.float64]

#: Slip below which the chord mu / kappa is taken as its limit B C D.
_SMALL_SLIP = 1e-9
#: The most sub-steps one prediction may take.
MAX_SUBSTEPS = 50


@dataclass(frozen=True, slots=True)
class PredictOutput:
    """What one prediction step computed per particle (shape (N,) each)."""

    mu_front: FloatArray
    mu_rear: FloatArray
    accel_m_s2: FloatArray


class StepConstants(NamedTuple):
    """The vehicle's constants of :func:`step_1`, in the kernel's floating-point type."""

    radius_m: float
    mass_kg: float
    inertia_kg_m2: float
    drag_k: float
    """Drag factor 0.5 rho C_d A (kg/m)."""
    rolling: float
    """Rolling-resistance coefficient :math:`f_{rr}` (-)."""
    slip_floor_m_s: float
    """:data:`~tval_ecu.core.tyre.SLIP_SPEED_FLOOR_M_S`."""
    small_slip: float
    """Slip below which the chord is taken as its limit B C D."""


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
        values = (
            self.radius_m,
            self.mass_kg,
            self.inertia_kg_m2,
            self.drag_k,
            self.rolling,
            SLIP_SPEED_FLOOR_M_S,
            _SMALL_SLIP,
        )
        # The kernels take numpy scalars of their type (typed as float for them).
        self._constants = {
            np.dtype(kind): StepConstants(*(cast(float, kind(value)) for value in values))
            for kind in (np.float64, np.float32)
        }

    def step_constants(self, dtype: np.dtype[Any]) -> StepConstants:
        """The constants of :func:`step_1` in ``dtype`` (float64 or float32)."""
        return self._constants[np.dtype(dtype)]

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
        torque_front_nm: float,
        torque_rear_nm: float,
        fz_front_n: float,
        fz_rear_n: float,
        dt_s: float,
        out: PredictOutput | None = None,
        substeps: int = 1,
    ) -> PredictOutput:
        """Advance the states of ``particles`` (7, N) in place over ``dt_s``.

        Rows 0..2 are v, omega_f, omega_r (changed); rows 3..6 are B, C, D, E (read);
        ``particles`` must be C-contiguous, float64 (the estimator) or float32; the step is
        computed in that type (:func:`step_1`), as ``substeps`` equal steps of
        ``dt_s / substeps`` with the torques and loads held. Returns the friction each
        particle used over the interval and its body acceleration (the means over the
        sub-steps of their values at each sub-step's start), in ``out`` where given
        (preallocated (N,) buffers of the same type), else in new arrays. (The DCEE's
        candidates, one rear torque each, are rolled out in float32 by their own kernel
        over the same :func:`step_1`, :mod:`tval_ecu.core.controller.dcee`.)
        """
        if not particles.flags.c_contiguous or particles.shape[0] != 7:
            raise ValueError("particles must be a C-contiguous (7, N) array")
        if not 1 <= substeps <= MAX_SUBSTEPS:
            raise ValueError(f"substeps = {substeps} must be in 1..{MAX_SUBSTEPS}")
        c = jit.real_of(particles.dtype)
        real = particles.dtype.type
        n = particles.shape[1]
        if out is None:
            out = PredictOutput(*(np.empty(n, dtype=particles.dtype) for _ in range(3)))
        inputs = (
            real(torque_front_nm), real(torque_rear_nm), real(fz_front_n), real(fz_rear_n),
            real(dt_s / substeps),
        )  # fmt: skip
        outputs = (out.mu_front, out.mu_rear, out.accel_m_s2)
        k = self.step_constants(particles.dtype)
        _predict_kernel(particles, inputs, k, outputs, (substeps, real(1.0 / substeps)), c)
        return out


@jit.inline
def _solve(
    slopes: tuple[float, float],
    wheels: tuple[float, float, float, float],
    r_inv_den: float,
    hf: tuple[float, float, float],
    d_drag: float,
    h: float,
    k: StepConstants,
    c: jit.Real,
) -> tuple[float, float, float]:
    r"""The step's linear system :math:`(I - h J)\,\Delta x = h f` in closed form.

    J is arrow-shaped: :math:`J_{12} = 2 b_f / m`, :math:`J_{21} = -R a_f / I_w`,
    :math:`J_{22} = -R b_f / I_w` (rear alike), with :math:`a = dF/dv = F_z \mu' d\kappa/dv
    \le 0` and :math:`b = dF/d\omega = F_z \mu' R / \max(|v|, v_{min}) \ge 0`; the
    wheel rows are eliminated into the body row. ``slopes`` are the front and rear
    :math:`\mu'`, ``wheels`` :math:`(F_{z,f}, F_{z,r}, d\kappa_f/dv, d\kappa_r/dv)`,
    ``r_inv_den`` :math:`R / \max(|v|, v_{min})`, ``hf`` the right-hand side
    :math:`h f` (body, front wheel, rear wheel) and ``d_drag`` the drag's term of
    :math:`-h J_{11}`.
    """
    slope_f, slope_r = slopes
    fz_f, fz_r, dk_dv_f, dk_dv_r = wheels
    hf_v, hf_wf, hf_wr = hf
    R, m, iw = k.radius_m, k.mass_kg, k.inertia_kg_m2
    g_f = fz_f * slope_f
    g_r = fz_r * slope_r
    a_f = g_f * dk_dv_f
    a_r = g_r * dk_dv_r
    b_f = g_f * r_inv_den
    b_r = g_r * r_inv_den
    dfw = c.one + (h * R / iw) * b_f
    drw = c.one + (h * R / iw) * b_r
    c12f = (h * c.two / m) * b_f
    c12r = (h * c.two / m) * b_r
    c21f = (-h * R / iw) * a_f
    c21r = (-h * R / iw) * a_r
    # The body row after eliminating the wheels, multiplied through by dfw drw:
    # lhs dv = rhs with lhs = (1 - 2h(a_f + a_r)/m + d_drag) dfw drw - c12f c21f drw
    # - c12r c21r dfw. One division gives 1/lhs, 1/dfw and 1/drw (all three >= 1: the
    # unscaled lhs is 1 + d_drag plus non-negative terms).
    dd = dfw * drw
    lhs = (
        (c.one - (h * c.two / m) * (a_f + a_r) + d_drag) * dd
        - c12f * c21f * drw
        - c12r * c21r * dfw
    )
    rhs = hf_v * dd + c12f * hf_wf * drw + c12r * hf_wr * dfw
    q = c.one / (lhs * dd)
    dv = rhs * (q * dd)
    inv_dfw = q * lhs * drw
    inv_drw = q * lhs * dfw
    return dv, (hf_wf + c21f * dv) * inv_dfw, (hf_wr + c21r * dv) * inv_drw


@jit.inline
def step_1(
    states: tuple[float, float, float],
    mf: tuple[float, float, float, float],
    inputs: tuple[float, float, float, float, float],
    k: StepConstants,
    c: jit.Real,
) -> tuple[float, float, float, float, float, float]:
    """One linearly implicit step of one particle (module docstring).

    ``states`` is (v, omega_f, omega_r), ``mf`` the Magic Formula's (B, C, D, E) and
    ``inputs`` the step's (torque front, torque rear, F_z front, F_z rear, h). Returns
    the new (v, omega_f, omega_r), the friction of each axle at the step's start and the
    body acceleration f_v there.
    """
    v, wf, wr = states
    B, C, D, E = mf
    torque_front_nm, torque_rear_nm, fz_f, fz_r, h = inputs
    R, m, iw, drag_k = k.radius_m, k.mass_kg, k.inertia_kg_m2, k.drag_k
    floor, small_slip = k.slip_floor_m_s, k.small_slip
    roll_f = k.rolling * R * fz_f
    roll_r = k.rolling * R * fz_r
    av = abs(v)
    inv_den = c.one / max(av, floor)
    kappa_f = (wf * R - v) * inv_den
    kappa_r = (wr * R - v) * inv_den
    mu_f, s_f, mu_r, s_r = mu_and_slope_2(kappa_f, kappa_r, B, C, D, E, c)
    force_f = mu_f * fz_f
    force_r = mu_r * fz_r
    f_v = (c.two * (force_f + force_r) - drag_k * v * av) / m
    hf_v = h * f_v
    hf_wf = h * (torque_front_nm - R * force_f - roll_f) / iw
    hf_wr = h * (torque_rear_nm - R * force_r - roll_r) / iw
    # d kappa / d v: -omega R / v^2 above the floor, -1 / floor below it.
    above = av > floor
    dk_dv_f = -wf * R * inv_den * inv_den if above else -inv_den
    dk_dv_r = -wr * R * inv_den * inv_den if above else -inv_den
    d_drag = h * c.two * drag_k * av / m
    wheels = (fz_f, fz_r, dk_dv_f, dk_dv_r)
    hf = (hf_v, hf_wf, hf_wr)
    # First with the tangent slope's stable part (exact for small steps, and
    # right when a wheel is being loaded towards and past its peak).
    s_f = max(s_f, c.zero)
    s_r = max(s_r, c.zero)
    dv, dwf, dwr = _solve((s_f, s_r), wheels, R * inv_den, hf, d_drag, h, k, c)
    # A wheel being unloaded (|slip| falling, or slip crossing zero) would
    # overshoot its equilibrium with the tangent, which underestimates the chord
    # of the concave curve: there use the chord from the origin, mu / kappa
    # (B C D at zero slip), which bounds it.
    bcd = B * C * D
    small_f = abs(kappa_f) < small_slip
    small_r = abs(kappa_r) < small_slip
    kf = c.one if small_f else kappa_f
    kr = c.one if small_r else kappa_r
    # One division for the new slip's denominator and both chords.
    new_den = max(abs(v + dv), floor)
    q_all = c.one / (new_den * kf * kr)
    new_inv = q_all * kf * kr
    q = q_all * new_den  # 1 / (kf kr)
    new_f = ((wf + dwf) * R - v - dv) * new_inv
    new_r = ((wr + dwr) * R - v - dv) * new_inv
    if new_f * kappa_f < kappa_f * kappa_f:
        s_f = max(s_f, bcd if small_f else mu_f * q * kr)
    if new_r * kappa_r < kappa_r * kappa_r:
        s_r = max(s_r, bcd if small_r else mu_r * q * kf)
    dv, dwf, dwr = _solve((s_f, s_r), wheels, R * inv_den, hf, d_drag, h, k, c)
    return v + dv, wf + dwf, wr + dwr, mu_f, mu_r, f_v


@jit.inline
def rear_wheel_step_1(
    v: float,
    dv: float,
    wr: float,
    mf: tuple[float, float, float, float],
    inputs: tuple[float, float, float],
    k: StepConstants,
    c: jit.Real,
) -> float:
    r"""One linearly implicit step of the rear wheel alone, the body's speed prescribed.

    The wheel equation of the module docstring with the body going from v to
    :math:`v + \Delta v` over the step (the DCEE's rollouts,
    :mod:`tval_ecu.core.controller.dcee`): with :math:`f(\omega, v) = (u_r - R \mu(\kappa)
    F_{z,r} - f_{rr} R F_{z,r}) / I_w`, linearised at the step's start,

    .. math::

        \Delta\omega = \frac{h f - (h R F_{z,r} / I_w)\, s\, (\partial\kappa/\partial v)
        \,\Delta v}{1 + (h R F_{z,r} / I_w)\, s\, R / \max(|v|, v_{min})}

    with the slope s the tangent's stable part :math:`\max(\mu', 0)`, or the chord
    :math:`\max(s, \mu/\kappa)` where the step unloads the wheel (the same rule as
    :func:`step_1`, of which this is the rear row with the body row replaced by the
    prescribed :math:`\Delta v`). ``mf`` is the Magic Formula's (B, C, D, E) and
    ``inputs`` the step's (rear torque :math:`u_r`, :math:`F_{z,r}`, h). Returns the new
    :math:`\omega_r`.
    """
    B, C, D, E = mf
    torque_rear_nm, fz_r, h = inputs
    R, iw = k.radius_m, k.inertia_kg_m2
    floor = k.slip_floor_m_s
    av = abs(v)
    inv_den = c.one / max(av, floor)
    kappa = (wr * R - v) * inv_den
    mu, slope = mu_and_slope_1(kappa, B, C, D, E, c)
    hf = h * (torque_rear_nm - R * mu * fz_r - k.rolling * R * fz_r) / iw
    # d kappa / d v: -omega R / v^2 above the floor, -1 / floor below it.
    dk_dv = -wr * R * inv_den * inv_den if av > floor else -inv_den
    g = h * R * fz_r / iw
    slope = max(slope, c.zero)
    dw = (hf - g * slope * dk_dv * dv) / (c.one + g * slope * R * inv_den)
    # Unloaded (|slip| falling or crossing zero): the chord from the origin.
    small = abs(kappa) < k.small_slip
    new_num = (wr + dw) * R - v - dv
    if new_num * kappa < kappa * kappa * max(abs(v + dv), floor):
        slope = max(slope, B * C * D if small else mu / kappa)
        dw = (hf - g * slope * dk_dv * dv) / (c.one + g * slope * R * inv_den)
    return wr + dw


@jit.kernel
def _predict_kernel(
    x: FloatArray,
    inputs: tuple[float, float, float, float, float],
    k: StepConstants,
    out: tuple[FloatArray, FloatArray, FloatArray],
    substeps: tuple[int, float],
    c: jit.Real,
) -> None:
    """``substeps[0]`` linearly implicit steps of every particle (:func:`step_1`), in place.

    ``inputs`` as :func:`step_1` takes them (h the sub-step); ``out`` receives each
    particle's front and rear friction and body acceleration, averaged over the
    sub-steps (``substeps[1]`` is 1 / ``substeps[0]``).
    """
    mu_f_out, mu_r_out, accel_out = out
    n_sub, inv_n = substeps
    # Sub-steps outside the particle loop: the particle loop is the one that vectorises.
    for i in range(x.shape[1]):
        x[0, i], x[1, i], x[2, i], mu_f_out[i], mu_r_out[i], accel_out[i] = step_1(
            (x[0, i], x[1, i], x[2, i]), (x[3, i], x[4, i], x[5, i], x[6, i]), inputs, k, c
        )
    for _ in range(n_sub - 1):
        for i in range(x.shape[1]):
            x[0, i], x[1, i], x[2, i], mu_f, mu_r, accel = step_1(
                (x[0, i], x[1, i], x[2, i]), (x[3, i], x[4, i], x[5, i], x[6, i]), inputs, k, c
            )
            mu_f_out[i] += mu_f
            mu_r_out[i] += mu_r
            accel_out[i] += accel
    if n_sub > 1:
        for i in range(x.shape[1]):
            mu_f_out[i] *= inv_n
            mu_r_out[i] *= inv_n
            accel_out[i] *= inv_n
