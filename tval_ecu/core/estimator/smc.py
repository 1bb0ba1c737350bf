r"""Sequential Monte Carlo building blocks: weights, ESS, resampling, regularization, MH.

All functions are pure (an explicit ``numpy.random.Generator`` where they draw) and work
on particles stored as an (n, N) array: one row per dimension, one column per particle.
The filter's move (the kernel's jitter and the Metropolis-Hastings step in one compiled
pass, run on the resampled cloud at the next step) is in :mod:`.filter`.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from tval_ecu import jit

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]


#: Shifted log-weights at or below this give a weight of exactly 0
#: (:func:`shift_and_normalise`).
LOG_WEIGHT_FLOOR = -700.0


def add_log_likelihood(log_weights: FloatArray, log_likelihood: FloatArray) -> float:
    r""":math:`\ell^i \mathrel{+}= \log p(y \mid x^i)` in place; returns :math:`\max_i \ell^i`.

    The maximum is over the finite values (-inf if there is none: every particle is
    impossible).
    """
    return float(_add_and_max(log_weights, log_likelihood))


@jit.kernel
def _add_and_max(log_weights: FloatArray, log_likelihood: FloatArray) -> float:
    n = log_weights.shape[0]
    for i in range(n):
        log_weights[i] += log_likelihood[i]
    # The maximum in eight partial maxima (independent chains; max is exact, so the
    # order does not matter). NaN (inf - inf) is never greater.
    blocks = n // 8
    m0 = m1 = m2 = m3 = m4 = m5 = m6 = m7 = -np.inf
    for k in range(blocks):
        i = 8 * k
        m0 = _finite_max(m0, log_weights[i])
        m1 = _finite_max(m1, log_weights[i + 1])
        m2 = _finite_max(m2, log_weights[i + 2])
        m3 = _finite_max(m3, log_weights[i + 3])
        m4 = _finite_max(m4, log_weights[i + 4])
        m5 = _finite_max(m5, log_weights[i + 5])
        m6 = _finite_max(m6, log_weights[i + 6])
        m7 = _finite_max(m7, log_weights[i + 7])
    top = max(max(max(m0, m1), max(m2, m3)), max(max(m4, m5), max(m6, m7)))
    for i in range(8 * blocks, n):
        top = _finite_max(top, log_weights[i])
    return top


@jit.inline
def _finite_max(m: float, x: float) -> float:
    return x if (x > m and x < np.inf) else m


def shift_and_normalise(log_weights: FloatArray, top: float, weights: FloatArray) -> float:
    r"""Shift the log-weights by their maximum in place and write the normalised weights.

    .. math::

        \ell^i \gets \ell^i - \max_j \ell^j, \qquad
        W^i = \frac{\exp \ell^i}{\sum_k \exp \ell^k}, \qquad
        N_{eff} = 1 / \sum_i (W^i)^2

    with ``top`` the maximum (:func:`add_log_likelihood`; it must be finite). A shifted
    log-weight at or below :data:`LOG_WEIGHT_FLOOR` gives exactly 0 (its weight relative
    to the best particle is below 1e-304): ``exp`` of such an argument would be a
    subnormal number, which costs ten times a normal one to produce. The exponential is
    :func:`~tval_ecu.jit.exp_normal`. Writes ``weights``; returns :math:`N_{eff}`.
    """
    return float(_shift_and_normalise(log_weights, top, weights))


@jit.kernel
def _shift_and_normalise(log_weights: FloatArray, top: float, weights: FloatArray) -> float:
    n = log_weights.shape[0]
    for i in range(n):
        shifted = log_weights[i] - top
        log_weights[i] = shifted
        # NaN and everything at or below the floor give 0.
        keep = shifted > LOG_WEIGHT_FLOOR
        weights[i] = jit.exp_normal(shifted if keep else 0.0) if keep else 0.0
    scale = 1.0 / _sum(weights)
    for i in range(n):
        weights[i] *= scale
    return 1.0 / _dot(weights, weights)


@jit.inline
def _sum(x: FloatArray) -> float:
    # In eight partial sums, added in a fixed order (the result does not depend on the
    # CPU; independent chains, where one would wait for every add).
    n = x.shape[0]
    blocks = n // 8
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
    for k in range(blocks):
        i = 8 * k
        s0 += x[i]
        s1 += x[i + 1]
        s2 += x[i + 2]
        s3 += x[i + 3]
        s4 += x[i + 4]
        s5 += x[i + 5]
        s6 += x[i + 6]
        s7 += x[i + 7]
    total = ((s0 + s1) + (s2 + s3)) + ((s4 + s5) + (s6 + s7))
    for i in range(8 * blocks, n):
        total += x[i]
    return total


@jit.inline
def _dot(a: FloatArray, b: FloatArray) -> float:
    # sum of a_i b_i in eight partial sums, added in a fixed order (as _sum).
    n = a.shape[0]
    blocks = n // 8
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
    for k in range(blocks):
        i = 8 * k
        s0 += a[i] * b[i]
        s1 += a[i + 1] * b[i + 1]
        s2 += a[i + 2] * b[i + 2]
        s3 += a[i + 3] * b[i + 3]
        s4 += a[i + 4] * b[i + 4]
        s5 += a[i + 5] * b[i + 5]
        s6 += a[i + 6] * b[i + 6]
        s7 += a[i + 7] * b[i + 7]
    total = ((s0 + s1) + (s2 + s3)) + ((s4 + s5) + (s6 + s7))
    for i in range(8 * blocks, n):
        total += a[i] * b[i]
    return total


def systematic_resample(weights: FloatArray, rng: np.random.Generator) -> IntArray:
    r"""Systematic resampling: indices of the particles to copy.

    One uniform draw :math:`u_0 \sim U[0, 1/N)` and the points :math:`u_0 + i/N`; particle
    j is copied once per point that falls in its slice of the cumulative weights, so its
    copy count is :math:`\lfloor N W^j \rfloor` or :math:`\lceil N W^j \rceil`.
    """
    out = np.empty(weights.size, dtype=np.intp)
    _systematic_indices(weights, rng.random(), out)
    return out


@jit.kernel
def _systematic_indices(weights: FloatArray, u0: float, out: IntArray) -> None:
    # Index i is the number of j < n - 1 whose cumulative weight C_j (the running sum,
    # the same additions in the same order as numpy's cumsum) is <= the point
    # p_i = (u0 + i) / n: the first j with C_j > p_i, and the last particle where the
    # round-off of the sum leaves points beyond C_{n-2}. Without a data-dependent
    # branch: for each j the number of points below C_j, k_j = #{i: p_i < C_j}, from
    # its estimate ceil(n C_j - u0) corrected against the exact comparison (the points
    # rise with i), is counted in first[k_j]; index i is then the running count of
    # first[0..i]. A merge of the two sorted sequences gives the same indices, but its
    # branch on every comparison is mispredicted about as often as not (2.1 times
    # slower on 10,000 particles).
    n = out.shape[0]
    scale = 1.0 / n
    first = np.zeros(n + 1, dtype=np.intp)
    cumulative = 0.0
    for j in range(n - 1):
        cumulative += weights[j]
        k = int(min(max(math.ceil(cumulative * n - u0), 0.0), float(n)))
        while k > 0 and not ((u0 + (k - 1)) * scale < cumulative):
            k -= 1
        while k < n and (u0 + k) * scale < cumulative:
            k += 1
        first[k] += 1
    count = 0
    for i in range(n):
        count += first[i]
        out[i] = count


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


def subsample_cov(resampled: FloatArray, centre: FloatArray, sample_size: int) -> FloatArray:
    r"""Covariance of a resampled (equally weighted) cloud about a given centre, from a subsample.

    .. math::

        \Sigma \approx \frac{1}{m} \sum_{k=0}^{m-1} (x^{ks} - c)(x^{ks} - c)^T,
        \qquad s = \max(1, \lfloor N / \text{sample\_size} \rfloor), \quad
        m = \lceil N / s \rceil

    ``resampled`` is an (n, N) cloud just out of :func:`systematic_resample` and
    :func:`gather_columns`, whose columns are its parents' copies in the parents' order,
    so every s-th column is a systematic resample of m points of the same weighted
    cloud: a stratified sample of the posterior, not a block of neighbours. ``centre``
    is the weighted cloud's mean (exact, so no degree of freedom is lost: the divisor is
    m). With m = 1,000 the variances have a relative standard error of
    :math:`\sqrt{2/m}` = 4.5 % (2.2 % on a kernel width); at 10,000 particles it took
    19 us here, the full weighted covariance 81 us (alone, median of 2,000 calls).
    """
    stride = max(1, resampled.shape[1] // sample_size)
    centred = np.ascontiguousarray(resampled[:, ::stride] - centre[:, None])
    cov = np.empty((centred.shape[0], centred.shape[0]))
    _gram(centred, cov)
    cov /= centred.shape[1]
    return cov


@jit.kernel
def _gram(x: FloatArray, out: FloatArray) -> None:
    # out = x x^T by _dot, in a fixed order: the same on every CPU (numpy's @ calls BLAS,
    # whose kernels, and with them the order of the sums, OpenBLAS picks by CPU).
    for r in range(x.shape[0]):
        for s in range(r + 1):
            v = _dot(x[r], x[s])
            out[r, s] = v
            out[s, r] = v


def dot(a: FloatArray, b: FloatArray) -> float:
    r""":math:`\sum_i a_i b_i` of two 1-D arrays, compiled, in a fixed order.

    The same sum on every CPU (:func:`_dot`'s eight partial sums), where numpy's ``@``
    calls BLAS, whose kernel OpenBLAS picks by CPU (another order of the sums, other last
    bits). Inputs are made contiguous float64 first.
    """
    return float(
        _dot_kernel(
            np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64)
        )
    )


@jit.kernel
def _dot_kernel(a: FloatArray, b: FloatArray) -> float:
    return _dot(a, b)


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
    order at the end (the result does not depend on the CPU): sixteen independent
    chains of scalar multiply-adds, where one chain would wait for every add. The
    compiler does not turn these into vector code (that would need reassociation).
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
    the Cholesky factorisation exists: :math:`L L^T = h^2 (\Sigma + \mathrm{diag}(s^2))`.
    A matrix that still does not factorise (not finite) gives the floor alone,
    :math:`L = h\,\mathrm{diag}(s)`.
    """
    factor = np.empty_like(cov)
    if not _cholesky_lower(cov, floor_sd, factor):
        factor[:] = np.diag(floor_sd)
    factor *= bandwidth
    return factor


@jit.kernel
def _cholesky_lower(cov: FloatArray, floor_sd: FloatArray, out: FloatArray) -> bool:
    r"""Cholesky-Banachiewicz factor of :math:`\Sigma + \mathrm{diag}(s^2)` into ``out``.

    .. math:: L_{jj} = \sqrt{A_{jj} - \sum_{k<j} L_{jk}^2}, \qquad
              L_{ij} = \big(A_{ij} - \sum_{k<j} L_{ik} L_{jk}\big) / L_{jj}

    Returns False where a pivot is not positive and finite.
    """
    n = cov.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.0
    for j in range(n):
        d = cov[j, j] + floor_sd[j] * floor_sd[j]
        for k in range(j):
            d -= out[j, k] * out[j, k]
        if not (d > 0.0 and math.isfinite(d)):
            return False
        out[j, j] = math.sqrt(d)
        for i in range(j + 1, n):
            a = cov[i, j]
            for k in range(j):
                a -= out[i, k] * out[j, k]
            out[i, j] = a / out[j, j]
    return True


def weighted_quantile_bounds(
    values: FloatArray, weights: FloatArray, low: float, high: float, q: float, bins: FloatArray
) -> tuple[float, float]:
    r"""The weighted q and 1 - q quantiles of ``values`` in [low, high], rounded outwards.

    With the range cut into ``len(bins)`` equal bins of width :math:`\Delta` and
    :math:`W_b` the weight in bin b (values outside [low, high] counted in the end bins),
    the lower bound is the lower edge of the first bin at which the cumulative weight
    reaches q and the upper bound the upper edge of the bin at which it reaches 1 - q:

    .. math::

        \underline{x} = \text{low} + \Delta \min\{b : \textstyle\sum_{c \le b} W_c \ge q\},
        \qquad
        \overline{x} = \text{low} + \Delta (1 + \min\{b : \textstyle\sum_{c \le b} W_c
        \ge 1 - q\})

    so :math:`\underline{x} \le x_q` and :math:`\overline{x} \ge x_{1-q}` (the exact
    weighted quantiles), each within one bin (up to the rounding of a value that lies
    within a few ulps of a bin's edge, which the published figures' 0.001 steps
    absorb). One pass over the particles and one over the bins, where a sort would cost
    :math:`N \log N`. ``bins`` is scratch space (its contents are overwritten);
    ``weights`` must sum to 1 (a shortfall moves the bounds outwards).
    """
    out = np.empty(2)
    _quantile_bounds(values, weights, (low, high, q), bins, out)
    return float(out[0]), float(out[1])


@jit.kernel
def _quantile_bounds(
    x: FloatArray,
    w: FloatArray,
    spec: tuple[float, float, float],
    bins: FloatArray,
    out: FloatArray,
) -> None:
    low, high, q = spec
    nb = bins.shape[0]
    for b in range(nb):
        bins[b] = 0.0
    scale = nb / (high - low)
    top = nb - 1.0
    for i in range(x.shape[0]):
        f = (x[i] - low) * scale
        # Clamped before the conversion (values far outside, inf: the end bins; NaN: 0).
        b = int(min(f, top)) if f > 0.0 else 0
        bins[b] += w[i]
    width = (high - low) / nb
    lower, upper = 0, nb - 1
    found = False
    total = 0.0
    for b in range(nb):
        total += bins[b]
        if not found and total >= q:
            lower, found = b, True
        if total >= 1.0 - q:
            upper = b
            break
    out[0] = low + width * lower
    out[1] = min(low + width * (upper + 1), high)


def edge_mass(
    params: FloatArray, weights: FloatArray, box: FloatArray, margin: float, closed: FloatArray
) -> float:
    r"""The largest weight of the cloud within ``margin`` of one edge of the box.

    For each row r of ``params`` (its (n, N) parameter rows) and each of its bounds
    :math:`[l_r, h_r]` (``box``, (n, 2)), the weight of the particles with
    :math:`x_r < l_r + m (h_r - l_r)` and with :math:`x_r > h_r - m (h_r - l_r)`,
    m = ``margin``; returns the largest of these 2n sums. A bound with ``closed`` set
    (row r's low, high: (n, 2), 1.0) is a physical limit rather than the prior's choice,
    and is not counted.
    """
    return float(_edge_mass(params, weights, box, margin, closed))


@jit.kernel
def _edge_mass(
    x: FloatArray, w: FloatArray, box: FloatArray, margin: float, closed: FloatArray
) -> float:
    top = 0.0
    for r in range(x.shape[0]):
        lo, hi = box[r, 0], box[r, 1]
        band = margin * (hi - lo)
        near_lo, near_hi = lo + band, hi - band
        below = 0.0
        above = 0.0
        for i in range(x.shape[1]):
            v = x[r, i]
            below += w[i] if v < near_lo else 0.0
            above += w[i] if v > near_hi else 0.0
        if closed[r, 0] == 0.0:
            top = max(top, below)
        if closed[r, 1] == 0.0:
            top = max(top, above)
    return top
