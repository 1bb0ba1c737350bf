"""The compiled kernels' elementary functions and Magic Formula against numpy."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tests.helpers import magic_formula_numpy
from tval_ecu import jit
from tval_ecu.core.prior import PRIOR_BOX
from tval_ecu.core.tyre import mu, mu_and_slope, mu_and_slope_1, mu_and_slope_particles


@jit.kernel
def _atan_many(x, out_atan, out_slope, c=jit.F64):
    for i in range(x.shape[0]):
        out_atan[i], out_slope[i] = jit.atan_and_slope(x[i], c)


@jit.kernel
def _sin_cos_many(y, out_sin, out_cos, c=jit.F64):
    for i in range(y.shape[0]):
        out_sin[i], out_cos[i] = jit.sin_cos(y[i], c)


@jit.kernel
def _mf_many(kappa, B, C, D, E, out_mu, out_slope):
    for i in range(kappa.shape[0]):
        out_mu[i], out_slope[i] = mu_and_slope_1(kappa[i], B[i], C[i], D[i], E[i], jit.F64)


def test_arctangent_and_its_derivative_on_the_whole_line():
    x = np.concatenate(
        [np.linspace(-3.0, 3.0, 60_001), np.geomspace(1e-12, 1e12, 5_001), [0.0, 1.0, -1.0]]
    )
    x = np.concatenate([x, -x])
    a, s = np.empty_like(x), np.empty_like(x)
    _atan_many(x, a, s)
    assert np.max(np.abs(a - np.arctan(x))) < 1e-10
    np.testing.assert_allclose(s, 1.0 / (1.0 + x * x), rtol=1e-14)
    assert np.all(np.sign(a) == np.sign(x))  # odd, exact at 0


def test_sine_and_cosine_on_minus_pi_to_pi():
    y = np.linspace(-np.pi, np.pi, 200_001)
    s, c = np.empty_like(y), np.empty_like(y)
    _sin_cos_many(y, s, c)
    assert np.max(np.abs(s - np.sin(y))) < 1e-12
    assert np.max(np.abs(c - np.cos(y))) < 1e-12


def test_compiled_magic_formula_matches_numpy_over_the_prior_box():
    rng = np.random.default_rng(0)
    n = 200_000
    B, C, D, E = (rng.uniform(*PRIOR_BOX[k], n) for k in ("B", "C", "D", "E"))
    kappa = np.concatenate([rng.uniform(-1.0, 1.0, n // 2), rng.uniform(-50.0, 50.0, n // 2)])
    m, s = np.empty(n), np.empty(n)
    _mf_many(kappa, B, C, D, E, m, s)
    m_ref, s_ref = magic_formula_numpy(kappa, B, C, D, E)
    assert np.max(np.abs(m - m_ref)) < 1e-9
    assert np.max(np.abs(s - s_ref) / np.maximum(np.abs(s_ref), 1.0)) < 1e-8
    m_p, s_p = mu_and_slope_particles(kappa, B, C, D, E)
    np.testing.assert_allclose(m_p, m_ref, rtol=0, atol=1e-9)
    assert np.max(np.abs(s_p - s_ref) / np.maximum(np.abs(s_ref), 1.0)) < 1e-8
    # The broadcasting functions (the bench's tyres) give the compiled kernel's values.
    m_b, s_b = mu_and_slope(kappa, B, C, D, E)
    np.testing.assert_array_equal(m_b, m_p)
    np.testing.assert_array_equal(s_b, s_p)
    m_p, s_p = mu_and_slope_particles(0.08, B, C, D, E)
    m_ref, s_ref = magic_formula_numpy(0.08, B, C, D, E)
    np.testing.assert_allclose(m_p, m_ref, atol=1e-9)
    np.testing.assert_array_equal(mu(0.08, B, C, D, E), m_p)
    assert np.max(np.abs(s_p - s_ref) / np.maximum(np.abs(s_ref), 1.0)) < 1e-8


def test_broadcast_magic_formula_any_shape_factor():
    # Surfaces outside the prior (C up to 3.5: the argument C atan(phi) passes pi).
    rng = np.random.default_rng(3)
    kappa = rng.uniform(-2.0, 2.0, (50, 40))
    B, C, D, E = rng.uniform(3.0, 25.0, 40), rng.uniform(0.8, 3.5, 40), 0.9, rng.uniform(-3, 1, 40)
    m, s = mu_and_slope(kappa, B, C, D, E)
    assert m.shape == s.shape == (50, 40)
    m_ref, s_ref = magic_formula_numpy(kappa, B, C, D, E)
    assert np.max(np.abs(m - m_ref)) < 1e-9
    assert np.max(np.abs(s - s_ref) / np.maximum(np.abs(s_ref), 1.0)) < 1e-8
    assert mu(0.1, 10.0, 1.6, 1.0, 0.5).shape == ()


@jit.kernel
def _sin_cos_any_many(y, out_sin, out_cos):
    for i in range(y.shape[0]):
        out_sin[i], out_cos[i] = jit.sin_cos_any(y[i])


@jit.kernel
def _tanh_many(x, out):
    for i in range(x.shape[0]):
        out[i] = jit.tanh(x[i])


def test_sine_cosine_any_argument_and_tanh():
    y = np.concatenate([np.linspace(-40.0, 40.0, 400_001), [np.pi, -np.pi, 0.0, -0.0]])
    s, c = np.empty_like(y), np.empty_like(y)
    _sin_cos_any_many(y, s, c)
    assert np.max(np.abs(s - np.sin(y))) < 2e-12
    assert np.max(np.abs(c - np.cos(y))) < 2e-12
    inside = np.abs(y) <= np.pi  # passed on unchanged: sin_cos's values
    y_in = y[inside]
    s0, c0 = np.empty_like(y_in), np.empty_like(y_in)
    _sin_cos_many(y_in, s0, c0)
    np.testing.assert_array_equal(s[inside], s0)
    np.testing.assert_array_equal(c[inside], c0)
    x = np.concatenate([np.linspace(-30.0, 30.0, 300_001), [1e300, -1e300, 0.0]])
    t = np.empty_like(x)
    _tanh_many(x, t)
    assert np.max(np.abs(t - np.tanh(x))) < 4e-16
    assert np.all(np.sign(t) == np.sign(x))


def test_kernels_are_deterministic():
    rng = np.random.default_rng(1)
    args = [rng.uniform(*PRIOR_BOX[k], 1000) for k in ("B", "C", "D", "E")]
    kappa = rng.uniform(-0.5, 0.5, 1000)
    first = mu_and_slope_particles(kappa, *args)
    again = mu_and_slope_particles(kappa, *args)
    assert again[0].tobytes() == first[0].tobytes() and again[1].tobytes() == first[1].tobytes()


_PREDICT_SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    from tval_ecu.core.controller.dcee import DceeInput, dcee_action
    from tval_ecu.core.controller.tuning import TvalTuning
    from tval_ecu.core.estimator.belief import Belief
    from tval_ecu.core.estimator.model import LongitudinalModel
    from tval_ecu.vehicle import load_vehicle
    model = LongitudinalModel(load_vehicle())
    rng = np.random.default_rng(5)
    x = np.empty((7, 1001))
    x[0] = rng.uniform(0.0, 40.0, 1001)
    x[1] = x[0] / model.radius_m * rng.uniform(0.8, 1.3, 1001)
    x[2] = x[0] / model.radius_m * rng.uniform(0.8, 1.3, 1001)
    for row, (lo, hi) in zip(range(3, 7), [(4, 21), (1.3, 1.7), (0.2, 1.6), (-12, 2)]):
        x[row] = rng.uniform(lo, hi, 1001)
    out = model.predict(x, 120.0, -350.0, 4100.0, 3900.0, 0.01)
    w = np.full(1001, 1.0 / 1001)
    increments = (0.0, 1.0, -1.0, 10.0, -10.0, 100.0, -100.0)
    tuning = TvalTuning(
        increments_nm=increments, dcee_particles=1001, dcee_substeps=4, horizon_steps=3
    )
    inputs = DceeInput(400.0, 0.4, 3900.0, 0.05, 0.01, (-2000.0, 2000.0), 200.0, 0.5)
    dcee = dcee_action(Belief(x, w, x @ w), inputs, tuning, model)
    sys.stdout.write(
        np.concatenate([x.ravel(), out.mu_front, out.accel_m_s2, dcee.costs_n]).tobytes().hex()
    )
    """
)


