"""Log-weight bookkeeping and resampling (stratified, as in the paper; systematic).

Everything works on unnormalised log-weights.  NaN log-weights count as -inf; if every
weight is -inf the weights are treated as uniform (the caller flags the collapse).
The cumulative sum is renormalised by its last entry and indices are clipped, so float32
round-off can never select an index past the end.

The prefix sums and maxima are ``lax.associative_scan`` trees rather than ``jnp.cumsum``
/ ``lax.cummax``: XLA:CPU lowers those to reduce-windows that took 1.4-3x as long at
N = 5000.  The integer sum and the maximum are exact in any order, so they are the same
numbers; the float cdf is rounded as a pairwise tree (error O(log N) ulp, against
O(N) for a left-to-right sum).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array, lax
from jax.scipy.special import logsumexp

from jaxneedle import prng


def sanitize(log_weights: Array) -> Array:
    """NaN -> -inf."""
    return jnp.where(jnp.isnan(log_weights), -jnp.inf, log_weights)


def normalize(log_weights: Array) -> tuple[Array, Array]:
    """(normalised log-weights, log of the total).  Uniform if all are -inf."""
    lw = sanitize(log_weights)
    total = logsumexp(lw)
    dead = ~jnp.isfinite(total)
    n = lw.shape[0]
    lw_norm = jnp.where(dead, -jnp.log(n) * jnp.ones_like(lw), lw - jnp.where(dead, 0.0, total))
    return lw_norm, total


def relative_weights(log_weights: Array) -> Array:
    """exp(log w - max log w): the weights scaled so the largest is 1 (one reduction,
    where ``normalize`` needs two); all ones if every weight is -inf or NaN.  The select
    comes before the ``exp``, so a dead cloud's gradient is zero, not NaN."""
    lw = sanitize(log_weights)
    lw_max = jnp.max(lw)
    return jnp.exp(jnp.where(jnp.isfinite(lw_max), lw - lw_max, jnp.zeros_like(lw)))


def ess(log_weights: Array) -> Array:
    """Effective sample size ``(sum w)^2 / sum w^2`` = ``1 / sum w_i^2`` of the normalised
    weights, from (unnormalised) log-weights; N if all are -inf."""
    w = relative_weights(log_weights)
    return jnp.sum(w) ** 2 / jnp.sum(w * w)  # both sums >= 1: the largest weight is 1


#: Bisection steps of ``tempering_exponent``, on log2 beta in [-64, 0]: beta to 0.07 %.
TEMPER_STEPS = 16


def tempering_exponent(log_prior: Array, log_lik: Array, min_ess: Array, active: Array) -> Array:
    """The likelihood exponent beta in (0, 1] of a tempered update ``log_prior + beta *
    log_lik`` (both (N,), unnormalised; NaN likelihoods count as -inf).

    1 unless ``active`` and the full update leaves an ESS below ``min_ess``; then the
    largest beta whose ESS is at least ``min_ess``, by bisection on log2 beta over
    [-64, 0] (to a factor 2^(64 / 2^TEMPER_STEPS)), or 2^-64 if none is.  For equal
    prior weights (the usual case: after resampling) the ESS falls monotonically as beta
    grows, so this is the crossing; otherwise it is a beta that meets the floor.

    The bisection is a ``while_loop`` that runs no step when none is needed, also under
    ``vmap`` (there it runs while any batch member needs one).  Not reverse
    differentiable: pass ``lax.stop_gradient`` arguments."""
    log_lik = jnp.where(jnp.isnan(log_lik), -jnp.inf, log_lik)
    zero = jnp.zeros((), log_prior.dtype)

    def ess_at(log2_beta):
        return ess(log_prior + jnp.exp2(log2_beta) * log_lik)

    need = active & (ess_at(zero) < min_ess)

    def cond(carry):
        i, _, _ = carry
        return need & (i < TEMPER_STEPS)

    def body(carry):
        i, lo, hi = carry
        mid = 0.5 * (lo + hi)
        ok = ess_at(mid) >= min_ess
        return i + 1, jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    _, lo, _ = lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), zero - 64.0, zero))
    return jnp.where(need, jnp.exp2(lo), jnp.ones((), log_prior.dtype))


