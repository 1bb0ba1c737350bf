r"""Gaussian and exponential draws for the particle filter, generated in compiled loops.

numpy's ``Generator.standard_normal`` costs about 10 ns per draw on the ECU's machine,
and the filter needs 30,000 normals every cycle and 100,000 on a resampling cycle. Here
the draws come from a counter-based generator in a vectorised loop, keyed by the
caller's seeded ``numpy.random.Generator``: every call takes one 64-bit key from it, so
the sequence of draws is still determined by the seed alone, and two calls never reuse
a key's stream.

- **Bits**: SplitMix64 (Steele, Lea and Flood 2014) of the counter,
  :math:`z_i = \mathrm{mix}(k + (i + 1)\gamma)` with :math:`\gamma` = 0x9E3779B97F4A7C15:
  the SplitMix64 generator started at the key (it passes BigCrush). Two keys' streams
  of n outputs overlap with probability about :math:`2n/2^{64}`.
- **Uniforms**, float32: each output gives two, from its top 24 bits and the next 24,
  :math:`u = (b + 1)\,2^{-24} \in (0, 1]`.
- **Normals**, float32: Box-Muller on the two uniforms of output i,
  :math:`z_{2i} = r\cos\theta`, :math:`z_{2i+1} = r\sin\theta`,
  :math:`r = \sqrt{-2 \ln u_1}`, :math:`\theta = \pi (2 u_2 - 1)`, with the float32
  sine and cosine of :mod:`.jit` and the logarithm below.
- **Exponentials**, float32: :math:`-\ln u` of the first uniform of output i (the
  Metropolis-Hastings test :math:`\ln u < \Delta` is :math:`-E < \Delta`).

Float32 rather than float64 because these draws only jitter the particles and decide
the moves: their 24-bit resolution and the normals' tail, cut at
:math:`\sqrt{2 \cdot 24 \ln 2} = 5.8` standard deviations (a probability of 7e-9 per
draw), are far below what the filter resolves, and in float32 they cost half as much
(100,000 normals in about 80 us here).

``tests/tval_ecu/core/test_noise.py`` checks the moments, the distribution
(Kolmogorov-Smirnov) and the independence of neighbouring draws and of keys.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import cast

import numpy as np
import numpy.typing as npt

from tval_ecu import jit

Float32Array = npt.NDArray[np.float32]
#: numpy's float32 conversion, typed as float for the kernels' annotations.
_f32 = cast(Callable[[object], float], np.float32)

_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_MANTISSA = np.uint32((1 << 23) - 1)
_ONE_BITS = np.uint32(127 << 23)
_BITS_24 = np.uint64((1 << 24) - 1)
_TWO_TO_MINUS_24 = _f32(2.0**-24)
_LN2 = _f32(math.log(2.0))
_SQRT2 = _f32(math.sqrt(2.0))
_HALF, _ONE, _TWO = _f32(0.5), _f32(1.0), _f32(2.0)
_PI = _f32(math.pi)
#: artanh(s) / s = sum of s^(2k) / (2k + 1), k = 0..4.
_ARTANH = tuple(_f32(1.0 / (2 * k + 1)) for k in range(5))


#: Bit generators whose raw output is 64 bits: for them ``random_raw()`` is the value that
#: ``integers(0, 2**64, dtype=uint64)`` returns (numpy takes one raw output for the full
#: range), at a tenth of its cost (0.4 against 1.7 us here, 15 us inside the ECU cycle).
_RAW_64 = (np.random.PCG64, np.random.PCG64DXSM, np.random.SFC64, np.random.Philox)


def draw_key(rng: np.random.Generator) -> np.uint64:
    """One 64-bit key from the caller's generator: ``integers(0, 2**64, dtype=uint64)``.

    It advances the generator by one 64-bit output (the same value and state either way).
    """
    bits = rng.bit_generator
    if type(bits) in _RAW_64:
        return np.uint64(bits.random_raw())
    return np.uint64(rng.integers(0, 2**64, dtype=np.uint64))


@jit.inline
def bits(key: np.uint64, counter: np.uint64) -> np.uint64:
    """Output number ``counter`` of SplitMix64 started at ``key`` (64 random bits)."""
    z = key + (counter + np.uint64(1)) * _GAMMA
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


@jit.inline
def uniform_pair(key: np.uint64, counter: np.uint64) -> tuple[float, float]:
    r"""The two float32 uniforms on (0, 1] of output ``counter`` of ``key`` (module docstring)."""
    z = bits(key, counter)
    u1 = _f32((z >> np.uint64(40)) + np.uint64(1)) * _TWO_TO_MINUS_24
    u2 = _f32(((z >> np.uint64(16)) & _BITS_24) + np.uint64(1)) * _TWO_TO_MINUS_24
    return u1, u2


@jit.inline
def log_positive(x: float) -> float:
    r"""Natural logarithm of a positive, normal float32, to float32's rounding.

    .. math::

        \ln x = e \ln 2 + 2\,\mathrm{artanh}\,s, \qquad s = \frac{m - 1}{m + 1},
        \qquad x = m\,2^e,\ m \in [1/\sqrt2, \sqrt2)

    with the artanh series to :math:`s^{9}` (:math:`|s| \le 0.172`; the next term is
    below 1e-9).
    """
    b = np.float32(x).view(np.uint32)
    e = _f32(np.int32(b >> np.uint32(23)) - np.int32(127))
    m: float = np.uint32((b & _MANTISSA) | _ONE_BITS).view(np.float32)  # type: ignore[assignment]
    if m > _SQRT2:
        m = _HALF * m
        e += _ONE
    s = (m - _ONE) / (m + _ONE)
    return e * _LN2 + _TWO * s * jit.horner(_ARTANH, s * s)


@jit.inline
def normal_pair(key: np.uint64, counter: np.uint64) -> tuple[float, float]:
    """The two float32 normals of output ``counter`` of ``key`` (Box-Muller)."""
    u1, u2 = uniform_pair(key, counter)
    r = math.sqrt(-_TWO * log_positive(u1))
    s, c = jit.sin_cos(_PI * (_TWO * u2 - _ONE), jit.F32)
    return r * c, r * s


@jit.kernel
def _fill_normal(key: np.uint64, out: Float32Array) -> None:
    n = out.shape[0]
    half = n // 2
    for i in range(half):
        z0, z1 = normal_pair(key, np.uint64(i))
        out[2 * i] = z0
        out[2 * i + 1] = z1
    if n % 2:
        out[n - 1] = normal_pair(key, np.uint64(half))[0]


@jit.kernel
def _fill_exponential(key: np.uint64, out: Float32Array) -> None:
    for i in range(out.shape[0]):
        out[i] = -log_positive(uniform_pair(key, np.uint64(i))[0])


def _flat(out: Float32Array) -> Float32Array:
    if out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError("out must be a C-contiguous float32 array")
    return out.reshape(-1)


def standard_normal(rng: np.random.Generator, out: Float32Array) -> Float32Array:
    """Fill ``out`` (a C-contiguous float32 array, any shape) with standard normals.

    One key is taken from ``rng``; returns ``out``.
    """
    _fill_normal(draw_key(rng), _flat(out))
    return out


def standard_exponential(rng: np.random.Generator, out: Float32Array) -> Float32Array:
    """Fill ``out`` (C-contiguous float32) with Exp(1) draws; one key from ``rng``."""
    _fill_exponential(draw_key(rng), _flat(out))
    return out
