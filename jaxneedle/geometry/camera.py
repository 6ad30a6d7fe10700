"""Pinhole cameras for a rig of C cameras.

``extrinsics`` (4, 4) maps reference-frame points into the camera frame
(``x_cam = R x_ref + t``).  Pixels follow OpenCV's convention (origin at the centre of
the top-left pixel, x right, y down).  Functions act on one camera; vmap over the rig.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

#: Points closer than this to the camera plane (metres) count as behind the camera.
MIN_DEPTH_M = 1e-6


def to_camera(points_ref: Array, extrinsics: Array) -> Array:
    """Map (..., 3) reference-frame points into the camera frame."""
    return points_ref @ extrinsics[:3, :3].T + extrinsics[:3, 3]


def project(points_cam: Array, intrinsics: Array) -> tuple[Array, Array]:
    """Pinhole projection of (..., 3) camera-frame points.

    Returns:
      px: (..., 2) pixels; finite even for points behind the camera.
      in_front: (...,) bool, False for points with depth <= ``MIN_DEPTH_M``.
    """
    z = points_cam[..., 2]
    in_front = z > MIN_DEPTH_M
    z_safe = jnp.where(in_front, z, 1.0)
    x = points_cam[..., 0] / z_safe
    y = points_cam[..., 1] / z_safe
    k = intrinsics
    u = k[0, 0] * x + k[0, 1] * y + k[0, 2]
    v = k[1, 1] * y + k[1, 2]
    return jnp.stack([u, v], axis=-1), in_front


def project_components(point_cam: list, intrinsics: Array) -> tuple[list, Array]:
    """``project`` of one camera-frame point given as three scalars: ``([u, v],
    in_front)``.  Written on components so that, vmapped over particles, it stays
    elementwise on (N,) arrays (no stack of a trailing (3,) or (2,) axis)."""
    z = point_cam[2]
    front = z > MIN_DEPTH_M
    z_safe = jnp.where(front, z, 1.0)
    x, y = point_cam[0] / z_safe, point_cam[1] / z_safe
    k = intrinsics
    return [k[0, 0] * x + k[0, 1] * y + k[0, 2], k[1, 1] * y + k[1, 2]], front


def project_ref(points_ref: Array, intrinsics: Array, extrinsics: Array) -> tuple[Array, Array]:
    """Project (..., 3) reference-frame points into one camera."""
    return project(to_camera(points_ref, extrinsics), intrinsics)


def normalized_from_pixel(px: Array, intrinsics: Array) -> Array:
    """(..., 2) pixels to normalised image coordinates ``K^-1 [u, v, 1]`` (first two)."""
    k = intrinsics
    y = (px[..., 1] - k[1, 2]) / k[1, 1]
    x = (px[..., 0] - k[0, 2] - k[0, 1] * y) / k[0, 0]
    return jnp.stack([x, y], axis=-1)


def inverse_intrinsics(intrinsics: Array) -> Array:
    """Closed-form inverse of an upper-triangular pinhole K (no LU under vmap)."""
    fx, s, cx = intrinsics[0, 0], intrinsics[0, 1], intrinsics[0, 2]
    fy, cy = intrinsics[1, 1], intrinsics[1, 2]
    zero = jnp.zeros_like(fx)
    one = jnp.ones_like(fx)
    return jnp.stack(
        [
            jnp.stack([1.0 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)]),
            jnp.stack([zero, 1.0 / fy, -cy / fy]),
            jnp.stack([zero, zero, one]),
        ]
    )