def cdf(weights: Array) -> Array:
    """Cumulative sums of (N,) non-negative weights, divided by their total (a pairwise
    tree: see the module docstring)."""
    c = lax.associative_scan(jnp.add, weights)
    return c / c[-1]


def _indices_from_uniforms(log_weights: Array, u: Array) -> Array:
    """Ancestor indices ``searchsorted(cdf, u, side="right")`` for stratum uniforms.

    ``u`` must be sorted with ``u_j`` in (or within round-off of) the stratum
    ``[j / N, (j + 1) / N)``, as stratified and systematic resampling draw them.  Then the
    number of uniforms below ``cdf_i`` is ``floor(N cdf_i)`` up to a few strata, so it is
    found by comparing ``cdf_i`` with the five uniforms around that stratum, and the
    indices follow by counting: ``idx_j = #{i : c_i <= j}`` with ``c_i = #{j : u_j <
    cdf_i}`` (a scatter-add and a cumulative sum).  O(N), versus O(N log N) for a sort
    or binary search, and exactly the same indices.
    """
    n = log_weights.shape[0]
    cum = cdf(relative_weights(log_weights))
    u = u.astype(cum.dtype)
    # c_i = #{j : u_j < cdf_i}: all j below the window count, none above it.
    base = jnp.clip(jnp.floor(cum * n).astype(jnp.int32) - 2, 0, n)

    def window(offset, count):
        j = base + offset
        below = (j < n) & (u[jnp.clip(j, 0, n - 1)] < cum)
        return count + below.astype(jnp.int32)

    # A loop, not a Python unroll: its operands are materialised, so XLA does not
    # recompute the uniforms (a hash each) inside every one of the five gathers.
    count = lax.fori_loop(0, 5, window, base)
    count = lax.associative_scan(jnp.maximum, count)  # monotone even if the cdf is not
    hist = jnp.zeros((n + 1,), jnp.int32).at[count].add(1)
    idx = lax.associative_scan(jnp.add, hist[:n])
    return jnp.clip(idx, 0, n - 1)


#: The largest float32 below 1: ``(N - 1 + U) / N`` rounds to 1.0 when U is within half
#: a float32 step of 1 (about 1e-4 of draws at N = 5000), and a uniform at 1.0 lies past
#: the cdf, which would hand the last stratum to the LAST particle, whatever its weight
#: (-inf included).  Below 1, it goes to the last particle of positive weight.
_BELOW_ONE = float(np.nextafter(np.float32(1.0), np.float32(0.0)))


def _strata(offsets: Array, n: int) -> Array:
    """``(j + offset_j) / N`` for j = 0..N-1, kept below 1 (``_BELOW_ONE``)."""
    return jnp.minimum((jnp.arange(n, dtype=jnp.float32) + offsets) / n, _BELOW_ONE)


def stratified(key: Array, log_weights: Array) -> Array:
    """Stratified resampling (Kitagawa 1996): one uniform per stratum [i/N, (i+1)/N)."""
    n = log_weights.shape[0]
    return _indices_from_uniforms(log_weights, _strata(prng.uniform(key, (n,)), n))


def systematic(key: Array, log_weights: Array) -> Array:
    """Systematic resampling: one shared uniform offset."""
    n = log_weights.shape[0]
    return _indices_from_uniforms(log_weights, _strata(prng.uniform(key, ()), n))


RESAMPLERS = {"stratified": stratified, "systematic": systematic}


def get_resampler(name: str):
    if name not in RESAMPLERS:
        raise ValueError(f"resampling: expected one of {sorted(RESAMPLERS)}, got {name!r}")
    return RESAMPLERS[name]
