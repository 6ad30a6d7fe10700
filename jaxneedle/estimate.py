"""The reported pose: dominant-mode weighted mean, Markley rotation average, covariance.

The circle's two-fold ambiguity can leave the posterior with two modes whose needle
normals differ by tens of degrees.  Averaging them gives a pose that is in neither, so
the particles are split into two clusters on their needle normals (weighted 2-means,
seeded at the heaviest particle); when the clusters are well separated relative to
their spreads, only the heavier one is averaged and its weight is reported as
``mode_weight``.  Otherwise all particles are averaged and ``mode_weight`` is 1.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxneedle.geometry import so3

#: Clusters whose mean normals are closer than this are one mode (rad).
MIN_MODE_SEPARATION_RAD = 0.02
#: ... or closer than this multiple of the larger cluster's angular RMS spread.
SEPARATION_IN_SPREADS = 4.0
KMEANS_ITERATIONS = 4


class Estimate(NamedTuple):
    pose: Array  # (6,) [b (m), q (axis-angle, rad)]
    pose_cov: Array  # (6, 6) [position, left rotation perturbation]
    mode_weight: Array  # () posterior weight of the reported mode
    bimodal: Array  # () bool: two separated modes were found


def _normals(quats: Array) -> Array:
    """(N, 3) needle normals (third column of R) from (N, 4) quaternions."""
    w, x, y, z = quats[:, 0], quats[:, 1], quats[:, 2], quats[:, 3]
    return jnp.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=-1)


def _unit(v: Array) -> Array:
    return v / jnp.sqrt(jnp.maximum(jnp.sum(v * v), 1e-30))


def split_modes(quats: Array, weights: Array) -> tuple[Array, Array, Array]:
    """Weighted 2-means on needle normals.

    Returns:
      (in_dominant (N,) bool, dominant weight (), bimodal () bool)
    """
    n = _normals(quats)
    m_a = n[jnp.argmax(weights)]
    # Seed B at the heaviest-mass point far from A: the particle least aligned with A
    # among those carrying non-negligible weight.
    significant = weights > 1e-4 * jnp.max(weights)
    m_b = n[jnp.argmin(jnp.where(significant, n @ m_a, jnp.inf))]
    for _ in range(KMEANS_ITERATIONS):
        in_a = (n @ m_a) >= (n @ m_b)
        w_a = jnp.where(in_a, weights, 0.0)
        w_b = jnp.where(in_a, 0.0, weights)
        m_a = _unit(w_a @ n)
        m_b = jnp.where(jnp.sum(w_b) > 0, _unit(w_b @ n), m_b)
    in_a = (n @ m_a) >= (n @ m_b)
    w_a = jnp.where(in_a, weights, 0.0)
    w_b = jnp.where(in_a, 0.0, weights)
    mass_a, mass_b = jnp.sum(w_a), jnp.sum(w_b)

    def spread(w, mass, m):
        ang2 = jnp.arccos(jnp.clip(n @ m, -1.0, 1.0)) ** 2
        return jnp.sqrt(jnp.sum(w * ang2) / jnp.maximum(mass, 1e-30))

    sep = jnp.arccos(jnp.clip(m_a @ m_b, -1.0, 1.0))
    spread_max = jnp.maximum(spread(w_a, mass_a, m_a), spread(w_b, mass_b, m_b))
    bimodal = (
        (sep > MIN_MODE_SEPARATION_RAD)
        & (sep > SEPARATION_IN_SPREADS * spread_max)
        & (mass_b > 0.0)
    )
    a_wins = mass_a >= mass_b
    in_dom = jnp.where(a_wins, in_a, ~in_a)
    total = jnp.maximum(mass_a + mass_b, 1e-30)
    dom_weight = jnp.where(a_wins, mass_a, mass_b) / total
    in_dom = jnp.where(bimodal, in_dom, jnp.ones_like(in_dom))
    dom_weight = jnp.where(bimodal, dom_weight, 1.0)
    return in_dom, dom_weight, bimodal


def weighted_estimate(positions: Array, quats: Array, log_weights: Array) -> Estimate:
    """Estimate from N weighted particles (normalised or not; -inf allowed)."""
    lw = jnp.where(jnp.isnan(log_weights), -jnp.inf, log_weights)
    lw_max = jnp.max(lw)
    lw = jnp.where(jnp.isfinite(lw_max), lw - lw_max, jnp.zeros_like(lw))
    weights = jnp.exp(lw)
    in_dom, dom_weight, bimodal = split_modes(quats, weights)
    w = jnp.where(in_dom, weights, 0.0)
    w = w / jnp.maximum(jnp.sum(w), 1e-30)
    mean_pos = w @ positions
    mean_q = so3.markley_mean(quats, w)
    # Tangent-space residuals at the estimate: R_i = exp(d_i) R_mean.
    q_inv = so3.quat_conjugate(mean_q)
    d_rot = jax.vmap(lambda q: so3.axis_angle_from_quat(so3.quat_multiply(q, q_inv)))(quats)
    e = jnp.concatenate([positions - mean_pos, d_rot], axis=1)
    cov = jnp.einsum("n,ni,nj->ij", w, e, e)
    cov = 0.5 * (cov + cov.T)
    pose = jnp.concatenate([mean_pos, so3.axis_angle_from_quat(mean_q)])
    return Estimate(pose=pose, pose_cov=cov, mode_weight=dom_weight, bimodal=bimodal)
