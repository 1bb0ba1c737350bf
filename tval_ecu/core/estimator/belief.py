r"""The estimator's belief: the particle layout, and the weighted cloud as a typed value.

Each particle is the augmented state of paper eq. abssystdyn,
:math:`\chi = [v, \omega_f, \omega_r, B, C, D, E]`: the vehicle's speed, the front and
rear wheel speeds, and the Magic Formula parameters of the road (paper eq. MF). The
cloud is stored as one C-contiguous (7, N) float64 array, a row per component, in the
order of :class:`Row`; this module is the only place that says which row is which.
Code outside the estimator reads a :class:`Belief` by name.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class Row(enum.IntEnum):
    """The rows of the particle array (module docstring)."""

    SPEED = 0
    """v: the vehicle's longitudinal speed (m/s)."""
    OMEGA_FRONT = 1
    """omega_f: the front wheels' angular speed (rad/s)."""
    OMEGA_REAR = 2
    """omega_r: the rear wheels' angular speed (rad/s)."""
    B = 3
    """Magic Formula stiffness factor B."""
    C = 4
    """Magic Formula shape factor C."""
    D = 5
    """Magic Formula peak factor D: the road's peak friction coefficient."""
    E = 6
    """Magic Formula curvature factor E."""


#: Rows per particle, and how many of them are vehicle states (the rest: parameters).
N_DIMS = len(Row)
N_STATES = 3
#: The vehicle states' rows and the Magic Formula parameters' rows (B, C, D, E).
STATE_ROWS = slice(Row.SPEED, Row.OMEGA_REAR + 1)
PARAM_ROWS = slice(Row.B, Row.E + 1)


@dataclass(frozen=True, slots=True)
class Belief:
    """The weighted particle cloud after one estimator step.

    ``particles`` is the (7, N) cloud (rows :class:`Row`) and ``weights`` its normalised
    weights :math:`W^i` (after a resampling: the resampled cloud, uniform weights);
    ``mean`` is the weighted mean of every row over the cloud before any resampling
    (the estimate's, paper eq. exp). The arrays belong to the estimator's state of that
    step and are not written afterwards. ``peak_mu_bounds`` are D's published 5 % and
    95 % quantiles (:mod:`.filter`, step 5: rounded outwards, the prior's D range while
    the belief is at the prior's edge); None where the cloud was built by hand, and
    :attr:`peak_mu_low` is then D's lowest particle, which is never above them.
    """

    particles: FloatArray
    weights: FloatArray
    mean: FloatArray
    peak_mu_bounds: tuple[float, float] | None = None

    def row(self, row: Row) -> FloatArray:
        """One row of the cloud (a view)."""
        values: FloatArray = self.particles[row]
        return values

    @property
    def b(self) -> FloatArray:
        """B of every particle."""
        return self.row(Row.B)

    @property
    def c(self) -> FloatArray:
        """C of every particle."""
        return self.row(Row.C)

    @property
    def d(self) -> FloatArray:
        """D (peak friction) of every particle."""
        return self.row(Row.D)

    @property
    def e(self) -> FloatArray:
        """E of every particle."""
        return self.row(Row.E)

    @property
    def magic_formula(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(B, C, D, E) of every particle."""
        return self.b, self.c, self.d, self.e

    @property
    def speed_m_s(self) -> float:
        """The weighted mean speed v."""
        return float(self.mean[Row.SPEED])

    @property
    def omega_rear_rad_s(self) -> float:
        """The weighted mean rear wheel speed."""
        return float(self.mean[Row.OMEGA_REAR])

    @property
    def omega_front_rad_s(self) -> float:
        """The weighted mean front wheel speed."""
        return float(self.mean[Row.OMEGA_FRONT])

    @property
    def peak_mu(self) -> float:
        """The weighted mean D."""
        return float(self.mean[Row.D])

    @property
    def peak_mu_low(self) -> float:
        """D's lower bound: its 5 % quantile (the class docstring)."""
        if self.peak_mu_bounds is None:
            return float(np.min(self.d)) if self.d.size else float(self.mean[Row.D])
        return self.peak_mu_bounds[0]
