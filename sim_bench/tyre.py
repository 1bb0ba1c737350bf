r"""The plant's own tyre: Magic Formula with load sensitivity, and its slip ratio.

The bench's truth, written apart from the ECU's model (:mod:`tval_ecu.core.tyre`), so that
the plant can differ from what the ECU believes. The force law is the longitudinal Magic
Formula (paper eq. magic),

.. math::

    \mu(\kappa) = D \sin\big(C \arctan(\varphi)\big), \qquad
    \varphi = B\kappa - E\,(B\kappa - \arctan B\kappa),

with, for ``tyre = "own"``, the peak and the slip stiffness depending on the wheel load
as Pacejka's MF 5.2/6.1 coefficients make them (pDx2 and pKx2, pKx3, linearised about
the nominal load F_z0):

.. math::

    df_z = \frac{F_z - F_{z0}}{F_{z0}}, \qquad
    D(F_z) = D\,(1 - s_D\,df_z), \qquad
    \Big(\frac{K_x}{F_z}\Big)(F_z) = B C D\,(1 + s_K\,df_z)

so B(F_z) = B (1 + s_K df_z) / (1 - s_D df_z); s_D is the scenario's
``load_sensitivity`` and s_K its ``stiffness_load_sensitivity``. With s_D = s_K = 0 this
is the ECU's formula: the kernel below repeats :func:`tval_ecu.core.tyre.mu_and_slope`'s
arithmetic operation for operation, and ``tests/sim_bench/test_plant_truth.py`` checks
the two bit for bit, so that a scenario without a ``[plant]`` table runs the paper's
idealised case exactly. The slip relaxation (first-order lag of the slip the force sees)
is integrated by the plant (:mod:`sim_bench.plant`).
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from tval_ecu import jit

FloatArray = npt.NDArray[np.float64]
#: A factor: one number (or an array of them, as the surfaces' type allows).
Factor = float | npt.NDArray[np.floating[Any]]

#: Speed (m/s) below which the plant's slip ratio holds its denominator (standstill gives
#: a finite slip); the same value as the ECU's, by choice.
SLIP_SPEED_FLOOR_M_S = 0.5
#: Lowest factor 1 - s_D df_z the load sensitivity may give (an overloaded tyre keeps
#: a tenth of its nominal peak instead of a negative one).
MIN_PEAK_FACTOR = 0.1


class TyreParams(Protocol):
    """A Magic Formula parameter set (B, C, D, E) at the nominal load."""

    @property
    def B(self) -> Factor:  # noqa: N802 - the formula's names
        """Stiffness factor."""

    @property
    def C(self) -> Factor:  # noqa: N802
        """Shape factor."""

    @property
    def D(self) -> Factor:  # noqa: N802
        """Peak factor (the peak friction at the nominal load)."""

    @property
    def E(self) -> Factor:  # noqa: N802
        """Curvature factor."""


def slip_ratio(omega_rad_s: FloatArray, speed_m_s: float, radius_m: float) -> FloatArray:
    r"""Longitudinal slip ratio per wheel, :math:`(\omega R - U) / \max(|U|, U_{min})`."""
    denom = max(abs(speed_m_s), SLIP_SPEED_FLOOR_M_S)
    return np.asarray((np.multiply(omega_rad_s, radius_m) - speed_m_s) / denom)


def load_scaled(
    tyre: TyreParams,
    fz_n: FloatArray,
    nominal_load_n: float,
    load_sensitivity: float,
    stiffness_load_sensitivity: float,
) -> tuple[FloatArray, FloatArray]:
    r"""B and D per wheel at the loads ``fz_n`` (module docstring).

    .. math::

        D_j = D\,\max(1 - s_D\,df_{z,j}, f_{min}), \qquad
        B_j = B\,\frac{\max(1 + s_K\,df_{z,j}, f_{min})}{\max(1 - s_D\,df_{z,j}, f_{min})}

    Returns
    -------
    tuple of numpy.ndarray
        (B, D), each shape of ``fz_n``.
    """
    dfz = (fz_n - nominal_load_n) / nominal_load_n
    peak_factor = np.maximum(1.0 - load_sensitivity * dfz, MIN_PEAK_FACTOR)
    stiffness_factor = np.maximum(1.0 + stiffness_load_sensitivity * dfz, MIN_PEAK_FACTOR)
    b_w = np.asarray(tyre.B * stiffness_factor / peak_factor, dtype=np.float64)
    return b_w, np.asarray(tyre.D * peak_factor, dtype=np.float64)


def mu_and_slope(
    kappa: FloatArray, B: Factor, C: Factor, D: Factor, E: Factor
) -> tuple[FloatArray, FloatArray]:
    r"""Magic Formula friction and its slip derivative per wheel.

    .. math::

        \frac{d\mu}{d\kappa} = D\cos(C\arctan\varphi)\,\frac{C}{1+\varphi^2}\,
        B\Big(1 - E + \frac{E}{1 + (B\kappa)^2}\Big)

    Parameters
    ----------
    kappa
        (n,) slip ratio (-).
    B, D
        (n,) stiffness and peak factors (one per wheel, or broadcast from a scalar).
    C, E
        Shape and curvature factors.

    Returns
    -------
    tuple of numpy.ndarray
        (n,) mu and (n,) d mu / d kappa.
    """
    n = kappa.shape[0]
    k = np.ascontiguousarray(kappa, dtype=np.float64)
    mu_out, slope_out = np.empty(n), np.empty(n)
    _mf_kernel(k, _column(B, n), float(C), _column(D, n), float(E), mu_out, slope_out)
    return mu_out, slope_out


def _column(x: Factor, n: int) -> FloatArray:
    # One value per wheel, contiguous float64 (a scalar is repeated).
    if isinstance(x, np.ndarray) and x.shape == (n,) and x.dtype == np.float64:
        return np.ascontiguousarray(x)
    return np.full(n, float(x))


@jit.kernel
def _mf_kernel(
    kappa: FloatArray,
    B: FloatArray,
    C: float,
    D: FloatArray,
    E: float,
    mu_out: FloatArray,
    slope_out: FloatArray,
) -> None:
    # The ECU's tyre kernel's operations in the same order (module docstring), with the
    # same portable arctangent, sine and cosine (no libm, no SIMD library: CPU-independent).
    c = jit.F64
    for i in range(mu_out.shape[0]):
        b = B[i]
        bk = b * kappa[i]
        atan_bk, d_atan_bk = jit.atan_and_slope(bk, c)
        phi = bk - E * (bk - atan_bk)
        dphi = b * (c.one - E + E * d_atan_bk)
        atan_phi, d_atan_phi = jit.atan_and_slope(phi, c)
        s, co = jit.sin_cos_any(C * atan_phi)
        mu_out[i] = D[i] * s
        slope_out[i] = D[i] * co * C * d_atan_phi * dphi
