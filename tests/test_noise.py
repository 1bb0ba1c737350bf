"""The filter's counter-based normal and uniform draws (tval_ecu.core.noise)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tval_ecu.core import jit, noise


def _normal_cdf(x):
    return 0.5 * (1.0 + np.vectorize(math.erf)(x / math.sqrt(2.0)))


def test_normals_have_the_standard_moments_and_distribution():
    n = 1_000_000
    z = noise.standard_normal(np.random.default_rng(7), np.empty(n))
    # Standard errors: mean 1/sqrt(n), variance sqrt(2/n), skewness sqrt(6/n) (third
    # moment sqrt(15/n)), kurtosis sqrt(96/n); 5 of them each.
    assert abs(z.mean()) < 5 / math.sqrt(n)
    assert abs(z.var() - 1.0) < 5 * math.sqrt(2 / n)
    assert abs((z**3).mean()) < 5 * math.sqrt(15 / n)
    assert abs((z**4).mean() - 3.0) < 5 * math.sqrt(96 / n)
    # Kolmogorov-Smirnov distance on a subsample (1 % critical value 1.63 / sqrt(m)).
    sub = np.sort(z[::20])
    m = sub.size
    ecdf_hi = np.arange(1, m + 1) / m
    cdf = _normal_cdf(sub)
    ks = max(np.max(ecdf_hi - cdf), np.max(cdf - (ecdf_hi - 1 / m)))
    assert ks < 1.63 / math.sqrt(m)


def test_uniforms_lie_in_the_half_open_unit_interval_and_are_flat():
    u = noise.uniform_01(np.random.default_rng(3), np.empty(400_000))
    assert u.min() > 0.0 and u.max() <= 1.0
    counts = np.histogram(u, bins=20, range=(0.0, 1.0))[0]
    expected = u.size / 20
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 43.8  # 19 degrees of freedom, 0.1 % critical value


def test_draws_are_set_by_the_generator_alone():
    a = noise.standard_normal(np.random.default_rng(11), np.empty((3, 1001)))
    b = noise.standard_normal(np.random.default_rng(11), np.empty((3, 1001)))
    assert a.tobytes() == b.tobytes()
    rng = np.random.default_rng(11)
    first = noise.standard_normal(rng, np.empty(1000))
    second = noise.standard_normal(rng, np.empty(1000))  # a new key: a new stream
    assert abs(np.corrcoef(first, second)[0, 1]) < 5 / math.sqrt(1000)


def test_neighbouring_draws_and_keys_are_uncorrelated():
    z = noise.standard_normal(np.random.default_rng(5), np.empty(200_001))
    n = z.size - 1
    assert abs(np.corrcoef(z[:-1], z[1:])[0, 1]) < 5 / math.sqrt(n)
    assert abs(np.corrcoef(z[0:-1:2], z[1::2])[0, 1]) < 5 / math.sqrt(n / 2)  # a pair
    # Keys one apart (the worst case for an additive counter) give unrelated streams.
    out_a, out_b = np.empty(100_000), np.empty(100_000)
    noise._fill_normal(np.uint64(1234567), out_a)
    noise._fill_normal(np.uint64(1234568), out_b)
    assert abs(np.corrcoef(out_a, out_b)[0, 1]) < 5 / math.sqrt(out_a.size)


@jit.kernel
def _log_many(x, out):
    for i in range(x.shape[0]):
        out[i] = noise.log_positive(x[i])


def test_logarithm_of_positive_numbers():
    x = np.concatenate([np.geomspace(1e-300, 1e300, 100_001), np.linspace(0.5, 2.0, 10_001)])
    out = np.empty_like(x)
    _log_many(x, out)
    ref = np.log(x)
    assert np.max(np.abs(out - ref) / np.maximum(np.abs(ref), 1.0)) < 2e-14


def test_fill_takes_only_contiguous_float64():
    with pytest.raises(ValueError, match="C-contiguous float64"):
        noise.standard_normal(np.random.default_rng(0), np.empty((3, 4))[:, ::2])
    with pytest.raises(ValueError, match="C-contiguous float64"):
        noise.uniform_01(np.random.default_rng(0), np.empty(4, dtype=np.float32))
