"""Noise learning: the detector's pixel noise and the motion noise of a sequence, without
ground truth, by maximising the particle filter's log marginal likelihood.

The particle filter's estimate of ``log p(o_1:T | theta)`` is the sum of its per-frame
``log_evidence`` (``log sum_i w_{t-1,i} p(o_t | x_t,i)``).  Resampling is not
differentiable; with ``FilterConfig.stop_gradient_resampling`` (the default) the
resampled log-weights carry ``w_i - stop_gradient(w_i)`` (Scibior & Wood 2021,
"Differentiable particle filtering without modifying the forward pass"), so the value
is unchanged and ``jax.grad`` of the estimate is an unbiased estimate of the score
``grad p(o | theta) / p(o | theta)`` up to the usual ``1 / N`` bias of ratio estimators.

``learn_noise`` runs ``optax.adam`` on ``log sigma_px`` (and, optionally, the log of the
motion noise): the logarithm keeps the parameters positive and makes the step size a
relative one.  Every step uses a FRESH PRNG key (independent particle clouds), so the
gradients are independent noisy estimates and Adam is a stochastic-gradient method; the
reported value is the average of the iterates over the last ``average_fraction`` of the
steps (Polyak-Ruppert averaging), which removes most of the step-to-step jitter.
``common_random_numbers=True`` instead reuses one key, making the objective a
deterministic (piecewise smooth) function of the parameters: less noisy, but biased
towards that one cloud.

Example:
  >>> import jaxneedle
  >>> from jaxneedle.learn import learn_noise
  >>> sim = jaxneedle.simulate(scene="paper", num_frames=30, sigma_px=1.5, seed=0)
  >>> res = learn_noise(  # doctest: +SKIP
  ...     sim.sequence, init_sigma_px=3.0, steps=40, num_particles=300
  ... )
  >>> round(float(res.sigma_px), 1)  # doctest: +SKIP
  1.5
"""

from __future__ import annotations

import functools
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from jaxneedle import api
from jaxneedle import filter as pf
from jaxneedle.types import Frame, Scene


class LearnHistory(NamedTuple):
    """Per optimisation step (S steps), the values BEFORE the step's update."""

    sigma_px: np.ndarray  # (S,) pixel noise std (px), camera-shared
    motion_std: np.ndarray  # (S, 2) motion noise std: position (m), rotation (rad)
    log_marginal: np.ndarray  # (S,) the filter's log marginal likelihood estimate


class LearnResult(NamedTuple):
    sigma_px: float  # learned pixel noise std (px), shared by all cameras
    motion_std: np.ndarray  # (2,) learned (or fixed) motion noise: position (m), rotation (rad)
    history: LearnHistory
    seconds_per_step: float  # wall time of one loss-and-gradient step (after compilation)


def log_marginal_likelihood(
    params: pf.FilterParams,
    prior: pf.Prior,
    frames: Frame,
    scene: Scene,
    config: pf.FilterConfig,
    key: Array,
    mask: Array | None = None,
    burn_in: int = 0,
) -> Array:
    """The particle filter's estimate of ``log p(o_1:T | params)`` (differentiable).

    Samples the initial cloud from ``prior`` with ``key``, runs ``jaxneedle.filter.run``
    over ``frames`` and sums the per-frame ``log_evidence``.  Differentiable with respect
    to ``params`` (``motion_std``, ``obs.sigma_px``, ...) and ``scene``; with
    ``config.stop_gradient_resampling=True`` (the default) the gradient is the
    Scibior-Wood score estimate.  Frames whose update was rejected (weight collapse)
    contribute 0.

    Args:
      params: ``FilterParams`` (``motion_std`` (6,), ``obs``).
      prior: the initial-pose prior (``jaxneedle.api.initial_prior``).
      frames: stacked frames, leading axis T.
      scene: the device-side scene.
      config: the static filter configuration.
      key: PRNG key (typed, ``jax.random.key``).
      mask: optional (T,) bool; False frames are skipped (padding).
      burn_in: leave the first ``burn_in`` frames' evidence out: the conditional
        ``log p(o_b:T | o_0:b-1, params)`` (see ``learn_noise``).

    Returns:
      () the log marginal likelihood estimate.
    """
    state = pf.init(key, prior, config)
    _, info = pf.run(state, frames, scene, params, config, mask)
    return jnp.sum(info.log_evidence[burn_in:])


def _check_positive(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}") from None
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
    return v


