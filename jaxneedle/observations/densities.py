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


#: ``with_outliers`` switches to its log-sum-exp form where the outlier density exceeds
#: the inlier one by more than e^this (``expm1`` stays finite in float32 below 88).
_MIX_SWITCH = 80.0


def with_outliers(log_inlier: Array, outlier_prob: Array, log_outlier_density: Array) -> Array:
    """log((1 - eps) p_inlier + eps p_outlier): one wrong detection cannot kill a particle.

    Written as ``log p_in + log1p(eps expm1(log p_out - log p_in))``, so that eps = 0 (a
    valid value) has the value ``log p_in`` and the finite derivative ``p_out / p_in -
    1`` (``log(eps)`` there gave 0 * inf = NaN); where p_out / p_in > e^80, as the
    log-sum-exp of the two terms (eps > 0; at eps = 0 the value is still ``log p_in``)."""
    a, p, b = log_inlier, outlier_prob, log_outlier_density
    d = b - a
    near = a + jnp.log1p(p * jnp.expm1(jnp.minimum(d, _MIX_SWITCH)))
    p_safe = jnp.where(p > 0.0, p, 1.0)
    far = jnp.where(p > 0.0, jnp.logaddexp(jnp.log1p(-p) + a, jnp.log(p_safe) + b), a)
    return jnp.where(d > _MIX_SWITCH, far, near)