@pytest.mark.slow
def test_model_step_is_identical_with_256_and_512_bit_vectors_and_generic_code(tmp_path):
    """The kernels hold no reduction, no reassociation and no fused multiply-add, so
    neither the vector width (which numba picks from the CPU) nor the CPU's features
    change a bit of the result: the filter's model step (float64) and the DCEE's
    rollouts (float32), for the host's CPU with 256- and 512-bit vectors and for a
    generic x86-64 (SSE2, no FMA)."""
    results = []
    for variant in ("256", "512", "generic"):
        env = {
            **os.environ,
            "TVAL_JIT_VECTOR_BITS": variant,
            "NUMBA_CACHE_DIR": str(tmp_path / variant),
        }
        env.pop("NUMBA_CPU_NAME", None)
        env.pop("NUMBA_CPU_FEATURES", None)
        if variant == "generic":
            env["NUMBA_CPU_NAME"] = "generic"
        done = subprocess.run(
            [sys.executable, "-c", _PREDICT_SCRIPT],
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
            check=True,
        )
        results.append(done.stdout)
    assert len(results[0]) > 1000
    assert results[0] == results[1] == results[2]


def test_float32_polynomials_reach_float32_rounding():
    """The shorter float32 fits (jit.F32) are accurate to about float32's own rounding."""
    x = np.concatenate([np.linspace(-3.0, 3.0, 60_001), np.geomspace(1e-6, 1e6, 5_001)])
    x = np.concatenate([x, -x]).astype(np.float32)
    a, s = np.empty_like(x), np.empty_like(x)
    _atan_many(x, a, s, jit.F32)
    assert np.max(np.abs(a - np.arctan(x.astype(np.float64)))) < 3e-7
    y = np.linspace(-np.pi, np.pi, 200_001).astype(np.float32)
    sn, cs = np.empty_like(y), np.empty_like(y)
    _sin_cos_many(y, sn, cs, jit.F32)
    assert np.max(np.abs(sn - np.sin(y.astype(np.float64)))) < 5e-7
    assert np.max(np.abs(cs - np.cos(y.astype(np.float64)))) < 5e-7


