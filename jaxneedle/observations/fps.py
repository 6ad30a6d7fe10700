"""Feature point similarity (the paper's `FPS` baseline, Kurose et al.).

Every detected point is registered to a PREDEFINED needle angle: the tail to 0, the tip
to ``arc`` and the k-th of a camera's m valid body points, counted from the tail, to
``(k + 1) / (m + 1) * arc``; each is then a Gaussian point observation.  A detector
reports body points in no particular order, so they are first put in order along the
needle by their image distance from the tail (``order_along_arc``; the chord from the
tail grows monotonically with the arc angle up to a half circle).  The registration is
still wrong wherever the detector puts a body point away from its evenly spaced slot,
which is the weakness the paper points out.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from jaxneedle.geometry import camera
from jaxneedle.needle import needle_points
from jaxneedle.observations import densities
from jaxneedle.observations.params import ObsParams
from jaxneedle.observations.view import NeedleView
from jaxneedle.types import Scene


def order_along_arc(
    body_px: Array, body_valid: Array, tail_px: Array, tail_valid: Array
) -> tuple[Array, Array]:
    """Body points (C, M, 2) and masks (C, M) sorted per camera by their image distance
    from the tail, valid points first; a camera without a tail keeps the detector's
    order."""
    d2 = jnp.sum((body_px - tail_px[:, None, :]) ** 2, axis=-1)
    order = jnp.argsort(jnp.where(body_valid, d2, jnp.inf), axis=1)
    order = jnp.where(tail_valid[:, None], order, jnp.arange(body_px.shape[1]))
    return (
        jnp.take_along_axis(body_px, order[:, :, None], axis=1),
        jnp.take_along_axis(body_valid, order, axis=1),
    )


def registered_angles(body_valid: Array, arc_rad: Array) -> Array:
    """(C, M) predefined needle angles: ``(k + 1) / (m + 1) * arc`` for the k-th of a
    camera's m valid body points (invalid slots get a finite, unused angle)."""
    rank = jnp.cumsum(body_valid, axis=1) - 1.0
    count = jnp.sum(body_valid, axis=1, keepdims=True)
    return (jnp.maximum(rank, 0.0) + 1.0) / (count + 1.0) * arc_rad


def fps_body_log_likelihood(
    view: NeedleView, body_px: Array, body_valid: Array, scene: Scene, params: ObsParams
) -> Array:
    """Gaussian point terms of body points ALREADY in arc order (``order_along_arc``)."""
    angles = registered_angles(body_valid, scene.arc_rad)  # (C, M)

    def one_camera(rot, ctr, k, ang):
        pts_n = needle_points(scene.radius_m, ang)  # (M, 3)
        return camera.project(pts_n @ rot.T + ctr, k)[0]

    pred = jax.vmap(one_camera)(view.rotation_cam, view.center_cam, scene.intrinsics, angles)
    ll = densities.gaussian_2d(body_px - pred, params.sigma_px[:, None])
    return jnp.sum(jnp.where(body_valid, ll, 0.0))
