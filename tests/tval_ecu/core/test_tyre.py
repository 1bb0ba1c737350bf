import numpy as np
import pytest

from sim_bench.surfaces import BUILTIN_SURFACES
from tests.helpers import magic_formula_numpy
from tval_ecu.core.prior import PRIOR_BOX
from tval_ecu.core.tyre import mu, mu_and_slope, peak, slip_ratio

PARAMS = [
    (15.0, 1.6, 1.1, 0.4),
    (16.0, 1.55, 0.7, 0.2),
    (4.0, 1.3, 0.2, -12.0),
    (21.0, 1.7, 1.6, 2.0),
    (9.0, 1.5, 0.55, 1.5),
    (10.0, 1.9, 0.6, 0.6),
    (21.0, 2.3, 0.05, 1.0),
    (4.0, 2.3, 1.6, -12.0),
]


@pytest.mark.parametrize("params", PARAMS)
def test_peak_equals_d_and_matches_dense_grid(params):
    B, C, D, E = params
    k = np.linspace(0.0, 2.0, 400_001)
    m = mu(k, B, C, D, E)
    pk = peak(B, C, D, E)
    assert float(pk.mu) == pytest.approx(m.max(), abs=1e-9)
    assert float(pk.kappa) == pytest.approx(k[m.argmax()], abs=2e-5)
    if E <= 1.0 or float(pk.mu) > D - 1e-12:
        assert float(pk.mu) == pytest.approx(D, rel=1e-12)


def test_peak_below_d_when_curvature_stops_phi_short():
    # E > 1: phi peaks at B k = 1/sqrt(E - 1); here before tan(pi / 2C) is reached.
    B, C, D, E = 10.0, 1.3, 1.0, 2.0
    pk = peak(B, C, D, E)
    assert float(pk.mu) < D
    k = np.linspace(0.0, 1.0, 200_001)
    assert float(pk.mu) == pytest.approx(mu(k, B, C, D, E).max(), abs=1e-9)


@pytest.mark.parametrize("params", PARAMS)
def test_odd_symmetry(params):
    k = np.linspace(-1.0, 1.0, 2001)
    np.testing.assert_allclose(mu(-k, *params), -mu(k, *params), rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        mu_and_slope(-k, *params)[1], mu_and_slope(k, *params)[1], rtol=1e-13
    )


@pytest.mark.parametrize("params", PARAMS)
def test_derivative_matches_central_differences(params):
    # Differences of the formula as printed (numpy's arctan and sin): the compiled mu's
    # polynomial arctangent steps by up to 1e-10 where its two branches meet (|x| = 1),
    # which a difference over 2e-6 would read as a slope error of 5e-5.
    k = np.linspace(-0.8, 0.8, 161)
    h = 1e-6
    fd = (magic_formula_numpy(k + h, *params)[0] - magic_formula_numpy(k - h, *params)[0]) / (2 * h)
    np.testing.assert_allclose(mu_and_slope(k, *params)[1], fd, rtol=1e-6, atol=1e-7)
    value, _ = mu_and_slope(k, *params)
    np.testing.assert_array_equal(value, mu(k, *params))


def test_vectorised_over_parameter_particles():
    rng = np.random.default_rng(0)
    n = 1000
    B, C, D, E = (rng.uniform(*PRIOR_BOX[name], n) for name in "BCDE")
    k = rng.uniform(-0.5, 0.5, n)
    out = mu(k, B, C, D, E)
    assert out.shape == (n,)
    assert np.all(np.abs(out) <= D + 1e-12)
    one = np.array([float(mu(k[i], B[i], C[i], D[i], E[i])) for i in range(20)])
    np.testing.assert_array_equal(out[:20], one)
    pk = peak(B, C, D, E)
    assert pk.kappa.shape == (n,) and np.all(pk.kappa > 0)


def test_builtin_surface_peaks():
    expected = {"dry": 1.1, "wet": 0.7, "snow": 0.3, "ice": 0.1}
    for name, d in expected.items():
        pk = peak(*BUILTIN_SURFACES[name].tyre)
        assert float(pk.mu) == pytest.approx(d)
        assert 0.05 < float(pk.kappa) < 0.2


def test_slip_ratio_guards_standstill():
    assert float(slip_ratio(0.0, 0.0, 0.33)) == 0.0
    assert np.isfinite(slip_ratio(10.0, 0.0, 0.33))
    assert float(slip_ratio(0.0, 20.0, 0.33)) == -1.0
    assert float(slip_ratio(110.0, 33.0, 0.33)) == pytest.approx((110 * 0.33 - 33) / 33)
