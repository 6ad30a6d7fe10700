"""Cramér–Rao yardsticks for needle pose estimation from keypoint detections.

The measurement of one frame is every valid detected pixel: per camera the tail, the
tip and M body points at *unknown* arc angles ``phi``, each with isotropic Gaussian
noise ``sigma_px``.  Stacking the predicted pixels as a function of the pose
perturbation ``x = [db (m), dtheta (rad)]`` (position increment and LEFT rotation
perturbation ``R = exp(dtheta) R0``, the convention of ``TrackResult.pose_cov``) and of
the body angles, the Fisher information is ``F = J^T J`` of the whitened residual's
Jacobian ``J`` (``jax.jacfwd``).  The body angles are nuisance parameters; the
information about the pose alone is the Schur complement

    S = F_pp - F_pf F_ff^{-1} F_fp.

``S^{-1}`` is the single-frame bound.  Along a trajectory with the random-walk motion
model ``x_t = x_{t-1} + a_t + w_t``, ``w_t ~ N(0, Q)`` (the filter's and the
simulator's), the posterior Cramér–Rao bound of Tichavsky, Muravchik and Nehorai
(1998) follows the recursion

    J_0 = P_0^{-1} + S_0,        J_t = (Q + J_{t-1}^{-1})^{-1} + S_t,

and ``E[(x_hat_t - x_t)(x_hat_t - x_t)^T] >= J_t^{-1}`` for any estimator of ``x_t``
from the detections of frames 0..t and the actions.  Without a prior (``P_0`` infinite,
the filter initialises from the detections) ``J_0 = S_0``.

The bound is a property of the data, not of an observation model: every model of the
paper's Table I sees (a subset of) these detections, so one bound serves all of them.

The Jacobian kernels are pure JAX (jit/vmap-able, any float dtype); the host wrappers
(``single_frame_bound``, ``posterior_crb``) run them in float64 (``jax.enable_x64``) and
do the inversions in NumPy float64, because position (metres) and rotation (radians)
information differ by orders of magnitude.

Example:
    >>> import jaxneedle
    >>> from jaxneedle import crlb
    >>> sim = jaxneedle.simulate("paper", num_frames=20, sigma_px=1.0, seed=0)
    >>> bound = crlb.posterior_crb(
    ...     sim.sequence.gt_pose,
    ...     sim.sequence,
    ...     None,
    ...     1.0,
    ...     motion_std=(2e-5, 2e-4),
    ...     body_angle_rad=sim.body_angle_rad,
    ... )
    >>> bound.shape
    (20, 6, 6)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxneedle.chunked import vmap_in_chunks
from jaxneedle.contract import Sequence
from jaxneedle.types import Frame, Scene

__all__ = [
    "body_angles_from_detections",
    "fisher_information",
    "fisher_sequence",
    "motion_covariance",
    "posterior_crb",
    "predicted_pixels",
    "single_frame_bound",
    "sqrt_trace",
]

#: Arc samples used to infer a body detection's arc angle when it is not given.
_ANGLE_SAMPLES = 512
_SMALL_ANGLE2 = 1e-10


# ------------------------------------------------------------------------- kernels


def _hat(v: Array) -> Array:
    z = jnp.zeros_like(v[0])
    return jnp.stack(
        [
            jnp.stack([z, -v[2], v[1]]),
            jnp.stack([v[2], z, -v[0]]),
            jnp.stack([-v[1], v[0], z]),
        ]
    )


def _exp_so3(v: Array) -> Array:
    """Rodrigues' formula with a Taylor branch; exact first derivative at 0 (hat)."""
    theta2 = jnp.sum(v * v)
    small = theta2 < _SMALL_ANGLE2
    safe2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(safe2)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe2)
    k = _hat(v)
    return jnp.eye(3, dtype=v.dtype) + a * k + b * (k @ k)


def _arc_points(radius_m: Array, angles_rad: Array) -> Array:
    """(...,) arc angles -> (..., 3) needle-frame points."""
    return jnp.stack(
        [radius_m * jnp.cos(angles_rad), radius_m * jnp.sin(angles_rad), 0.0 * angles_rad],
        axis=-1,
    )


def _project(points_ref: Array, intrinsics: Array, extrinsics: Array) -> Array:
    """(..., 3) reference-frame points -> (..., 2) pixels of one camera."""
    cam = points_ref @ extrinsics[:3, :3].T + extrinsics[:3, 3]
    uvw = cam @ intrinsics.T
    return uvw[..., :2] / uvw[..., 2:3]


