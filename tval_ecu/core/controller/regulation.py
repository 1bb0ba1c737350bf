r"""Regulation of TVAL (paper sec. 5): energy, stability, availability and blending.

Each check is a pure function of estimated or predicted quantities; the controller
(:mod:`.tval`) calls them every cycle and requests active learning only when all three
hold, :math:`\tau_r = \tau_p \wedge \tau_s \wedge \tau_a`.

- **Energy** (eq. power with the hysteresis switch): the ratio
  :math:`\rho = S^2_k / S^2_{k+1|k}` of the variance of the estimated maximum rear force
  to its variance predicted after the DCEE action. The paper's test is
  :math:`\rho > 1`; with the hysteresis the switch turns on when :math:`\rho > k_{s2}`
  and off when :math:`\rho < k_{s1}` (:math:`1 \le k_{s1} < k_{s2}`), and keeps its
  state in between.
- **Stability** (eqs. undsteer, vcritical, vcrit): cornering stiffness per wheel under
  longitudinal force (Pacejka 2002), understeer gradient from the axle stiffnesses and
  the static axle loads, critical speed; TVAL only while the predicted speed stays below
  it when the car oversteers.
- **Availability** (eq. ava, read as in ``docs/controller.md``): the front tyre at its
  estimated peak must supply the driver's demand minus the rear exploration force,
  :math:`|F_{ref} - F^*_r| \le F^*_f` per side.
- **Input management** (eqs. linmapfn, hystf, linmapweight): a request counter
  :math:`f_k = f_{k-1} \pm 1`, clamped to :math:`[0, \Delta P]`, and
  :math:`w_1 = f_k / \Delta P`, with :math:`\Delta P` counted in cycles.
"""

from __future__ import annotations

import math

from tval_ecu.core.vehicle import GRAVITY_M_S2


def energy_switch(on: bool, s2_now: float, s2_pred: float, k_s1: float, k_s2: float) -> bool:
    r"""Hysteresis switch of the energy request :math:`\tau_p`.

    .. math::

        \rho = S^2_k / S^2_{k+1|k};\quad
        \tau_{p,k} = \begin{cases} 1 & \rho > k_{s2} \\ 0 & \rho < k_{s1} \\
        \tau_{p,k-1} & \text{otherwise} \end{cases}

    A predicted variance of zero with a positive current one counts as an infinite ratio
    (the action would settle the question); both zero (or a non-finite input) as 1.
    """
    if not (math.isfinite(s2_now) and math.isfinite(s2_pred)) or s2_now <= 0.0:
        ratio = 1.0
    elif s2_pred <= 0.0:
        ratio = math.inf
    else:
        ratio = s2_now / s2_pred
    if ratio > k_s2:
        return True
    if ratio < k_s1:
        return False
    return on


def cornering_stiffness_n_rad(c1_per_rad: float, c2: float, fz0_n: float, fz_n: float) -> float:
    r"""Cornering stiffness of one tyre at its normal load, without longitudinal force.

    .. math:: C_{F\alpha}(F_z) = c_1 c_2 F_{z0} \sin\big(2 \arctan(F_z / (c_2 F_{z0}))\big)

    (Pacejka 2002, the paper's eq. below eq. vcrit); N/rad. Evaluated as
    :math:`\sin(2\arctan x) = 2x / (1 + x^2)` with :math:`x = F_z / (c_2 F_{z0})`: the same
    value from arithmetic alone, where the C library's ``sin`` and ``atan`` take other code
    paths on CPUs with and without FMA.
    """
    x = max(fz_n, 0.0) / (c2 * fz0_n)
    return c1_per_rad * c2 * fz0_n * (2.0 * x / (1.0 + x * x))


def reduced_cornering_stiffness_n_rad(
    c_f_alpha_n_rad: float, mu: float, fz_n: float, fx_n: float, n: float
) -> float:
    r"""Cornering stiffness under a longitudinal force (Pacejka's reduction).

    .. math::

        \varphi = \Big[1 - \big(|F_x| / (\mu F_z)\big)^n\Big]^{1/n}, \qquad
        C_\alpha = \varphi \big(C_{F\alpha} - \tfrac12 \mu F_z\big)
                 + \tfrac12 \big(\mu F_z - |F_x|\big)

    The paper writes :math:`F_x` for a driving tyre; the reduction is symmetric in
    braking, so :math:`|F_x|` is used, clamped to the friction limit :math:`\mu F_z`
    (where the tyre has no lateral stiffness left). Returns N/rad, >= 0.
    """
    limit = max(mu, 0.0) * max(fz_n, 0.0)
    if limit <= 0.0:
        return 0.0
    ratio = min(abs(fx_n) / limit, 1.0)
    phi = float((1.0 - ratio**n) ** (1.0 / n))
    return max(phi * (c_f_alpha_n_rad - 0.5 * limit) + 0.5 * (limit - min(abs(fx_n), limit)), 0.0)


def understeer_gradient(
    fz_front_static_n: float,
    fz_rear_static_n: float,
    c_alpha_front_n_rad: float,
    c_alpha_rear_n_rad: float,
) -> float:
    r"""Understeer gradient from axle loads and axle cornering stiffnesses (rad).

    .. math:: K_{us} = \frac{F_{zf0}}{C_{\alpha f}} - \frac{F_{zr0}}{C_{\alpha r}}

    An axle without lateral stiffness makes the car infinitely oversteering (rear) or
    understeering (front); the rear wins when both are zero.
    """
    if c_alpha_rear_n_rad <= 0.0:
        return -math.inf
    if c_alpha_front_n_rad <= 0.0:
        return math.inf
    return fz_front_static_n / c_alpha_front_n_rad - fz_rear_static_n / c_alpha_rear_n_rad


def critical_speed_m_s(k_us: float, wheelbase_m: float) -> float:
    r"""Critical speed of an oversteering car, :math:`v_{crit} = \sqrt{g l / |K_{us}|}`.

    Returns inf for :math:`K_{us} \ge 0` (no critical speed) and 0 for
    :math:`K_{us} = -\infty`.
    """
    if not k_us < 0.0:
        return math.inf
    return math.sqrt(GRAVITY_M_S2 * wheelbase_m / abs(k_us))


def stability_ok(speed_pred_m_s: float, k_us: float, v_crit_m_s: float) -> bool:
    r""":math:`\tau_s`: an understeering car, or a predicted speed below :math:`v_{crit}`."""
    return k_us >= 0.0 or abs(speed_pred_m_s) < v_crit_m_s


def availability_ok(force_ref_n: float, fmax_rear_n: float, fmax_front_n: float) -> bool:
    r""":math:`\tau_a`: the front tyre's estimated peak covers the reactive force, per side.

    .. math:: |F_{ref} - F^*_r| \le F^*_f
    """
    return abs(force_ref_n - fmax_rear_n) <= fmax_front_n


def request_counter(count: int, request: bool, delta_p_steps: int) -> int:
    r"""Request counter, eqs. linmapfn and hystf.

    .. math:: f_k = \mathrm{clip}(f_{k-1} + [\tau_r] - [\lnot\tau_r],\ 0,\ \Delta P)
    """
    return min(max(count + (1 if request else -1), 0), delta_p_steps)


def blend(weight: float, tval: float, driver: float) -> float:
    r"""Eq. linmapweight for one wheel: :math:`U_{veh} = w_1 U_{tv} + (1 - w_1) U_{driver}`."""
    return weight * tval + (1.0 - weight) * driver