def _theta_to_params(theta: dict, base: pf.FilterParams, num_cameras: int) -> pf.FilterParams:
    dtype = base.motion_std.dtype
    sigma = jnp.broadcast_to(jnp.exp(theta["log_sigma_px"]).astype(dtype), (num_cameras,))
    motion = jnp.exp(theta["log_motion_std"]).astype(dtype)
    motion6 = jnp.concatenate([jnp.repeat(motion[:1], 3), jnp.repeat(motion[1:], 3)])
    return base._replace(motion_std=motion6, obs=base.obs._replace(sigma_px=sigma))


def _loss(theta, key, data, config, burn_in):
    prior, frames, scene, base = data
    params = _theta_to_params(theta, base, scene.intrinsics.shape[0])
    return -log_marginal_likelihood(params, prior, frames, scene, config, key, burn_in=burn_in)


#: Compiled once per (config, shapes): repeated calls on same-size data reuse it.
_loss_and_grad = jax.jit(jax.value_and_grad(_loss), static_argnames=("config", "burn_in"))


@functools.partial(jax.jit, static_argnames="optimizer")
def _apply(theta, grads, opt_state, optimizer):
    grads = jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grads)
    updates, opt_state = optimizer.update(grads, opt_state, theta)
    return optax.apply_updates(theta, updates), opt_state


def learn_noise(
    sequence,
    init_sigma_px: float = 1.0,
    learn_motion: bool = False,
    init_motion_std=None,
    steps: int = 100,
    num_particles: int = 1000,
    seed: int = 0,
    *,
    model: str = "2pt+em",
    num_frames: int | None = 40,
    learning_rate: float = 0.1,
    average_fraction: float = 0.3,
    common_random_numbers: bool = False,
    prior_sigma_px: float = 3.0,
    burn_in_frames: int = 5,
) -> LearnResult:
    """Estimate ``sigma_px`` (and optionally the motion noise) of a sequence without
    ground truth, by stochastic gradient ascent on the particle filter's log marginal
    likelihood (``optax.adam`` on the logarithms of the parameters).

    The prior over the first pose is built once, as ``jaxneedle.track`` builds it (around
    ``init_pose`` if the sequence has one, else from the first usable frame's detections
    with ``prior_sigma_px``), and is held fixed: it is part of the model whose evidence is
    maximised, so it must not depend on the starting point, and it should be broad
    compared with the posterior (its width only affects the first frames' evidence).
    The loss-and-gradient function is jitted once per (config, shapes); each step runs
    the filter over the first ``num_frames`` frames.

    Args:
      sequence: a ``Sequence`` or the path of a sequence ``.npz``.
      init_sigma_px: starting pixel noise std (px), shared by all cameras.
      learn_motion: also learn the motion noise (position std, rotation std).
      init_motion_std: starting (position_m, rotation_rad) motion noise; default the
        library's ``DEFAULT_MOTION_STD``.
      steps: optimisation steps.
      num_particles: particles per filter run.  The estimate's bias is upwards and
        shrinks with N (paper scene, true 1.0 px: about +10-20 % with 300 particles,
        +4-8 % with 1000); at larger sigma a few hundred suffice.
      seed: PRNG seed (step s uses ``fold_in(key(seed), s)``, or ``key(seed)`` throughout
        with ``common_random_numbers``).
      model: observation-model preset (must not need images).
      num_frames: frames per gradient step (the first ones); None for all.
      learning_rate: initial Adam step size on the log parameters (a relative step),
        cosine-decayed to a tenth over the steps.
      average_fraction: the result is the mean of the log-parameter iterates over this
        final fraction of the steps.
      common_random_numbers: reuse one PRNG key for every step.
      prior_sigma_px: pixel noise used to build the prior from the detections.
      burn_in_frames: the objective leaves out the evidence of the first frames, while
        the cloud contracts from the broad prior.  There the prior-to-posterior volume
        ratio (~ sigma^-6) far exceeds N, the evidence estimate is dominated by its
        downward Jensen bias, and that bias grows as sigma shrinks, which would pull
        the estimate upwards.  The conditional likelihood of the remaining frames is a
        consistent objective.

    Returns:
      A ``LearnResult`` (learned ``sigma_px``, ``motion_std`` (2,), per-step history,
      seconds per step).

    Raises:
      ValueError: bad arguments (message names the field).
    """
    seq = api._load(sequence)
    init_sigma_px = _check_positive("init_sigma_px", init_sigma_px)
    steps = api._check_int("steps", steps, 1)
    if not 0.0 < float(average_fraction) <= 1.0:
        raise ValueError(f"average_fraction: expected in (0, 1], got {average_fraction!r}")
    _check_positive("learning_rate", learning_rate)
    t_total = seq.num_frames
    if num_frames is not None:
        num_frames = api._check_int("num_frames", num_frames, 1)
        t_total = min(t_total, num_frames)
    burn_in_frames = api._check_int("burn_in_frames", burn_in_frames, 0)
    if burn_in_frames >= t_total:
        raise ValueError(
            f"burn_in_frames: expected fewer than the {t_total} frames used, got {burn_in_frames}"
        )
    opts = api.make_options(
        seq.num_cameras,
        model,
        num_particles,
        seed,
        pixel_sigma=_check_positive("prior_sigma_px", prior_sigma_px),
        motion_std=init_motion_std,
    )
    if opts.config.model.needs_images:
        raise ValueError(f"model: expected a model without images, got {model!r}")
    scene = api.scene_from_sequence(seq)
    frames = api.frames_from_sequence(seq)
    prior = api.initial_prior(seq, scene, frames, opts)
    frames = jax.tree_util.tree_map(lambda a: a[:t_total], frames)
    config = opts.config
    base = opts.params

    theta = {
        "log_sigma_px": jnp.asarray(math.log(init_sigma_px), jnp.float32),
        "log_motion_std": jnp.log(base.motion_std[jnp.asarray([0, 3])]).astype(jnp.float32),
    }

    labels = {"log_sigma_px": "learn", "log_motion_std": "learn" if learn_motion else "fixed"}
    optimizer = optax.multi_transform(
        {
            "learn": optax.adam(optax.cosine_decay_schedule(float(learning_rate), steps, 0.1)),
            "fixed": optax.set_to_zero(),
        },
        labels,
    )
    opt_state = optimizer.init(theta)
    data = (prior, frames, scene, base)

    base_key = jax.random.key(opts.seed)
    hist_sigma, hist_motion, hist_lml, iterates = [], [], [], []
    seconds = []
    for s in range(steps):
        key = base_key if common_random_numbers else jax.random.fold_in(base_key, s)
        start = time.perf_counter()
        value, grads = _loss_and_grad(theta, key, data, config, burn_in_frames)
        value = float(value)
        if s > 0:
            seconds.append(time.perf_counter() - start)
        hist_sigma.append(float(jnp.exp(theta["log_sigma_px"])))
        hist_motion.append(np.exp(np.asarray(theta["log_motion_std"], np.float64)))
        hist_lml.append(-value)
        theta, opt_state = _apply(theta, grads, opt_state, optimizer)
        iterates.append(jax.tree_util.tree_map(np.asarray, theta))
    n_avg = max(1, int(round(average_fraction * steps)))
    tail = iterates[-n_avg:]
    log_sigma = float(np.mean([it["log_sigma_px"] for it in tail]))
    log_motion = np.mean([it["log_motion_std"] for it in tail], axis=0).astype(np.float64)
    history = LearnHistory(
        sigma_px=np.asarray(hist_sigma),
        motion_std=np.asarray(hist_motion),
        log_marginal=np.asarray(hist_lml),
    )
    return LearnResult(
        sigma_px=math.exp(log_sigma),
        motion_std=np.exp(log_motion),
        history=history,
        seconds_per_step=float(np.mean(seconds)) if seconds else float("nan"),
    )