def predicted_pixels(
    delta: Array, body_angle_rad: Array, pose: Array, scene: Scene
) -> tuple[Array, Array, Array]:
    """Pixels of the tail, the tip and the body points of a perturbed pose.

    Args:
      delta: (6,) perturbation ``[db (m), dtheta (rad)]``: ``b = b0 + db``,
        ``R = exp(dtheta) R0``.
      body_angle_rad: (C, M) arc angle of each body point (one set per camera).
      pose: (6,) reference pose ``[b0, q0]``.
      scene: the cameras and the needle.

    Returns:
      ``(tail (C, 2), tip (C, 2), body (C, M, 2))`` pixels.
    """
    rot = _exp_so3(delta[3:]) @ _exp_so3(pose[3:])
    centre = pose[:3] + delta[:3]
    r = scene.radius_m
    ends = _arc_points(r, jnp.stack([jnp.zeros_like(scene.arc_rad), scene.arc_rad]))  # (2, 3)
    ends_ref = ends @ rot.T + centre
    body_ref = _arc_points(r, body_angle_rad) @ rot.T + centre  # (C, M, 3)

    def one_camera(k, e, body_c):
        px_ends = _project(ends_ref, k, e)
        return px_ends[0], px_ends[1], _project(body_c, k, e)

    return jax.vmap(one_camera)(scene.intrinsics, scene.extrinsics, body_ref)


def body_angles_from_detections(pose: Array, frame: Frame, scene: Scene) -> Array:
    """(C, M) arc angle of each body detection: the nearest of 512 projected arc samples.

    Use it when the true registration is unknown (real data); the simulator reports the
    true angles (``Simulation.body_angle_rad``).
    """
    angles = jnp.linspace(0.0, 1.0, _ANGLE_SAMPLES, dtype=pose.dtype) * scene.arc_rad
    rot = _exp_so3(pose[3:])
    arc_ref = _arc_points(scene.radius_m, angles) @ rot.T + pose[:3]  # (S, 3)

    def one_camera(k, e, body_px):
        arc_px = _project(arc_ref, k, e)  # (S, 2)
        d2 = jnp.sum((body_px[:, None, :] - arc_px[None]) ** 2, axis=-1)  # (M, S)
        return angles[jnp.argmin(d2, axis=1)]

    return jax.vmap(one_camera)(scene.intrinsics, scene.extrinsics, frame.body_px)


def fisher_information(
    pose: Array,
    frame: Frame,
    scene: Scene,
    sigma_px,
    body_angle_rad: Array | None = None,
    *,
    use_tail: bool = True,
    use_tip: bool = True,
    use_body: bool = True,
) -> Array:
    """Fisher information (6, 6) of one frame about the pose, body angles eliminated.

    Args:
      pose: (6,) true pose ``[b (m), q (rad)]`` (the point where the bound is taken).
      frame: the frame's detections; only the validity masks are used (and the body
        pixels when ``body_angle_rad`` is None).
      scene: cameras and needle.
      sigma_px: pixel noise std, scalar or (C,) per camera (> 0).
      body_angle_rad: (C, M) true arc angles of the body points (NaN where invalid);
        None: inferred with :func:`body_angles_from_detections`.
      use_tail, use_tip, use_body: which detections count.

    Returns:
      ``S = F_pp - F_pf F_ff^{-1} F_fp`` in the ``[position, left rotation]`` tangent
      space (units 1/m^2, 1/(m rad), 1/rad^2), dtype of ``pose``.
    """
    pose = jnp.asarray(pose)
    dtype = pose.dtype
    c, m = frame.body_valid.shape
    if body_angle_rad is None:
        body_angle_rad = body_angles_from_detections(pose, frame, scene)
    body_angle_rad = jnp.asarray(body_angle_rad, dtype)
    body_ok = frame.body_valid & jnp.isfinite(body_angle_rad) & use_body
    phi0 = jnp.where(body_ok, body_angle_rad, 0.0)
    inv_sigma = 1.0 / jnp.broadcast_to(jnp.asarray(sigma_px, dtype), (c,))
    w_tail = jnp.where(frame.tail_valid & use_tail, inv_sigma, 0.0)
    w_tip = jnp.where(frame.tip_valid & use_tip, inv_sigma, 0.0)
    w_body = jnp.where(body_ok, inv_sigma[:, None], 0.0)

    def residual(x):
        tail, tip, body = predicted_pixels(x[:6], phi0 + x[6:].reshape(c, m), pose, scene)
        return jnp.concatenate(
            [
                (tail * w_tail[:, None]).ravel(),
                (tip * w_tip[:, None]).ravel(),
                (body * w_body[..., None]).ravel(),
            ]
        )

    jac = jax.jacfwd(residual)(jnp.zeros(6 + c * m, dtype))
    info = jac.T @ jac
    f_pp, f_pf, f_ff = info[:6, :6], info[:6, 6:], info[6:, 6:]
    # Unused body slots carry no information: make their block the identity (their
    # F_pf rows are zero, so they drop out of the Schur complement).
    unused = (~body_ok).ravel()
    f_ff = f_ff + jnp.diag(jnp.where(unused, 1.0, 0.0).astype(dtype))
    schur = f_pp - f_pf @ jnp.linalg.solve(f_ff, f_pf.T)
    return 0.5 * (schur + schur.T)


