"""sampleInitial: the prior over the first pose.

Either a Gaussian around a given ``init_pose``, or — like the paper's automatic start —
from one frame's detections: every camera's fitted ellipse gives two circle poses
(``geometry.circle_pose``); each candidate is refined by Levenberg-Marquardt on that
frame's reprojection residuals (tail, tip, Sampson distances of the body points, in all
cameras), and the prior is a mixture of Laplace approximations (Gaussian with the
inverse Gauss-Newton Hessian, inflated) around the refined candidates.  Both circle
candidates are seeded; the one consistent across cameras gets the larger weight, the
other keeps at least ``min_weight`` so motion and later frames can still decide.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array, lax

from jaxneedle.filter import Prior
from jaxneedle.geometry import camera, circle_pose, so3
from jaxneedle.observations import em
from jaxneedle.observations.view import needle_view
from jaxneedle.types import Frame, Scene

#: Upper bound on the prior std of a refined candidate: position (m), rotation (rad).
MAX_PRIOR_STD = (0.02, 0.5)


def frame_residuals(
    position: Array, rotation: Array, frame: Frame, scene: Scene, sigma_px: Array
) -> Array:
    """Whitened reprojection residuals of one pose for one frame (zeros where invalid).

    Tail and tip pixel residuals and Sampson distances of the body points, each divided
    by the camera's ``sigma_px``: the residual vector of ``2pt+em``.
    """
    view = needle_view(position, rotation, scene)
    s = sigma_px[:, None]
    r_tail = jnp.where(frame.tail_valid[:, None], (frame.tail_px - view.tail_px) / s, 0.0)
    r_tip = jnp.where(frame.tip_valid[:, None], (frame.tip_px - view.tip_px) / s, 0.0)
    body_n = jax.vmap(camera.normalized_from_pixel)(frame.body_px, scene.intrinsics)
    d = em.sampson_distances(view, body_n, scene)
    r_body = jnp.where(frame.body_valid, d / s, 0.0)
    return jnp.concatenate([r_tail.ravel(), r_tip.ravel(), r_body.ravel()])


def refine_pose(
    pose: Array, frame: Frame, scene: Scene, sigma_px: Array, iterations: int = 15
) -> tuple[Array, Array, Array]:
    """Levenberg-Marquardt on ``frame_residuals`` from a starting pose.

    The update is a left perturbation: ``b += d_b``, ``R = exp(d_r) R``.

    Returns:
      (pose (6,), cost () = sum of squared whitened residuals, hessian (6, 6) = J^T J)
    """

    def resid(delta, b, rot):
        return frame_residuals(b + delta[:3], so3.exp(delta[3:]) @ rot, frame, scene, sigma_px)

    zero = jnp.zeros(6, pose.dtype)
    b0, r0 = pose[:3], so3.exp(pose[3:])
    c0 = jnp.sum(resid(zero, b0, r0) ** 2)

    def body(_, carry):
        b, rot, lam, cost = carry
        jac = jax.jacfwd(resid)(zero, b, rot)
        r = resid(zero, b, rot)
        h = jac.T @ jac
        g = jac.T @ r
        damp = lam * (jnp.diag(h) + 1e-12) + 1e-12
        delta = -jnp.linalg.solve(h + jnp.diag(damp), g)
        delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, zero)
        b2, rot2 = b + delta[:3], so3.exp(delta[3:]) @ rot
        c2 = jnp.sum(resid(zero, b2, rot2) ** 2)
        better = c2 < cost
        return (
            jnp.where(better, b2, b),
            jnp.where(better, rot2, rot),
            jnp.where(better, lam * 0.3, lam * 5.0),
            jnp.where(better, c2, cost),
        )

    b, rot, _, cost = lax.fori_loop(
        0, iterations, body, (b0, r0, jnp.asarray(1e-3, pose.dtype), c0)
    )
    jac = jax.jacfwd(resid)(zero, b, rot)
    pose_out = jnp.concatenate([b, so3.log(rot)])
    return pose_out, cost, jac.T @ jac


def prior_from_frame(
    frame: Frame,
    scene: Scene,
    sigma_px: Array,
    *,
    inflation: float = 2.0,
    min_weight: float = 0.1,
    iterations: int = 15,
) -> tuple[Prior, Array]:
    """Prior from one frame's detections (jittable).

    Args:
      inflation: factor on the Laplace standard deviations (the Gauss-Newton covariance
        ignores the ellipse fit's bias on short arcs).
      min_weight: floor of a candidate's mixture weight relative to the best one.

    Returns:
      (prior with 4C components, ok () bool: at least one candidate exists)
    """
    # Candidates from both fits: the direct fit often returns a hyperbola on short noisy
    # arcs; the ellipse-specific fit always returns an ellipse but shrinks short arcs.
    cands = [
        circle_pose.pose_candidates_from_frame(
            scene.intrinsics,
            scene.extrinsics,
            scene.radius_m,
            scene.arc_rad,
            frame.tail_px,
            frame.tail_valid,
            frame.tip_px,
            frame.tip_valid,
            frame.body_px,
            frame.body_valid,
            fit=fit,
        )
        for fit in ("direct", "fitzgibbon")
    ]
    poses = jnp.concatenate([c[0] for c in cands])
    ok = jnp.concatenate([c[2] for c in cands])
    refined, cost, hess = jax.vmap(lambda p: refine_pose(p, frame, scene, sigma_px, iterations))(
        poses
    )
    max_std = jnp.asarray([MAX_PRIOR_STD[0]] * 3 + [MAX_PRIOR_STD[1]] * 3, poses.dtype)
    prior_info = jnp.diag(1.0 / max_std**2)

    def chol_of(h):
        cov = jnp.linalg.inv(h + prior_info) * inflation**2
        cov = 0.5 * (cov + cov.T) + jnp.diag(jnp.full(6, 1e-14, h.dtype))
        return jnp.linalg.cholesky(cov)

    chol = jax.vmap(chol_of)(hess)
    ok = ok & jnp.isfinite(cost) & jnp.all(jnp.isfinite(chol), axis=(1, 2))
    cost = jnp.where(ok, cost, jnp.inf)
    best = jnp.min(cost)
    rel = jnp.exp(-0.5 * (cost - jnp.where(jnp.isfinite(best), best, 0.0)))
    weights = jnp.where(ok, jnp.maximum(rel, min_weight), 0.0)
    any_ok = jnp.any(ok)
    weights = jnp.where(any_ok, weights, jnp.ones_like(weights))
    chol = jnp.where(ok[:, None, None], chol, jnp.diag(max_std)[None])
    refined = jnp.where(ok[:, None], refined, 0.0)
    return Prior(means=refined, chol=chol, weights=weights), any_ok
