"""sampleInitial: the prior over the first pose.

Either a Gaussian around a given ``init_pose``, or — like the paper's automatic start —
from the detections of the first frames, sharpened by a short window of frames: every
camera's fitted ellipse gives two circle poses (``geometry.circle_pose``; a camera with
too few points for a fit, the two of the stereo tail-tip chord instead), in each of
the window's first ``START_FRAMES`` frames (moved back to the first frame by the
actions); each candidate is refined by Levenberg-Marquardt on the window's reprojection
residuals (tail, tip, and the body points' distances to the projected arc, in all
cameras; the actions chain the window's poses) under a Cauchy loss, so that one wrong
detection cannot drag the start away; the start frame whose candidates explain the
window best is kept.  The prior is a mixture of Laplace approximations (Gaussian with
the inverse Gauss-Newton Hessian of the first frame, inflated) around its refined
candidates, weighted by their window costs.  Every candidate is seeded; the ones the
window explains worse keep at least ``min_weight`` of the best one's weight so that
later frames can still decide.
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

#: Scale c (in units of the pixel sigma) of the Cauchy loss the automatic start minimises
#: over its window, ``c^2 log(1 + r^2 / c^2)`` per detected point.  One wrong detection
#: anywhere in the window (a body point at the other end of the image, a pixel at 1e9)
#: otherwise dominates the least-squares cost and drags every candidate, and with it
#: the whole track, away.  A point 2 sigma off costs 7 % less than in least squares;
#: one 100 sigma off costs as much as a 12 sigma one, and pulls on the pose like a
#: 0.25 sigma one (1e9 sigma: 31 sigma and 2.5e-8).
ROBUST_SCALE = 5.0

#: Frames of the window whose ellipses give candidate poses (``prior_from_frames``).
START_FRAMES = 3


def undo_actions(actions: Array, j: Array, dtype) -> tuple[Array, Array]:
    """(position shift, rotation) that undo the actions of frames ``1..j``: a pose
    ``(b_j, R_j)`` at frame ``j`` was ``(b_j - shift, rotation @ R_j)`` at frame 0
    (``actions``: (J, 6) rows of frames 0..J-1, row 0 unused; ``j`` < J may be traced)."""
    rot_back = jnp.eye(3, dtype=dtype)
    db = jnp.zeros(3, dtype)
    for i in range(1, actions.shape[0]):
        use = i <= j  # R_j = E_j ... E_1 R_0  =>  R_0 = E_1^T ... E_j^T R_j
        step = so3.exp(actions[i, 3:].astype(dtype))
        rot_back = jnp.where(use, rot_back @ step.T, rot_back)
        db = jnp.where(use, db + actions[i, :3].astype(dtype), db)
    return db, rot_back


def back_to_first_frame(poses: Array, actions: Array, j: Array) -> Array:
    """(n, 6) poses at frame ``j`` moved back to frame 0 by undoing the actions of frames
    ``1..j`` (``undo_actions``)."""
    db, rot_back = undo_actions(actions, j, poses.dtype)

    def move(p):
        return jnp.concatenate([p[:3] - db, so3.log(rot_back @ so3.exp(p[3:]))])

    return jax.vmap(move)(poses)


def cauchy_factor(squared: Array, scale: float) -> Array:
    """``sqrt(rho(s) / s)`` for the Cauchy loss ``rho(s) = c^2 log(1 + s / c^2)`` of a
    squared whitened residual ``s``: multiplied into a residual vector, it makes the
    vector's sum of squares ``rho(s)`` (1 at s = 0; smooth, with a finite gradient)."""
    x = squared / scale**2
    small = x < 1e-4
    x_safe = jnp.where(small, 1.0, x)
    # log1p(x) / x = 1 - x / 2 + x^2 / 3 - ...; its sqrt = 1 - x / 4 + 13 x^2 / 96 - ...
    series = 1.0 - 0.25 * x + (13.0 / 96.0) * x * x
    return jnp.where(small, series, jnp.sqrt(jnp.log1p(x_safe) / x_safe))


