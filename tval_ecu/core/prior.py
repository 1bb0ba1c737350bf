r"""The estimator's prior box over the augmented state (paper Table init).

The paper prints E's range as [2.0, -12]; it is read as E in [-12, 2]
(``docs/physics.md``), and its top is cut at Pacejka's bound E <= 1.
With :math:`\varphi = (1 - E) B \kappa + E \arctan(B \kappa)`, the Magic Formula
:math:`\mu = D \sin(C \arctan\varphi)` turns back for E > 1: :math:`\varphi` falls
once :math:`(E - 1)(1 + B^2\kappa^2) > E`, and the force changes sign at a large enough
slip, which no tyre does. Those curves have a long flat top, so a tyre worked at its
peak without being driven well past it gives their forces with a much higher D: with E
up to 2 a wet learning cycle's data fit D from the truth up to 1.0 about equally well,
with E <= 1 they do not (``docs/controller.md``, "The prior's E"). The bench checks its
road surfaces against the Magic Formula part of this box, because a truth outside it
cannot be found by a filter whose particles never leave it.

D reaches down to 0.05, below the paper's 0.2, so that ice (about 0.1) and worse lie
inside the box. C keeps the paper's [1.3, 1.7], although published longitudinal Magic
Formula sets reach 1.9-2.3: with C up to 2.3 the box's volume is 2.5 times larger, and
the energy switch's variance ratio of a wide belief fell from 21.9 to 2.8 at the 2 m/s
crawl of short-dry (TVAL no longer asked to learn there), the dry start-up cycle of
short-mixed ended at 5.1 % instead of 3 % (``docs/estimator.md``). A road outside the
box shows as a belief piled up at its edge, which is flagged and made conservative
(:mod:`.estimator.filter`, step 5).
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Final

#: Initial ranges (low, high) of the augmented state chi = [v, omega_f, omega_r, B, C, D, E].
PRIOR_BOX: Final = MappingProxyType(
    {
        "v_m_s": (0.5, 4.5),
        "omega_f_rad_s": (2.0, 9.0),
        "omega_r_rad_s": (2.0, 9.0),
        "B": (4.0, 21.0),
        "C": (1.3, 1.7),
        "D": (0.05, 1.6),
        "E": (-12.0, 1.0),
    }
)

#: The Magic Formula parameters, in order.
TYRE_PARAMETER_NAMES: Final = ("B", "C", "D", "E")
