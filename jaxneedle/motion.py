"""Motion model (paper eq. 1): b_t = b_{t-1} + a_b + w_b,  R_t = exp(a_q + w_q) R_{t-1}.

Both increments are expressed in the reference frame; w ~ N(0, diag(motion_std^2)).
Written for one particle; the noise is drawn for all particles at the call site (one
PRNG call per frame instead of one per particle).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from jaxneedle.geometry import so3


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
    """Move all N particles (positions (N, 3), quats (N, 4))."""
    noise = jax.random.normal(key, (positions.shape[0], 6), positions.dtype)
    return jax.vmap(propagate, in_axes=(0, 0, None, 0, None))(
        positions, quats, action, noise, motion_std
    )


def default_motion_std(pos_m: float = 1e-4, rot_rad: float = 1e-3, dtype=jnp.float32) -> Array:
    """(6,) per-axis motion noise std from a position and a rotation figure."""
    return jnp.asarray([pos_m] * 3 + [rot_rad] * 3, dtype)
