r"""Compiled kernels: the numba settings, and the elementary functions they may call.

The estimator's and the DCEE's per-particle loops (:mod:`tval_ecu.core.estimator.model`,
:mod:`tval_ecu.core.controller.dcee`) and the bench plant's tyre and wheel kernels
(:mod:`sim_bench.tyre`, :mod:`sim_bench.plant`) are compiled with numba. This module is
a numerical library like numpy, shared by the ECU and the bench; it holds no model. A
loop only becomes SIMD code when it calls no library function and has no division
check, so every kernel is compiled with

- ``error_model="numpy"`` (a division by zero gives inf or nan, as in numpy, instead
  of raising; the kernels' callers handle non-finite results as before);
- no fast-math at all (:data:`FASTMATH_FLAGS` is empty): every operation is rounded as
  IEEE 754 prescribes, in the order the source writes, so no result depends on the CPU. With
  ``contract`` LLVM fuses a multiply and an add into one FMA where the CPU has FMA (and
  not on one without, nor under ``NUMBA_CPU_NAME=generic``); with ``reassoc`` it
  re-orders sums by the vector width; ``arcp`` would allow reciprocal estimates, whose
  bits differ between CPU makers. The filter also relies on NaN and inf propagating
  (``nnan``, ``ninf``). ``tests/system/test_determinism.py`` runs the bench with the host's
  and a generic CPU's code and checks every recorded bit;
- the arctangent, sine and cosine below as polynomials instead of ``math.atan`` and
  ``math.sin`` (which numba calls once per element), and as few divisions as the
  equations allow (a vector division costs about as much as 16 multiply-adds);
- on CPUs with AVX-512, 512-bit vectors (:func:`_prefer_wide_vectors`, at import).

The compiled code is cached on disk (numba's ``cache=True``, in ``__pycache__`` next
to the source or under ``NUMBA_CACHE_DIR``), so only the first process after an
install pays the compilation (about 16 s); :func:`tval_ecu.core.step.warm_up_kernels`
runs every kernel once so that no ECU cycle does. numba checks a cached kernel against
its own source file only: after editing a helper that kernels inline from another file
(this one, ``core/tyre.py``, ``noise.py``, ``model.step_1``), delete the caches
(``find . -name '*.nb[ic]' -delete``), or the kernels keep the old helper.

Polynomial accuracy (measured against numpy on 200,001 points, float64): arctangent
7.3e-11 absolute on the whole real line; sine 2.7e-13 and cosine 8.0e-13 absolute on
:math:`[-\pi, \pi]`. The coefficients are least-squares fits on 4,000 Chebyshev nodes,
refined by 30 Lawson reweightings towards the minimax fit. The float32 constants
(:data:`F32`) are shorter fits of the same kind, accurate to float32's rounding
(1.2e-7 for the arctangent, 1.5e-7 for sine and cosine, in float32 arithmetic).
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable
from typing import Any, NamedTuple, TypeVar, cast

import llvmlite.binding as llvm
import numba
import numba.core.config
import numba.core.registry
import numpy as np


def _prefer_wide_vectors() -> None:
    """Let LLVM use 512-bit vectors on CPUs that have them (module docstring), or not.

    LLVM's tuning for Intel's AVX-512 server cores prefers 256-bit vectors (against the
    clock reduction that wide vectors can cause in light code); the kernels here are
    long, dense floating-point loops, faster with 512-bit vectors
    (``docs/performance.md``). This sets numba's own CPU settings,
    ``numba.core.config.CPU_NAME`` and ``CPU_FEATURES`` (what ``NUMBA_CPU_NAME`` and
    ``NUMBA_CPU_FEATURES`` set), to the host's CPU and features with
    ``-prefer-256-bit``; the process's environment is left as it is. With
    ``TVAL_JIT_VECTOR_BITS`` = 256 the features end in ``+prefer-256-bit`` instead: LLVM's
    own tuning for AMD's AVX-512 cores (znver4, znver5) prefers 512-bit vectors, so
    leaving the setting to the host would not give 256-bit code there. Nothing is set
    when either is set already (numba's environment variables rule) or when the CPU
    has no AVX-512.

    This runs when this module is imported, before its first kernel is declared, and
    cannot run later: numba builds its CPU target (LLVM's target machine, for the CPU
    name and features that are also part of every cached kernel's key) when the first
    numba function of the process is declared, not when it is compiled, and a setting
    made after that changes neither the code nor the cache. A set-up call at a
    program's start (:func:`tval_ecu.runtime.process.prepare_process`) would come too
    late: the programs import the kernels first.
    """
    config: Any = numba.core.config  # its settings are module globals made at run time
    if config.CPU_NAME is not None or config.CPU_FEATURES is not None:
        return
    if "_toplevel_target_context" in vars(numba.core.registry.cpu_target):
        return  # a numba function was declared before this module: too late (docstring)
    features = llvm.get_host_cpu_features()
    if not features.get("avx512f", False):
        return
    narrow = os.environ.get("TVAL_JIT_VECTOR_BITS") == "256"
    prefer = "+prefer-256-bit" if narrow else "-prefer-256-bit"
    config.CPU_NAME = llvm.get_host_cpu_name()
    config.CPU_FEATURES = f"{features.flatten()},{prefer}"


_prefer_wide_vectors()

F = TypeVar("F", bound=Callable[..., Any])

#: Fast-math flags of every kernel: none, so that no result depends on the CPU (module
#: docstring).
FASTMATH_FLAGS: frozenset[str] = frozenset()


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


# The same on float32's scale (errors 1.2e-7, 1.5e-7 and 1.5e-7 in float32 arithmetic,
# at float32's own rounding; fitted as above, with 8, 5 and 5 terms instead of 12, 7, 7).
_ATAN_32 = (
    0.9999993443489075,
    -0.33329862356185913,
    0.19946567714214325,
    -0.13908633589744568,
    0.09642203897237778,
    -0.055912356823682785,
    0.021862952038645744,
    -0.004054560326039791,
)
_SIN_32 = (
    1.0,
    -0.16666647791862488,
    0.008332899771630764,
    -0.00019800897280219942,
    2.590488293208182e-06,
)
_COS_32 = (
    0.9999999403953552,
    -0.4999990463256836,
    0.04166358336806297,
    -0.0013853703858330846,
    2.3153930669650435e-05,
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
    atan_cap: float
    atan: tuple[float, ...]
    sin: tuple[float, ...]
    cos: tuple[float, ...]


def _real(
    kind: type[np.floating[Any]], atan_cap: float, polynomials: tuple[tuple[float, ...], ...]
) -> Real:
    # Typed as float for the kernels' annotations; the values are numpy scalars of `kind`.
    f = cast(Callable[[float], float], kind)
    atan, sin, cos = (tuple(f(a) for a in p) for p in polynomials)
    return Real(f(0.0), f(1.0), f(2.0), f(HALF_PI), f(math.pi), f(atan_cap), atan, sin, cos)


F64 = _real(np.float64, 1e50, (_ATAN, _SIN, _COS))
F32 = _real(np.float32, 1e6, (_ATAN_32, _SIN_32, _COS_32))


def real_of(dtype: np.dtype[Any]) -> Real:
    """:data:`F64` or :data:`F32` for an array's dtype (ValueError for any other)."""
    if dtype == np.float64:
        return F64
    if dtype == np.float32:
        return F32
    raise ValueError(f"kernels run in float64 or float32, not {dtype}")


def horner(coefficients: tuple[float, ...], s: float) -> float:
    r""":math:`\sum_k a_k s^k` by second-order Horner: the even and the odd terms apart.

    .. math:: \sum_k a_k s^k = \sum_j a_{2j} (s^2)^j + s \sum_j a_{2j+1} (s^2)^j

    Each sum by Horner's rule in :math:`s^2`, from the highest coefficient down. The two
    chains are independent, so the polynomial's latency is about half of plain Horner's
    (the kernels' loops are long dependency chains: the latency, not the number of
    operations, bounds them). The code is generated for the tuple's length
    (:func:`_horner_source`): compiled into the kernels (:func:`_horner_compiled`), and
    run as it is when called from Python.
    """
    return _horner_python(len(coefficients))(coefficients, s)


@functools.cache
def _horner_python(n: int) -> Callable[[tuple[float, ...], float], float]:
    namespace: dict[str, Any] = {}
    exec(_horner_source(n), namespace)
    return cast(Callable[[tuple[float, ...], float], float], namespace["impl"])


def _horner_source(n: int) -> str:
    """Straight-line source of :func:`horner` for ``n`` coefficients (constant indices)."""
    if n == 1:
        return "def impl(coefficients, s):\n    return coefficients[0]\n"
    top_even = (n - 1) - (n - 1) % 2
    top_odd = (n - 1) - n % 2
    c = "coefficients"
    lines = ["def impl(coefficients, s):", "    s2 = s * s", f"    even = {c}[{top_even}]"]
    lines += [f"    even = even * s2 + {c}[{k}]" for k in range(top_even - 2, -1, -2)]
    lines.append(f"    odd = {c}[{top_odd}]")
    lines += [f"    odd = odd * s2 + {c}[{k}]" for k in range(top_odd - 2, 0, -2)]
    lines.append("    return even + s * odd")
    return "\n".join(lines) + "\n"


@numba.extending.overload(
    horner,
    inline="always",
    jit_options={"error_model": "numpy", "fastmath": set(FASTMATH_FLAGS)},
)
def _horner_compiled(coefficients, s):  # type: ignore[no-untyped-def]
    # No annotations: numba compares this signature with the implementation's.
    # Generated per tuple length: constant indices into the tuple compile to plain
    # values, where a loop over the tuple made numba emit a switch per access that LLVM
    # then had to fold (seconds of compile time per kernel).
    return _horner_python(len(coefficients))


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
    return _atan_finish(x, a, d, big, q, c)


@inline
def atan_and_slope_2(x: float, y: float, c: Real) -> tuple[float, float, float, float]:
    r""":func:`atan_and_slope` of two arguments with one division.

    With :math:`X, Y` the two denominators of :func:`atan_and_slope`,
    :math:`q = 1/(XY)` gives :math:`1/X = qY` and :math:`1/Y = qX`. So that the product
    cannot overflow, :math:`|x|` and :math:`|y|` are first capped at ``c.atan_cap``
    (1e50 in float64, 1e6 in float32; the arctangent there is within
    :math:`1/\text{cap}` of :math:`\pm\pi/2`, 8 float32 ulps at most, and only for
    slips no tyre reaches). Returns (atan x, its slope, atan y, its slope).
    """
    ax, ay = min(abs(x), c.atan_cap), min(abs(y), c.atan_cap)
    dx, dy = c.one + ax * ax, c.one + ay * ay
    big_x, big_y = ax > c.one, ay > c.one
    den_x = ax * dx if big_x else dx
    den_y = ay * dy if big_y else dy
    q = c.one / (den_x * den_y)
    atan_x, slope_x = _atan_finish(x, ax, dx, big_x, q * den_y, c)
    atan_y, slope_y = _atan_finish(y, ay, dy, big_y, q * den_x, c)
    return atan_x, slope_x, atan_y, slope_y


@inline
def _atan_finish(x: float, a: float, d: float, big: bool, q: float, c: Real) -> tuple[float, float]:
    # q = 1 / (a d) where big, else 1 / d (atan_and_slope).
    t = q * d if big else a
    s = t * t
    r = t * horner(c.atan, s)
    r = c.half_pi - r if big else r
    return (-r if x < c.zero else r), (q * a if big else q)


_LOG2_E = 1.0 / math.log(2.0)
# ln 2 in two parts (Cody and Waite): the high part has 32 significant bits, so k times
# it is exact for the |k| <= 1100 of float64's range; the low part is the rest of ln 2
# rounded to float64 (fdlibm's constants).
_LN2_HI = float.fromhex("0x1.62e42feep-1")
_LN2_LO = float.fromhex("0x1.a39ef35793c76p-33")
#: exp(r) = sum of r^k / k!, k = 0..12 (truncation below 2e-16 for |r| <= ln(2) / 2).
_EXP = tuple(1.0 / math.factorial(k) for k in range(13))


@inline
def exp_normal(x: float) -> float:
    r"""Exponential of a float64 x in [-708, 709] (normal results), to about 3 ulp.

    .. math:: e^x = 2^k e^r, \qquad k = \lfloor x / \ln 2 + 1/2 \rfloor, \quad
              r = x - k \ln 2 \in [-\ln 2 / 2, \ln 2 / 2]

    with :math:`e^r` by its Taylor series to :math:`r^{12}` and :math:`2^k` built from
    its exponent bits. Outside that range the result is wrong (no check: the caller
    clamps).
    """
    k = math.floor(x * _LOG2_E + 0.5)
    r = (x - k * _LN2_HI) - k * _LN2_LO
    scale = np.uint64(np.int64(k) + np.int64(1023)) << np.uint64(52)
    return horner(_EXP, r) * np.uint64(scale).view(np.float64)


@inline
def sin_cos(y: float, c: Real) -> tuple[float, float]:
    r"""Sine and cosine of y in :math:`[-3\pi/2, 3\pi/2]`, to 8e-13 in float64.

    Outside :math:`[-\pi/2, \pi/2]` the argument is reflected,
    :math:`\sin y = \sin(\pm\pi - y)`, :math:`\cos y = -\cos(\pm\pi - y)`, which
    brings every y in :math:`[-3\pi/2, 3\pi/2]` into it. The Magic Formula's argument
    :math:`C \arctan\varphi` stays in :math:`[-C\pi/2, C\pi/2]`, inside that range for
    C <= 3 (the prior's C is at most 1.7).
    """
    far = abs(y) > c.half_pi
    r = (c.pi - y if y > c.zero else -c.pi - y) if far else y
    s = r * r
    sp = horner(c.sin, s)
    cp = horner(c.cos, s)
    return r * sp, -cp if far else cp


# 2 pi in two parts (sin_cos_any), as ln 2 for exp_normal.
_TWO_PI_HI = float.fromhex("0x1.921fb544p+2")
_TWO_PI_LO = 2.0 * math.pi - _TWO_PI_HI
_INV_TWO_PI = 1.0 / (2.0 * math.pi)


@inline
def sin_cos_any(y: float) -> tuple[float, float]:
    r""":func:`sin_cos` in float64 of any y of moderate size (:math:`|y| < 10^6`).

    .. math:: r = y - 2\pi k, \quad k = \mathrm{round}(y / 2\pi), \qquad r \in [-\pi, \pi]

    with :math:`2\pi` in two parts (the high part has 33 significant bits, so
    :math:`k` times it is exact for :math:`|k| < 2^{20}`). Within :math:`[-\pi, \pi]`
    the argument is passed on unchanged, so the result equals :func:`sin_cos`'s there.
    For the bench's tyres, whose shape factor C may exceed 2 (a surface outside the
    estimator's prior); the estimator's kernels call :func:`sin_cos` directly.
    """
    k = math.floor(y * _INV_TWO_PI + 0.5) if abs(y) > math.pi else 0.0
    return sin_cos((y - k * _TWO_PI_HI) - k * _TWO_PI_LO, F64)


@inline
def tanh(x: float) -> float:
    r"""Hyperbolic tangent of a float64 x, to 2e-16 absolute.

    .. math:: \tanh x = \operatorname{sign}(x)\,\frac{1 - e}{1 + e}, \qquad e = e^{-2\min(|x|, 20)}

    with :func:`exp_normal` (beyond :math:`|x| = 20`, :math:`\tanh x` is 1 to float64's
    precision). The error is absolute: near 0 the relative error grows (:math:`1 - e`
    cancels), which suits a fade-in factor, not a function whose small values matter.
    """
    e = exp_normal(-2.0 * min(abs(x), 20.0))
    t = (1.0 - e) / (1.0 + e)
    return -t if x < 0.0 else t
