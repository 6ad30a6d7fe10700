"""Motion model (paper eq. 1): b_t = b_{t-1} + a_b + w_b,  R_t = exp(a_q + w_q) R_{t-1}.

Both increments are expressed in the reference frame; w ~ N(0, diag(motion_std^2)).
Written for one particle; the noise is drawn for all particles at the call site (one
PRNG call per frame instead of one per particle).

Speed (the motion step runs for every particle and frame): on the CPU, XLA lowers
``sin``/``cos`` to scalar library calls (about 20x a vectorised multiply-add), and
``jax.random.normal``'s hash runs as a rolled loop.  ``quat_from_axis_angle_fast`` and
``jaxneedle.prng`` avoid both, with the same law and float32 accuracy; ``benchmarks/``
measures the gain.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array, lax

from jaxneedle import prng
from jaxneedle.geometry import fastmath, so3


def _quat_exp_components(wx: Array, wy: Array, wz: Array) -> tuple[Array, ...]:
    """(w, x, y, z) of ``exp(omega)`` from the three components of omega (any shape).

    float32: polynomial sin / cos (no library calls), and ``sin(h) / h`` straight from
    its polynomial in the primary range (finite values and gradients at 0).  Other
    dtypes: ``jnp.sin`` / ``jnp.cos`` as in ``so3.quat_from_axis_angle``.
    """
    sq = wx * wx + wy * wy + wz * wz
    pos = sq > 0.0
    half = 0.5 * jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
    if half.dtype == jnp.float32:
        sin_h, cos_h, quadrant = fastmath.sin_cos_reduced(half)
        z = half * half
        s1, s2, s3 = fastmath.SIN_COEFFS
        sinc_poly = 1.0 + z * (s1 + z * (s2 + z * s3))  # sin(h) / h for |h| <= pi / 4
        primary = quadrant == 0
        sinc = jnp.where(primary, sinc_poly, sin_h / jnp.where(primary, 1.0, half))
    else:
        small = half < 1e-4
        h_safe = jnp.where(small, 1.0, half)
        sinc = jnp.where(small, 1.0 - half * half / 6.0, jnp.sin(h_safe) / h_safe)
        cos_h = jnp.cos(half)
    k = 0.5 * sinc
    return cos_h, k * wx, k * wy, k * wz


def _quat_multiply_components(p: tuple, q: tuple) -> tuple[Array, ...]:
    """Hamilton product ``p * q`` of quaternions given as (w, x, y, z) components."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def _quat_normalize_components(q: tuple) -> tuple[Array, ...]:
    """``so3.quat_normalize`` on (w, x, y, z) components."""
    eps = float(jnp.finfo(q[0].dtype).eps)
    scale = lax.rsqrt(jnp.maximum(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3], eps))
    return tuple(c * scale for c in q)


def quat_from_axis_angle_fast(omega: Array) -> Array:
    """``so3.quat_from_axis_angle`` without transcendental library calls.

    Args:
      omega: (..., 3) axis-angle vectors (rad); any leading shape.

    Returns:
      (..., 4) unit quaternions (w, x, y, z), equal to ``so3.quat_from_axis_angle`` to
      float32 round-off.  Finite values and gradients at 0.
    """
    omega = jnp.asarray(omega)
    return jnp.stack(_quat_exp_components(omega[..., 0], omega[..., 1], omega[..., 2]), axis=-1)


def perturb_left(positions: Array, quats: Array, delta: Array) -> tuple[Array, Array]:
    """``b + delta[:3]``, ``exp(delta[3:]) R`` for all particles ((N, 3), (N, 4), (N, 6)).

    Component by component, with one stack at the end: XLA (CPU) then fuses it into one
    loop; reductions over the small trailing axes would each become a separate kernel.
    """
    return _perturb_left_rows(positions, quats, [delta[..., k] for k in range(6)])


def _perturb_left_rows(positions: Array, quats: Array, d: list) -> tuple[Array, Array]:
    """``perturb_left`` with the increment given as its six (N,) components."""
    q = tuple(quats[..., k] for k in range(4))
    dq = _quat_exp_components(d[3], d[4], d[5])
    new_q = _quat_normalize_components(_quat_multiply_components(dq, q))
    new_pos = jnp.stack([positions[..., k] + d[k] for k in range(3)], axis=-1)
    return new_pos, jnp.stack(new_q, axis=-1)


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


