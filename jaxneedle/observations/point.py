"""Point observation (paper eq. 9-10): tail / tip projections, Gaussian in pixels."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from jaxneedle.observations import densities
from jaxneedle.observations.params import ObsParams
from jaxneedle.types import Scene


def point_log_likelihood(
    predicted_px: Array,
    observed_px: Array,
    valid: Array,
    scene: Scene,
    params: ObsParams,
    robust: bool = False,
) -> Array:
    """Sum over cameras of log N(observed; predicted, sigma_c^2 I) for valid points.

    Args:
      predicted_px, observed_px: (C, 2).  valid: (C,) bool.
      robust: mix in a uniform outlier density over the image.
    """
    # Per camera and summed in Python: elementwise under vmap (see em.py).
    total = jnp.zeros((), predicted_px.dtype)
    log_area = jnp.log(scene.image_size[:, 0] * scene.image_size[:, 1])
    for c in range(predicted_px.shape[0]):
        # densities.gaussian_2d written out (a reduce over the 2 coordinates would end up
        # in a separate, slower kernel).
        dx = observed_px[c, 0] - predicted_px[c, 0]
        dy = observed_px[c, 1] - predicted_px[c, 1]
        sigma = params.sigma_px[c]
        ll = -0.5 * (dx * dx + dy * dy) / sigma**2 - densities.LOG_2PI - 2 * jnp.log(sigma)
        if robust:
            ll = densities.with_outliers(ll, params.outlier_prob, -log_area[c])
        total = total + jnp.where(valid[c], ll, 0.0)
    return total
