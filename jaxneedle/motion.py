"""Motion model (paper eq. 1): b_t = b_{t-1} + a_b + w_b,  R_t = exp(a_q + w_q) R_{t-1}.

Both increments are expressed in the reference frame; w ~ N(0, diag(motion_std^2)).
Written for one particle; the noise is drawn for all particles at the call site (one
PRNG call per frame instead of one per particle).

Speed (the motion step runs for every particle and frame): on the CPU, XLA lowers
``sin``/``cos`` to scalar library calls (about 20x a vectorised multiply-add), and
``jax.random.normal`` with the default (partitionable) threefry spends one full
threefry block per 32-bit word.  ``standard_normal`` and ``quat_from_axis_angle_fast``
avoid both with the same law and float32 accuracy; ``benchmarks/`` measures the gain.
"""

from __future__ import annotations

import jax
import jax.extend.random as jax_random_ext
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from jaxneedle.geometry import so3

# Cephes sinf / cosf: Cody-Waite split of pi / 2 and minimax polynomials on [-pi/4, pi/4].
_TWO_OVER_PI = 0.6366197723675814
_PIO2_HI, _PIO2_MID, _PIO2_LO = 1.5703125, 4.837512969970703125e-4, 7.549789954891882e-8
_SIN_COEFFS = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_COS_COEFFS = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)


def _is_threefry(key: Array) -> bool:
    return jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and (
        str(jax.random.key_impl(key)) == "threefry2x32"
    )


def standard_normal(key: Array, shape: tuple[int, ...], dtype=jnp.float32) -> Array:
    """Standard-normal draws of ``shape``: the law of ``jax.random.normal``, faster.

    Same inverse-CDF transform as ``jax.random.normal`` (``sqrt(2) erfinv(u)``, u
    uniform on (-1, 1) with 23 random mantissa bits), fed by counter-mode threefry2x32
    on the counters 0..n-1 with both output words of each block used (half the hashing
    of the default partitionable mode).  Deterministic for a key on every backend, and
    consistent under ``vmap``.  Other key implementations and float64 fall back to
    ``jax.random.normal``.  The streams differ from ``jax.random.normal``'s.
    """
    dtype = jnp.dtype(dtype)
    if dtype != jnp.float32 or not _is_threefry(key):
        return jax.random.normal(key, shape, dtype)
    size = int(np.prod(shape))
    bits = jax_random_ext.threefry_2x32(jax.random.key_data(key), lax.iota(jnp.uint32, size))
    # 23 random mantissa bits -> [0, 1) -> (-1, 1), as jax.random.uniform does.
    unit = lax.bitcast_convert_type((bits >> 9) | np.uint32(0x3F800000), jnp.float32) - 1.0
    lo = np.nextafter(np.float32(-1.0), np.float32(0.0))
    u = jnp.maximum(lo, unit * (np.float32(1.0) - lo) + lo)
    return (np.float32(np.sqrt(2.0)) * lax.erf_inv(u)).reshape(shape)


def _sincos(x: Array) -> tuple[Array, Array, Array]:
    """(sin x, cos x, quadrant): Cody-Waite reduction plus Cephes float32 polynomials.

    About 1 ulp in float32 for |x| < 8192; elementwise multiply-adds only, so XLA fuses
    and vectorises it.  Returns the reduced-argument quadrant too (0: |x| <= pi / 4).
    """
    q = jnp.round(x * _TWO_OVER_PI)
    r = ((x - q * _PIO2_HI) - q * _PIO2_MID) - q * _PIO2_LO
    z = r * r
    s1, s2, s3 = _SIN_COEFFS
    c1, c2, c3 = _COS_COEFFS
    sin_r = r + r * z * (s1 + z * (s2 + z * s3))
    cos_r = 1.0 - 0.5 * z + z * z * (c1 + z * (c2 + z * c3))
    quad = q.astype(jnp.int32) & 3
    sin_x = jnp.where(
        quad == 0, sin_r, jnp.where(quad == 1, cos_r, jnp.where(quad == 2, -sin_r, -cos_r))
    )
    cos_x = jnp.where(
        quad == 0, cos_r, jnp.where(quad == 1, -sin_r, jnp.where(quad == 2, -cos_r, sin_r))
    )
    return sin_x, cos_x, q


