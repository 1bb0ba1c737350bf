r"""Gaussian draws for the particle filter, generated in a compiled loop.

numpy's ``Generator.standard_normal`` costs about 10 ns per draw on the ECU's machine,
and the filter needs 30,000 normals every cycle and 100,000 on a resampling cycle (0.3
and 1.1 ms at 10,000 particles). Here the normals come from a counter-based generator
in a vectorised loop, keyed by the caller's seeded ``numpy.random.Generator``: every call
takes one 64-bit key from it, so the sequence of draws is still determined by the seed
alone, and two calls never reuse a key's stream.

- **Uniforms**: SplitMix64 (Steele, Lea and Flood 2014) of the counter,
  :math:`z_i = \mathrm{mix}(k + (i + 1)\gamma)` with :math:`\gamma` = 0x9E3779B97F4A7C15;
  the top 53 bits give :math:`u_i = (\lfloor z_i / 2^{11} \rfloor + 1)\,2^{-53}
  \in (0, 1]`. This is the SplitMix64 generator started at the key (it passes
  BigCrush). Two keys' streams of n draws overlap with probability about
  :math:`2n/2^{64}`.
- **Normals**: Box-Muller, :math:`z_{2i} = r\cos\theta`, :math:`z_{2i+1} = r\sin\theta`,
  :math:`r = \sqrt{-2 \ln u_{2i}}`, :math:`\theta = \pi (2 u_{2i+1} - 1)`, with the
  sine and cosine of :mod:`.jit` and the logarithm below (70,000 normals in 0.18 ms
  here, numpy's ziggurat 0.84 ms).

``tests/test_noise.py`` checks the moments, the distribution (Kolmogorov-Smirnov) and the
independence of keys.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from tval_ecu.core import jit

FloatArray = npt.NDArray[np.float64]

_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_MANTISSA = np.uint64((1 << 52) - 1)
_ONE_BITS = np.uint64(1023 << 52)
_LN2 = math.log(2.0)
_SQRT2 = math.sqrt(2.0)
#: artanh(s) / s = sum of s^(2k) / (2k + 1), k = 0..7.
_ARTANH = tuple(1.0 / (2 * k + 1) for k in range(8))


def draw_key(rng: np.random.Generator) -> np.uint64:
    """One 64-bit key from the caller's generator (it advances the generator)."""
    return np.uint64(rng.integers(0, 2**64, dtype=np.uint64))


@jit.inline
def bits(key: np.uint64, counter: np.uint64) -> np.uint64:
    """Output number ``counter`` of SplitMix64 started at ``key`` (64 random bits)."""
    z = key + (counter + np.uint64(1)) * _GAMMA
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


@jit.inline
def uniform(key: np.uint64, counter: np.uint64) -> float:
    r"""Draw number ``counter`` of ``key``'s stream, uniform on (0, 1] (module docstring)."""
    z = bits(key, counter)
    return float((z >> np.uint64(11)) + np.uint64(1)) * (1.0 / 9007199254740992.0)


@jit.inline
def log_positive(x: float) -> float:
    r"""Natural logarithm of a positive, normal float64.

    The error is below 1.2e-14 (relative where :math:`|\ln x| > 1`):

    .. math::

        \ln x = e \ln 2 + 2\,\mathrm{artanh}\,s, \qquad s = \frac{m - 1}{m + 1},
        \qquad x = m\,2^e,\ m \in [1/\sqrt2, \sqrt2)

    with the artanh series to :math:`s^{15}` (:math:`|s| \le 0.172`).
    """
    bits = np.float64(x).view(np.uint64)
    e = float(np.int64(bits >> np.uint64(52)) - 1023)
    m = np.uint64((bits & _MANTISSA) | _ONE_BITS).view(np.float64)
    if m > _SQRT2:
        m = 0.5 * m
        e += 1.0
    s = (m - 1.0) / (m + 1.0)
    return e * _LN2 + 2.0 * s * jit.horner(_ARTANH, s * s)


@jit.inline
def normal_pair(key: np.uint64, pair: np.uint64) -> tuple[float, float]:
    """Normals number 2 ``pair`` and 2 ``pair`` + 1 of ``key``'s stream (Box-Muller)."""
    u1 = uniform(key, np.uint64(2) * pair)
    u2 = uniform(key, np.uint64(2) * pair + np.uint64(1))
    r = math.sqrt(-2.0 * log_positive(u1))
    s, c = jit.sin_cos(math.pi * (2.0 * u2 - 1.0), jit.F64)
    return r * c, r * s


@jit.kernel
def _fill_normal(key: np.uint64, out: FloatArray) -> None:
    n = out.shape[0]
    half = n // 2
    for i in range(half):
        z0, z1 = normal_pair(key, np.uint64(i))
        out[2 * i] = z0
        out[2 * i + 1] = z1
    if n % 2:
        out[n - 1] = normal_pair(key, np.uint64(half))[0]


@jit.kernel
def _fill_uniform(key: np.uint64, out: FloatArray) -> None:
    for i in range(out.shape[0]):
        out[i] = uniform(key, np.uint64(i))


def _flat(out: FloatArray) -> FloatArray:
    if out.dtype != np.float64 or not out.flags.c_contiguous:
        raise ValueError("out must be a C-contiguous float64 array")
    return out.reshape(-1)


def standard_normal(rng: np.random.Generator, out: FloatArray) -> FloatArray:
    """Fill ``out`` (a C-contiguous float64 array, any shape) with standard normals.

    One key is taken from ``rng``; returns ``out``.
    """
    _fill_normal(draw_key(rng), _flat(out))
    return out


def uniform_01(rng: np.random.Generator, out: FloatArray) -> FloatArray:
    """Fill ``out`` (C-contiguous float64) with uniforms on (0, 1]; one key from ``rng``."""
    _fill_uniform(draw_key(rng), _flat(out))
    return out