def psd_cholesky(a: Array) -> Array:
    """Lower Cholesky factor of a small symmetric positive SEMI-definite matrix, entry by
    entry (multiply-adds only: vectorises under ``vmap``, no LAPACK call per matrix).

    A zero pivot (an axis without variance, e.g. a motion std of 0) gives a zero column
    instead of NaN; a negative pivot (round-off) counts as zero.  NaN input gives NaN.
    """
    n = a.shape[-1]
    zero = jnp.zeros((), a.dtype)
    rows: list[list[Array]] = [[zero] * n for _ in range(n)]
    for j in range(n):
        d = a[j, j] - sum((rows[j][k] * rows[j][k] for k in range(j)), zero)
        pos = d > 0.0
        rows[j][j] = jnp.where(pos, jnp.sqrt(jnp.where(pos, d, 1.0)), jnp.where(d == d, 0.0, d))
        inv = jnp.where(pos, 1.0 / jnp.where(pos, rows[j][j], 1.0), 0.0)  # grad-safe
        for i in range(j + 1, n):
            s = a[i, j] - sum((rows[i][k] * rows[j][k] for k in range(j)), zero)
            rows[i][j] = s * inv
    return jnp.stack([jnp.stack(r) for r in rows])


def sample_motion(
    key: Array,
    positions: Array,
    quats: Array,
    action: Array,
    motion_std: Array,
    extra_cov: Array | None = None,
    vmapped: bool = False,
) -> tuple[Array, Array]:
    """Move all N particles (positions (N, 3), quats (N, 4)); ``propagate`` for each.

    Batched over particles directly (elementwise, no transcendental calls); equals
    ``vmap(propagate)`` with the noise ``prng.normal(key, (N, 6))`` to round-off.

    ``extra_cov`` (6, 6), optional: a further zero-mean Gaussian perturbation in the same
    tangent coordinates, independent of the motion noise (the filter's regularisation
    jitter owed from the last resampling): the noise is then drawn once from
    ``N(0, diag(motion_std^2) + extra_cov)``.  For the rotation this composes the two
    left perturbations as ``exp(a + w + j)`` rather than ``exp(a + w) exp(j)``; the
    difference is second order (``|a + w| |j| / 2``, ~1e-6 rad at typical sizes).

    ``vmapped`` (static): the caller vmaps this over sequences (``filter.step_batch``).
    It picks the layout of the noise, for speed only (the same numbers).  One sequence
    draws it as six contiguous (N,) rows (``prng.normal_columns``): the quaternion update
    reads every component for every particle, and strided reads of an (N, 6) array kept
    XLA:CPU from vectorising its loops.  Under ``vmap`` the same rows made XLA fuse the
    hash into the update's loops instead of reading the drawn noise (a slower batched
    step), so there the noise stays an (N, 6) array, read column by column (drawn as
    six rows, materialised, and transposed once).
    """
    n = positions.shape[0]
    if extra_cov is None:
        scale = jnp.diag(motion_std)
    else:
        scale = psd_cholesky(jnp.diag(motion_std * motion_std) + extra_cov)
    # noise scale^T as broadcast multiply-adds (XLA:CPU's dot for a (N, 6) x (6, 6)
    # product was slower), all six terms though scale is triangular: without the zero
    # terms the increments got cheap enough for XLA to fuse the hash into each of their
    # consumers (one sequence: 1.63 ms per frame against 0.68 for the previous code;
    # benchmarks/README.md).
    if vmapped:
        # The same (N, 6) numbers, hashed in the (6, N) layout and materialised before
        # the transpose: drawn as (N, 6) under vmap, the hash's loop ran along the
        # six-wide minor axis and vectorised poorly (B = 64 x N = 1024: 1.44 against
        # 1.08 ms of thread time per frame for the draw; benchmarks/README.md).  Without
        # the barrier XLA fused the draw back into the (N, 6) layout.
        noise = lax.optimization_barrier(prng.normal_columns(key, (n, 6), positions.dtype)).T
        scale_t = scale.T
        delta = action + sum(noise[:, j, None] * scale_t[j] for j in range(6))
        moved = perturb_left(positions, quats, delta)
    else:
        noise = prng.normal_columns(key, (n, 6), positions.dtype)  # (6, N)
        rows = [action[k] + sum(noise[j] * scale[k, j] for j in range(6)) for k in range(6)]
        moved = _perturb_left_rows(positions, quats, rows)
    # The moved particles behind an optimisation barrier: without it XLA re-fuses the
    # draws and the quaternion product into each of their many consumers (likelihood,
    # estimate, resampling gather).
    return lax.optimization_barrier(moved)


def default_motion_std(pos_m: float = 1e-4, rot_rad: float = 1e-3, dtype=jnp.float32) -> Array:
    """(6,) per-axis motion noise std from a position and a rotation figure."""
    return jnp.asarray([pos_m] * 3 + [rot_rad] * 3, dtype)