def main(argv=None) -> None:
    """``python -m jaxneedle.learn``: learned vs true sigma_px on the paper scene."""
    import argparse

    from jaxneedle import simulator

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--true", type=float, nargs="+", default=[1.0, 1.5])
    parser.add_argument("--init", type=float, nargs="+", default=[0.5, 3.0])
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--motion", default="static")
    parser.add_argument("--learn-motion", action="store_true")
    parser.add_argument("--burn-in", type=int, default=5)
    args = parser.parse_args(argv)
    for true in args.true:
        for seed in range(args.seeds):
            sim = simulator.simulate(
                scene="paper",
                motion=args.motion,
                num_frames=args.frames,
                sigma_px=true,
                seed=seed,
            )
            for init in args.init:
                res = learn_noise(
                    sim.sequence,
                    init_sigma_px=init,
                    learn_motion=args.learn_motion,
                    steps=args.steps,
                    num_particles=args.particles,
                    seed=seed,
                )
                print(
                    f"true {true:.2f} px  seed {seed}  start {init:.2f}  learned "
                    f"{res.sigma_px:.3f} px ({100 * (res.sigma_px / true - 1):+5.1f} %)  "
                    f"motion {res.motion_std[0]:.2e} m {res.motion_std[1]:.2e} rad  "
                    f"{res.seconds_per_step:.2f} s/step",
                    flush=True,
                )


if __name__ == "__main__":
    main()
