"""Feature point similarity (the paper's `FPS` baseline, Kurose et al.).

Every detected point is registered to a PREDEFINED needle angle: the tail to 0, the tip
to ``arc`` and the k-th of a camera's m valid body points, counted from the tail, to
``(k + 1) / (m + 1) * arc``; each is then a Gaussian point observation.  A detector
reports body points in no particular order, so they are first put in order along the
needle by their image distance from the tail (``order_along_arc``; the chord from the
tail grows monotonically with the arc angle up to a half circle).

The registration is wrong wherever the detector puts a body point away from its evenly
spaced slot, which is the weakness the paper points out.  The model says how wrong: for
body points anywhere on the arc (independent, uniform), the j-th from the tail of m lies
at ``arc`` times a Beta(j, m + 1 - j) variable, whose mean is the slot and whose std is
``registration_std_rad``.  Propagated through the particle's projection, that spread
adds ``(std * |d pixel / d angle|)^2`` to the pixel variance of each body point
(isotropic: the registration error is treated as extra detector noise).  Without it the
body points would be trusted to ``sigma_px`` while their slots are off by a good part of
the arc (a std of 15-17 px in the paper scene): the filter then locked onto whichever
wrong pose matched the slots (3-6 of 10 trials in every Table I cell, 38-51 deg mean
orientation error; none with the spread).  Keeping the spread along the arc only
(``sigma^2 I + std^2 J J^T``) is no better: its linearisation fails for offsets that
large on a curved arc.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from jaxneedle.geometry import camera
from jaxneedle.observations import densities
from jaxneedle.observations.params import ObsParams
from jaxneedle.observations.view import NeedleView
from jaxneedle.types import Scene


def order_along_arc(
    body_px: Array, body_valid: Array, tail_px: Array, tail_valid: Array
) -> tuple[Array, Array]:
    """Body points (C, M, 2) and masks (C, M) sorted per camera by their image distance
    from the tail, valid points first; a camera without a tail keeps the detector's
    order."""
    d2 = jnp.sum((body_px - tail_px[:, None, :]) ** 2, axis=-1)
    order = jnp.argsort(jnp.where(body_valid, d2, jnp.inf), axis=1)
    order = jnp.where(tail_valid[:, None], order, jnp.arange(body_px.shape[1]))
    return (
        jnp.take_along_axis(body_px, order[:, :, None], axis=1),
        jnp.take_along_axis(body_valid, order, axis=1),
    )


def _rank_and_count(body_valid: Array, dtype) -> tuple[Array, Array]:
    """(C, M) 1-based rank of each valid point among its camera's valid points, and
    (C, 1) their count m, in ``dtype`` (invalid slots get a rank >= 1)."""
    rank = jnp.maximum(jnp.cumsum(body_valid, axis=1), 1).astype(dtype)
    count = jnp.sum(body_valid, axis=1, keepdims=True).astype(dtype)
    return rank, count


def _dtype(arc_rad) -> jnp.dtype:
    return jnp.result_type(jnp.asarray(arc_rad).dtype, jnp.float32)


def registered_angles(body_valid: Array, arc_rad: Array) -> Array:
    """(C, M) predefined needle angles: ``(k + 1) / (m + 1) * arc`` for the k-th of a
    camera's m valid body points (invalid slots get a finite, unused angle)."""
    rank, count = _rank_and_count(body_valid, _dtype(arc_rad))
    return rank / (count + 1.0) * arc_rad


def registration_std_rad(body_valid: Array, arc_rad: Array) -> Array:
    """(C, M) std (rad) of a body point's true needle angle about its registered slot,
    for m points independent and uniform on the arc: the j-th from the tail is ``arc``
    times a Beta(j, m + 1 - j) variable, std ``arc sqrt(j (m + 1 - j) / ((m + 1)^2
    (m + 2)))``."""
    j, m = _rank_and_count(body_valid, _dtype(arc_rad))
    var = j * jnp.maximum(m + 1.0 - j, 0.0) / ((m + 1.0) ** 2 * (m + 2.0))
    return arc_rad * jnp.sqrt(var)


