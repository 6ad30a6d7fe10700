"""Arc-aware points matching (ours): distance to the projected ARC, not the ellipse.

The Sampson form of EM scores a detection lying on the unseen part of the ellipse as
perfect; here the residual is the pixel distance to the closest point of the visible
arc (tail to tip), found by a coarse search plus Gauss-Newton on the arc angle.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from jaxneedle.geometry import conic
from jaxneedle.observations import densities
from jaxneedle.observations.params import ObsParams
from jaxneedle.observations.view import NeedleView
from jaxneedle.types import Scene


def arc_distances(view: NeedleView, points_px: Array, scene: Scene) -> Array:
    """(C, K) distances (px) of per-camera pixels to the projected arc.

    Cameras in a Python loop, not ``vmap``: under the particles' vmap each camera's
    search is then a loop over the particles alone (vectorised on the CPU)."""
    return jnp.stack(
        [
            conic.arc_distance_px(
                view.rotation_cam[c],
                view.center_cam[c],
                scene.radius_m,
                scene.arc_rad,
                scene.intrinsics[c],
                points_px[c],
            )
            for c in range(points_px.shape[0])
        ]
    )


def em_arc_log_likelihood(
    view: NeedleView,
    points_px: Array,
    valid: Array,
    scene: Scene,
    params: ObsParams,
    robust: bool = False,
) -> Array:
    d = arc_distances(view, points_px, scene)
    ll = densities.gaussian_1d(d, params.sigma_px[:, None])
    if robust:
        log_len = 0.5 * jnp.log(jnp.sum(scene.image_size**2, axis=-1))
        ll = densities.with_outliers(ll, params.outlier_prob, -log_len[:, None])
    return jnp.sum(jnp.where(valid, ll, 0.0))