def frame_residuals(
    position: Array,
    rotation: Array,
    frame: Frame,
    scene: Scene,
    sigma_px: Array,
    body: str = "sampson",
    robust_scale: float | None = None,
) -> Array:
    """Whitened reprojection residuals of one pose for one frame (zeros where invalid).

    Tail and tip pixel residuals and the body points' distances, each divided by the
    camera's ``sigma_px``: Sampson distances to the ellipse (``body="sampson"``, the
    residual vector of ``2pt+em``) or distances to the projected arc (``body="arc"``, of
    ``2pt+em-arc``).  With ``robust_scale`` c, each point's residual is scaled by
    ``cauchy_factor`` of its squared norm: the sum of squares becomes the Cauchy loss.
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
    if robust_scale is not None:
        r_tail = r_tail * cauchy_factor(jnp.sum(r_tail**2, axis=-1), robust_scale)[:, None]
        r_tip = r_tip * cauchy_factor(jnp.sum(r_tip**2, axis=-1), robust_scale)[:, None]
        r_body = r_body * cauchy_factor(r_body**2, robust_scale)
    return jnp.concatenate([r_tail.ravel(), r_tip.ravel(), r_body.ravel()])


def window_residuals(
    position: Array,
    rotation: Array,
    frames: Frame,
    scene: Scene,
    sigma_px: Array,
    body: str = "sampson",
    robust_scale: float | None = None,
) -> Array:
    """``frame_residuals`` over a window of K frames (leading axis K) whose first frame
    has the given pose; later poses follow the frames' actions (no process noise)."""
    # One scan over all K frames (the residuals written once: they are most of the
    # compiled code); frame k's pose moves on by frame k+1's action.
    next_action = jnp.concatenate([frames.action[1:], jnp.zeros_like(frames.action[:1])])

    def one_frame(carry, frame_and_next):
        frame, action = frame_and_next
        b, rot = carry
        r = frame_residuals(b, rot, frame, scene, sigma_px, body, robust_scale)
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
    robust_scale: float | None = None,
) -> tuple[Array, Array, Array]:
    """Levenberg-Marquardt on ``window_residuals`` from a starting pose (least squares, or
    the Cauchy loss with ``robust_scale``).

    ``frames`` has a leading window axis K (K = 1: one frame).  The update is a left
    perturbation: ``b += d_b``, ``R = exp(d_r) R``.

    Returns:
      (pose (6,), cost () = sum of squared (robust) whitened residuals, jacobian (R, 6) of the
      residuals at the linearisation point the last step was computed from)
    """

    def resid(delta, b, rot):
        return window_residuals(
            b + delta[:3], so3.exp(delta[3:]) @ rot, frames, scene, sigma_px, body, robust_scale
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
    robust_scale: float | None = ROBUST_SCALE,
    start_frames: int = START_FRAMES,
) -> tuple[Prior, Array]:
    """Prior at the first frame of a window of K frames (leading axis K; jittable).

    Candidates come from the ellipses of each of the window's first ``start_frames``
    frames (moved back to the first frame by the actions); each is refined by LM on the
    whole window (the actions chain the poses), which averages the pixel noise of K frames and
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
      robust_scale: the refinement's Cauchy loss scale (``ROBUST_SCALE``; None: least
        squares).  Costs and Hessians are those of the robust residuals.
      start_frames: how many of the window's first frames give candidates (static); the
        frame whose best refined candidate has the lowest window cost is used.  With
        one, a wrong detection in the first frame makes every candidate wrong.

    Returns:
      (prior with 2C components, ok () bool: at least one candidate exists)
    """
    k_window = frames.action.shape[0]
    num_starts = max(1, min(int(start_frames), k_window))
    starts = jax.tree_util.tree_map(lambda a: a[:num_starts], frames)

    def candidates(fn, **kwargs):  # a circle_pose candidate function, per start frame
        rig = (scene.intrinsics, scene.extrinsics, scene.radius_m, scene.arc_rad)
        return jax.vmap(
            lambda f: fn(
                *rig,
                f.tail_px,
                f.tail_valid,
                f.tip_px,
                f.tip_valid,
                f.body_px,
                f.body_valid,
                **kwargs,
            )
        )(starts)

    # The ellipse-specific fit: the direct fit (constant fixed to 1) returns a hyperbola on
    # a third of short noisy arcs; the LM refinement removes the ellipse-specific fit's
    # shrinkage bias.
    poses, _, ok = candidates(circle_pose.pose_candidates_from_frame, fit="fitzgibbon")

    # A camera without an ellipse fit (fewer than five points: a detector that drops body
    # points) takes the two candidates of the triangulated tail-tip chord instead, where
    # two cameras saw both ends.  Under a ``cond``, so that a window in which every
    # camera has its fit runs the same program as before (the same poses bit for bit).
    def with_chords(poses_ok):
        poses, ok = poses_ok  # (J, 2C, 6), (J, 2C)
        chord_poses, _, chord_ok = candidates(circle_pose.chord_pose_candidates)  # (J, 2, .)
        n_cams = ok.shape[1] // 2
        fill = ~ok & jnp.tile(chord_ok, (1, n_cams))
        poses = jnp.where(fill[..., None], jnp.tile(chord_poses, (1, n_cams, 1)), poses)
        return poses, ok | fill

    poses, ok = lax.cond(jnp.all(ok), lambda po: po, with_chords, (poses, ok))
    poses = jax.vmap(back_to_first_frame, in_axes=(0, None, 0))(
        poses, frames.action[:num_starts], jnp.arange(num_starts)
    )
    j, n_cand = ok.shape
    refined, cost, jac = jax.vmap(
        lambda p: refine_pose(p, frames, scene, sigma_px, iterations, "arc", robust_scale)
    )(poses.reshape(j * n_cand, 6))
    # The start frame whose candidates explain the window best; its 2C candidates (the
    # two circle poses of every camera) make the mixture.
    cost = cost.reshape(j, n_cand)
    cost = jnp.where(ok & jnp.isfinite(cost), cost, jnp.inf)
    pick = jnp.argmin(jnp.min(cost, axis=1))
    refined = refined.reshape(j, n_cand, 6)[pick]
    jac = jac.reshape((j, n_cand) + jac.shape[1:])[pick]
    cost, ok = cost[pick], ok[pick]
    frame = jax.tree_util.tree_map(lambda a: a[0], frames)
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