def quat_from_axis_angle_fast(omega: Array) -> Array:
    """``so3.quat_from_axis_angle`` without transcendental library calls.

    Args:
      omega: (..., 3) axis-angle vectors (rad); any leading shape.

    Returns:
      (..., 4) unit quaternions (w, x, y, z), equal to ``so3.quat_from_axis_angle`` to
      float32 round-off (float64 inputs use it directly).  Finite values and gradients
      at 0 (the half-angle ``sin(h) / h`` comes from its polynomial, no division).
    """
    omega = jnp.asarray(omega)
    if omega.dtype != jnp.float32:
        fn = so3.quat_from_axis_angle
        for _ in range(omega.ndim - 1):
            fn = jax.vmap(fn)
        return fn(omega)
    sq = jnp.sum(omega * omega, axis=-1, keepdims=True)
    pos = sq > 0.0
    half = 0.5 * jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
    sin_h, cos_h, quadrant = _sincos(half)
    z = half * half
    s1, s2, s3 = _SIN_COEFFS
    sinc_poly = 1.0 + z * (s1 + z * (s2 + z * s3))  # sin(h) / h for |h| <= pi / 4
    primary = quadrant == 0
    sinc = jnp.where(primary, sinc_poly, sin_h / jnp.where(primary, 1.0, half))
    return jnp.concatenate([cos_h, (0.5 * sinc) * omega], axis=-1)


def quat_multiply_batched(p: Array, q: Array) -> Array:
    """Hamilton products ``p * q`` over (..., 4) arrays (broadcasting)."""
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_normalize_batched(q: Array) -> Array:
    """Project (..., 4) quaternions onto the unit sphere (as ``so3.quat_normalize``)."""
    eps = float(jnp.finfo(q.dtype).eps)
    return q * lax.rsqrt(jnp.maximum(jnp.sum(q * q, axis=-1, keepdims=True), eps))


def perturb_left(positions: Array, quats: Array, delta: Array) -> tuple[Array, Array]:
    """``b + delta[:3]``, ``exp(delta[3:]) R`` for all particles ((N, 3), (N, 4), (N, 6))."""
    dq = quat_from_axis_angle_fast(delta[..., 3:])
    return positions + delta[..., :3], quat_normalize_batched(quat_multiply_batched(dq, quats))


def propagate(
    position: Array, quat: Array, action: Array, noise: Array, motion_std: Array
) -> tuple[Array, Array]:
    """Move ONE particle.

    Args:
      position: (3,) circle centre (m).  quat: (4,) unit quaternion of R_ref_needle.
      action: (6,) [db (m), dq (axis-angle, rad)].
      noise: (6,) standard-normal draws.  motion_std: (6,) per-axis std.

    Returns:
      (position, quat) after the motion; the quaternion is re-normalised so long runs
      do not drift off the unit sphere.
    """
    w = noise * motion_std
    new_position = position + action[:3] + w[:3]
    dq = so3.quat_from_axis_angle(action[3:] + w[3:])
    new_quat = so3.quat_normalize(so3.quat_multiply(dq, quat))
    return new_position, new_quat


def sample_motion(
    key: Array, positions: Array, quats: Array, action: Array, motion_std: Array
) -> tuple[Array, Array]:
    """Move all N particles (positions (N, 3), quats (N, 4)); ``propagate`` for each.

    Batched over particles directly (elementwise, no transcendental calls); equals
    ``vmap(propagate)`` with the noise ``standard_normal(key, (N, 6))`` to round-off.
    """
    noise = standard_normal(key, (positions.shape[0], 6), positions.dtype)
    return perturb_left(positions, quats, action + noise * motion_std)


def default_motion_std(pos_m: float = 1e-4, rot_rad: float = 1e-3, dtype=jnp.float32) -> Array:
    """(6,) per-axis motion noise std from a position and a rotation figure."""
    return jnp.asarray([pos_m] * 3 + [rot_rad] * 3, dtype)
