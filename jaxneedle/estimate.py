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

from jaxneedle import resampling
from jaxneedle.geometry import fastmath, so3

#: Clusters whose mean normals are closer than this are one mode (rad).
MIN_MODE_SEPARATION_RAD = 0.02
#: ... or closer than this multiple of the larger cluster's angular RMS spread.
SEPARATION_IN_SPREADS = 4.0
KMEANS_ITERATIONS = 2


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


def _log_quats(quats: Array) -> Array:
    """(N, 3) axis-angle vectors of (N, 4) unit quaternions: ``so3.axis_angle_from_quat``
    for every row, float32 without library calls (``geometry.fastmath``)."""
    if quats.dtype != jnp.float32:
        return jax.vmap(so3.axis_angle_from_quat)(quats)
    sign = jnp.where(quats[:, 0] < 0.0, -1.0, 1.0)
    w = sign * quats[:, 0]
    v = [sign * quats[:, k] for k in (1, 2, 3)]
    sq = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    n = jnp.where(sq > 0.0, jnp.sqrt(jnp.where(sq > 0.0, sq, 1.0)), 0.0)  # grad-safe at 0
    # angle = 2 atan2(n, w); factor = angle / n.  w >= n: 2 atan(n / w) / n; else
    # 2 (pi / 2 - atan(w / n)) / n.
    near = w >= n
    w_safe = jnp.where(near & (w > 0.0), w, 1.0)
    n_safe = jnp.where(near, 1.0, n)
    t_far = jnp.where(near, 0.0, w / n_safe)
    factor = jnp.where(
        near,
        2.0 * fastmath.atan_over(n / w_safe) / w_safe,
        2.0 * (0.5 * jnp.pi - t_far * fastmath.atan_over(t_far)) / n_safe,
    )
    return jnp.stack([factor * vk for vk in v], axis=-1)


def split_modes(quats: Array, weights: Array) -> tuple[Array, Array, Array]:
    """Weighted 2-means on needle normals.

    Returns:
      (in_dominant (N,) bool, dominant weight (), bimodal () bool)
    """
    n = _normals(quats)
    nx, ny, nz = n.T

    def dots(m):
        return nx * m[0] + ny * m[1] + nz * m[2]

    m_a = n[fastmath.first_argmax(weights)]
    # Seed B at the heaviest-mass point far from A: the particle least aligned with A
    # among those carrying non-negligible weight.
    significant = weights > 1e-4 * jnp.max(weights)
    m_b = n[fastmath.first_argmax(jnp.where(significant, -dots(m_a), -jnp.inf))]

    def cluster_sums(in_a):
        # Both clusters' weighted normal sums and masses, each its own sum: XLA fuses
        # them into one pass; stacking the eight rows first made a slow concatenation.
        w_a = jnp.where(in_a, weights, 0.0)
        w_b = jnp.where(in_a, 0.0, weights)
        rows = (w_a * nx, w_a * ny, w_a * nz, w_a, w_b * nx, w_b * ny, w_b * nz, w_b)
        return w_a, w_b, jnp.stack([jnp.sum(r) for r in rows])

    for _ in range(KMEANS_ITERATIONS):
        _, _, sums = cluster_sums(dots(m_a) >= dots(m_b))
        # A cluster can come out empty (identical particles, whose dots with the two
        # seeds tie up to round-off): it keeps its centre, which must not become the
        # zero vector (90 deg from every normal: a false second mode).
        m_a = jnp.where(sums[3] > 0, _unit(sums[0:3]), m_a)
        m_b = jnp.where(sums[7] > 0, _unit(sums[4:7]), m_b)
    dot_a, dot_b = dots(m_a), dots(m_b)
    in_a = dot_a >= dot_b
    w_a, w_b, sums = cluster_sums(in_a)
    mass_a, mass_b = sums[3], sums[7]

    # Each particle's squared angle to its own cluster's centre: one arccos per particle
    # (a particle's weight is 0 in the other cluster's sum, where its angle to the other
    # centre used to be computed too: the same sums, 3 % of a batched frame).
    ang2 = fastmath.arccos(jnp.clip(jnp.where(in_a, dot_a, dot_b), -1.0, 1.0)) ** 2

    def spread(w, mass):
        return jnp.sqrt(jnp.sum(w * ang2) / jnp.maximum(mass, 1e-30))

    sep = jnp.arccos(jnp.clip(m_a @ m_b, -1.0, 1.0))
    spread_max = jnp.maximum(spread(w_a, mass_a), spread(w_b, mass_b))
    bimodal = (
        (sep > MIN_MODE_SEPARATION_RAD)
        & (sep > SEPARATION_IN_SPREADS * spread_max)
        & (mass_a > 0.0)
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
    weights = resampling.relative_weights(log_weights)
    in_dom, dom_weight, bimodal = split_modes(quats, weights)
    w = jnp.where(in_dom, weights, 0.0)
    w = w / jnp.maximum(jnp.sum(w), 1e-30)
    mean_pos = w @ positions
    mean_q = so3.markley_mean(quats, w)
    # Tangent-space residuals at the estimate: R_i = exp(d_i) R_mean.
    q_inv = so3.quat_conjugate(mean_q)
    d_rot = _log_quats(jax.vmap(lambda q: so3.quat_multiply(q, q_inv))(quats))
    e = jnp.concatenate([positions - mean_pos, d_rot], axis=1)
    cov = fastmath.weighted_outer_sum(w, e)  # symmetric by construction
    pose = jnp.concatenate([mean_pos, so3.axis_angle_from_quat(mean_q)])
    return Estimate(pose=pose, pose_cov=cov, mode_weight=dom_weight, bimodal=bimodal)
