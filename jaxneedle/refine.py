"""MAP refinement of the filter's estimates by gradient ascent on the log posterior (optax).

The particle filter reports a weighted mean of N particles; with a sharp likelihood the
Monte Carlo error of that mean is visible.  Because every observation model is
differentiable, the estimate can be polished by maximising the log posterior directly:

* ``refine_frame``: one frame, ``log p(o_t | x) + log N(x ⊖ m; 0, P)`` (``P`` None: the
  likelihood alone, a maximum-likelihood refinement);
* ``refine_window``: W consecutive frames jointly, with the motion prior of the filter
  (paper eq. 1: ``b_k = b_{k-1} + a_b + w_b``, ``R_k = exp(a_q + w_q) R_{k-1}``,
  ``w ~ N(0, diag(motion_std^2))``) between consecutive poses and a Gaussian prior on the
  first pose;
* ``refine_track``: every frame of a ``TrackResult``, each from a window ending at (or
  centred on) it, the first pose's prior being the filter's prediction from the frame
  before the window (``m = a_s ∘ x̂_{s-1}``, ``P = P_{s-1} + diag(motion_std^2)``), so no
  frame's information is counted twice.  The windows are refined at most 256 at a time
  (``jaxneedle.chunked.vmap_in_chunks``: one ``vmap`` for shorter tracks).

Poses are parameterised as left perturbations of the starting poses,
``b = b0 + d_b``, ``R = exp(d_r) R0``, with ``d = L z`` whitened by the Cholesky factor
``L`` of the prior covariance (or ``DEFAULT_SCALE``): metres and radians then have the
same unit step, which the optimisers need.  The optimiser is ``optax.lbfgs`` (with its
zoom line search) or ``optax.adam``; a fixed number of ``steps`` keeps it jittable and
vmappable.  Whatever the optimiser does, a pose is only accepted if it lowers the
negative log posterior (else the starting pose is returned).
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array, lax

from jaxneedle import api
from jaxneedle.chunked import vmap_in_chunks
from jaxneedle.contract import TrackResult
from jaxneedle.geometry import so3
from jaxneedle.observations import presets
from jaxneedle.observations.params import ObsParams, default_obs_params
from jaxneedle.types import Frame, Scene

#: Perturbation scale without a prior: position (m), rotation (rad).
DEFAULT_SCALE = (1e-3, 1e-2)
OPTIMIZERS = ("lbfgs", "adam")


# --------------------------------------------------------------------------- pieces


def perturb(pose: Array, delta: Array) -> tuple[Array, Array]:
    """Left perturbation of a pose (6,) by delta (6,): (position (3,), rotation (3, 3))."""
    return pose[:3] + delta[:3], so3.exp(delta[3:]) @ so3.exp(pose[3:])


def pose_difference(position: Array, rotation: Array, mean: Array) -> Array:
    """(6,) ``[b - b_m, log(R R_m^T)]``: the tangent-space residual of a pose at ``mean``."""
    return jnp.concatenate([position - mean[:3], so3.log(rotation @ so3.exp(mean[3:]).T)])


def motion_residual(
    position: Array, rotation: Array, prev_position: Array, prev_rotation: Array, action: Array
) -> Array:
    """(6,) the motion noise ``w`` that takes the previous pose to this one (paper eq. 1)."""
    w_b = position - prev_position - action[:3]
    w_q = so3.log(rotation @ prev_rotation.T) - action[3:]
    return jnp.concatenate([w_b, w_q])


def _scale_factor(prior_cov: Array | None, dtype) -> Array:
    if prior_cov is None:
        return jnp.diag(jnp.asarray([DEFAULT_SCALE[0]] * 3 + [DEFAULT_SCALE[1]] * 3, dtype))
    cov = 0.5 * (prior_cov + prior_cov.T)
    floor = jnp.asarray([1e-14] * 3 + [1e-10] * 3, dtype)  # (0.1 um)^2, (10 urad)^2
    return jnp.linalg.cholesky(cov + jnp.diag(floor))


def _frame_ll(position, rotation, frame, feats, scene, model, params) -> Array:
    return presets.log_likelihood(model, position, rotation, frame, feats, scene, params)


def _optimise(objective, z0: Array, steps: int, optimizer: str, learning_rate: float) -> Array:
    """Minimise ``objective`` from ``z0`` with a fixed number of optax steps; returns the
    best finite point visited (so a late NaN or a non-descent step cannot lose progress)."""
    if optimizer == "lbfgs":
        opt = optax.lbfgs()
        value_and_grad = optax.value_and_grad_from_state(objective)

        def update(z, state):
            value, grad = value_and_grad(z, state=state)
            updates, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=objective)
            return value, updates, state

    else:
        opt = optax.adam(optax.cosine_decay_schedule(learning_rate, max(steps, 1)))
        value_and_grad = jax.value_and_grad(objective)

        def update(z, state):
            value, grad = value_and_grad(z)
            grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
            updates, state = opt.update(grad, state, z)
            return value, updates, state

    def keep_best(z, value, best_z, best_value):
        better = jnp.isfinite(value) & (value < best_value) & jnp.all(jnp.isfinite(z))
        return jnp.where(better, z, best_z), jnp.where(better, value, best_value)

    def body(_, carry):
        z, state, best_z, best_value = carry
        value, updates, state = update(z, state)
        best_z, best_value = keep_best(z, value, best_z, best_value)
        return optax.apply_updates(z, updates), state, best_z, best_value

    v0 = objective(z0)
    init = (z0, opt.init(z0), z0, jnp.where(jnp.isfinite(v0), v0, jnp.inf))
    z, _, best_z, best_value = lax.fori_loop(0, steps, body, init)
    best_z, _ = keep_best(z, objective(z), best_z, best_value)
    return best_z


def _check_optimizer(optimizer: str, steps) -> int:
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer: expected one of {OPTIMIZERS}, got {optimizer!r}")
    return api._check_int("steps", steps, 0)


def _params(params: ObsParams | None, scene: Scene, dtype, pixel_sigma) -> ObsParams:
    if params is not None:
        return params
    return default_obs_params(scene.intrinsics.shape[0], pixel_sigma, dtype=dtype)


# --------------------------------------------------------------------------- one frame


def negative_log_posterior_frame(
    pose: Array,
    frame: Frame,
    scene: Scene,
    model: str | presets.ObservationModel = "2pt+em",
    params: ObsParams | None = None,
    prior_mean: Array | None = None,
    prior_cov: Array | None = None,
    pixel_sigma=1.0,
) -> Array:
    """``-log p(o | pose) + 0.5 |L^-1 (pose ⊖ prior_mean)|^2`` (prior term only with both
    ``prior_mean`` and ``prior_cov``).  Jittable and differentiable; called eagerly it
    runs one compiled program per model, shapes and dtypes."""
    model = presets.get_model(model)
    pose = jnp.asarray(pose)
    params = _params(params, scene, pose.dtype, pixel_sigma)
    return _negative_log_posterior_frame(model, pose, frame, scene, params, prior_mean, prior_cov)


@functools.partial(jax.jit, static_argnames="model")
def _negative_log_posterior_frame(model, pose, frame, scene, params, prior_mean, prior_cov):
    feats = presets.prepare(model, frame, scene, params)
    position, rotation = pose[:3], so3.exp(pose[3:])
    nlp = -_frame_ll(position, rotation, frame, feats, scene, model, params)
    if prior_mean is not None and prior_cov is not None:
        chol = _scale_factor(prior_cov, pose.dtype)
        r = jax.scipy.linalg.solve_triangular(
            chol, pose_difference(position, rotation, prior_mean), lower=True
        )
        nlp = nlp + 0.5 * jnp.sum(r * r)
    return nlp


def refine_frame(
    pose: Array,
    frame: Frame,
    scene: Scene,
    model: str | presets.ObservationModel = "2pt+em",
    params: ObsParams | None = None,
    steps: int = 20,
    *,
    prior_mean: Array | None = None,
    prior_cov: Array | None = None,
    optimizer: str = "lbfgs",
    learning_rate: float = 0.1,
    pixel_sigma=1.0,
) -> Array:
    """MAP pose of one frame, starting from ``pose`` (jittable, vmappable).

    Maximises ``log p(o | x) + log N(x ⊖ prior_mean; 0, prior_cov)``; without
    ``prior_cov`` the likelihood alone (maximum likelihood).  ``prior_mean`` defaults to
    ``pose`` (e.g. the filter's estimate with its ``pose_cov``: a Laplace-style
    shrinkage towards it).

    Args:
      pose: (6,) starting pose [b (m), axis-angle (rad)].
      frame, scene: device-side ``Frame`` (one frame) and ``Scene``.
      model: observation-model preset or ``ObservationModel``.
      params: ``ObsParams`` (default: ``default_obs_params`` with ``pixel_sigma``).
      steps: optimiser steps (0: return ``pose``).
      prior_mean: (6,) prior mean; default ``pose``.
      prior_cov: (6, 6) prior covariance [position, left rotation]; None: no prior.
      optimizer: "lbfgs" or "adam" (cosine-decayed ``learning_rate`` on the whitened
        perturbation).

    Returns:
      (6,) the refined pose; the starting pose if no step lowered the objective.
    """
    model = presets.get_model(model)
    steps = _check_optimizer(optimizer, steps)
    pose = jnp.asarray(pose)
    params = _params(params, scene, pose.dtype, pixel_sigma)
    return _refine_frame(
        model, steps, optimizer, pose, frame, scene, params, prior_mean, prior_cov, learning_rate
    )


@functools.partial(jax.jit, static_argnames=("model", "steps", "optimizer"))
def _refine_frame(
    model, steps, optimizer, pose, frame, scene, params, prior_mean, prior_cov, learning_rate
):
    """``refine_frame`` after its host-side checks, compiled once per model, step count,
    optimiser, shapes and dtypes (inlined under a caller's own ``jit`` or ``vmap``)."""
    chol = _scale_factor(prior_cov, pose.dtype)
    mean = pose if prior_mean is None else jnp.asarray(prior_mean, pose.dtype)
    feats = presets.prepare(model, frame, scene, params)

    def objective(z):
        position, rotation = perturb(pose, chol @ z)
        nlp = -_frame_ll(position, rotation, frame, feats, scene, model, params)
        if prior_cov is not None:
            r = jax.scipy.linalg.solve_triangular(
                chol, pose_difference(position, rotation, mean), lower=True
            )
            nlp = nlp + 0.5 * jnp.sum(r * r)
        return nlp

    z = _optimise(objective, jnp.zeros(6, pose.dtype), steps, optimizer, learning_rate)
    position, rotation = perturb(pose, chol @ z)
    return jnp.concatenate([position, so3.log(rotation)])


# --------------------------------------------------------------------------- a window


def _window_objective(
    poses0, chol, frames, feats, scene, model, params, motion_std, prior_mean, prior_chol, mask
):
    """Negative log posterior of a window as a function of the whitened perturbations."""
    inv_motion = 1.0 / motion_std

    def objective(z):
        positions, rotations = jax.vmap(perturb)(poses0, z @ chol.T)
        ll = jax.vmap(
            lambda p, r, f, ft: _frame_ll(p, r, f, ft, scene, model, params), in_axes=(0, 0, 0, 0)
        )(positions, rotations, frames, feats)
        ll = jnp.where(mask, ll, 0.0)
        w = jax.vmap(motion_residual)(
            positions[1:], rotations[1:], positions[:-1], rotations[:-1], frames.action[1:]
        )
        both = mask[1:] & mask[:-1]
        motion_term = jnp.sum(jnp.where(both, 0.5 * jnp.sum((w * inv_motion) ** 2, axis=1), 0.0))
        first = mask & ~jnp.concatenate([jnp.zeros((1,), bool), mask[:-1]])
        k0 = jnp.argmax(first)
        r = jax.scipy.linalg.solve_triangular(
            prior_chol, pose_difference(positions[k0], rotations[k0], prior_mean), lower=True
        )
        return -jnp.sum(ll) + motion_term + 0.5 * jnp.sum(r * r)

    return objective


def refine_window(
    poses: Array,
    frames: Frame,
    scene: Scene,
    model: str | presets.ObservationModel = "2pt+em",
    params: ObsParams | None = None,
    motion_std: Array | None = None,
    prior_cov: Array | None = None,
    steps: int = 30,
    *,
    prior_mean: Array | None = None,
    mask: Array | None = None,
    optimizer: str = "lbfgs",
    learning_rate: float = 0.1,
    pixel_sigma=1.0,
) -> Array:
    """Joint MAP of W consecutive poses with the motion prior (jittable, vmappable).

    Minimises ``-sum_k log p(o_k | x_k) + sum_k 0.5 |w_k / motion_std|^2
    + 0.5 |L^-1 (x_0 ⊖ prior_mean)|^2``, ``w_k`` the motion noise between ``x_{k-1}`` and
    ``x_k`` given frame k's action, ``L L^T = prior_cov``.

    Args:
      poses: (W, 6) starting poses (e.g. the filter's estimates).
      frames: stacked ``Frame`` with leading axis W (``frames.action[k]`` moves pose k-1
        to pose k).
      scene: the device-side ``Scene``.
      model, params: as in ``refine_frame``.
      motion_std: (6,) per-frame motion noise std; default ``DEFAULT_MOTION_STD``.
      prior_cov: (6, 6) covariance of the prior on the first (valid) pose, e.g. the
        filter's ``pose_cov`` there; None: ``DEFAULT_SCALE`` squared (weak).
      steps: optimiser steps.
      prior_mean: (6,) the prior's mean; default the first valid starting pose.
      mask: (W,) bool, False slots are ignored (their poses are returned unchanged);
        default all True.  Valid slots must be contiguous.
      optimizer, learning_rate: as in ``refine_frame``.

    Returns:
      (W, 6) refined poses.
    """
    model = presets.get_model(model)
    steps = _check_optimizer(optimizer, steps)
    poses = jnp.asarray(poses)
    params = _params(params, scene, poses.dtype, pixel_sigma)
    return _refine_window(
        model,
        steps,
        optimizer,
        poses,
        frames,
        scene,
        params,
        motion_std,
        prior_cov,
        prior_mean,
        mask,
        learning_rate,
    )


@functools.partial(jax.jit, static_argnames=("model", "steps", "optimizer"))
def _refine_window(
    model,
    steps,
    optimizer,
    poses,
    frames,
    scene,
    params,
    motion_std,
    prior_cov,
    prior_mean,
    mask,
    learning_rate,
):
    """``refine_window`` after its host-side checks, compiled as ``_refine_frame``."""
    dtype = poses.dtype
    w_len = poses.shape[0]
    if motion_std is None:
        motion_std = jnp.asarray(
            [api.DEFAULT_MOTION_STD[0]] * 3 + [api.DEFAULT_MOTION_STD[1]] * 3, dtype
        )
    motion_std = jnp.asarray(motion_std, dtype)
    mask = jnp.ones((w_len,), bool) if mask is None else jnp.asarray(mask, bool)
    k0 = jnp.argmax(mask)
    prior_mean = poses[k0] if prior_mean is None else jnp.asarray(prior_mean, dtype)
    prior_chol = _scale_factor(prior_cov, dtype)
    feats = jax.vmap(lambda f: presets.prepare(model, f, scene, params))(frames)
    objective = _window_objective(
        poses,
        prior_chol,
        frames,
        feats,
        scene,
        model,
        params,
        motion_std,
        prior_mean,
        prior_chol,
        mask,
    )
    z = _optimise(objective, jnp.zeros((w_len, 6), dtype), steps, optimizer, learning_rate)
    z = jnp.where(mask[:, None], z, 0.0)
    positions, rotations = jax.vmap(perturb)(poses, z @ prior_chol.T)
    return jnp.concatenate([positions, jax.vmap(so3.log)(rotations)], axis=1)


# --------------------------------------------------------------------------- a track


def _predicted_prior(result_pose, result_cov, actions, motion_std, s, s_valid):
    """Prior on the pose at frame s: the filter's estimate at s-1 moved by action s."""
    prev = jnp.clip(s - 1, 0, result_pose.shape[0] - 1)
    prev_pose = result_pose[prev]
    a = actions[jnp.clip(s, 0, result_pose.shape[0] - 1)]
    pred = jnp.concatenate([prev_pose[:3] + a[:3], so3.compose(a[3:], prev_pose[3:])])
    cov = result_cov[prev] + jnp.diag(motion_std**2)
    first = s_valid <= 0  # no frame before: the filter's own estimate at frame 0
    mean = jnp.where(first, result_pose[0], pred)
    cov = jnp.where(first, result_cov[0], cov)
    return mean, cov


def _refine_track_impl(
    poses,
    covs,
    frames,
    scene,
    params,
    motion_std,
    window,
    centred,
    steps,
    model,
    optimizer,
    learning_rate,
):
    t_len = poses.shape[0]
    offset = window // 2 if centred else window - 1
    actions = frames.action

    def one(t):
        idx = t - offset + jnp.arange(window)
        mask = (idx >= 0) & (idx < t_len)
        idx_c = jnp.clip(idx, 0, t_len - 1)
        s = idx_c[jnp.argmax(mask)]
        mean, cov = _predicted_prior(poses, covs, actions, motion_std, s, s)
        win_frames = jax.tree_util.tree_map(lambda a: a[idx_c], frames)
        out = refine_window(
            poses[idx_c],
            win_frames,
            scene,
            model,
            params,
            motion_std,
            cov,
            steps,
            prior_mean=mean,
            mask=mask,
            optimizer=optimizer,
            learning_rate=learning_rate,
        )
        return out[offset]

    # 256 windows at a time (batched triangular solves; see jaxneedle.chunked).
    return vmap_in_chunks(one, jnp.arange(t_len), 256)


_refine_track_jit = jax.jit(
    _refine_track_impl,
    static_argnames=("window", "centred", "steps", "model", "optimizer", "learning_rate"),
)


def refine_track(
    result: TrackResult,
    sequence,
    window: int = 1,
    *,
    centred: bool = False,
    model: str | presets.ObservationModel | None = None,
    pixel_sigma=1.0,
    obs_params: ObsParams | None = None,
    motion_std=None,
    steps: int = 20,
    optimizer: str = "lbfgs",
    learning_rate: float = 0.1,
    return_seconds: bool = False,
):
    """Refine every per-frame estimate of a ``TrackResult`` (all frames at once).

    Frame t's pose is taken from the MAP of the window ``[t - W + 1, t]`` (causal: what an
    online tracker could do) or, with ``centred``, ``[t - W // 2, t + W - 1 - W // 2]``
    (uses later frames: a fixed-lag smoother), clipped to the sequence.  The prior on
    the window's first pose ``s`` is the filter's prediction from frame ``s - 1``, with
    covariance ``pose_cov[s - 1] + diag(motion_std^2)``; at ``s = 0`` it is the filter's
    own estimate and covariance.  ``window=1`` refines each frame alone.

    Args:
      result: the filter's ``TrackResult`` for ``sequence``.
      sequence: the ``Sequence`` (or path) that was tracked.
      window: W >= 1 frames per window.
      centred: centre the window on t instead of ending it at t.
      model: observation model; default the result's model.
      pixel_sigma, obs_params, motion_std: as in ``jaxneedle.track``.
      steps, optimizer, learning_rate: as in ``refine_frame``.
      return_seconds: also return the wall time per frame (after compilation).

    Returns:
      (T, 6) float64 refined poses (and seconds per frame with ``return_seconds``).

    Raises:
      ValueError: bad arguments or a result that does not match the sequence.
    """
    seq = api._load(sequence)
    window = api._check_int("window", window, 1)
    steps = _check_optimizer(optimizer, steps)
    pose = np.asarray(result.pose, np.float64)
    if pose.shape != (seq.num_frames, 6):
        raise ValueError(
            f"result.pose: expected shape ({seq.num_frames}, 6) for this sequence, got {pose.shape}"
        )
    model = presets.get_model(result.model if model is None else model)
    if model.needs_images:
        raise ValueError(f"model: expected a model without images, got {model.name!r}")
    opts = api.make_options(
        seq.num_cameras, model, 1, 0, pixel_sigma, motion_std, obs_params=obs_params
    )
    dtype = api.DTYPE
    scene = api.scene_from_sequence(seq, dtype=dtype)
    frames = api.frames_from_sequence(seq, dtype=dtype)
    cov = np.asarray(result.pose_cov, np.float64)
    cov = np.where(np.isfinite(cov), cov, 0.0)
    args = (
        jnp.asarray(pose, dtype),
        jnp.asarray(cov, dtype),
        frames,
        scene,
        opts.params.obs,
        opts.params.motion_std,
    )
    static = dict(
        window=window,
        centred=bool(centred),
        steps=steps,
        model=model,
        optimizer=optimizer,
        learning_rate=float(learning_rate),
    )
    compiled = _refine_track_jit.lower(*args, **static).compile()
    start = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    seconds = (time.perf_counter() - start) / seq.num_frames
    out = np.asarray(out, np.float64)
    out = np.where(np.isfinite(out).all(axis=1, keepdims=True), out, pose)
    return (out, seconds) if return_seconds else out


__all__ = [
    "DEFAULT_SCALE",
    "motion_residual",
    "negative_log_posterior_frame",
    "perturb",
    "pose_difference",
    "refine_frame",
    "refine_track",
    "refine_window",
]


# --------------------------------------------------------------------------- experiment


def main(argv=None) -> None:
    """``python -m jaxneedle.refine``: filter vs refined error on the paper scene."""
    import argparse

    from jaxneedle import metrics, simulator

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--sigma", type=float, default=1.0)
    parser.add_argument("--windows", type=int, nargs="+", default=[1, 5])
    parser.add_argument("--skip", type=int, default=5, help="burn-in frames left out")
    args = parser.parse_args(argv)
    for motion in ("static", "moving"):
        rows: dict[str, list] = {"filter": []}
        seconds: dict[str, list] = {}
        for seed in range(args.seeds):
            sim = simulator.simulate(
                scene="paper",
                motion=motion,
                num_frames=args.frames,
                sigma_px=args.sigma,
                seed=seed,
            )
            res = api.track(
                sim.sequence, num_particles=args.particles, seed=seed, pixel_sigma=args.sigma
            )
            gt = sim.sequence.gt_pose
            rows["filter"].append(metrics.pose_errors(res.pose, gt))
            for w in args.windows:
                for centred in (False, True) if w > 1 else (False,):
                    name = f"W={w}" + (" centred" if centred else "")
                    out, sec = refine_track(
                        res,
                        sim.sequence,
                        w,
                        centred=centred,
                        pixel_sigma=args.sigma,
                        return_seconds=True,
                    )
                    rows.setdefault(name, []).append(metrics.pose_errors(out, gt))
                    seconds.setdefault(name, []).append(sec)
        print(
            f"paper scene, {motion}, sigma {args.sigma} px, N={args.particles}, "
            f"{args.seeds} seeds x {args.frames} frames (first {args.skip} left out)"
        )
        for name, errs in rows.items():
            pos = np.concatenate([e["position_mm"][args.skip :] for e in errs])
            rot = np.concatenate([e["rotation_deg"][args.skip :] for e in errs])
            cost = f"{1e3 * np.median(seconds[name]):7.2f} ms/frame" if name in seconds else ""
            print(
                f"  {name:12s} position {pos.mean():6.3f} mm (median {np.median(pos):6.3f})  "
                f"rotation {rot.mean():6.3f} deg (median {np.median(rot):6.3f})  {cost}"
            )


if __name__ == "__main__":
    main()
