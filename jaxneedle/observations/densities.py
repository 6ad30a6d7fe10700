"""Log-densities shared by the observation terms (Gaussian, with an optional outlier mix)."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

LOG_2PI = 1.8378770664093453


def gaussian_2d(residual_px: Array, sigma_px: Array) -> Array:
    """log N(residual; 0, sigma^2 I_2) for (..., 2) residuals."""
    return -0.5 * jnp.sum(residual_px**2, axis=-1) / sigma_px**2 - LOG_2PI - 2 * jnp.log(sigma_px)


def gaussian_1d(distance_px: Array, sigma_px: Array) -> Array:
    """log N(distance; 0, sigma^2) for a distance normal to the needle curve."""
    return -0.5 * distance_px**2 / sigma_px**2 - 0.5 * LOG_2PI - jnp.log(sigma_px)


def with_outliers(log_inlier: Array, outlier_prob: Array, log_outlier_density: Array) -> Array:
    """log((1 - eps) p_inlier + eps p_outlier): one wrong detection cannot kill a particle."""
    return jnp.logaddexp(
        jnp.log1p(-outlier_prob) + log_inlier, jnp.log(outlier_prob) + log_outlier_density
    )