# ------------------------------------------------------------------------- host side


def _as_scene_frames(frames, scene) -> tuple[Frame, Scene]:
    """Stacked float64 ``Frame`` and ``Scene`` from a Sequence or the device tuples."""
    from jaxneedle import api, contract

    if isinstance(frames, Sequence):
        seq = contract.validate_sequence(frames)
        if scene is None:
            scene = api.scene_from_sequence(seq, dtype=jnp.float64)
        frames = api.frames_from_sequence(seq, dtype=jnp.float64)
    if scene is None:
        raise ValueError("scene: expected a Scene when frames is not a Sequence, got None")
    if not isinstance(frames, Frame) or not isinstance(scene, Scene):
        raise ValueError(
            f"frames/scene: expected a Sequence (scene None) or a Frame and a Scene, got "
            f"{type(frames).__name__} and {type(scene).__name__}"
        )
    scene = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), scene)
    frames = frames._replace(
        **{
            f: jnp.asarray(getattr(frames, f), jnp.float64)
            for f in ("tail_px", "tip_px", "body_px", "action")
        }
    )
    return frames, scene


def _check_sigma(sigma_px) -> np.ndarray:
    sigma = np.asarray(sigma_px, np.float64)
    if sigma.ndim > 1 or not np.all(np.isfinite(sigma)) or np.any(sigma <= 0):
        raise ValueError(
            f"sigma_px: expected a finite scalar > 0 or one per camera, got {sigma_px!r}"
        )
    return sigma


def motion_covariance(motion_std) -> np.ndarray:
    """(6, 6) Q from ``(position_m, rotation_rad)``, a (6,) std or a (6, 6) covariance."""
    arr = np.asarray(motion_std, np.float64)
    if arr.shape == (2,):
        arr = np.repeat(arr, 3)
    if arr.shape == (6,):
        if np.any(arr < 0) or not np.all(np.isfinite(arr)):
            raise ValueError(f"motion_std: expected finite values >= 0, got {motion_std!r}")
        return np.diag(arr**2)
    if arr.shape == (6, 6):
        if not np.all(np.isfinite(arr)) or np.min(np.linalg.eigvalsh(0.5 * (arr + arr.T))) < 0:
            raise ValueError("motion_cov: expected a finite positive semi-definite (6, 6)")
        return 0.5 * (arr + arr.T)
    raise ValueError(
        f"motion_std: expected (position_m, rotation_rad), (6,) or (6, 6), got shape {arr.shape}"
    )


@jax.jit
def _fisher_batch(poses, frames, scene, sigma, angles):
    # 256 frames at a time (a batched LAPACK solve per frame; see jaxneedle.chunked).
    return vmap_in_chunks(
        lambda a: fisher_information(a[0], a[1], scene, sigma, a[2]), (poses, frames, angles), 256
    )


def fisher_sequence(gt_poses, frames, scene, sigma_px, body_angle_rad=None) -> np.ndarray:
    """(T, 6, 6) float64 single-frame informations ``S_t`` along a trajectory."""
    poses = np.asarray(gt_poses, np.float64)
    if poses.ndim != 2 or poses.shape[1] != 6:
        raise ValueError(f"gt_poses: expected shape (T, 6), got {poses.shape}")
    sigma = _check_sigma(sigma_px)
    with jax.enable_x64(True):
        frames, scene = _as_scene_frames(frames, scene)
        t = frames.action.shape[0]
        if poses.shape[0] != t:
            raise ValueError(f"gt_poses: expected {t} poses (one per frame), got {poses.shape[0]}")
        if body_angle_rad is None:
            angles = jax.vmap(lambda p, f: body_angles_from_detections(p, f, scene))(
                jnp.asarray(poses), frames
            )
        else:
            angles = jnp.asarray(body_angle_rad, jnp.float64)
            if angles.shape != frames.body_valid.shape:
                raise ValueError(
                    f"body_angle_rad: expected shape {frames.body_valid.shape}, got {angles.shape}"
                )
        info = _fisher_batch(jnp.asarray(poses), frames, scene, jnp.asarray(sigma), angles)
        return np.asarray(info, np.float64)


