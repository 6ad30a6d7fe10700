"""Ellipse-parameter observation (paper Sec. II-C-3): the ellipse fitted to the frame's
detections, (centre, semi-axes, angle), against the particle's projected ellipse.

The fit is done once per frame (``prepare_ep``); cameras whose fit is not an ellipse,
or whose covariance below cannot be factored, contribute nothing (``ok`` and the fit
status in the features).  A particle whose projection is not an
ellipse (edge-on) gets ``NOT_ELLIPSE_LOG_LIKELIHOOD``.

The residual's covariance is derived from the pixel noise, per frame and camera:
``S = sigma^2 J J^T + diag(ep_std^2)`` with ``J`` the Jacobian of the fitted parameters
with respect to the detected pixels (``jax.jacfwd`` through the fit).  Five points on a
short arc pin the ellipse down poorly, and how poorly depends on where they lie: at
sigma = 1 px on the paper scene the fitted centre and major axis are off by 3-4 px in
the median and by 35-40 px at the 90th percentile.  A fixed ``ep_std`` of a few pixels
makes the filter trust a wild fit and jump to whichever circle pose it favours; with
``S`` the same fit counts for what it is worth.  ``ep_std`` is the floor (model error
beyond pixel noise).

The residual's density is a Student t with ``ep_dof`` degrees of freedom and scale
matrix ``ep_cov_scale * S`` (``ep_dof = inf``: the Gaussian ``N(0, ep_cov_scale * S)``).
``S`` is linearised at the noisy points, and the fitted parameters' errors are
heavy-tailed: at the true pose of the paper scene (sigma 0.5-1.5 px, 1916 weighed
camera-frames) 4-11 % of the squared whitened residuals lie beyond the chi-square(5)
99 % point, and a maximum-likelihood fit of a t to them gives 1.7-2.3 degrees of
freedom.  Under the Gaussian one such fit drags the cloud, and the filter's covariance
was overconfident (NEES up to 40 and 16 for ``1pt+ep`` / ``2pt+ep`` in Table I, ideal 6).
The defaults (``default_obs_params``: 3 degrees of freedom, scale 8) were chosen on the
filter's NEES and errors on seeds that Table I does not use (README, Accuracy).  The
scale is above 1 although the squared residuals' median is below the chi-square's: the
fitted ellipse of short arcs is also biased the same way from frame to frame, and a
filter that trusts each fit at ``S`` averages that bias into a confident wrong pose.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.scipy.special import gammaln

from jaxneedle.geometry import conic, ellipse_fit, fastmath
from jaxneedle.observations.densities import LOG_2PI
from jaxneedle.observations.params import ObsParams
from jaxneedle.observations.view import NeedleView, conic_entries
from jaxneedle.types import Frame, Scene

NOT_ELLIPSE_LOG_LIKELIHOOD = -50.0


class EllipseFeatures(NamedTuple):
    params: Array  # (C, 5) fitted centre x, y, major, minor (px), angle (rad)
    whitening: Array  # (C, 5, 5) W with W^T W = S^-1 (S: the residual covariance)
    log_norm: Array  # (C,) log of the density's peak (``student_t_log_norm`` - 0.5 log det S)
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


def _fit_vector(pts: Array, valid: Array) -> tuple[Array, Array]:
    fit = ellipse_fit.fit_ellipse_direct(pts, valid)
    return _as_vector(fit.ellipse), fit.status


def fit_covariance(pts: Array, valid: Array, sigma_px: Array, floor_std: Array) -> Array:
    """(5, 5) covariance of the fitted parameters: ``sigma^2 J J^T + diag(floor^2)``.

    ``J`` (5, 2K) is the Jacobian of the fit with respect to the pixels; invalid points
    do not enter the fit, so their columns are zero.  Where the fit is not an ellipse
    the result is finite but meaningless (the term is switched off there).
    """
    jac = jax.jacfwd(lambda q: _fit_vector(q, valid)[0])(pts)  # (5, K, 2)
    jac = jnp.where(jnp.isfinite(jac), jac, 0.0).reshape(5, -1)
    return sigma_px**2 * jac @ jac.T + jnp.diag(floor_std**2)


def prepare_ep(frame: Frame, params: ObsParams) -> EllipseFeatures:
    pts, valid = frame_points(frame)

    def one_camera(p, v, sigma):
        vec, status = _fit_vector(p, v)
        cov = fit_covariance(p, v, sigma, params.ep_std)
        chol = jnp.linalg.cholesky(0.5 * (cov + cov.T))
        # A fit whose covariance has no float Cholesky factor (a wild fit on a short
        # arc: semi-axes of 1e3 px, their std 4e5 px, condition number 8e12) carries no
        # information and cannot be weighed: the camera is switched off, as for a fit
        # that is not an ellipse (before, its NaN reached every particle).
        ok = (status == 0) & jnp.all(jnp.isfinite(chol)) & jnp.all(jnp.isfinite(vec))
        chol = jnp.where(ok, chol, jnp.diag(params.ep_std))
        whitening = jax.scipy.linalg.solve_triangular(chol, jnp.eye(5, dtype=cov.dtype), lower=True)
        log_norm = t_log_norm - jnp.sum(jnp.log(jnp.diagonal(chol)))
        return vec, whitening, log_norm, ok, status

    t_log_norm = student_t_log_norm(params.ep_dof, params.ep_cov_scale)  # the cameras share it
    vec, whitening, log_norm, ok, status = jax.vmap(one_camera)(pts, valid, params.sigma_px)
    return EllipseFeatures(params=vec, whitening=whitening, log_norm=log_norm, ok=ok, status=status)


#: Below this ``dof / 2`` the t's normaliser uses ``lgamma``; above it, its series.
_SERIES_HALF_DOF = 1e3


def student_t_log_norm(dof: Array, cov_scale: Array) -> Array:
    """``log`` of the normaliser of a 5-dimensional Student t with ``dof`` degrees of
    freedom and scale matrix ``cov_scale * S``, without the ``-0.5 log det S`` term:
    ``lgamma((dof + 5) / 2) - lgamma(dof / 2) - 2.5 log(dof pi cov_scale)``.

    Written as ``g(dof) - 2.5 log(2 pi cov_scale)`` with ``g = lgamma(a + 5/2) -
    lgamma(a) - 5/2 log a`` (``a = dof / 2``), which tends to 0: ``dof = inf`` gives the
    Gaussian's ``-2.5 log(2 pi cov_scale)``, and large ``dof`` take ``g``'s series (the
    two ``lgamma`` s would cancel to float32 round-off)."""
    a = 0.5 * dof
    small = a < _SERIES_HALF_DOF
    a_small = jnp.where(small, a, 1.0)
    a_large = jnp.where(small, _SERIES_HALF_DOF, a)
    direct = gammaln(a_small + 2.5) - gammaln(a_small) - 2.5 * jnp.log(a_small)
    series = 1.875 / a_large - 1.25 / a_large**2  # b(b-1)/(2a) - b(b-1)(2b-1)/(12a^2), b=5/2
    g = jnp.where(small, direct, series)
    return g - 2.5 * (LOG_2PI + jnp.log(cov_scale))


def student_t_penalty(quad: Array, dof: Array, cov_scale: Array) -> Array:
    """``-log`` of the t density's shape at a squared whitened residual ``quad`` (``S``
    whitened): ``(dof + 5) / 2 * log(1 + quad / (dof cov_scale))``; for ``dof = inf``,
    ``quad / (2 cov_scale)``."""
    finite = jnp.isfinite(dof)
    nu = jnp.where(finite, dof, 1.0)
    t = 0.5 * (nu + 5.0) * fastmath.log1p(quad / (nu * cov_scale))
    return jnp.where(finite, t, 0.5 * quad / cov_scale)


def wrap_half_pi(angle_rad: Array) -> Array:
    """Wrap an axis-angle difference into [-pi/2, pi/2) (an ellipse's axis has period pi)."""
    shifted = angle_rad + 0.5 * jnp.pi  # mod(shifted, pi) via floor (no fmod call)
    return shifted - jnp.pi * jnp.floor(shifted / jnp.pi) - 0.5 * jnp.pi


def ep_log_likelihood(
    view: NeedleView, feats: EllipseFeatures, scene: Scene, params: ObsParams
) -> Array:
    """Sum over cameras of ``log t(fitted - particle's ellipse; ep_dof, ep_cov_scale S)``.

    Scalar by scalar with a Python loop over the cameras (the pixel conic, its ellipse
    and the whitened residual written out): elementwise under ``vmap``, where the
    (3, 3) and (5, 5) products and their small reductions were several times slower on
    the CPU."""
    total = jnp.zeros((), feats.log_norm.dtype)
    for c in range(feats.params.shape[0]):
        pix = conic.pixel_conic_entries(conic_entries(view, c), scene.intrinsics[c])
        predicted, is_ell = conic.ellipse_from_entries(pix)
        res = [feats.params[c, i] - predicted[i] for i in range(5)]
        res[4] = wrap_half_pi(res[4])
        w = feats.whitening[c]
        quad = sum(sum(w[i, j] * res[j] for j in range(5)) ** 2 for i in range(5))
        shape = student_t_penalty(quad, params.ep_dof, params.ep_cov_scale)
        ll = jnp.where(is_ell, feats.log_norm[c] - shape, NOT_ELLIPSE_LOG_LIKELIHOOD)
        total = total + jnp.where(feats.ok[c], ll, 0.0)
    return total
