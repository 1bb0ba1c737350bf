r"""Compiled kernels: the numba settings, and the elementary functions they may call.

The estimator's and the DCEE's per-particle loops (:mod:`.estimator.model`,
:mod:`.controller.dcee`) are compiled with numba. A loop only becomes SIMD code when it
calls no library function and has no division check, so every kernel is compiled with

- ``error_model="numpy"`` (a division by zero gives inf or nan, as in numpy, instead
  of raising; the kernels' callers handle non-finite results as before);
- a subset of fast-math: no NaN/inf assumptions dropped (``nnan``, ``ninf`` stay off,
  the filter relies on non-finite values propagating), no reassociation (``reassoc``
  off: the kernels hold no reduction, and re-ordered sums would make the result depend
  on the CPU's vector width); allowed are ``nsz`` (the sign of zero), ``arcp``
  (reciprocals) and ``contract`` (fused multiply-add);
- the arctangent, sine and cosine below as polynomials instead of ``math.atan`` and
  ``math.sin`` (which numba calls once per element), and as few divisions as the
  equations allow (a vector division costs about as much as 16 multiply-adds);
- on CPUs with AVX-512, 512-bit vectors (:func:`_prefer_wide_vectors`).

The compiled code is cached on disk (numba's ``cache=True``, in ``__pycache__`` next
to the source or under ``NUMBA_CACHE_DIR``), so only the first process after an
install pays the compilation (about 6 s); :func:`tval_ecu.core.step.warm_up_kernels`
runs every kernel once so that no ECU cycle does.

Polynomial accuracy (measured against numpy on 200,001 points, float64): arctangent
7.3e-11 absolute on the whole real line; sine 2.7e-13 and cosine 8.0e-13 absolute on
:math:`[-\pi, \pi]`. The coefficients are least-squares fits on 4,000 Chebyshev nodes,
refined by 30 Lawson reweightings towards the minimax fit.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any, NamedTuple, TypeVar, cast


def _prefer_wide_vectors() -> None:
    """Let LLVM use 512-bit vectors on CPUs that have them (module docstring).

    LLVM's tuning for Intel's AVX-512 server cores prefers 256-bit vectors (against the
    clock reduction that wide vectors can cause in light code); the kernels here are
    long, dense floating-point loops, and the estimator's step ran 1.36 times faster
    with 512-bit vectors on the ECU's machine. Applied through numba's own
    ``NUMBA_CPU_NAME`` / ``NUMBA_CPU_FEATURES`` settings, so only when the user has set
    neither, when ``TVAL_JIT_VECTOR_BITS`` is not 256, and only if numba has not been
    imported yet (its settings are read once).
    """
    if os.environ.get("TVAL_JIT_VECTOR_BITS") == "256":
        return
    if "NUMBA_CPU_NAME" in os.environ or "NUMBA_CPU_FEATURES" in os.environ:
        return
    import sys

    if "numba" in sys.modules:
        return
    import llvmlite.binding as llvm

    features = llvm.get_host_cpu_features()
    if not features.get("avx512f", False):
        return
    os.environ["NUMBA_CPU_NAME"] = llvm.get_host_cpu_name()
    os.environ["NUMBA_CPU_FEATURES"] = features.flatten() + ",-prefer-256-bit"


_prefer_wide_vectors()

import numba  # noqa: E402  (after its settings)
import numpy as np  # noqa: E402

F = TypeVar("F", bound=Callable[..., Any])

#: Fast-math flags of every kernel (module docstring).
FASTMATH_FLAGS = frozenset({"nsz", "arcp", "contract"})


def kernel(fn: F) -> F:
    """Compile ``fn`` with numba in nopython mode with this module's settings, cached."""
    compiled = numba.njit(cache=True, error_model="numpy", fastmath=set(FASTMATH_FLAGS))(fn)
    return cast(F, compiled)


def inline(fn: F) -> F:
    """:func:`kernel` for a scalar helper, inlined into every kernel that calls it.

    Inlined in numba's own IR: a call that LLVM would see as a call into another
    compiled function would stop the caller's loop from vectorising.
    """
    compiled = numba.njit(
        cache=True, error_model="numpy", fastmath=set(FASTMATH_FLAGS), inline="always"
    )(fn)
    return cast(F, compiled)


HALF_PI = 0.5 * math.pi

