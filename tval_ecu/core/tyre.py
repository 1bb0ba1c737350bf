r"""Longitudinal Magic Formula tyre model (paper eq. magic) and slip ratio (eq. slip).

The ECU's model of its four tyres (the bench's plant has its own, :mod:`sim_bench.tyre`,
which with its ``tyre = "shared"`` default is this formula bit for bit):

.. math::

    \mu(\kappa) = D \sin\big(C \arctan(\varphi)\big), \qquad
    \varphi = B\kappa - E\,(B\kappa - \arctan B\kappa)

with B the stiffness, C the shape, D the peak and E the curvature factor. The function
is odd in the slip ratio kappa: driving (kappa > 0) and braking (kappa < 0) are
mirror images. Every function here broadcasts over numpy arrays of any shape (a scalar
parameter set against a slip vector, or one parameter set per particle).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from tval_ecu import jit

FloatArray = npt.NDArray[np.float64]
ArrayLike = float | npt.NDArray[np.floating]

#: Speed (m/s) below which the slip ratio's denominator is held, so that standstill gives
#: a finite slip: eq. slip divides by U.
SLIP_SPEED_FLOOR_M_S = 0.5


class MagicFormula(NamedTuple):
    """One Magic Formula parameter set (B, C, D, E); fields may be arrays that broadcast."""

    B: ArrayLike
    C: ArrayLike
    D: ArrayLike
    E: ArrayLike


def mu(kappa: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike, E: ArrayLike) -> FloatArray:
    r"""Friction coefficient at slip ratio ``kappa`` (eq. magic).

    .. math:: \mu = D \sin(C \arctan(B\kappa - E(B\kappa - \arctan B\kappa)))

    Parameters
    ----------
    kappa
        Longitudinal slip ratio (-), any shape.
    B, C, D, E
        Stiffness, shape, peak and curvature factors; broadcast against ``kappa``.

    Returns
    -------
    numpy.ndarray
        mu (-), the broadcast shape of the inputs.
    """
    return mu_and_slope(kappa, B, C, D, E)[0]


def mu_and_slope(
    kappa: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike, E: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    r"""Magic Formula friction and its slip derivative, sharing the intermediate terms.

    .. math::

        \mu = D\sin(C\arctan\varphi), \qquad
        \frac{d\mu}{d\kappa} = D\cos(C\arctan\varphi)\,\frac{C}{1+\varphi^2}\,
        B\Big(1 - E + \frac{E}{1 + (B\kappa)^2}\Big)

    Compiled (:func:`_atan_phi` with :func:`.jit.sin_cos_any`, so any C), from
    arithmetic alone: the result does not depend on the CPU, where numpy's ``arctan``
    and ``sin`` take other SIMD paths on other CPUs (AVX2, AVX-512) and differ in the
    last bits.

    Parameters
    ----------
    kappa, B, C, D, E
        As for :func:`mu`.

    Returns
    -------
    tuple of numpy.ndarray
        (mu, d mu / d kappa), each the broadcast shape of the inputs; mu is odd and
        its derivative even in kappa.
    """
    columns = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (kappa, B, C, D, E)))
    shape = columns[0].shape
    k, b, c, d, e = (np.ascontiguousarray(a).ravel() for a in columns)
    mu_out, slope_out = np.empty(k.size), np.empty(k.size)
    _mu_kernel(k, b, c, d, e, mu_out, slope_out)
    return mu_out.reshape(shape), slope_out.reshape(shape)


@jit.kernel
def _mu_kernel(
    kappa: FloatArray,
    B: FloatArray,
    C: FloatArray,
    D: FloatArray,
    E: FloatArray,
    mu_out: FloatArray,
    slope_out: FloatArray,
) -> None:
    for i in range(mu_out.shape[0]):
        atan_phi, d_atan_phi, dphi = _atan_phi(kappa[i], B[i], E[i], jit.F64)
        s, co = jit.sin_cos_any(C[i] * atan_phi)
        mu_out[i] = D[i] * s
        slope_out[i] = D[i] * co * C[i] * d_atan_phi * dphi


@jit.inline
def mu_and_slope_1(
    kappa: float, B: float, C: float, D: float, E: float, c: jit.Real
) -> tuple[float, float]:
    r"""Compiled scalar :func:`mu_and_slope` for the ECU's kernels (:mod:`.jit`).

    The same equations, with :func:`.jit.atan_and_slope` and :func:`.jit.sin_cos`, in the
    floating-point type of ``c``, for C <= 3 (:func:`.jit.sin_cos`'s range; the prior's C
    is at most 1.7). mu and its slope are within 1e-9 of numpy's ``arctan`` and ``sin``
    in float64 for the prior's parameters (``tests/tval_ecu/core/test_jit.py``).
    """
    atan_phi, d_atan_phi, dphi = _atan_phi(kappa, B, E, c)
    return _mu_slope(atan_phi, d_atan_phi, dphi, C, D, c)


@jit.inline
def _atan_phi(kappa: float, B: float, E: float, c: jit.Real) -> tuple[float, float, float]:
    # arctan(phi), its derivative in phi, and d phi / d kappa (mu_and_slope).
    bk = B * kappa
    atan_bk, d_atan_bk = jit.atan_and_slope(bk, c)
    phi, dphi = _phi_1(bk, atan_bk, d_atan_bk, B, E, c)
    atan_phi, d_atan_phi = jit.atan_and_slope(phi, c)
    return atan_phi, d_atan_phi, dphi


@jit.inline
def mu_and_slope_2(
    kappa_1: float, kappa_2: float, B: float, C: float, D: float, E: float, c: jit.Real
) -> tuple[float, float, float, float]:
    """:func:`mu_and_slope_1` at two slips of one tyre (the model's two axles).

    Each pair of arctangents shares one division (:func:`.jit.atan_and_slope_2`).
    Returns (mu_1, slope_1, mu_2, slope_2).
    """
    bk_1, bk_2 = B * kappa_1, B * kappa_2
    atan_1, d_atan_1, atan_2, d_atan_2 = jit.atan_and_slope_2(bk_1, bk_2, c)
    phi_1, dphi_1 = _phi_1(bk_1, atan_1, d_atan_1, B, E, c)
    phi_2, dphi_2 = _phi_1(bk_2, atan_2, d_atan_2, B, E, c)
    atan_1, d_atan_1, atan_2, d_atan_2 = jit.atan_and_slope_2(phi_1, phi_2, c)
    mu_1, slope_1 = _mu_slope(atan_1, d_atan_1, dphi_1, C, D, c)
    mu_2, slope_2 = _mu_slope(atan_2, d_atan_2, dphi_2, C, D, c)
    return mu_1, slope_1, mu_2, slope_2


@jit.inline
def _phi_1(
    bk: float, atan_bk: float, d_atan_bk: float, B: float, E: float, c: jit.Real
) -> tuple[float, float]:
    # phi and d phi / d kappa (mu_and_slope).
    return bk - E * (bk - atan_bk), B * (c.one - E + E * d_atan_bk)


@jit.inline
def _mu_slope(
    atan_phi: float, d_atan_phi: float, dphi: float, C: float, D: float, c: jit.Real
) -> tuple[float, float]:
    # mu = D sin(C atan phi) and its slope (mu_and_slope).
    s, co = jit.sin_cos(C * atan_phi, c)
    return D * s, D * co * C * d_atan_phi * dphi


def mu_and_slope_particles(
    kappa: float | FloatArray, B: FloatArray, C: FloatArray, D: FloatArray, E: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """:func:`mu_and_slope` of one parameter set per particle, without its broadcasting.

    Parameters
    ----------
    kappa
        Slip ratio (-): one value, or one per particle.
    B, C, D, E
        (N,) Magic Formula factors of the particles.

    Returns
    -------
    tuple of numpy.ndarray
        (N,) mu (-) and (N,) d mu / d kappa (-).
    """
    n = B.shape[0]

    def column(a: float | FloatArray) -> FloatArray:
        if isinstance(a, np.ndarray) and a.shape == (n,) and a.dtype == np.float64:
            return np.ascontiguousarray(a)
        return np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=np.float64), (n,)))

    mu_out, slope_out = np.empty(n), np.empty(n)
    _mu_kernel(column(kappa), column(B), column(C), column(D), column(E), mu_out, slope_out)
    return mu_out, slope_out


def slip_ratio(omega_rad_s: ArrayLike, speed_m_s: ArrayLike, radius_m: float) -> FloatArray:
    r"""Longitudinal slip ratio (eq. slip) with a guarded denominator.

    .. math:: \kappa = \frac{\omega R - U}{\max(|U|, U_{min})}

    ``U_min`` is :data:`SLIP_SPEED_FLOOR_M_S`. Above it this is exactly eq. slip; below
    it the slip, and with it the tyre force, fades linearly to zero as the car and the
    wheel come to rest together, so standstill gives no division by zero.

    Parameters
    ----------
    omega_rad_s
        Wheel spin (rad/s).
    speed_m_s
        Longitudinal speed of the wheel centre (m/s).
    radius_m
        Rolling radius R (m).

    Returns
    -------
    numpy.ndarray
        kappa (-).
    """
    denom = np.maximum(np.abs(speed_m_s), SLIP_SPEED_FLOOR_M_S)
    return np.asarray((np.multiply(omega_rad_s, radius_m) - speed_m_s) / denom)


class TyrePeak(NamedTuple):
    """Where the driving half of a Magic Formula curve peaks."""

    kappa: FloatArray
    """Slip ratio of the peak (-), > 0; the braking peak is at -kappa."""
    mu: FloatArray
    """Friction at the peak (-); equals D whenever C > 1 and the peak is reachable."""


def peak(B: ArrayLike, C: ArrayLike, D: ArrayLike, E: ArrayLike) -> TyrePeak:
    """Peak slip and peak friction of the driving branch (kappa > 0).

    For C > 1 the curve peaks where C arctan(phi) = pi/2, i.e. phi* = tan(pi / (2C)),
    and the peak value is D. phi(kappa) rises monotonically for E <= 1; for E > 1 it
    rises only up to B kappa = 1/sqrt(E - 1), and if phi* lies above that maximum the
    curve peaks there instead with a value below D. For C <= 1 the curve has no
    interior peak (it rises towards D sin(C pi/2)); then the slip is reported as
    inf and mu as that supremum. Solved by bisection on B kappa (vectorised, 80
    halvings of [0, 1e4]: exact to rounding for any parameter set of the prior).

    Parameters
    ----------
    B, C, D, E
        Magic Formula factors; scalars or arrays that broadcast.

    Returns
    -------
    TyrePeak
        Peak slip and peak friction, the broadcast shape of the inputs.
    """
    B_a, C_a, D_a, E_a = np.broadcast_arrays(
        *(np.asarray(x, dtype=np.float64) for x in (B, C, D, E))
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        u_turn = np.where(E_a > 1.0, 1.0 / np.sqrt(np.maximum(E_a - 1.0, 1e-300)), 1e4)
        phi_star = np.where(C_a > 1.0, np.tan(np.pi / (2.0 * C_a)), np.inf)

    def phi_of_u(u: FloatArray) -> FloatArray:
        return np.asarray(u - E_a * (u - np.arctan(u)))

    reachable = phi_of_u(u_turn) >= phi_star
    lo = np.zeros_like(B_a)
    hi = u_turn.copy()
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        below = phi_of_u(mid) < phi_star
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    u_peak = np.where(reachable, 0.5 * (lo + hi), u_turn)
    kappa_peak = u_peak / B_a
    mu_peak = mu(kappa_peak, B_a, C_a, D_a, E_a)
    no_peak = C_a <= 1.0
    kappa_peak = np.where(no_peak, np.inf, kappa_peak)
    mu_peak = np.where(no_peak, D_a * np.sin(C_a * np.pi / 2.0), mu_peak)
    return TyrePeak(kappa=np.asarray(kappa_peak), mu=np.asarray(mu_peak))
