"""Points matching to ellipse (paper Sec. II-C-2), in the Sampson form.

The paper's residual ``f(x) = a x^2 + 2b xy + c y^2 + 2d x + 2e y + 1`` with its derived
variance ``4[(a x + b y + d)^2 + (b x + c y + e)^2] sigma^2`` gives
``f / sqrt(var) = d_S / sigma`` where ``d_S = f / |grad f|`` is the Sampson distance, so
this term is ``log N(d_S; 0, sigma^2)`` per body point and camera: scale-invariant, no
conic normalisation needed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from jaxneedle.geometry import conic
from jaxneedle.observations import densities
from jaxneedle.observations.params import ObsParams
from jaxneedle.observations.view import NeedleView, conic_entries
from jaxneedle.types import Scene


def sampson_distances(view: NeedleView, points_normalized: Array, scene: Scene) -> Array:
    """(C, K) Sampson distances (px) of per-camera points given in normalised coords."""

    def one_camera(con, pts, k):
        return jax.vmap(lambda m: conic.sampson_distance_normalized(con, m, k))(pts)

    return jax.vmap(one_camera)(view.conic_normalized, points_normalized, scene.intrinsics)


def em_log_likelihood(
    view: NeedleView,
    points_normalized: Array,
    valid: Array,
    scene: Scene,
    params: ObsParams,
    robust: bool = False,
) -> Array:
    """Sum of the EM log-likelihoods of the valid points ((C, K) normalised coords)."""
    # A Python loop over the (static) cameras and points and a Python sum: under vmap
    # over particles this stays elementwise on (N,) arrays, which XLA fuses.
    total = jnp.zeros((), view.conic_normalized.dtype)
    log_len = 0.5 * jnp.log(jnp.sum(scene.image_size**2, axis=-1))
    for c in range(points_normalized.shape[0]):
        entries, k = conic_entries(view, c), scene.intrinsics[c]
        for j in range(points_normalized.shape[1]):
            m = points_normalized[c, j]
            d = conic.sampson_distance_from_entries(entries, m[0], m[1], k)
            ll = densities.gaussian_1d(d, params.sigma_px[c])
            if robust:
                ll = densities.with_outliers(ll, params.outlier_prob, -log_len[c])
            total = total + jnp.where(valid[c, j], ll, 0.0)
    return total
