"""Ellipse-parameter observation (paper Sec. II-C-3): the ellipse fitted to the frame's
detections, (centre, semi-axes, angle), against the particle's projected ellipse.

The fit is done once per frame (``prepare_ep``); cameras whose fit is not an ellipse
contribute nothing (status in the features).  A particle whose projection is not an
ellipse (edge-on) gets ``NOT_ELLIPSE_LOG_LIKELIHOOD``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxneedle.geometry import conic, ellipse_fit
from jaxneedle.observations.densities import LOG_2PI
from jaxneedle.observations.params import ObsParams
from jaxneedle.observations.view import NeedleView
from jaxneedle.types import Frame, Scene

NOT_ELLIPSE_LOG_LIKELIHOOD = -50.0


class EllipseFeatures(NamedTuple):
    params: Array  # (C, 5) fitted centre x, y, major, minor (px), angle (rad)
    ok: Array  # (C,) bool: the fit is an ellipse
    status: Array  # (C,) int32 fit status (see ellipse_fit.EllipseFit)


def frame_points(frame: Frame) -> tuple[Array, Array]:
    """All detections of a frame per camera: (C, 2 + M, 2) pixels and (C, 2 + M) masks."""
    pts = jnp.concatenate([frame.tail_px[:, None], frame.tip_px[:, None], frame.body_px], axis=1)
    valid = jnp.concatenate(
        [frame.tail_valid[:, None], frame.tip_valid[:, None], frame.body_valid], axis=1
    )
    return pts, valid


def _as_vector(e: conic.Ellipse) -> Array:
    return jnp.concatenate([e.center_px, e.semi_axes_px, e.angle_rad[None]])


def prepare_ep(frame: Frame) -> EllipseFeatures:
    pts, valid = frame_points(frame)
    fit = jax.vmap(ellipse_fit.fit_ellipse_direct)(pts, valid)
    vec = jax.vmap(_as_vector)(fit.ellipse)
    return EllipseFeatures(params=vec, ok=fit.status == 0, status=fit.status)


def wrap_half_pi(angle_rad: Array) -> Array:
    """Wrap an axis-angle difference into [-pi/2, pi/2) (an ellipse's axis has period pi)."""
    return jnp.mod(angle_rad + 0.5 * jnp.pi, jnp.pi) - 0.5 * jnp.pi


def ep_log_likelihood(
    view: NeedleView, feats: EllipseFeatures, scene: Scene, params: ObsParams
) -> Array:
    def one_camera(con_n, k, obs, ok):
        ell, is_ell = conic.conic_to_ellipse(conic.pixel_conic(con_n, k))
        res = obs - _as_vector(ell)
        res = res.at[4].set(wrap_half_pi(res[4]))
        ll = -0.5 * jnp.sum((res / params.ep_std) ** 2) - jnp.sum(
            jnp.log(params.ep_std) + 0.5 * LOG_2PI
        )
        ll = jnp.where(is_ell, ll, NOT_ELLIPSE_LOG_LIKELIHOOD)
        return jnp.where(ok, ll, 0.0)

    return jnp.sum(
        jax.vmap(one_camera)(view.conic_normalized, scene.intrinsics, feats.params, feats.ok)
    )
