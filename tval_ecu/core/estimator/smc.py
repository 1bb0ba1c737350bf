r"""Sequential Monte Carlo building blocks: weights, ESS, resampling, regularization, MH.

All functions are pure (an explicit ``numpy.random.Generator`` where they draw) and work
on particles stored as an (n, N) array: one row per dimension, one column per particle.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]


def normalized_weights(log_weights: FloatArray) -> FloatArray:
    r"""Normalised weights from log-weights, with a max shift against underflow.

    .. math:: W^i = \frac{\exp(\ell^i - \max_j \ell^j)}{\sum_k \exp(\ell^k - \max_j \ell^j)}

    Raises
    ------
    ValueError
        No finite log-weight (every particle impossible).
    """
    top = float(np.max(log_weights))
    if not math.isfinite(top):
        raise ValueError("no particle has a finite log-weight")
    w = np.exp(log_weights - top)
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
    positions = (rng.random() + np.arange(n)) / n
    cumulative = np.cumsum(weights)
    cumulative[-1] = 1.0  # guard the round-off of the sum
    return np.searchsorted(cumulative, positions, side="right")


def kernel_bandwidth(n_particles: int, n_dims: int) -> float:
    r"""Optimal bandwidth of the Gaussian regularization kernel (Musso et al.).

    .. math:: h_{opt} = A N^{-1/(n+4)}, \qquad A = \big(4/(n+2)\big)^{1/(n+4)}
    """
    a = (4.0 / (n_dims + 2)) ** (1.0 / (n_dims + 4))
    return float(a * n_particles ** (-1.0 / (n_dims + 4)))


def weighted_mean_cov(particles: FloatArray, weights: FloatArray) -> tuple[FloatArray, FloatArray]:
    r"""Weighted mean and covariance of an (n, N) cloud.

    .. math:: \bar x = \sum_i W^i x^i, \qquad \Sigma = \sum_i W^i (x^i - \bar x)(x^i - \bar x)^T
    """
    mean = particles @ weights
    centred = particles - mean[:, None]
    cov = (centred * weights) @ centred.T
    return mean, cov


def weighted_mean_var(particles: FloatArray, weights: FloatArray) -> tuple[FloatArray, FloatArray]:
    r"""Weighted mean and per-row variance of an (n, N) cloud (no covariance, cheaper).

    .. math:: \bar x = \sum_i W^i x^i, \qquad \sigma^2 = \max(\sum_i W^i (x^i)^2 - \bar x^2, 0)
    """
    mean = particles @ weights
    second = (particles * particles) @ weights
    return mean, np.maximum(second - mean * mean, 0.0)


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
    log_u = np.log(rng.random(current.shape[1]))
    accept: npt.NDArray[np.bool_] = log_u < (log_target_proposal - log_target_current)
    current[:, accept] = proposal[:, accept]
    return accept
