"""Log-densities shared by the observation terms (Gaussian, with an optional outlier mix)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

LOG_2PI = 1.8378770664093453


def gaussian_2d(residual_px: Array, sigma_px: Array) -> Array:
    """log N(residual; 0, sigma^2 I_2) for (..., 2) residuals."""
    return -0.5 * jnp.sum(residual_px**2, axis=-1) / sigma_px**2 - LOG_2PI - 2 * jnp.log(sigma_px)


def gaussian_1d(distance_px: Array, sigma_px: Array) -> Array:
    """log N(distance; 0, sigma^2) for a distance normal to the needle curve."""
    return -0.5 * distance_px**2 / sigma_px**2 - 0.5 * LOG_2PI - jnp.log(sigma_px)


#: Largest exponent taken in ``with_outliers``'s derivative (``exp`` stays finite in
#: float32 below 88): its outlier-probability derivative at eps = 0 is p_out / p_in - 1.
_MAX_EXP = 80.0


@jax.custom_jvp
def with_outliers(log_inlier: Array, outlier_prob: Array, log_outlier_density: Array) -> Array:
    """log((1 - eps) p_inlier + eps p_outlier): one wrong detection cannot kill a particle.

    eps = 0 is a valid value: there the value is ``log p_in`` and the derivative in eps
    ``p_out / p_in - 1`` (a custom JVP: through ``log(eps)`` it was 0 * inf = NaN; the
    rule costs nothing when nothing is differentiated).  The exponent of that derivative
    is capped at 80 (a point e^80 likelier an outlier than an inlier)."""
    a, p, b = log_inlier, outlier_prob, log_outlier_density
    p_safe = jnp.where(p > 0.0, p, 1.0)
    mix = jnp.logaddexp(jnp.log1p(-p) + a, jnp.log(p_safe) + b)
    return jnp.where(p > 0.0, mix, a + jnp.zeros_like(b))


@with_outliers.defjvp
def _with_outliers_jvp(primals, tangents):
    a, p, b = primals
    da, dp, db = tangents
    v = with_outliers(a, p, b)
    alive = v > -jnp.inf  # both densities 0: no derivative
    v_safe = jnp.where(alive, v, 0.0)
    e_in = jnp.where(alive, jnp.exp(jnp.minimum(a - v_safe, _MAX_EXP)), 0.0)
    e_out = jnp.where(alive, jnp.exp(jnp.minimum(b - v_safe, _MAX_EXP)), 0.0)
    # d v = (1 - eps) p_in / p da + eps p_out / p db + (p_out - p_in) / p d eps
    return v, (1.0 - p) * e_in * da + p * e_out * db + (e_out - e_in) * dp