def _inverse(info: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric information matrix; inf where it is singular."""
    try:
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return np.full_like(info, np.inf)
    if np.linalg.cond(info) > 1e14 or not np.all(np.isfinite(cov)):
        return np.full_like(info, np.inf)
    return 0.5 * (cov + cov.T)


def single_frame_bound(
    pose, frame: Frame, scene: Scene, sigma_px, body_angle_rad=None
) -> np.ndarray:
    """(6, 6) float64 Cramér–Rao bound ``S^{-1}`` of one frame (inf if unobservable).

    Args and conventions as in :func:`fisher_information`; ``frame`` is one frame
    (no leading T axis).
    """
    stacked = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], frame)
    angles = None if body_angle_rad is None else np.asarray(body_angle_rad, np.float64)[None]
    info = fisher_sequence(np.asarray(pose, np.float64)[None], stacked, scene, sigma_px, angles)
    return _inverse(info[0])


def posterior_crb(
    gt_poses,
    frames,
    scene: Scene | None,
    sigma_px,
    motion_std=None,
    prior_cov=None,
    *,
    body_angle_rad=None,
    motion_cov=None,
) -> np.ndarray:
    """Posterior Cramér–Rao bound along a true trajectory (Tichavsky et al. 1998).

    Args:
      gt_poses: (T, 6) true poses.
      frames: a ``Sequence`` (then ``scene`` may be None) or stacked ``Frame`` (T, ...).
      scene: the ``Scene`` (None with a Sequence).
      sigma_px: detection noise std (px), scalar or per camera.
      motion_std: per-frame random-walk noise of the motion model, ``(position_m,
        rotation_rad)`` or (6,) std; for the simulator, its ``action_noise``.
      prior_cov: (6, 6) covariance of the prior at frame 0, or None for none
        (initialisation from the detections).
      body_angle_rad: (T, C, M) true arc angles of the body detections (NaN where
        invalid), e.g. ``Simulation.body_angle_rad``; None infers them from the pixels.
      motion_cov: (6, 6) Q instead of ``motion_std``.

    Returns:
      (T, 6, 6) float64 bounds ``J_t^{-1}`` on the ``[position (m), left rotation
      (rad)]`` error covariance (inf where the information is singular).

    Raises:
      ValueError: on inconsistent shapes or non-positive noise.
    """
    if (motion_std is None) == (motion_cov is None):
        raise ValueError("motion_std/motion_cov: expected exactly one of them, got both or none")
    q = motion_covariance(motion_std if motion_cov is None else motion_cov)
    infos = fisher_sequence(gt_poses, frames, scene, sigma_px, body_angle_rad)
    if prior_cov is None:
        j = np.zeros((6, 6))
    else:
        p0 = np.asarray(prior_cov, np.float64)
        if p0.shape != (6, 6):
            raise ValueError(f"prior_cov: expected shape (6, 6), got {p0.shape}")
        j = np.linalg.inv(p0)
    bounds = np.empty_like(infos)
    for t, s in enumerate(infos):
        if t > 0:
            # (Q + J^{-1})^{-1} = J - J (Q^{-1} + J)^{-1} J, written to survive Q = 0
            # and J singular: J (I + Q J)^{-1}.
            j = j @ np.linalg.inv(np.eye(6) + q @ j)
            j = 0.5 * (j + j.T)
        j = j + s
        bounds[t] = _inverse(j)
    return bounds


def sqrt_trace(bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Root traces of the position (m) and rotation (rad) blocks of (..., 6, 6) bounds."""
    bounds = np.asarray(bounds, np.float64)
    pos = np.sqrt(np.trace(bounds[..., :3, :3], axis1=-2, axis2=-1))
    rot = np.sqrt(np.trace(bounds[..., 3:, 3:], axis1=-2, axis2=-1))
    return pos, rot
