"""The particle filter of the paper's Algorithm 1, as pure functions.

``init`` samples the initial particle cloud from a prior (sampleInitial), ``step``
predicts with the motion model (sampleMotion), weights with the observation model
(probObsModel), normalises, resamples when the ESS drops below a threshold and reports
the estimate; ``run`` is ``step`` under ``lax.scan``.  Everything is in log space.

The carry (``FilterState``) is minimal; per-frame diagnostics come out as ``StepInfo``
(the ``ys`` of the scan), as in blackjax's SMC.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array, lax
from jax.scipy.special import logsumexp

from jaxneedle import estimate as estimate_lib
from jaxneedle import motion, resampling
from jaxneedle.geometry import so3
from jaxneedle.observations import presets
from jaxneedle.observations.params import ObsParams
from jaxneedle.types import Frame, Scene

# Status bit flags of StepInfo.status.
STATUS_NO_DETECTIONS = 1  #: nothing valid: prediction only
STATUS_WEIGHT_COLLAPSE = 2  #: every particle had zero likelihood: update rejected
STATUS_RESAMPLED = 4
STATUS_BIMODAL = 8  #: two separated modes; the estimate is the dominant one
STATUS_LOW_ESS = 16  #: ESS below 1% of N after the update
STATUS_REINITIALISED = 32  #: the cloud was re-seeded from the detections


@dataclasses.dataclass(frozen=True)
class FilterConfig:
    """Static configuration (jit specialises on it)."""

    model: presets.ObservationModel
    num_particles: int
    resampling: str = "stratified"
    ess_threshold: float = 0.5
    #: Scibior & Wood (2021): resampled log-weights keep their gradient (value unchanged).
    stop_gradient_resampling: bool = True
    #: Regularised resampling (Musso et al. 2001): after resampling, jitter every particle
    #: by N(0, h^2 Sigma), Sigma the posterior covariance of the reported mode, in the
    #: tangent space.  h = ``jitter_scale`` times the optimal Gaussian-kernel bandwidth
    #: (4 / (N (d + 2)))^(1 / (d + 4)), d = 6.  Keeps duplicates apart when the
    #: likelihood is sharp; 0 disables it.
    jitter_scale: float = 0.5

    def __post_init__(self):
        if int(self.num_particles) < 1:
            raise ValueError(f"num_particles: expected >= 1, got {self.num_particles}")
        resampling.get_resampler(self.resampling)
        if not 0.0 <= float(self.ess_threshold) <= 1.0:
            raise ValueError(f"ess_threshold: expected in [0, 1], got {self.ess_threshold}")


class FilterParams(NamedTuple):
    """Differentiable parameters."""

    motion_std: Array  # (6,) per-frame motion noise std [position (m), rotation (rad)]
    obs: ObsParams


class Prior(NamedTuple):
    """A mixture of Gaussians on the pose (in the tangent space of each mean)."""

    means: Array  # (K, 6) poses [b, axis-angle]
    chol: Array  # (K, 6, 6) lower Cholesky factors of [position, left rotation] covariances
    weights: Array  # (K,) mixture weights (need not be normalised)


class FilterState(NamedTuple):
    position: Array  # (N, 3) circle centres (m)
    quat: Array  # (N, 4) unit quaternions of R_ref_needle
    log_weight: Array  # (N,) normalised log-weights
    key: Array  # PRNG key


class StepInfo(NamedTuple):
    pose: Array  # (6,)
    pose_cov: Array  # (6, 6)
    ess: Array  # ()
    log_evidence: Array  # () log p(o_t | o_{1:t-1})
    mode_weight: Array  # ()
    resampled: Array  # () bool
    status: Array  # () int32 bit flags
    num_observations: Array  # () int32 detections used


def prior_from_pose(pose: Array, std: Array) -> Prior:
    """A single Gaussian around ``pose`` with per-axis std (6,)."""
    pose = jnp.asarray(pose)
    return Prior(
        means=pose[None],
        chol=jnp.diag(jnp.asarray(std, pose.dtype))[None],
        weights=jnp.ones((1,), pose.dtype),
    )


def sample_prior(key: Array, prior: Prior, num_particles: int) -> tuple[Array, Array]:
    """Draw (positions (N, 3), quats (N, 4)); component counts are proportional to the
    weights (deterministic allocation, so a light mode still gets its share)."""
    w = prior.weights / jnp.sum(prior.weights)
    cdf = jnp.cumsum(w)
    u = (jnp.arange(num_particles) + 0.5) / num_particles
    comp = jnp.clip(jnp.searchsorted(cdf / cdf[-1], u), 0, w.shape[0] - 1)
    z = jax.random.normal(key, (num_particles, 6), prior.means.dtype)
    delta = jnp.einsum("nij,nj->ni", prior.chol[comp], z)
    mean = prior.means[comp]
    positions = mean[:, :3] + delta[:, :3]

    def rot(m, d):
        return so3.quat_multiply(so3.quat_from_axis_angle(d), so3.quat_from_axis_angle(m))

    quats = jax.vmap(rot)(mean[:, 3:], delta[:, 3:])
    return positions, jax.vmap(so3.quat_normalize)(quats)


def init(key: Array, prior: Prior, config: FilterConfig) -> FilterState:
    """sampleInitial: N particles from the prior, uniform log-weights."""
    key, sub = jax.random.split(key)
    positions, quats = sample_prior(sub, prior, config.num_particles)
    n = config.num_particles
    log_w = jnp.full((n,), -jnp.log(n), positions.dtype)
    return FilterState(position=positions, quat=quats, log_weight=log_w, key=key)


def particle_log_likelihoods(
    positions: Array,
    quats: Array,
    frame: Frame,
    scene: Scene,
    obs: ObsParams,
    model: presets.ObservationModel,
) -> tuple[Array, Array]:
    """(N,) log-likelihoods of all particles for one frame, and the observation count."""
    feats = presets.prepare(model, frame, scene, obs)
    rotations = jax.vmap(so3.matrix_from_quat)(quats)

    def one(p, r):
        return presets.log_likelihood(model, p, r, frame, feats, scene, obs)

    return jax.vmap(one)(positions, rotations), presets.num_observations(model, frame, feats)


def kernel_bandwidth(num_particles: int, scale: float, dim: int = 6) -> float:
    """``scale`` times the optimal Gaussian-kernel bandwidth for N particles in d dims."""
    return scale * (4.0 / (num_particles * (dim + 2.0))) ** (1.0 / (dim + 4.0))


def regularize(
    key: Array, positions: Array, quats: Array, cov: Array, bandwidth: float
) -> tuple[Array, Array]:
    """Jitter particles by N(0, h^2 cov) in the tangent space (left perturbation)."""
    dtype = positions.dtype
    c = jax.lax.stop_gradient(cov) * bandwidth**2 + jnp.eye(6, dtype=dtype) * 1e-18
    chol = jnp.linalg.cholesky(c)
    chol = jnp.where(jnp.all(jnp.isfinite(chol)), chol, jnp.zeros_like(chol))
    delta = jax.random.normal(key, (positions.shape[0], 6), dtype) @ chol.T

    def rot(d, q):
        return so3.quat_normalize(so3.quat_multiply(so3.quat_from_axis_angle(d), q))

    return positions + delta[:, :3], jax.vmap(rot)(delta[:, 3:], quats)


def step(
    state: FilterState, frame: Frame, scene: Scene, params: FilterParams, config: FilterConfig
) -> tuple[FilterState, StepInfo]:
    """One frame of Algorithm 1: predict, update, estimate, resample if needed."""
    n = config.num_particles
    key, k_motion, k_resample = jax.random.split(state.key, 3)
    positions, quats = motion.sample_motion(
        k_motion, state.position, state.quat, frame.action, params.motion_std
    )
    ll, num_obs = particle_log_likelihoods(positions, quats, frame, scene, params.obs, config.model)
    ll = resampling.sanitize(ll)
    lw_prev, _ = resampling.normalize(state.log_weight)
    lw = lw_prev + ll
    log_z = logsumexp(lw)
    collapse = ~jnp.isfinite(log_z)
    lw = jnp.where(collapse, lw_prev, lw)
    log_evidence = jnp.where(collapse, 0.0, log_z)
    lw = lw - logsumexp(lw)

    est = estimate_lib.weighted_estimate(positions, quats, lw)
    ess = resampling.ess(lw)
    do_resample = ess < config.ess_threshold * n
    resampler = resampling.get_resampler(config.resampling)

    def resample(args):
        pos, q, lw_ = args
        k_idx, k_jit = jax.random.split(k_resample)
        idx = resampler(k_idx, lw_)
        new_lw = jnp.full((n,), -jnp.log(n), lw_.dtype)
        if config.stop_gradient_resampling:
            picked = lw_[idx]
            new_lw = new_lw + picked - lax.stop_gradient(picked)
        pos, q = pos[idx], q[idx]
        if config.jitter_scale > 0.0:
            pos, q = regularize(
                k_jit, pos, q, est.pose_cov, kernel_bandwidth(n, config.jitter_scale)
            )
        return pos, q, new_lw

    positions, quats, lw = lax.cond(
        do_resample, resample, lambda args: args, (positions, quats, lw)
    )
    status = (
        jnp.where(num_obs == 0, STATUS_NO_DETECTIONS, 0)
        | jnp.where(collapse, STATUS_WEIGHT_COLLAPSE, 0)
        | jnp.where(do_resample, STATUS_RESAMPLED, 0)
        | jnp.where(est.bimodal, STATUS_BIMODAL, 0)
        | jnp.where(ess < 0.01 * n, STATUS_LOW_ESS, 0)
    ).astype(jnp.int32)
    info = StepInfo(
        pose=est.pose,
        pose_cov=est.pose_cov,
        ess=ess,
        log_evidence=log_evidence,
        mode_weight=est.mode_weight,
        resampled=do_resample,
        status=status,
        num_observations=num_obs.astype(jnp.int32),
    )
    return FilterState(positions, quats, lw, key), info


def run(
    state: FilterState,
    frames: Frame,
    scene: Scene,
    params: FilterParams,
    config: FilterConfig,
    mask: Array | None = None,
) -> tuple[FilterState, StepInfo]:
    """``step`` over stacked frames (leading axis T) with ``lax.scan``.

    ``mask`` (T,) bool marks real frames; masked (padding) frames leave the state,
    PRNG key included, untouched (and their info zeroed), so padding never changes the
    result; outside ``vmap`` the ``cond`` also skips their computation.
    """
    if mask is None:
        mask = jnp.ones(frames.action.shape[0], bool)

    def body(carry, xs):
        frame, m = xs
        info_shape = jax.eval_shape(lambda c, f: step(c, f, scene, params, config)[1], carry, frame)

        def skip(c, f):
            return c, jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), info_shape)

        return lax.cond(m, lambda c, f: step(c, f, scene, params, config), skip, carry, frame)

    return lax.scan(body, state, (frames, mask))
