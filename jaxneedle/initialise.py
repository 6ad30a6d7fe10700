"""sampleInitial: the prior over the first pose.

Either a Gaussian around a given ``init_pose``, or — like the paper's automatic start —
from the detections of the first frame, sharpened by a short window of frames: every
camera's fitted ellipse gives two circle poses (``geometry.circle_pose``); each
candidate is refined by Levenberg-Marquardt on the window's reprojection residuals
(tail, tip, and the body points' distances to the projected arc, in all cameras; the
actions chain the window's poses), and the prior is a mixture of Laplace approximations
(Gaussian with the inverse Gauss-Newton Hessian of the first frame, inflated) around
the refined candidates, weighted by their window costs.  Every candidate is seeded; the
ones the window explains worse keep at least ``min_weight`` of the best one's weight so
that later frames can still decide.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array, lax

from jaxneedle.filter import Prior
from jaxneedle.geometry import camera, circle_pose, so3
from jaxneedle.observations import em, em_arc
from jaxneedle.observations.view import needle_view
from jaxneedle.types import Frame, Scene

#: The body-point residuals ``frame_residuals`` knows.
BODY_RESIDUALS = ("sampson", "arc")

#: Upper bound on the prior std of a refined candidate: position (m), rotation (rad).
MAX_PRIOR_STD = (0.02, 0.5)


def frame_residuals(
    position: Array,
    rotation: Array,
    frame: Frame,
    scene: Scene,
    sigma_px: Array,
    body: str = "sampson",
) -> Array:
    """Whitened reprojection residuals of one pose for one frame (zeros where invalid).

    Tail and tip pixel residuals and the body points' distances, each divided by the
    camera's ``sigma_px``: Sampson distances to the ellipse (``body="sampson"``, the
    residual vector of ``2pt+em``) or distances to the projected arc (``body="arc"``, of
    ``2pt+em-arc``).
    """
    if body not in BODY_RESIDUALS:
        raise ValueError(f"body: expected one of {BODY_RESIDUALS}, got {body!r}")
    view = needle_view(position, rotation, scene)
    s = sigma_px[:, None]
    r_tail = jnp.where(frame.tail_valid[:, None], (frame.tail_px - view.tail_px) / s, 0.0)
    r_tip = jnp.where(frame.tip_valid[:, None], (frame.tip_px - view.tip_px) / s, 0.0)
    if body == "arc":
        d = em_arc.arc_distances(view, frame.body_px, scene)
    else:
        body_n = jax.vmap(camera.normalized_from_pixel)(frame.body_px, scene.intrinsics)
        d = em.sampson_distances(view, body_n, scene)
    r_body = jnp.where(frame.body_valid, d / s, 0.0)
    return jnp.concatenate([r_tail.ravel(), r_tip.ravel(), r_body.ravel()])


def window_residuals(
    position: Array,
    rotation: Array,
    frames: Frame,
    scene: Scene,
    sigma_px: Array,
    body: str = "sampson",
) -> Array:
    """``frame_residuals`` over a window of K frames (leading axis K) whose first frame
    has the given pose; later poses follow the frames' actions (no process noise)."""
    # One scan over all K frames (the residuals written once: they are most of the
    # compiled code); frame k's pose moves on by frame k+1's action.
    next_action = jnp.concatenate([frames.action[1:], jnp.zeros_like(frames.action[:1])])

    def one_frame(carry, frame_and_next):
        frame, action = frame_and_next
        b, rot = carry
        r = frame_residuals(b, rot, frame, scene, sigma_px, body)
        return (b + action[:3], so3.exp(action[3:]) @ rot), r

    _, rs = lax.scan(one_frame, (position, rotation), (frames, next_action))
    # In the pose's dtype (a float64 scene must not promote a float32 refinement).
    return rs.ravel().astype(position.dtype)