@jit.kernel
def _exp_many(x, out):
    for i in range(x.shape[0]):
        out[i] = jit.exp_normal(x[i])


def test_exponential_over_the_normal_range():
    x = np.concatenate([np.linspace(-708.0, 709.0, 400_001), np.linspace(-1.0, 1.0, 20_001)])
    out = np.empty_like(x)
    _exp_many(x, out)
    ref = np.exp(x)
    assert np.max(np.abs(out - ref) / ref) < 8e-16  # about 3 ulp
    assert _exp_one(0.0) == 1.0


@jit.kernel
def _exp_one(x):
    return jit.exp_normal(x)


_WARM_UP_SCRIPT = textwrap.dedent(
    """
    import importlib, pkgutil, sys
    import numba
    import tval_ecu.core
    from tval_ecu.core.step import warm_up_kernels
    from tval_ecu.vehicle import load_vehicle
    warm_up_kernels(load_vehicle())
    missing = []
    for info in pkgutil.walk_packages(tval_ecu.core.__path__, "tval_ecu.core."):
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            inlined = getattr(obj, "targetoptions", {}).get("inline") == "always"
            if isinstance(obj, numba.core.registry.CPUDispatcher) and not inlined:
                if obj.__module__ == info.name and not obj.signatures:
                    missing.append(info.name + "." + name)
    sys.stdout.write(" ".join(sorted(missing)))
    """
)


def test_the_warm_up_runs_every_kernel_of_the_core():
    """No ECU cycle compiles (or loads) a kernel: the warm-up has called each one."""
    done = subprocess.run(
        [sys.executable, "-c", _WARM_UP_SCRIPT],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    assert done.stdout == ""
