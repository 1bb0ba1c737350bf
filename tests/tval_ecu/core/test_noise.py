"""The filter's counter-based float32 normal and exponential draws (tval_ecu.core.noise)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tval_ecu import jit
from tval_ecu.core import noise


def _normal_cdf(x):
    return 0.5 * (1.0 + np.vectorize(math.erf)(x / math.sqrt(2.0)))


def _ks_distance(sample, cdf):
    sub = np.sort(sample)
    m = sub.size
    ecdf_hi = np.arange(1, m + 1) / m
    f = cdf(sub)
    return max(np.max(ecdf_hi - f), np.max(f - (ecdf_hi - 1 / m)))


def test_normals_have_the_standard_moments_and_distribution():
    n = 1_000_000
    z = noise.standard_normal(np.random.default_rng(7), np.empty(n, dtype=np.float32))
    z = z.astype(np.float64)
    # Standard errors: mean 1/sqrt(n), variance sqrt(2/n), skewness sqrt(6/n) (third
    # moment sqrt(15/n)), kurtosis sqrt(96/n); 5 of them each.
    assert abs(z.mean()) < 5 / math.sqrt(n)
    assert abs(z.var() - 1.0) < 5 * math.sqrt(2 / n)
    assert abs((z**3).mean()) < 5 * math.sqrt(15 / n)
    assert abs((z**4).mean() - 3.0) < 5 * math.sqrt(96 / n)
    # Kolmogorov-Smirnov distance on a subsample (1 % critical value 1.63 / sqrt(m)).
    sub = z[::20]
    assert _ks_distance(sub, _normal_cdf) < 1.63 / math.sqrt(sub.size)
    # The tail is cut where u reaches 2^-24: |z| <= sqrt(2 * 24 ln 2) = 5.77.
    assert np.max(np.abs(z)) <= math.sqrt(2 * 24 * math.log(2)) + 1e-5


def test_exponentials_have_the_unit_mean_and_distribution():
    n = 400_000
    e = noise.standard_exponential(np.random.default_rng(3), np.empty(n, dtype=np.float32))
    e = e.astype(np.float64)
    assert e.min() >= 0.0 and e.max() <= 24 * math.log(2) + 1e-5
    assert abs(e.mean() - 1.0) < 5 / math.sqrt(n)  # sd of Exp(1) is 1
    assert abs(e.var() - 1.0) < 5 * math.sqrt(8 / n)  # var of the sample variance: 8/n
    sub = e[::10]
    assert _ks_distance(sub, lambda x: 1.0 - np.exp(-x)) < 1.63 / math.sqrt(sub.size)


def test_draws_are_set_by_the_generator_alone():
    a = noise.standard_normal(np.random.default_rng(11), np.empty((3, 1001), dtype=np.float32))
    b = noise.standard_normal(np.random.default_rng(11), np.empty((3, 1001), dtype=np.float32))
    assert a.tobytes() == b.tobytes()
    rng = np.random.default_rng(11)
    first = noise.standard_normal(rng, np.empty(1000, dtype=np.float32))
    second = noise.standard_normal(rng, np.empty(1000, dtype=np.float32))  # a new key
    assert abs(np.corrcoef(first, second)[0, 1]) < 5 / math.sqrt(1000)


def test_neighbouring_draws_and_keys_are_uncorrelated():
    z = noise.standard_normal(np.random.default_rng(5), np.empty(200_001, dtype=np.float32))
    z = z.astype(np.float64)
    n = z.size - 1
    assert abs(np.corrcoef(z[:-1], z[1:])[0, 1]) < 5 / math.sqrt(n)
    assert abs(np.corrcoef(z[0:-1:2], z[1::2])[0, 1]) < 5 / math.sqrt(n / 2)  # a pair
    # The pair's radius and angle come from one 64-bit output: no dependence between
    # the squared radius and the angle's quadrant.
    r2 = z[0:-1:2] ** 2 + z[1::2] ** 2
    assert abs(np.corrcoef(r2, np.arctan2(z[1::2], z[0:-1:2]))[0, 1]) < 5 / math.sqrt(n / 2)
    # Keys one apart (the worst case for an additive counter) give unrelated streams.
    out_a, out_b = np.empty(100_000, dtype=np.float32), np.empty(100_000, dtype=np.float32)
    noise._fill_normal(np.uint64(1234567), out_a)
    noise._fill_normal(np.uint64(1234568), out_b)
    assert abs(np.corrcoef(out_a, out_b)[0, 1]) < 5 / math.sqrt(out_a.size)
    # The exponentials of a key are not its normals' radii.
    e = np.empty(100_000, dtype=np.float32)
    noise._fill_exponential(np.uint64(99), e)
    noise._fill_normal(np.uint64(99), out_a)
    assert abs(np.corrcoef(e[: out_a.size // 2], out_a[0::2] ** 2)[0, 1]) > 0.1  # same u1
    noise._fill_normal(np.uint64(100), out_b)
    assert abs(np.corrcoef(e[: out_b.size // 2], out_b[0::2] ** 2)[0, 1]) < 0.02


@jit.kernel
def _log_many(x, out):
    for i in range(x.shape[0]):
        out[i] = noise.log_positive(x[i])


def test_logarithm_of_positive_float32_numbers():
    x = np.concatenate([np.geomspace(1e-37, 1e37, 100_001), np.linspace(0.5, 2.0, 10_001)])
    x = x.astype(np.float32)
    out = np.empty_like(x)
    _log_many(x, out)
    ref = np.log(x.astype(np.float64))
    assert np.max(np.abs(out - ref) / np.maximum(np.abs(ref), 1.0)) < 3e-7


def test_fill_takes_only_contiguous_float32():
    with pytest.raises(ValueError, match="C-contiguous float32"):
        noise.standard_normal(np.random.default_rng(0), np.empty((3, 4), np.float32)[:, ::2])
    with pytest.raises(ValueError, match="C-contiguous float32"):
        noise.standard_exponential(np.random.default_rng(0), np.empty(4))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "bit_generator",
    [np.random.SFC64, np.random.PCG64, np.random.PCG64DXSM, np.random.Philox, np.random.MT19937],
)
def test_a_key_is_the_generators_next_full_range_integer(bit_generator):
    """draw_key takes the raw output where that is what integers() would return: the same
    keys, and the generator left in the same state, as integers(0, 2**64)."""
    a = np.random.Generator(bit_generator(11))
    b = np.random.Generator(bit_generator(11))
    keys = [noise.draw_key(a) for _ in range(1000)]
    assert keys == [np.uint64(b.integers(0, 2**64, dtype=np.uint64)) for _ in range(1000)]
    assert all(type(k) is np.uint64 for k in keys)
    assert a.random() == b.random()