def refine_pose(
    pose: Array,
    frames: Frame,
    scene: Scene,
    sigma_px: Array,
    iterations: int = 15,
    body: str = "sampson",
) -> tuple[Array, Array, Array]:
    """Levenberg-Marquardt on ``window_residuals`` from a starting pose.

    ``frames`` has a leading window axis K (K = 1: one frame).  The update is a left
    perturbation: ``b += d_b``, ``R = exp(d_r) R``.

    Returns:
      (pose (6,), cost () = sum of squared whitened residuals, jacobian (R, 6) of the
      residuals at the linearisation point the last step was computed from)
    """

    def resid(delta, b, rot):
        return window_residuals(
            b + delta[:3], so3.exp(delta[3:]) @ rot, frames, scene, sigma_px, body
        )

    def resid_and_jac(b, rot):
        jac, r = jax.jacfwd(lambda d: (resid(d, b, rot),) * 2, has_aux=True)(zero)
        return r, jac

    zero = jnp.zeros(6, pose.dtype)
    k, c, m = frames.body_valid.shape
    n_res = k * c * (4 + m)  # tail (2) + tip (2) + body (m) residuals per camera and frame

    # Each round linearises at the candidate (the residuals come with the Jacobian, so
    # the residual code is compiled once) and keeps it if it lowers the cost.  Round 0
    # is the start itself; the first step from it is always taken (cost +inf), as in a
    # Gauss-Newton start.  Round i >= 1 is LM iteration i - 1.
    def lm_round(i, carry):
        b, rot, r_acc, jac_acc, lam, cost, b_c, rot_c, _ = carry
        r, jac = resid_and_jac(b_c, rot_c)
        c2 = jnp.sum(r**2)
        start = i == 0
        better = start | (c2 < cost)
        jac_used = jac_acc  # the linearisation the last step came from
        b, rot = jnp.where(better, b_c, b), jnp.where(better, rot_c, rot)
        r_acc, jac_acc = jnp.where(better, r, r_acc), jnp.where(better, jac, jac_acc)
        lam = jnp.where(start, lam, jnp.where(better, lam * 0.3, lam * 5.0))
        cost = jnp.where(start, jnp.inf, jnp.where(better, c2, cost))
        h = jac_acc.T @ jac_acc
        g = jac_acc.T @ r_acc
        damp = lam * (jnp.diag(h) + 1e-12) + 1e-12
        delta = -jnp.linalg.solve(h + jnp.diag(damp), g)
        delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, zero)
        b_c, rot_c = b + delta[:3], so3.exp(delta[3:]) @ rot
        return b, rot, r_acc, jac_acc, lam, cost, b_c, rot_c, jac_used

    b0, rot0 = pose[:3], so3.exp(pose[3:])
    r_init = jnp.zeros(n_res, pose.dtype)
    jac_init = jnp.zeros((n_res, 6), pose.dtype)
    lam0, inf = jnp.asarray(1e-3, pose.dtype), jnp.asarray(jnp.inf, pose.dtype)
    init = (b0, rot0, r_init, jac_init, lam0, inf, b0, rot0, jac_init)
    b, rot, _, _, _, cost, _, _, jac = lax.fori_loop(0, iterations + 1, lm_round, init)
    pose_out = jnp.concatenate([b, so3.log(rot)])
    return pose_out, cost, jac


def prior_from_frames(
    frames: Frame,
    scene: Scene,
    sigma_px: Array,
    *,
    inflation: float = 2.0,
    min_weight: float = 0.05,
    iterations: int = 15,
) -> tuple[Prior, Array]:
    """Prior at the first frame of a window of K frames (leading axis K; jittable).

    Candidates come from the first frame's ellipses; each is refined by LM on the whole
    window (the actions chain the poses), which averages the pixel noise of K frames and
    separates the two circle solutions.  The body points enter through their distance to
    the projected ARC: with the Sampson (whole-ellipse) distance a 1/2-circle needle
    turned 180 deg about its tail-tip diameter fits exactly as well (same tail, tip and
    ellipse), so the window could not tell the two apart.  The mixture weights use the
    window costs.  The
    covariance is the inflated Laplace covariance of the FIRST frame alone, so the
    filter, which processes the window's frames again, does not count their information
    twice (the window only sharpens the mean and the mode choice).

    Args:
      inflation: factor on the Laplace standard deviations (the Gauss-Newton covariance
        ignores the ellipse fit's bias on short arcs).
      min_weight: floor of a candidate's mixture weight relative to the best one.

    Returns:
      (prior with 2C components, ok () bool: at least one candidate exists)
    """
    frame = jax.tree_util.tree_map(lambda a: a[0], frames)
    # The ellipse-specific fit: the direct fit (constant fixed to 1) returns a hyperbola on
    # a third of short noisy arcs; the LM refinement removes the ellipse-specific fit's
    # shrinkage bias.
    poses, _, ok = circle_pose.pose_candidates_from_frame(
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
        fit="fitzgibbon",
    )
    refined, cost, jac = jax.vmap(
        lambda p: refine_pose(p, frames, scene, sigma_px, iterations, body="arc")
    )(poses)
    n0 = frame.tail_px.size + frame.tip_px.size + frame.body_valid.size  # frame 0's rows
    hess = jnp.einsum("kri,krj->kij", jac[:, :n0], jac[:, :n0])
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


def prior_from_frame(frame: Frame, scene: Scene, sigma_px: Array, **kwargs) -> tuple[Prior, Array]:
    """``prior_from_frames`` with a window of one frame."""
    frames = jax.tree_util.tree_map(lambda a: a[None], frame)
    return prior_from_frames(frames, scene, sigma_px, **kwargs)
