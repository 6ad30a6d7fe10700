"""Feature point similarity (the paper's `FPS` baseline, Kurose et al.).

Every detected point is registered to a PREDEFINED needle angle: the tail to 0, the tip
to ``arc`` and body slot j of M to ``(j + 1) / (M + 1) * arc``; each is then a Gaussian
point observation.  The registration is wrong wherever the detector puts a body point
elsewhere on the arc, which is the weakness the paper points out.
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


def registered_angles(num_body: int, arc_rad: Array) -> Array:
    """(M,) the predefined needle angles of the body slots."""
    return (jnp.arange(num_body) + 1.0) / (num_body + 1.0) * arc_rad


def fps_body_log_likelihood(
    view: NeedleView, body_px: Array, body_valid: Array, scene: Scene, params: ObsParams
) -> Array:
    angles = registered_angles(body_px.shape[1], scene.arc_rad)
    pts_n = needle_points(scene.radius_m, angles)  # (M, 3)

    def one_camera(rot, ctr, k):
        return camera.project(pts_n @ rot.T + ctr, k)[0]

    pred = jax.vmap(one_camera)(view.rotation_cam, view.center_cam, scene.intrinsics)
    ll = densities.gaussian_2d(body_px - pred, params.sigma_px[:, None])
    return jnp.sum(jnp.where(body_valid, ll, 0.0))
