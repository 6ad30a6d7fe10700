"""SO(3): axis-angle, unit quaternions (w, x, y, z), rotation matrices, Markley mean.

All functions act on a single rotation (vmap them for batches), are jit-, vmap- and
grad-safe, and stay finite (values and reverse-mode gradients) at rotation angles 0
and pi thanks to the double-``where`` trick.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from jaxneedle.geometry import fastmath


def _eps(x: Array) -> float:
    return float(jnp.finfo(x.dtype).eps)


def quat_from_axis_angle(omega: Array) -> Array:
    """Unit quaternion (w, x, y, z) of the rotation ``exp(omega)``.

    Args:
      omega: (3,) axis-angle vector (rad).

    Returns:
      (4,) unit quaternion with w >= 0 for angles <= pi.
    """
    omega = jnp.asarray(omega)
    sq = jnp.sum(omega * omega)
    small = sq < 16.0 * _eps(omega)
    sq_safe = jnp.where(small, 1.0, sq)
    theta = jnp.sqrt(sq_safe)
    half_sin_over = jnp.where(small, 0.5 - sq / 48.0, jnp.sin(0.5 * theta) / theta)
    w = jnp.where(small, 1.0 - sq / 8.0, jnp.cos(0.5 * theta))
    return jnp.concatenate([w[None], half_sin_over * omega])


def axis_angle_from_quat(quat: Array) -> Array:
    """Axis-angle vector (rad, angle in [0, pi]) of a unit quaternion (sign-invariant)."""
    quat = jnp.asarray(quat)
    quat = jnp.where(quat[0] < 0.0, -quat, quat)
    w, xyz = quat[0], quat[1:]
    return _axis_angle_factor(w, jnp.sum(xyz * xyz), _eps(quat), jnp.arctan2) * xyz


def _axis_angle_factor(w: Array, sq: Array, eps: float, arctan2) -> Array:
    """``angle / |v|`` of a unit quaternion (w >= 0, v) from w and ``sq = |v|^2``: the
    series ``2 / w (1 - sq / 3 w^2)`` near the identity, else ``2 arctan2(|v|, w) /
    |v|`` (``arctan2``: ``jnp.arctan2`` or ``fastmath.arctan2``)."""
    small = sq < 16.0 * eps
    n = jnp.sqrt(jnp.where(small, 1.0, sq))
    w_safe = jnp.where(small, jnp.where(jnp.abs(w) > 0.5, w, 1.0), 1.0)
    return jnp.where(
        small,
        2.0 / w_safe * (1.0 - sq / (3.0 * w_safe * w_safe)),
        2.0 * arctan2(n, w) / n,
    )


def quat_multiply(p: Array, q: Array) -> Array:
    """Hamilton product ``p * q`` (the rotation q followed by p)."""
    pw, px, py, pz = p[0], p[1], p[2], p[3]
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def quat_conjugate(q: Array) -> Array:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_normalize(q: Array) -> Array:
    """Project onto the unit sphere (removes drift after many compositions)."""
    return q / jnp.sqrt(jnp.maximum(jnp.sum(q * q), _eps(q)))


def matrix_from_quat(q: Array) -> Array:
    """(3, 3) rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def quat_from_matrix(rotation: Array) -> Array:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method, branch-free)."""
    m = rotation
    t = jnp.trace(m)
    # Four candidate 4*q_k^2 values; pick the largest for conditioning.
    cands = jnp.stack(
        [1.0 + t, 1.0 + 2 * m[0, 0] - t, 1.0 + 2 * m[1, 1] - t, 1.0 + 2 * m[2, 2] - t]
    )
    k = jnp.argmax(cands)
    s = 2.0 * jnp.sqrt(jnp.maximum(cands[k], _eps(m)))
    q0 = jnp.stack(
        [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    )
    q1 = jnp.stack(
        [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    )
    q2 = jnp.stack(
        [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    )
    q3 = jnp.stack(
        [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    )
    q = jnp.stack([q0, q1, q2, q3])[k]
    q = jnp.where(q[0] < 0.0, -q, q)
    return quat_normalize(q)


def exp(omega: Array) -> Array:
    """Rotation matrix ``exp([omega]_x)`` of an axis-angle vector (rad)."""
    return matrix_from_quat(quat_from_axis_angle(omega))


def log(rotation: Array) -> Array:
    """Axis-angle vector (rad, angle in [0, pi]) of a rotation matrix."""
    return axis_angle_from_quat(quat_from_matrix(rotation))


def log_relative(rotation: Array, reference: Array) -> Array:
    """``log(rotation @ reference.T)``, written entry by entry: the per-particle form.

    The same steps as ``log`` of the product (Shepperd's quaternion from its largest
    candidate, first on ties as ``argmax``; then ``axis_angle_from_quat``), but on
    scalars: the branch is a chain of selects, not an ``argmax`` and a gather, and the
    angle is ``fastmath.arctan2`` (the float32 polynomial; ``jnp.arctan2`` for other
    dtypes).  Under ``vmap`` over particles those small axes and the library call made
    the ``pose`` likelihood the slowest point term.  Equal to ``log`` to round-off.
    """
    r, f = rotation, reference
    m = [[r[i, 0] * f[j, 0] + r[i, 1] * f[j, 1] + r[i, 2] * f[j, 2] for j in range(3)]
         for i in range(3)]  # fmt: skip
    t = m[0][0] + m[1][1] + m[2][2]
    c0, c1, c2, c3 = 1.0 + t, 1.0 + 2 * m[0][0] - t, 1.0 + 2 * m[1][1] - t, 1.0 + 2 * m[2][2] - t
    k0 = (c0 >= c1) & (c0 >= c2) & (c0 >= c3)
    k1 = ~k0 & (c1 >= c2) & (c1 >= c3)
    k2 = ~k0 & ~k1 & (c2 >= c3)

    def pick(a0, a1, a2, a3):
        return jnp.where(k0, a0, jnp.where(k1, a1, jnp.where(k2, a2, a3)))

    # the branch's own candidate (the largest), not a max: at a tie (a 90 deg rotation)
    # max's derivative would mix two branches' and break the branch's own derivative
    c_max = pick(c0, c1, c2, c3)
    s = 2.0 * jnp.sqrt(jnp.maximum(c_max, _eps(t)))
    d21, d02, d10 = m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1]
    s01, s02, s12 = m[0][1] + m[1][0], m[0][2] + m[2][0], m[1][2] + m[2][1]

    quarter = 0.25 * s * s  # the branch's own component, times s
    q = [pick(quarter, d21, d02, d10), pick(d21, quarter, s01, s02),
         pick(d02, s01, quarter, s12), pick(d10, s02, s12, quarter)]  # fmt: skip
    # (the components times s; w >= 0, then unit length, as quat_from_matrix)
    sign = jnp.where(q[0] < 0.0, -1.0, 1.0)
    norm = jnp.sqrt(jnp.maximum(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3],
                                _eps(t) * s * s))  # fmt: skip
    w, x, y, z = (sign * qk / norm for qk in q)
    # axis_angle_from_quat, w >= 0 already
    factor = _axis_angle_factor(w, x * x + y * y + z * z, _eps(t), fastmath.arctan2)
    return jnp.stack([factor * x, factor * y, factor * z])


def compose(omega_a: Array, omega_b: Array) -> Array:
    """Axis-angle of ``exp(omega_a) exp(omega_b)`` (the paper's ``a o b``)."""
    return axis_angle_from_quat(
        quat_multiply(quat_from_axis_angle(omega_a), quat_from_axis_angle(omega_b))
    )


def rotate(q: Array, v: Array) -> Array:
    """Rotate a (3,) vector by a unit quaternion."""
    return matrix_from_quat(q) @ v


def angle_between(q_a: Array, q_b: Array) -> Array:
    """Geodesic angle (rad) between two unit quaternions (sign-invariant).

    ``2 atan2(|r_v|, |r_w|)`` of the relative quaternion ``r = q_a q_b^*``: accurate for
    small angles too, where ``2 arccos(|q_a . q_b|)`` loses half the digits.
    """
    r = quat_multiply(q_a, quat_conjugate(q_b))
    sq = jnp.sum(r[1:] ** 2)
    norm_v = jnp.where(sq > 0.0, jnp.sqrt(jnp.where(sq > 0.0, sq, 1.0)), 0.0)
    return 2.0 * jnp.arctan2(norm_v, jnp.abs(r[0]))


#: Squarings of the normalised scatter matrix in ``markley_mean``: the start vector's
#: components off the dominant eigenvector shrink as (lambda_2 / lambda_1) ** (2 ** k).
MARKLEY_SQUARINGS = 8


def markley_mean(quats: Array, weights: Array) -> Array:
    """Weighted rotation average (Markley et al. 2007).

    The eigenvector of the largest eigenvalue of ``M = sum_i w_i q_i q_i^T``; invariant
    to the sign of each quaternion, exact for symmetric clouds, well defined near pi.

    The eigenvector comes from power iteration by repeated squaring (``M``, ``M^2``,
    ..., ``M^(2^k)``, trace-normalised) applied to the heaviest particle's quaternion,
    not from ``eigh``: multiply-adds only, so it vectorises under ``vmap`` (a batched
    ``eigh`` on the CPU is one LAPACK call per matrix) and differentiates everywhere.
    With ``k = 8`` the error factor is (lambda_2 / lambda_1) ** 256: float32-exact
    unless the two top eigenvalues are within a few percent, i.e. unless the weighted
    cloud has no well-defined mean rotation.

    Args:
      quats: (N, 4) unit quaternions.
      weights: (N,) non-negative weights (need not be normalised).

    Returns:
      (4,) unit quaternion with w >= 0.
    """
    m = fastmath.weighted_outer_sum(weights, quats)
    start = quats[fastmath.first_argmax(weights)]
    # The start must not be orthogonal to the dominant eigenvector: use the column of M
    # along the start (M start has a component v1 (v1 . start) lambda_1, and the start is
    # a cloud member, so v1 . start = 0 only for a cloud with no mean).
    # The 4x4 products as broadcast multiply-and-sum, not ``@``: under ``vmap`` over
    # sequences a ``@`` is a batched dot of tiny matrices, about 1.4 us per product on
    # XLA:CPU, and these are reductions over the short axis (about 6x faster at B=1024).
    v = jnp.sum(m * start[None, :], axis=1)
    p = m / jnp.maximum(jnp.trace(m), 1e-30)
    for _ in range(MARKLEY_SQUARINGS):
        p = jnp.sum(p[:, :, None] * p[None, :, :], axis=1)
        p = p / jnp.maximum(jnp.trace(p), 1e-30)
    q = jnp.sum(p * v[None, :], axis=1)
    q = jnp.where(q[0] < 0.0, -q, q)
    return quat_normalize(q)
