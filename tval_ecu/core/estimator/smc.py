r"""Sequential Monte Carlo building blocks: weights, ESS, resampling, regularization, MH.

All functions are pure (an explicit ``numpy.random.Generator`` where they draw) and work
on particles stored as an (n, N) array: one row per dimension, one column per particle.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from tval_ecu.core import jit
from tval_ecu.core.noise import log_positive, uniform_01

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]


#: Shifted log-weights at or below this give a weight of exactly 0 (module docstring).
LOG_WEIGHT_FLOOR = -700.0


def normalized_weights(log_weights: FloatArray) -> FloatArray:
    r"""Normalised weights from log-weights, with a max shift against underflow.

    .. math:: W^i = \frac{\exp(\ell^i - \max_j \ell^j)}{\sum_k \exp(\ell^k - \max_j \ell^j)}

    A shifted log-weight at or below :data:`LOG_WEIGHT_FLOOR` gives exactly 0 (its
    weight relative to the best particle is below 1e-304): ``exp`` of such an argument
    would be a subnormal number, which costs ten times a normal one to produce here.

    Raises
    ------
    ValueError
        No finite log-weight (every particle impossible).
    """
    top = float(np.max(log_weights))
    if not math.isfinite(top):
        raise ValueError("no particle has a finite log-weight")
    shifted = log_weights - top
    np.maximum(shifted, LOG_WEIGHT_FLOOR, out=shifted)
    w = np.exp(shifted)
    np.multiply(w, shifted > LOG_WEIGHT_FLOOR, out=w)
    w /= w.sum()
    return w


def effective_sample_size(weights: FloatArray) -> float:
    r"""Effective sample size of normalised weights, :math:`N_{eff} = 1 / \sum_i (W^i)^2`."""
    return float(1.0 / np.dot(weights, weights))


def systematic_resample(weights: FloatArray, rng: np.random.Generator) -> IntArray:
    r"""Systematic resampling: indices of the particles to copy.

    One uniform draw :math:`u_0 \sim U[0, 1/N)` and the points :math:`u_0 + i/N`; particle
    j is copied once per point that falls in its slice of the cumulative weights, so its
    copy count is :math:`\lfloor N W^j \rfloor` or :math:`\lceil N W^j \rceil`.
    """
    n = weights.size
    cumulative = np.cumsum(weights)
    cumulative[-1] = 1.0  # guard the round-off of the sum
    out = np.empty(n, dtype=np.intp)
    _systematic_indices(cumulative, rng.random(), out)
    return out


@jit.kernel
def _systematic_indices(cumulative: FloatArray, u0: float, out: IntArray) -> None:
    # One merge pass: index i is the first j with cumulative[j] > (u0 + i) / n.
    n = out.shape[0]
    j = 0
    for i in range(n):
        position = (u0 + i) / n
        while j < n - 1 and cumulative[j] <= position:
            j += 1
        out[i] = j


@jit.kernel
def gather_columns(source: FloatArray, index: IntArray, out: FloatArray) -> None:
    """``out[:, j] = source[:, index[j]]`` for a C-contiguous (n, N) cloud (resampling)."""
    for row in range(source.shape[0]):
        for j in range(index.shape[0]):
            out[row, j] = source[row, index[j]]


def kernel_bandwidth(n_particles: int, n_dims: int) -> float:
    r"""Optimal bandwidth of the Gaussian regularization kernel (Musso et al.).

    .. math:: h_{opt} = A N^{-1/(n+4)}, \qquad A = \big(4/(n+2)\big)^{1/(n+4)}
    """
    a = (4.0 / (n_dims + 2)) ** (1.0 / (n_dims + 4))
    return float(a * n_particles ** (-1.0 / (n_dims + 4)))


def weighted_mean_cov(particles: FloatArray, weights: FloatArray) -> tuple[FloatArray, FloatArray]:
    r"""Weighted mean and covariance of an (n, N) cloud.

    .. math::

        \bar x = \sum_i W^i x^i, \qquad
        \Sigma = \sum_i W^i (x^i - \bar x)(x^i - \bar x)^T
               = \sum_i W^i x^i (x^i)^T - \bar x \bar x^T

    from the raw second moments (one weighted copy and one matrix product; three times
    faster than centring first). The cancellation costs about
    :math:`10^{-14} \bar x^2` of absolute accuracy (1e-11 for a speed of 30 m/s), far
    below the filter's variances; the regularization adds a variance floor anyway.
    """
    mean = particles @ weights
    cov: FloatArray = (particles * weights) @ particles.T
    cov -= np.outer(mean, mean)
    return mean, cov


def weighted_mean_var(particles: FloatArray, weights: FloatArray) -> tuple[FloatArray, FloatArray]:
    r"""Weighted mean and per-row variance of an (n, N) cloud (no covariance, cheaper).

    .. math:: \bar x = \sum_i W^i x^i, \qquad \sigma^2 = \max(\sum_i W^i (x^i)^2 - \bar x^2, 0)

    Both sums in one compiled pass (:func:`_weighted_sums`).
    """
    rows = particles.shape[0]
    mean, second = np.empty(rows), np.empty(rows)
    _weighted_sums(np.ascontiguousarray(particles), weights, mean, second)
    return mean, np.maximum(second - mean * mean, 0.0)


@jit.kernel
def _weighted_sums(x: FloatArray, w: FloatArray, first: FloatArray, second: FloatArray) -> None:
    r""":math:`\sum_i w_i x_{r,i}` and :math:`\sum_i w_i x_{r,i}^2` per row r.

    Each sum is kept in eight partial sums over the particles i mod 8, added in a fixed
    order at the end: eight independent chains that the compiler packs into one vector
    (the result does not depend on the CPU), where one chain would wait for every add.
    """
    n = w.shape[0]
    blocks = n // 8
    for r in range(x.shape[0]):
        xr = x[r]
        a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = 0.0
        b0 = b1 = b2 = b3 = b4 = b5 = b6 = b7 = 0.0
        for k in range(blocks):
            i = 8 * k
            t0 = w[i] * xr[i]
            t1 = w[i + 1] * xr[i + 1]
            t2 = w[i + 2] * xr[i + 2]
            t3 = w[i + 3] * xr[i + 3]
            t4 = w[i + 4] * xr[i + 4]
            t5 = w[i + 5] * xr[i + 5]
            t6 = w[i + 6] * xr[i + 6]
            t7 = w[i + 7] * xr[i + 7]
            a0 += t0
            a1 += t1
            a2 += t2
            a3 += t3
            a4 += t4
            a5 += t5
            a6 += t6
            a7 += t7
            b0 += t0 * xr[i]
            b1 += t1 * xr[i + 1]
            b2 += t2 * xr[i + 2]
            b3 += t3 * xr[i + 3]
            b4 += t4 * xr[i + 4]
            b5 += t5 * xr[i + 5]
            b6 += t6 * xr[i + 6]
            b7 += t7 * xr[i + 7]
        sa = ((a0 + a1) + (a2 + a3)) + ((a4 + a5) + (a6 + a7))
        sb = ((b0 + b1) + (b2 + b3)) + ((b4 + b5) + (b6 + b7))
        for i in range(8 * blocks, n):
            t = w[i] * xr[i]
            sa += t
            sb += t * xr[i]
        first[r] = sa
        second[r] = sb


def regularization_factor(cov: FloatArray, floor_sd: FloatArray, bandwidth: float) -> FloatArray:
    r"""Lower-triangular factor of the kernel covariance :math:`h^2 \Sigma`.

    A degenerate cloud (a dimension collapsed onto one value) would make :math:`\Sigma`
    singular; ``floor_sd`` (one per dimension) is added to its diagonal as variance so
    the Cholesky factorisation always exists: :math:`L L^T = h^2 (\Sigma + \mathrm{diag}(s^2))`.
    """
    regular = cov + np.diag(floor_sd * floor_sd)
    factor: FloatArray = bandwidth * np.asarray(np.linalg.cholesky(regular), dtype=np.float64)
    return factor


def metropolis_hastings(
    current: FloatArray,
    proposal: FloatArray,
    log_target_current: FloatArray,
    log_target_proposal: FloatArray,
    rng: np.random.Generator,
) -> npt.NDArray[np.bool_]:
    r"""Accept or reject each particle's symmetric proposal; moves the accepted ones in place.

    .. math:: \alpha^i = \min\big(1, \exp(\log\pi(x^{*i}) - \log\pi(x^i))\big)

    With a symmetric proposal this kernel leaves :math:`\pi` invariant. ``current`` (n, N)
    is overwritten where accepted; the accepted mask is returned.
    """
    n = current.shape[1]
    u = uniform_01(rng, np.empty(n))
    accept = np.empty(n, dtype=np.bool_)
    _accept_moves(current, proposal, log_target_current, log_target_proposal, u, accept)
    return accept


@jit.kernel
def _accept_moves(
    current: FloatArray,
    proposal: FloatArray,
    log_target_current: FloatArray,
    log_target_proposal: FloatArray,
    u: FloatArray,
    accept: npt.NDArray[np.bool_],
) -> None:
    # log u < log pi(x*) - log pi(x); a proposal with log pi = -inf is never taken.
    # Two vectorised passes: the decisions, then a select per row.
    n = u.shape[0]
    for i in range(n):
        accept[i] = log_positive(u[i]) < log_target_proposal[i] - log_target_current[i]
    for row in range(current.shape[0]):
        for i in range(n):
            current[row, i] = proposal[row, i] if accept[i] else current[row, i]