def slot_pixel(
    rotation_cam: Array, center_cam: Array, intrinsics: Array, radius_m: Array, angle: Array
) -> tuple[list, list]:
    """Pixel ``[u, v]`` of the needle point at ``angle`` (a scalar) in one camera, and its
    derivative ``[du, dv]`` with respect to the angle (px / rad), on scalars (vmap it for
    several angles)."""
    rc, rs = radius_m * jnp.cos(angle), radius_m * jnp.sin(angle)
    rot = rotation_cam
    p = [rot[i, 0] * rc + rot[i, 1] * rs + center_cam[i] for i in range(3)]
    t = [rot[i, 1] * rc - rot[i, 0] * rs for i in range(3)]  # d p / d angle
    px, _ = camera.project_components(p, intrinsics)
    z = jnp.where(p[2] > camera.MIN_DEPTH_M, p[2], 1.0)
    x, y = p[0] / z, p[1] / z
    dx, dy = (t[0] - x * t[2]) / z, (t[1] - y * t[2]) / z
    k = intrinsics
    return px, [k[0, 0] * dx + k[0, 1] * dy, k[1, 1] * dy]


def fps_body_log_likelihood(
    view: NeedleView, body_px: Array, body_valid: Array, scene: Scene, params: ObsParams
) -> Array:
    """Gaussian point terms of body points ALREADY in arc order (``order_along_arc``),
    each with variance ``sigma^2 + (registration std * |d pixel / d angle|)^2``.

    Scalar by scalar (``slot_pixel``), with Python loops over cameras and slots:
    elementwise under ``vmap`` (see ``view.needle_view``; the array form's sums over the
    2 pixel coordinates were reductions several times slower on the CPU)."""
    angles = registered_angles(body_valid, scene.arc_rad)  # (C, M)
    spread = registration_std_rad(body_valid, scene.arc_rad)  # (C, M)
    total = jnp.zeros((), body_px.dtype)
    for c in range(body_px.shape[0]):
        sigma2 = params.sigma_px[c] ** 2
        for m in range(body_px.shape[1]):
            (u, v), (du, dv) = slot_pixel(
                view.rotation_cam[c],
                view.center_cam[c],
                scene.intrinsics[c],
                scene.radius_m,
                angles[c, m],
            )
            var = sigma2 + spread[c, m] ** 2 * (du * du + dv * dv)
            ru, rv = body_px[c, m, 0] - u, body_px[c, m, 1] - v
            ll = -0.5 * (ru * ru + rv * rv) / var - densities.LOG_2PI - jnp.log(var)
            total = total + jnp.where(body_valid[c, m], ll, 0.0)
    return total


def reference_body_std_px(
    tail_px: Array,
    tail_valid: Array,
    tip_px: Array,
    tip_valid: Array,
    body_valid: Array,
    sigma_px: Array,
    arc_rad: Array,
) -> Array:
    """(C, M) body-point std of a frame's zero-residual reference (the filter's
    track-loss test): the pixel noise plus the registration spread at the radius the
    tail-tip chord implies, ``|tip - tail| / (2 sin(arc / 2))`` px per rad.  Exact for a
    needle facing the camera, an approximation of the per-point scale otherwise (a
    factor of 2 in the spread moves a body point's peak by at most 2 log 2 = 1.4 nats).
    A camera without both ends uses the pixel noise alone, an upper bound of the
    density (its frames then look less consistent than they are)."""
    chord = jnp.sqrt(jnp.sum((tip_px - tail_px) ** 2, axis=-1))
    both = tail_valid & tip_valid
    radius_px = jnp.where(both, chord / (2.0 * jnp.sin(0.5 * arc_rad)), 0.0)
    spread_px = registration_std_rad(body_valid, arc_rad) * radius_px[:, None]
    return jnp.sqrt(sigma_px[:, None] ** 2 + spread_px**2)