# atan(t) = t P(t^2) on [0, 1].
_ATAN = (
    0.9999999999618029,
    -0.3333333208229001,
    0.19999932918564306,
    -0.1428431180427846,
    0.11095927107886004,
    -0.08992923621229906,
    0.07282999914121441,
    -0.05498183384049513,
    0.03505953222022501,
    -0.016749380691735805,
    0.005121111877628912,
    -0.0007341905303189412,
)
# sin(y) = y S(y^2) and cos(y) = K(y^2) on [-pi/2, pi/2].
_SIN = (
    0.9999999999999579,
    -0.1666666666650371,
    0.008333333322063345,
    -0.00019841266980610158,
    2.755697709344305e-06,
    -2.5031189963528186e-08,
    1.5424517006408267e-10,
)
_COS = (
    0.9999999999992016,
    -0.49999999996919336,
    0.0416666664683453,
    -0.0013888884091869563,
    2.4801033759500937e-05,
    -2.7524450027767793e-07,
    1.990456737164766e-09,
)


class Real(NamedTuple):
    """The constants of the kernels in one floating-point type (float64 or float32).

    A kernel takes one of these (:data:`F64`, :data:`F32`) and writes every constant as
    a field of it, so that the same source compiles to a float64 and a float32 kernel (a
    numba literal such as ``2.0`` is a float64 and would promote float32 arithmetic).
    """

    zero: float
    one: float
    two: float
    half_pi: float
    pi: float
    atan: tuple[float, ...]
    sin: tuple[float, ...]
    cos: tuple[float, ...]


def _real(kind: type[np.floating[Any]]) -> Real:
    # Typed as float for the kernels' annotations; the values are numpy scalars of `kind`.
    f = cast(Callable[[float], float], kind)
    return Real(
        f(0.0),
        f(1.0),
        f(2.0),
        f(HALF_PI),
        f(math.pi),
        tuple(f(a) for a in _ATAN),
        tuple(f(a) for a in _SIN),
        tuple(f(a) for a in _COS),
    )


F64 = _real(np.float64)
F32 = _real(np.float32)


def real_of(dtype: np.dtype[Any]) -> Real:
    """:data:`F64` or :data:`F32` for an array's dtype (ValueError for any other)."""
    if dtype == np.float64:
        return F64
    if dtype == np.float32:
        return F32
    raise ValueError(f"kernels run in float64 or float32, not {dtype}")


@inline
def horner(coefficients: tuple[float, ...], s: float) -> float:
    r""":math:`\sum_k a_k s^k` by Horner's rule, from the highest coefficient down.

    The loop runs over a tuple whose length numba knows, so it is unrolled: the same
    multiply-adds, in the same order, as the chain written out.
    """
    n = len(coefficients)
    p = coefficients[n - 1]
    for k in range(n - 2, -1, -1):
        p = p * s + coefficients[k]
    return p


@inline
def atan_and_slope(x: float, c: Real) -> tuple[float, float]:
    r"""Arctangent of any real x (to 7.3e-11 in float64) and its derivative :math:`1/(1+x^2)`.

    .. math::

        \arctan x = \operatorname{sign}(x)
        \begin{cases} t P(t^2), & t = |x| \le 1 \\
                      \pi/2 - t' P(t'^2), \ t' = 1/|x|, & |x| > 1 \end{cases}

    Both reciprocals come from one division, :math:`q = 1/(|x|(1+x^2))`:
    :math:`1/|x| = q (1+x^2)` and :math:`1/(1+x^2) = q |x|` (a division costs as much
    as about 16 multiply-adds in these loops).
    """
    a = abs(x)
    d = c.one + x * x
    big = a > c.one
    q = c.one / (a * d if big else d)
    t = q * d if big else a
    s = t * t
    p = horner(c.atan, s)
    r = t * p
    r = c.half_pi - r if big else r
    return (-r if x < c.zero else r), (q * a if big else q)


@inline
def sin_cos(y: float, c: Real) -> tuple[float, float]:
    r"""Sine and cosine of y in :math:`[-\pi, \pi]`, to 8e-13 in float64.

    Outside :math:`[-\pi/2, \pi/2]` the argument is reflected,
    :math:`\sin y = \sin(\pm\pi - y)`, :math:`\cos y = -\cos(\pm\pi - y)`. The Magic
    Formula's argument :math:`C \arctan\varphi` stays in :math:`[-\pi, \pi]` for C <= 2
    (the prior's C is at most 1.7).
    """
    far = abs(y) > c.half_pi
    r = (c.pi - y if y > c.zero else -c.pi - y) if far else y
    s = r * r
    sp = horner(c.sin, s)
    cp = horner(c.cos, s)
    return r * sp, -cp if far else cp
