"""Observation-model parameters (a pytree: differentiable, learnable)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array


class ObsParams(NamedTuple):
    sigma_px: Array  # (C,) pixel noise std per camera
    # (5,) ellipse-parameter std floor beyond pixel noise: x, y, major, minor (px), angle (rad)
    ep_std: Array
    pose_std: Array  # (6,) reconstructed-pose std: position (m), rotation (rad)
    outlier_prob: Array  # () weight of the uniform outlier component (`robust`)
    nccs_gain: Array  # () log-weight per unit of normalised cross-correlation
    nccs_width_px: Array  # () std of the rendered needle's Gaussian profile (px)
    # () Student-t degrees of freedom of the ellipse-parameter residual (inf: Gaussian)
    ep_dof: Array
    # () factor on the ellipse-parameter residual's covariance S (the t's scale is c S)
    ep_cov_scale: Array


def default_obs_params(
    num_cameras: int,
    pixel_sigma: float | Array = 1.0,
    *,
    ep_std=(2.0, 2.0, 2.0, 2.0, 0.2),
    pose_std=(5e-3, 5e-3, 5e-3, 0.1, 0.1, 0.1),
    outlier_prob: float = 0.05,
    nccs_gain: float = 30.0,
    nccs_width_px: float = 1.5,
    ep_dof: float = 3.0,
    ep_cov_scale: float = 8.0,
    dtype=jnp.float32,
) -> ObsParams:
    """Sensible defaults; ``pixel_sigma`` is a scalar or one value per camera."""
    sigma = jnp.broadcast_to(jnp.asarray(pixel_sigma, dtype), (num_cameras,))
    return ObsParams(
        sigma_px=sigma,
        ep_std=jnp.asarray(ep_std, dtype),
        pose_std=jnp.asarray(pose_std, dtype),
        outlier_prob=jnp.asarray(outlier_prob, dtype),
        nccs_gain=jnp.asarray(nccs_gain, dtype),
        nccs_width_px=jnp.asarray(nccs_width_px, dtype),
        ep_dof=jnp.asarray(ep_dof, dtype),
        ep_cov_scale=jnp.asarray(ep_cov_scale, dtype),
    )
