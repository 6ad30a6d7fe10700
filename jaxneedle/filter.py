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
import numpy as np
from jax import Array, lax
from jax.scipy.special import logsumexp

from jaxneedle import estimate as estimate_lib
from jaxneedle import motion, resampling
from jaxneedle.geometry import fastmath, so3
from jaxneedle.observations import densities, ep, fps, presets
from jaxneedle.observations.params import ObsParams
from jaxneedle.observations.view import needle_view
from jaxneedle.types import Frame, Scene

# Status bit flags of StepInfo.status.
#: nothing the model can use: no valid detection, or (``pose``) no pose reconstructed
#: from them, or (``nccs``) an empty detection image; the frame is prediction only.
STATUS_NO_DETECTIONS = 1
STATUS_WEIGHT_COLLAPSE = 2  #: every particle had zero likelihood: update rejected
STATUS_RESAMPLED = 4
STATUS_BIMODAL = 8  #: two separated modes; the estimate is the dominant one
STATUS_LOW_ESS = 16  #: ESS below 1% of N after the update
STATUS_REINITIALISED = 32  #: the cloud was re-seeded from the detections
#: The frame's log-evidence is far below what the noise model predicts (see
#: ``evidence_deficit``): the detections disagree with the predicted needle.
STATUS_INCONSISTENT = 64
#: The frame's likelihood was applied in stages (``FilterConfig.anneal_below``): the
#: prediction was far broader than the detections (typically a broad prior at the start).
STATUS_ANNEALED = 128
#: ``robust`` models: the tail or the tip is more likely an outlier than a detection of
#: the predicted needle in every camera that sees it (at least two), or all of the
#: frame's tail and tip detections are (at least two; ``keypoints_unexplained``).  Such a
#: frame is also flagged ``STATUS_INCONSISTENT``.
STATUS_KEYPOINTS_UNEXPLAINED = 256
#: ``robust`` models: the frame's evidence deficit has stayed above the track's own level
#: for long enough (a one-sided CUSUM, ``shift_test``): the cloud explains the frames
#: worse than it did, as after a regrasp that turned it to a wrong pose.  Such a frame is
#: also flagged ``STATUS_INCONSISTENT``.
STATUS_EVIDENCE_SHIFT = 512

#: Each status bit's name in reports (``status_counts``, the CLI's ``track`` summary).
STATUS_NAMES: dict[int, str] = {
    STATUS_NO_DETECTIONS: "no_detections",
    STATUS_WEIGHT_COLLAPSE: "weight_collapse",
    STATUS_RESAMPLED: "resampled",
    STATUS_BIMODAL: "bimodal",
    STATUS_LOW_ESS: "low_ess",
    STATUS_REINITIALISED: "reinitialised",
    STATUS_INCONSISTENT: "inconsistent",
    STATUS_ANNEALED: "annealed",
    STATUS_KEYPOINTS_UNEXPLAINED: "keypoints_unexplained",
    STATUS_EVIDENCE_SHIFT: "evidence_shift",
}


def status_counts(status) -> dict[str, int]:
    """Host side: the number of frames that carry each status bit, by ``STATUS_NAMES``,
    from a (T,) status array (``StepInfo.status``, ``TrackResult.status``)."""
    bits = np.asarray(status).astype(np.int64)
    return {name: int(np.count_nonzero(bits & bit)) for bit, name in STATUS_NAMES.items()}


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
    #: likelihood is sharp; 0 disables it.  The jitter is folded into the next frame's
    #: motion noise (``FilterState.jitter_cov``; one draw of 6 N normals per frame instead
    #: of two): the resampled particles of a step's output state are still duplicates.
    #: 0.7 (0.5 before): the reported covariance was overconfident with 0.5 (``2pt+em``,
    #: 40 trials, frames 10-39: mean NEES 6.7-9.7 at N = 5000, 31.9 at N = 1000, ideal 6)
    #: and is calibrated with 0.7 (5.0-6.8; 8.5), at equal or lower RMSE; 1.0 made it
    #: underconfident (NEES 4.3-4.5) and 1.5 raised the RMSE by 45 % (README, Accuracy).
    jitter_scale: float = 0.7
    #: Track-loss detection: a frame is flagged ``STATUS_INCONSISTENT`` when its
    #: log-evidence lies more than this many nats per observation below the zero-residual
    #: reference (``evidence_deficit``).  Clean runs stay near 1-2 nats per observation;
    #: a lost track (or a detector fault) goes far above.  The point, body and ellipse
    #: terms have a reference: models with a pose or nccs term never flag
    #: (``has_reference``).
    inconsistency_nats: float = 8.0
    #: Track-loss detection for outlier-robust models (``model.robust``): also flag a
    #: frame (``STATUS_KEYPOINTS_UNEXPLAINED`` and ``STATUS_INCONSISTENT``) when the
    #: tail or the tip is more likely an outlier than a detection of the predicted
    #: needle in every camera that sees it (at least two), or when all the tail and tip
    #: detections are (``keypoints_unexplained``).  The robust mixture caps what one
    #: observation can cost, so a needle that moved in the gripper (a regrasp) or a
    #: detector that swaps tail and tip could be explained as "the tip is an outlier"
    #: while the other points hold the frame's mean deficit under
    #: ``inconsistency_nats``.  Outliers that strike one detection at a time do not trip
    #: it.  No effect on non-robust models (their deficit is not capped).
    keypoint_check: bool = True
    #: Track-loss detection for outlier-robust models, with ``keypoint_check``: also flag
    #: a frame (``STATUS_EVIDENCE_SHIFT`` and ``STATUS_INCONSISTENT``) while the frame's
    #: evidence deficit stays above the track's own level (a CUSUM, ``shift_test``).  A
    #: regrasp can turn the cloud to a wrong pose that explains the keypoints well enough
    #: and costs 2-5 nats per observation where the tracked needle cost 0.5-1: under the
    #: single-frame threshold (8), but a lasting change.  Mis-specified noise or many
    #: outliers raise the deficit from the first frame on, which the test learns as the
    #: track's level.
    shift_check: bool = True
    #: Tempered update of an inconsistent frame: on a frame flagged
    #: ``STATUS_INCONSISTENT``, the likelihood is raised to the largest power beta <= 1
    #: that keeps the ESS at least this fraction of the prediction's (adaptive tempering
    #: as in SMC samplers; ``resampling.tempering_exponent``).  Under a Gaussian model
    #: one wrong detection otherwise collapses the cloud onto the few particles that fit
    #: it, and the motion noise (0.06 deg per frame by default) takes a hundred frames
    #: to undo a few degrees.  The frame's ``log_evidence`` stays the untempered one, and
    #: so do the weights of a frame whose re-seed is accepted (``reinit_after``): the
    #: kept and the re-seeded particles are weighed on the same, untempered scale.
    #: 0 (the default here) disables it and keeps it out of the compiled step;
    #: ``jaxneedle.api`` sets 0.5 for the Gaussian models (``INCONSISTENT_ESS_FLOOR``).
    inconsistent_ess_floor: float = 0.0
    #: Annealed update of a sharp frame (resample-move tempering, as in SMC samplers:
    #: Neal 2001, Del Moral et al. 2006): when a frame's one-shot update would leave an
    #: ESS below this fraction of N (and in any case below ``ANNEAL_MIN_ESS``), its
    #: likelihood is applied in up to
    #: ``anneal_stages`` powers summing to 1, each the largest keeping half of N
    #: (``resampling.tempering_exponent``), with a resampling and the regularisation
    #: jitter (``jitter_scale``, 0.5 if that is 0) between them.  A broad prior (a few mm
    #: and degrees around a given ``init_pose``) otherwise meets the first frame with a
    #: handful of particles inside its likelihood, and the motion noise takes many
    #: frames to spread them again.  The whole likelihood is used (the last stage takes
    #: what is left); ``log_evidence`` is the one-shot estimate; the frame carries
    #: ``STATUS_ANNEALED``.  A frame flagged inconsistent keeps the annealed update only
    #: if the annealed cloud explains it (``_apply_anneal``; the flag is then cleared),
    #: else its tempered one.  0 (the default here) disables it and keeps it out of the
    #: compiled step, and so does ``ess_threshold`` 0 (no resampling); ``jaxneedle.api``
    #: sets ``ANNEAL_BELOW`` (0.01).
    anneal_below: float = 0.0
    #: The most stages of an annealed update (the last takes the remaining exponent).
    anneal_stages: int = 8
    #: Re-initialise from the detections (``initialise.prior_from_frame``) after this many
    #: consecutive inconsistent frames; 0 (the default here) disables it and keeps it out
    #: of the compiled step.  ``jaxneedle.api`` turns it on (3) for outlier-robust models,
    #: where outliers alone cannot make a good cloud look lost.
    reinit_after: int = 0
    #: Fraction of the cloud, the lowest-weight particles, re-seeded at a re-initialisation.
    reinit_fraction: float = 0.5

    def __post_init__(self):
        if int(self.num_particles) < 1:
            raise ValueError(f"num_particles: expected >= 1, got {self.num_particles}")
        resampling.get_resampler(self.resampling)
        if not 0.0 <= float(self.ess_threshold) <= 1.0:
            raise ValueError(f"ess_threshold: expected in [0, 1], got {self.ess_threshold}")
        if not float(self.inconsistency_nats) > 0.0:
            raise ValueError(f"inconsistency_nats: expected > 0, got {self.inconsistency_nats}")
        reinit = self.reinit_after
        if isinstance(reinit, bool) or not isinstance(reinit, int) or reinit < 0:
            raise ValueError(f"reinit_after: expected an integer >= 0, got {reinit!r}")
        if not 0.0 <= float(self.inconsistent_ess_floor) <= 1.0:
            raise ValueError(
                f"inconsistent_ess_floor: expected in [0, 1], got {self.inconsistent_ess_floor}"
            )
        if not 0.0 <= float(self.anneal_below) <= 1.0:
            raise ValueError(f"anneal_below: expected in [0, 1], got {self.anneal_below}")
        stages = self.anneal_stages
        if isinstance(stages, bool) or not isinstance(stages, int) or stages < 1:
            raise ValueError(f"anneal_stages: expected an integer >= 1, got {stages!r}")
        if not 0.0 < float(self.reinit_fraction) <= 1.0:
            raise ValueError(f"reinit_fraction: expected in (0, 1], got {self.reinit_fraction}")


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
    #: () int32 consecutive inconsistent frames (track-loss counter, see FilterConfig).
    lost_frames: Array = 0
    #: (6, 6) regularisation jitter owed from the last resampling (zeros if none): the
    #: next prediction adds N(0, jitter_cov) to the motion noise (see FilterConfig).
    jitter_cov: Array | None = None
    #: (4,) the evidence-shift test's statistics (``shift_test``): frames seen, the
    #: deficit's level and scale (nats per observation) and the CUSUM; zeros at the start.
    shift_stats: Array | None = None


class StepInfo(NamedTuple):
    pose: Array  # (6,)
    pose_cov: Array  # (6, 6)
    ess: Array  # ()
    log_evidence: Array  # () log p(o_t | o_{1:t-1})
    mode_weight: Array  # ()
    resampled: Array  # () bool
    status: Array  # () int32 bit flags
    num_observations: Array  # () int32 detections used


def empty_info(dtype) -> StepInfo:
    """The all-zero StepInfo of a skipped (padding) frame; same structure as ``step``'s."""
    z = jnp.zeros((), dtype)
    return StepInfo(
        pose=jnp.zeros(6, dtype),
        pose_cov=jnp.zeros((6, 6), dtype),
        ess=z,
        log_evidence=z,
        mode_weight=z,
        resampled=jnp.zeros((), bool),
        status=jnp.zeros((), jnp.int32),
        num_observations=jnp.zeros((), jnp.int32),
    )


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
    return FilterState(
        position=positions,
        quat=quats,
        log_weight=log_w,
        key=key,
        lost_frames=jnp.zeros((), jnp.int32),
        jitter_cov=jnp.zeros((6, 6), positions.dtype),
        shift_stats=jnp.zeros((4,), positions.dtype),
    )


def particle_log_likelihoods(
    positions: Array,
    quats: Array,
    frame: Frame,
    scene: Scene,
    obs: ObsParams,
    model: presets.ObservationModel,
    feats: presets.Features | None = None,
) -> tuple[Array, Array]:
    """(N,) log-likelihoods of all particles for one frame, and the observation count.

    ``feats``: the frame's ``presets.prepare`` (computed here if None)."""
    if feats is None:
        feats = presets.prepare(model, frame, scene, obs)
    rotations = jax.vmap(so3.matrix_from_quat)(quats)

    def one(p, r):
        return presets.log_likelihood(model, p, r, frame, feats, scene, obs)

    return jax.vmap(one)(positions, rotations), presets.num_observations(model, frame, feats)


def kernel_bandwidth(num_particles: int, scale: float, dim: int = 6) -> float:
    """``scale`` times the optimal Gaussian-kernel bandwidth for N particles in d dims."""
    return scale * (4.0 / (num_particles * (dim + 2.0))) ** (1.0 / (dim + 4.0))


def jitter_covariance(cov: Array, bandwidth: float) -> Array:
    """The regularisation kernel's covariance h^2 cov (no gradient), or zeros when
    ``cov`` is not finite."""
    c = jax.lax.stop_gradient(cov) * bandwidth**2
    c = 0.5 * (c + c.T)
    return jnp.where(jnp.all(jnp.isfinite(c)), c, jnp.zeros_like(c))


# --------------------------------------------------------------------------- track loss


def has_reference(model: presets.ObservationModel) -> bool:
    """Whether ``model`` runs the track-loss test: ``reference_log_likelihood`` covers
    its point, body and ellipse terms.  The nccs term has no zero-residual peak (an NCC
    of 1 is not what a noisy detection image gives).  The pose term has one, but its
    deficit does not tell a lost track from a clean frame: the single-frame
    reconstruction takes the wrong circle pose often enough that 23 % of clean frames
    lie more than 100 nats below it, and the least deficit of a tail/tip-swapped frame
    was 124 (README, Reliability)."""
    return not (model.pose or model.nccs)


def reference_log_likelihood(
    frame: Frame,
    scene: Scene,
    obs: ObsParams,
    model: presets.ObservationModel,
    feats: presets.Features | None = None,
) -> Array:
    """The log-likelihood of a perfect explanation of the frame: every valid tail, tip
    and body detection, and every weighed ellipse fit, with zero residual (the peak of
    each term's density, outlier mixture included).  Under the noise model the
    log-likelihood at the true pose is this minus half a chi-square with one degree of
    freedom per residual coordinate.

    ``feats``: the frame's ``presets.prepare``, used for the ellipse fits (computed here
    if None).
    """
    ref = jnp.zeros((), obs.sigma_px.dtype)
    sigma = obs.sigma_px
    log_area = jnp.log(scene.image_size[:, 0] * scene.image_size[:, 1])
    log_len = 0.5 * jnp.log(jnp.sum(scene.image_size**2, axis=-1))
    point_peak = -densities.LOG_2PI - 2.0 * jnp.log(sigma)  # (C,)
    if model.robust:
        point_peak = densities.with_outliers(point_peak, obs.outlier_prob, -log_area)
    if model.tail:
        ref += jnp.sum(jnp.where(frame.tail_valid, point_peak, 0.0))
    if model.tip:
        ref += jnp.sum(jnp.where(frame.tip_valid, point_peak, 0.0))
    if model.body is not None:
        body_valid = frame.body_valid
        if model.tip_as_body:
            body_valid = jnp.concatenate([body_valid, frame.tip_valid[:, None]], axis=1)
        if model.body == "fps":
            # (C, M): the ranks of the valid points, 1..m, do not depend on their order.
            std = fps.reference_body_std_px(
                frame.tail_px,
                frame.tail_valid,
                frame.tip_px,
                frame.tip_valid,
                body_valid,
                sigma,
                scene.arc_rad,
            )
            body_peak = -densities.LOG_2PI - 2.0 * jnp.log(std)
        else:
            body_peak = -0.5 * densities.LOG_2PI - jnp.log(sigma)
            if model.robust:
                body_peak = densities.with_outliers(body_peak, obs.outlier_prob, -log_len)
            body_peak = body_peak[:, None]
        ref += jnp.sum(jnp.where(body_valid, body_peak, 0.0))
    if model.ellipse:  # the density's peak (Student t) per camera whose fit is weighed
        fits = ep.prepare_ep(presets.zero_invalid(frame), obs) if feats is None else feats.ellipse
        ref += jnp.sum(jnp.where(fits.ok, fits.log_norm, 0.0))
    return ref


def evidence_deficit(log_evidence: Array, reference: Array, num_observations: Array) -> Array:
    """Nats per observation by which the log-evidence falls short of the reference.

    About 1 (half a chi-square per coordinate, plus the prediction's spread) when the
    predicted cloud explains the detections; ``inf`` when no particle does; 0 when there
    is nothing to explain.
    """
    num = jnp.maximum(num_observations, 1).astype(reference.dtype)
    deficit = (reference - log_evidence) / num
    deficit = jnp.where(jnp.isnan(deficit), jnp.inf, deficit)
    return jnp.where(num_observations > 0, deficit, 0.0)


def keypoints_unexplained(
    positions: Array,
    quats: Array,
    log_weight: Array,
    frame: Frame,
    scene: Scene,
    obs: ObsParams,
    model: presets.ObservationModel,
) -> Array:
    """() bool: the tail or the tip is more likely an outlier than a detection of the
    weighted cloud's needle in every camera where it is valid (at least two cameras), or
    every valid tail and tip detection of the frame is (at least two).

    Detection by detection, the robust mixture's posterior predictive test:
    ``(1 - p) sum_i w_i N(o; proj_i, sigma^2 I) < p / area`` (``p`` the outlier
    probability, ``area`` the image's).  With ``p = 0.05`` and a sharp cloud the boundary
    lies about 4.9 sigma from the predicted pixel.  The test reads ``log_weight``
    normalised or not.
    """
    lw = resampling.normalize(log_weight)[0]
    rotations = jax.vmap(so3.matrix_from_quat)(quats)

    def pixel_logs(p, r):  # one particle: the Gaussian log-density of each keypoint
        view = needle_view(p, r, scene)
        out = []
        for c in range(scene.intrinsics.shape[0]):
            for name, pred in (("tail", view.tail_px), ("tip", view.tip_px)):
                if not getattr(model, name):
                    continue
                obs_px = getattr(frame, f"{name}_px")
                dx = obs_px[c, 0] - pred[c, 0]
                dy = obs_px[c, 1] - pred[c, 1]
                sigma = obs.sigma_px[c]
                ll = -0.5 * (dx * dx + dy * dy) / sigma**2 - densities.LOG_2PI - 2 * jnp.log(sigma)
                out.append(jnp.where(view.in_front[c], ll, -jnp.inf))
        return out

    logs = jax.vmap(pixel_logs)(positions, rotations)
    log_area = jnp.log(scene.image_size[:, 0] * scene.image_size[:, 1])
    counts = {}  # name -> (valid, outliers) over cameras
    j = 0
    for c in range(scene.intrinsics.shape[0]):
        for name in ("tail", "tip"):
            if not getattr(model, name):
                continue
            v = getattr(frame, f"{name}_valid")[c]
            inlier = jnp.log1p(-obs.outlier_prob) + logsumexp(lw + resampling.sanitize(logs[j]))
            outlier = v & ~(inlier >= jnp.log(obs.outlier_prob) - log_area[c])  # NaN: outlier
            nv, no = counts.get(name, (0, 0))
            counts[name] = (nv + v.astype(jnp.int32), no + outlier.astype(jnp.int32))
            j += 1
    if not counts:
        return jnp.zeros((), bool)
    num_valid = sum(nv for nv, _ in counts.values())
    num_outlier = sum(no for _, no in counts.values())
    flag = (num_valid >= 2) & (num_outlier == num_valid)
    for nv, no in counts.values():
        flag |= (nv >= 2) & (no == nv)
    return flag


#: The largest rotation (rad) between the old cloud's best particle and a re-seeded one
#: for a re-seed asked for by the keypoint test alone (``_reseed``; farther re-seeded
#: particles are dropped): a regrasp turns the needle in the gripper by tenths of a
#: radian; a tail/tip swap by about pi, the frame's other circle pose by about 90 deg.
KEYPOINT_RESEED_MAX_RAD = 0.25 * np.pi


#: The evidence-shift test (``shift_test``): frames that set the track's level (running
#: mean) before the test runs; the level's and the scale's exponential forgetting per
#: in-control frame; the CUSUM's allowance and alarm threshold, in scales; the CUSUM's
#: cap (so that it falls back under the threshold within a few frames of the shift's
#: end); the smallest scale (nats per observation).  Chosen on the deficit series of
#: `robust` runs of the `paper` scene (60 frames, N = 300; README, Reliability): no alarm
#: on clean runs, with sigma 2 and 3 px tracked at 1, or with 30 % outliers (48 runs);
#: alarms on the frames after a regrasp while the cloud sits at a wrong pose.
SHIFT_WARMUP_FRAMES = 10
SHIFT_FORGET = 0.05
SHIFT_ALLOWANCE = 1.5
SHIFT_ALARM = 8.0
SHIFT_CAP = 12.0
SHIFT_MIN_SCALE = 0.2


def shift_test(stats: Array, deficit: Array, num_obs: Array) -> tuple[Array, Array]:
    """One frame of the evidence-shift test: (new stats (4,), alarm () bool).

    ``stats`` = [frames, level, scale, cusum].  The first ``SHIFT_WARMUP_FRAMES`` frames
    with detections set the level (mean deficit) and the scale (mean absolute deviation).
    Then a one-sided CUSUM of the standardised excess,
    ``S = clip(S + (deficit - level) / scale - SHIFT_ALLOWANCE, 0, SHIFT_CAP)``, alarms
    while ``S > SHIFT_ALARM`` on the frames whose own excess is above the allowance;
    level and scale follow the deficit (forgetting ``SHIFT_FORGET``) only while ``S``
    is 0, so a lasting shift does not become the level.  A frame without detections
    changes nothing; an infinite deficit (a weight collapse) drives ``S`` to its cap.
    """
    count, level, scale, cusum = stats[0], stats[1], stats[2], stats[3]
    seen = num_obs > 0
    d = jnp.where(jnp.isfinite(deficit), deficit, jnp.asarray(1e6, deficit.dtype))
    warm = count < SHIFT_WARMUP_FRAMES
    n = count + 1.0
    z = (d - level) / jnp.maximum(scale, SHIFT_MIN_SCALE)
    new_cusum = jnp.where(warm, 0.0, jnp.clip(cusum + z - SHIFT_ALLOWANCE, 0.0, SHIFT_CAP))
    rate = jnp.where(warm, 1.0 / n, jnp.where(new_cusum == 0.0, SHIFT_FORGET, 0.0))
    d_level = jnp.minimum(d, level + 10.0 * scale + 10.0)  # a collapse: a bounded step
    new_level = level + rate * (d_level - level)
    new_scale = scale + rate * (jnp.abs(d_level - new_level) - scale)
    new = jnp.stack([n, new_level, new_scale, new_cusum]).astype(stats.dtype)
    # Only a frame that is itself above the allowance: once the deficit is back at the
    # level (a tail/tip swap that ended), the decaying CUSUM no longer flags frames.
    alarm = seen & ~warm & (new_cusum > SHIFT_ALARM) & (z > SHIFT_ALLOWANCE)
    return jnp.where(seen, new, stats), alarm


def _checks_shift(config: FilterConfig) -> bool:
    """Whether the evidence-shift test (``FilterConfig.shift_check``) runs."""
    return config.shift_check and _checks_keypoints(config)


def _checks_keypoints(config: FilterConfig) -> bool:
    """Whether the frame-level keypoint test (``FilterConfig.keypoint_check``) runs."""
    m = config.model
    return config.keypoint_check and m.robust and (m.tail or m.tip) and has_reference(m)


@jax.jit
def _reseed_proposal(frame: Frame, scene: Scene, sigma_px: Array) -> tuple[Prior, Array]:
    """``initialise.prior_from_frame``, jitted on its own: its trace, about half of a
    re-seeding step's, is then made once per process and frame shape and reused by every
    step program that contains it (XLA inlines the call; tracks are unchanged bit for bit)."""
    from jaxneedle import initialise  # initialise imports this module

    return initialise.prior_from_frame(frame, scene, sigma_px)


def _reseed(
    key: Array,
    positions: Array,
    quats: Array,
    log_weight: Array,
    joint_log_weight: Array,
    prev_log_weight: Array,
    frame: Frame,
    scene: Scene,
    params: FilterParams,
    config: FilterConfig,
    num_obs: Array,
    keypoints_off: Array,
    shifted: Array,
) -> tuple[Array, Array, Array, Array]:
    """Sensor resetting (Lenser & Veloso 2000): replace the lowest-weight particles by
    draws from ``prior_from_frame`` of this frame's detections, which share equally the
    mass of their mean likelihood.  Accepted only when the frame could be reconstructed
    and the re-seeded particles explain it well (the best one's evidence deficit at most
    half the flag threshold, their mean likelihood above the old cloud's); otherwise the
    cloud is returned unchanged.

    Returns:
      (positions, quats, normalised log-weights, accepted () bool)
    """
    n = config.num_particles
    n_new = max(1, min(n, int(round(config.reinit_fraction * n))))
    # The proposal is built without derivatives (its Levenberg-Marquardt refinement would
    # be differentiated through otherwise); gradients reach the re-seeded particles
    # through their likelihoods, which set their weights.
    prior, ok = _reseed_proposal(*lax.stop_gradient((frame, scene, params.obs.sigma_px)))
    new_pos, new_quat = sample_prior(key, prior, n_new)
    # The decision is taken under the outlier-robust variant of the model, so that a few
    # outliers (which make a non-robust model's evidence collapse) neither declare a good
    # cloud lost nor let a pose fitted to them take over: (1) the old cloud is lost under
    # the robust model too; (2) the best re-seeded particle explains the frame about as
    # well as a tracked needle does (clean frames: 0.5-2 nats per observation; here at
    # most half the flag threshold); (3) the re-seeded cloud beats the old one.  Where the
    # keypoint test runs (``keypoints_unexplained``, robust models), a frame it or the
    # evidence-shift test (``shift_test``) flagged also counts as lost for (1) (with the
    # re-seeded particles gated, below), and every
    # re-seed, whatever asked for it, needs re-seeded particles that explain the keypoints.
    rmodel = dataclasses.replace(config.model, robust=True)
    rref = reference_log_likelihood(frame, scene, params.obs, rmodel)
    # The old and the re-seeded particles under the robust model in one evaluation (one
    # copy of the likelihood's code in the compiled step, not two).
    both_rll, _ = particle_log_likelihoods(
        jnp.concatenate([positions, new_pos]),
        jnp.concatenate([quats, new_quat]),
        frame,
        scene,
        params.obs,
        rmodel,
    )
    old_rll, new_rll = both_rll[:n], resampling.sanitize(both_rll[n:])
    old_rev = logsumexp(prev_log_weight + resampling.sanitize(old_rll))
    if config.model.robust:
        new_ll = new_rll
    else:
        new_ll, _ = particle_log_likelihoods(
            new_pos, new_quat, frame, scene, params.obs, config.model
        )
        new_ll = resampling.sanitize(new_ll)
    thr = config.inconsistency_nats
    old_lost = evidence_deficit(old_rev, rref, num_obs) > thr
    gate_ok = jnp.ones((), bool)
    if _checks_keypoints(config):
        # Flagged by the keypoint test alone, the old cloud still explains the body points:
        # the needle moved in the gripper (a regrasp), or the detector mistakes the tail
        # or the tip (a tail/tip swap is explained as well by the needle turned over).
        # Only the first is re-seeded, with the re-seeded particles farther than
        # KEYPOINT_RESEED_MAX_RAD from the old cloud's best dropped (the turned-over
        # needle, the frame's other circle pose) and their slots refilled with copies of
        # near ones (a draw with replacement; the near ones stay); without a near one,
        # no re-seed.
        best_old = quats[fastmath.first_argmax(joint_log_weight)]
        angle = jax.vmap(so3.angle_between, (0, None))(new_quat, best_old)
        near = angle <= KEYPOINT_RESEED_MAX_RAD
        # The evidence-shift test's alarm (a lasting shift, the old cloud still explaining
        # the frame under the threshold) is gated the same way.
        gated = (keypoints_off | shifted) & ~old_lost
        any_near = jnp.any(near)
        fill = resampling.get_resampler(config.resampling)(
            jax.random.fold_in(key, 1), jnp.where(near | ~any_near, 0.0, -jnp.inf)
        )
        pick = jnp.where(gated & ~near & any_near, fill, jnp.arange(n_new))
        new_pos, new_quat = new_pos[pick], new_quat[pick]
        new_ll, new_rll = new_ll[pick], new_rll[pick]
        gate_ok = ~gated | any_near
        old_lost |= keypoints_off | shifted
    new_evidence = logsumexp(new_ll) - jnp.log(n_new)  # log mean likelihood
    # The new particles already are draws from (an approximation of) p(x | o_t): they
    # share their mass, (n_new / n) times their mean likelihood, equally; weighting each
    # by p(o_t | x) again would count the frame twice and, on a rig that cannot tell the
    # two circle poses apart in one frame, drop one of them before later frames decide.
    new_lw = jnp.full((n_new,), new_evidence - jnp.log(n), joint_log_weight.dtype)
    new_rev = logsumexp(new_rll) - jnp.log(n_new)
    new_explains = evidence_deficit(jnp.max(new_rll), rref, num_obs) <= 0.5 * thr
    if _checks_keypoints(config):
        new_explains &= ~keypoints_unexplained(
            new_pos, new_quat, jnp.zeros_like(new_rll), frame, scene, params.obs, config.model
        )
    accept = ok & gate_ok & old_lost & new_explains & (new_rev > old_rev)
    idx = jnp.argsort(joint_log_weight)[:n_new]  # the lowest weights
    pos = positions.at[idx].set(new_pos)
    quat = quats.at[idx].set(new_quat)
    lw = joint_log_weight.at[idx].set(new_lw)
    lw = lw - logsumexp(lw)
    return (
        jnp.where(accept, pos, positions),
        jnp.where(accept, quat, quats),
        jnp.where(accept, lw, log_weight),
        accept,
    )


def _consistency(
    lost_frames: Array,
    shift_stats: Array,
    log_z: Array,
    num_obs: Array,
    keypoints_off: Array,
    frame: Frame,
    scene: Scene,
    params: FilterParams,
    config: FilterConfig,
    feats: presets.Features | None = None,
) -> tuple[Array, Array, Array, Array]:
    """The track-loss test: (updated consecutive-inconsistent counter, inconsistent,
    evidence-shift alarm, updated shift statistics).

    ``log_z`` is the frame's log-evidence (-inf on a weight collapse); ``keypoints_off``
    the keypoint test's verdict (``keypoints_unexplained``; False where it does not
    run); ``feats`` the frame's ``presets.prepare``.  Frames without detections leave
    the counter as it is.
    """
    lost_frames = jnp.asarray(lost_frames, jnp.int32)
    no_alarm = jnp.zeros((), bool)
    if not has_reference(config.model):
        return lost_frames, no_alarm, no_alarm, shift_stats
    reference = reference_log_likelihood(frame, scene, params.obs, config.model, feats)
    deficit = evidence_deficit(lax.stop_gradient(log_z), reference, num_obs)
    shifted = no_alarm
    if _checks_shift(config):
        shift_stats, shifted = shift_test(shift_stats, deficit, num_obs)
    inconsistent = (num_obs > 0) & ((deficit > config.inconsistency_nats) | keypoints_off | shifted)
    lost_frames = jnp.where(inconsistent, lost_frames + 1, jnp.where(num_obs > 0, 0, lost_frames))
    return lost_frames, inconsistent, shifted, shift_stats


class _Updated(NamedTuple):
    """A frame half done: predicted, weighted and tested for track loss (``_update``);
    then, optionally, re-seeded (``_apply_reseed``) and finished (``_finish``)."""

    positions: Array
    quats: Array
    log_weight: Array  # normalised, after the update (the prediction's on a collapse)
    joint_log_weight: Array  # log w_prev + log p(o | x), unnormalised
    prev_log_weight: Array
    log_likelihood: Array  # (N,) log p(o | x), sanitised
    ess: Array  # () of log_weight
    ess_full: Array  # () of the one-shot update (before any tempering)
    log_evidence: Array  # 0 on a collapse
    collapse: Array
    num_obs: Array
    lost_frames: Array
    inconsistent: Array
    keypoints_off: Array  # the keypoint test flagged the frame (``keypoints_unexplained``)
    shifted: Array  # the evidence-shift test alarmed (``shift_test``)
    shift_stats: Array  # (4,) the next state's shift statistics
    reinit: Array
    annealed: Array
    key: Array  # the next state's key
    k_resample: Array


def _update(
    state: FilterState,
    frame: Frame,
    scene: Scene,
    params: FilterParams,
    config: FilterConfig,
    batched: bool = False,
) -> _Updated:
    """sampleMotion, probObsModel, normalizeWeights and the track-loss test.

    ``batched`` (static): the caller vmaps this over sequences.  It picks the motion
    noise's faster layout (``motion.sample_motion``'s ``vmapped``) and leaves the
    tempered update of an inconsistent frame (``_apply_temper``) to the caller, which
    runs it only on frames where some sequence needs it (``step_batch``): under ``vmap``
    the cond here would be a select, computed on every frame.
    """
    state = _complete(state)
    key, k_motion, k_resample = jax.random.split(state.key, 3)
    positions, quats = motion.sample_motion(
        k_motion,
        state.position,
        state.quat,
        frame.action,
        params.motion_std,
        state.jitter_cov if config.jitter_scale > 0.0 else None,
        vmapped=batched,
    )
    # The frame's features once, for the likelihood and the track-loss test's reference
    # (the ellipse fits: XLA kept two copies when each computed its own).
    feats = presets.prepare(config.model, frame, scene, params.obs)
    ll, num_obs = particle_log_likelihoods(
        positions, quats, frame, scene, params.obs, config.model, feats
    )
    ll = resampling.sanitize(ll)
    lw_prev, _ = resampling.normalize(state.log_weight)
    joint = lw_prev + ll
    log_z = logsumexp(joint)
    collapse = ~jnp.isfinite(log_z)
    # normalised: joint - log_z, or on a collapse the (normalised) prediction weights
    lw = jnp.where(collapse, lw_prev, joint - jnp.where(collapse, 0.0, log_z))
    keypoints_off = jnp.zeros((), bool)
    if _checks_keypoints(config):  # under the prediction, as the evidence is
        keypoints_off = keypoints_unexplained(
            *lax.stop_gradient((positions, quats, lw_prev)), frame, scene, params.obs, config.model
        )
    lost_frames, inconsistent, shifted, shift_stats = _consistency(
        state.lost_frames,
        state.shift_stats,
        log_z,
        num_obs,
        keypoints_off,
        frame,
        scene,
        params,
        config,
        feats,
    )
    ess_full = resampling.ess(lw)
    u = _Updated(
        positions=positions,
        quats=quats,
        log_weight=lw,
        joint_log_weight=joint,
        prev_log_weight=lw_prev,
        log_likelihood=ll,
        ess=ess_full,
        ess_full=ess_full,
        log_evidence=jnp.where(collapse, 0.0, log_z),
        collapse=collapse,
        num_obs=num_obs,
        lost_frames=lost_frames,
        inconsistent=inconsistent,
        keypoints_off=keypoints_off & inconsistent,
        shifted=shifted,
        shift_stats=shift_stats,
        reinit=jnp.zeros((), bool),
        annealed=jnp.zeros((), bool),
        key=key,
        k_resample=k_resample,
    )
    if _tempers(config) and not batched:
        # A cond, so a consistent frame (every clean one) does none of this work.
        u = lax.cond(_needs_temper(u), lambda u_: _apply_temper(u_, config), _identity, u)
    return u


def _tempers(config: FilterConfig) -> bool:
    """Whether the step includes the tempered update of inconsistent frames."""
    return config.inconsistent_ess_floor > 0.0


def _needs_temper(u: _Updated) -> Array:
    """A frame flagged inconsistent whose weights did not collapse."""
    return u.inconsistent & ~u.collapse


def _apply_temper(u: _Updated, config: FilterConfig) -> _Updated:
    """The tempered update of a frame flagged inconsistent: ``lw_prev + beta ll`` with
    the largest beta that keeps ``inconsistent_ess_floor`` of the prediction's ESS
    (``resampling.tempering_exponent``; the exponent is a constant to gradients)."""
    lw_prev, ll = u.prev_log_weight, u.log_likelihood
    min_ess = config.inconsistent_ess_floor * resampling.ess(lw_prev)
    beta = resampling.tempering_exponent(
        *lax.stop_gradient((lw_prev, ll, min_ess)), _needs_temper(u)
    )
    lw_t = resampling.normalize(lw_prev + beta * ll)[0]
    return u._replace(log_weight=lw_t, ess=resampling.ess(lw_t))


def _resampled_log_weights(log_weight: Array, idx: Array, config: FilterConfig) -> Array:
    """The uniform log-weights of a cloud resampled by ``idx``; with
    ``stop_gradient_resampling`` they carry the gradient of ``log_weight[idx]`` (value
    unchanged)."""
    n = log_weight.shape[0]
    new = jnp.full((n,), -jnp.log(n), log_weight.dtype)
    if config.stop_gradient_resampling:
        picked = log_weight[idx]
        new = new + picked - lax.stop_gradient(picked)
    return new


#: The ESS each stage of an annealed update keeps, as a fraction of N.
ANNEAL_STAGE_ESS = 0.5


def _anneals(config: FilterConfig) -> bool:
    """Whether the step includes the annealed update: it resamples, so a filter told never
    to resample (``ess_threshold`` 0) does not anneal either."""
    return config.anneal_below > 0.0 and config.ess_threshold > 0.0


#: The annealing threshold is at least this many effective particles: an ESS is never
#: below 1, so ``anneal_below`` N alone (1 % of N) would never fire for N <= 100 (a
#: 100-particle cloud met its first frame with an ESS of 1.0-1.3 and was flagged).
ANNEAL_MIN_ESS = 3.0


def anneal_threshold(config: FilterConfig) -> float:
    """The ESS below which a frame's update is annealed (``FilterConfig.anneal_below``)."""
    return max(config.anneal_below * config.num_particles, ANNEAL_MIN_ESS)


def _needs_anneal(u: _Updated, config: FilterConfig) -> Array:
    """A frame whose one-shot update leaves too few effective particles."""
    sharp = u.ess_full < anneal_threshold(config)
    return sharp & ~u.collapse & (u.num_obs > 0)


def _apply_anneal(
    u: _Updated,
    frame: Frame,
    scene: Scene,
    params: FilterParams,
    config: FilterConfig,
    batched: bool = False,
) -> _Updated:
    """The annealed update (``FilterConfig.anneal_below``): from the prediction, stage by
    stage, reweight by ``delta * log p(o | x)``; until the exponents reach 1, resample,
    jitter by N(0, h^2 Sigma) (Sigma the weighted cloud's covariance) and recompute the
    likelihood.  A ``fori_loop`` of ``cond`` s: reverse differentiable, and stages after
    the last needed one do nothing.

    A frame flagged inconsistent by its one-shot evidence may be inconsistent only with a
    broad prediction (few particles near the detections, none wrong): the annealed cloud
    then explains it, its posterior mean log-likelihood within ``inconsistency_nats`` per
    observation of the reference, and the annealed update is kept with the flag cleared.
    Otherwise (a wrong detection that no pose explains) the frame keeps its tempered
    update and its flag.  ``batched``: as in ``_update``."""
    n = config.num_particles
    dtype = u.log_weight.dtype
    resampler = resampling.get_resampler(config.resampling)
    bandwidth = kernel_bandwidth(n, config.jitter_scale if config.jitter_scale > 0.0 else 0.5)
    uniform = jnp.full((n,), -jnp.log(n), dtype)
    min_ess = jnp.asarray(ANNEAL_STAGE_ESS * n, dtype)
    zeros6 = jnp.zeros((6,), dtype)
    key = jax.random.fold_in(u.k_resample, 2)
    last_stage = config.anneal_stages - 1

    def move(s, pos, quat, lw):
        k_idx, k_jit = jax.random.split(jax.random.fold_in(key, s))
        cov = estimate_lib.weighted_estimate(pos, quat, lw).pose_cov
        idx = resampler(k_idx, lw)
        new_lw = _resampled_log_weights(lw, idx, config)
        pos, quat = motion.sample_motion(
            k_jit,
            pos[idx],
            quat[idx],
            zeros6,
            zeros6,
            jitter_covariance(cov, bandwidth),
            vmapped=batched,
        )
        ll, _ = particle_log_likelihoods(pos, quat, frame, scene, params.obs, config.model)
        return pos, quat, new_lw, resampling.sanitize(ll)

    def stage(s, carry):
        def active(c):
            pos, quat, lw, ll, beta = c
            rest = 1.0 - beta
            b = resampling.tempering_exponent(
                *lax.stop_gradient((lw, rest * ll, min_ess)), s < last_stage
            )
            done = b >= 1.0
            lw = resampling.normalize(lw + b * rest * ll)[0]
            beta = jnp.where(done, jnp.ones((), dtype), beta + b * rest)
            pos, quat, lw, ll = lax.cond(
                done, lambda: (pos, quat, lw, ll), lambda: move(s, pos, quat, lw)
            )
            return pos, quat, lw, ll, beta

        return lax.cond(carry[-1] < 1.0, active, lambda c: c, carry)

    start = (u.positions, u.quats, u.prev_log_weight, u.log_likelihood, jnp.zeros((), dtype))
    pos, quat, lw, ll, _ = lax.fori_loop(0, config.anneal_stages, stage, start)
    new = u._replace(
        positions=pos,
        quats=quat,
        log_weight=lw,
        joint_log_weight=lw,
        prev_log_weight=uniform,
        log_likelihood=ll,
        ess=resampling.ess(lw),
        inconsistent=jnp.zeros((), bool),
        keypoints_off=jnp.zeros((), bool),
        shifted=jnp.zeros((), bool),
        lost_frames=jnp.zeros((), jnp.int32),
        annealed=jnp.ones((), bool),
    )
    if not has_reference(config.model):
        return new  # such models never flag a frame
    reference = reference_log_likelihood(frame, scene, params.obs, config.model)
    w = resampling.relative_weights(lw)
    post_ll = jnp.sum(jnp.where(w > 0.0, w * ll, 0.0)) / jnp.sum(w)
    explained = evidence_deficit(lax.stop_gradient(post_ll), reference, u.num_obs) <= (
        config.inconsistency_nats
    )
    if _checks_keypoints(config):
        explained &= ~keypoints_unexplained(
            *lax.stop_gradient((pos, quat, lw)), frame, scene, params.obs, config.model
        )
    # A lasting evidence shift is a verdict on the track, not on this frame's prediction:
    # the annealed cloud fits the frame as well as any (it turned to the wrong pose).
    explained &= ~u.shifted
    keep = ~u.inconsistent | explained
    return jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), new, u)


def _needs_reseed(u: _Updated, config: FilterConfig) -> Array:
    return u.lost_frames >= config.reinit_after


def _apply_reseed(
    u: _Updated, frame: Frame, scene: Scene, params: FilterParams, config: FilterConfig
) -> _Updated:
    """The re-initialisation attempt (``_reseed``) for a cloud found lost."""
    positions, quats, lw, accept = _reseed(
        jax.random.fold_in(u.k_resample, 1),
        u.positions,
        u.quats,
        u.log_weight,
        u.joint_log_weight,
        u.prev_log_weight,
        frame,
        scene,
        params,
        config,
        u.num_obs,
        u.keypoints_off,
        u.shifted,
    )
    # An accepted re-seed starts the CUSUM again (the level and scale stay: the track's).
    restart = u.shift_stats.at[3].set(0.0)
    return u._replace(
        shift_stats=jnp.where(accept, restart, u.shift_stats),
        positions=positions,
        quats=quats,
        log_weight=lw,
        ess=resampling.ess(lw),
        lost_frames=jnp.where(accept, 0, u.lost_frames),
        reinit=accept,
    )


def _finish(u: _Updated, config: FilterConfig) -> tuple[FilterState, StepInfo]:
    """The estimate, effectiveParticles and resampling (with the jitter it owes)."""
    n = config.num_particles
    positions, quats, lw = u.positions, u.quats, u.log_weight
    est = estimate_lib.weighted_estimate(positions, quats, lw)
    ess = u.ess
    do_resample = ess < config.ess_threshold * n
    resampler = resampling.get_resampler(config.resampling)
    no_jitter = jnp.zeros((6, 6), positions.dtype)

    def resample(args):
        pos, q, lw_ = args
        idx = resampler(u.k_resample, lw_)
        new_lw = _resampled_log_weights(lw_, idx, config)
        jitter = no_jitter
        if config.jitter_scale > 0.0:
            jitter = jitter_covariance(est.pose_cov, kernel_bandwidth(n, config.jitter_scale))
        return pos[idx], q[idx], new_lw, jitter

    positions, quats, lw, jitter_cov = lax.cond(
        do_resample, resample, lambda args: (*args, no_jitter), (positions, quats, lw)
    )
    status = (
        jnp.where(u.num_obs == 0, STATUS_NO_DETECTIONS, 0)
        | jnp.where(u.collapse, STATUS_WEIGHT_COLLAPSE, 0)
        | jnp.where(do_resample, STATUS_RESAMPLED, 0)
        | jnp.where(est.bimodal, STATUS_BIMODAL, 0)
        | jnp.where(ess < 0.01 * n, STATUS_LOW_ESS, 0)
        | jnp.where(u.reinit, STATUS_REINITIALISED, 0)
        | jnp.where(u.inconsistent, STATUS_INCONSISTENT, 0)
        | jnp.where(u.annealed, STATUS_ANNEALED, 0)
        | jnp.where(u.keypoints_off, STATUS_KEYPOINTS_UNEXPLAINED, 0)
        | jnp.where(u.shifted & u.inconsistent, STATUS_EVIDENCE_SHIFT, 0)
    ).astype(jnp.int32)
    info = StepInfo(
        pose=est.pose,
        pose_cov=est.pose_cov,
        ess=ess,
        log_evidence=u.log_evidence,
        mode_weight=est.mode_weight,
        resampled=do_resample,
        status=status,
        num_observations=u.num_obs.astype(jnp.int32),
    )
    state = FilterState(positions, quats, lw, u.key, u.lost_frames, jitter_cov, u.shift_stats)
    return state, info


def step(
    state: FilterState, frame: Frame, scene: Scene, params: FilterParams, config: FilterConfig
) -> tuple[FilterState, StepInfo]:
    """One frame of Algorithm 1: predict, update, (re-initialise if the track is lost),
    estimate, resample if needed."""
    frame = presets.zero_invalid(frame)  # a NaN in an invalid slot: finite gradients
    u = _update(state, frame, scene, params, config)
    if _anneals(config):
        u = lax.cond(
            _needs_anneal(u, config),
            lambda u_: _apply_anneal(u_, frame, scene, params, config),
            _identity,
            u,
        )
    if config.reinit_after > 0:
        u = lax.cond(
            _needs_reseed(u, config),
            lambda u_: _apply_reseed(u_, frame, scene, params, config),
            _identity,
            u,
        )
    return _finish(u, config)


def _where_batch(pred: Array, a, b):
    """Per-sequence select between two pytrees with a leading batch axis."""

    def sel(x, y):
        return jnp.where(pred.reshape(pred.shape + (1,) * (x.ndim - 1)), x, y)

    return jax.tree_util.tree_map(sel, a, b)


#: Sequences re-seeded together by ``step_batch`` (``_apply_where_needed``): at most this
#: many in one vmapped call (``jaxneedle.chunked``'s LAPACK limit).
RESEED_CHUNK = 64
#: ``step_batch`` of B >= ANNEAL_GATHER_MIN_BATCH sequences anneals the sequences that
#: need it ``ceil(B / ANNEAL_CHUNKS)`` at a time (``_apply_where_needed``): a frame where a
#: few of them anneal costs one chunk, not the whole batch (B = 1024 sequences of 64
#: particles, where a few anneal on most frames: 16.9 against 57.8 ms per frame in
#: ``bench.bench_batched``), and a frame where all do (a broad prior's first frame) runs
#: ANNEAL_CHUNKS chunks.  Smaller batches anneal the whole batch at once.
ANNEAL_GATHER_MIN_BATCH = 32
ANNEAL_CHUNKS = 8


def _identity(x):
    return x


def _run_chunk(fn, u, frames, scenes, order: Array, count: Array, first, k: int):
    """``u`` with ``fn`` applied to the needing sequences ``order[first:first + k]``
    (those at positions below ``count``), each written back to its place in the batch."""
    b = order.shape[0]
    # Clamped inside the batch: entries before ``first`` are written back unchanged.
    start = jnp.minimum(first, b - k)
    idx = lax.dynamic_slice(order, (start,), (k,))
    pos = start + jnp.arange(k)
    take = (pos >= first) & (pos < count)
    sub_u, sub_f, sub_s = jax.tree_util.tree_map(lambda a: a[idx], (u, frames, scenes))
    new = _where_batch(take, jax.vmap(fn)(sub_u, sub_f, sub_s), sub_u)
    return jax.tree_util.tree_map(lambda a, n: a.at[idx].set(n), u, new)


def _apply_where_needed(fn, need: Array, u, frames, scenes, chunk: int):
    """``_where_batch(need, vmap(fn)(u, frames, scenes), u)``, computed only for the
    sequences that need it, and not at all on a frame where none does.

    ``chunk >= B``: ``fn`` for the whole batch, under one ``cond``.  Otherwise the
    needing sequences are gathered to the front (in batch order) and run ``chunk`` at a
    time, in a ``lax.scan`` over ``ceil(B / chunk)`` chunks, each under a ``cond`` that
    skips the chunks past the last needing sequence; no call holds more than ``chunk``
    sequences.  Reverse differentiable (``cond`` and ``scan``, no ``while``).
    """
    b = need.shape[0]
    k = max(1, min(b, chunk))
    count = jnp.sum(need, dtype=jnp.int32)
    if k == b:

        def whole(u_):
            return _where_batch(need, jax.vmap(fn)(u_, frames, scenes), u_)

        return lax.cond(count > 0, whole, _identity, u)

    def chunks(u_):
        # Sorted only on frames where some sequence needs ``fn``.
        order = jnp.argsort(~need, stable=True)  # the needing sequences first

        def body(carry, c):
            first = c * k

            def one(cur):
                return _run_chunk(fn, cur, frames, scenes, order, count, first, k)

            return lax.cond(first < count, one, _identity, carry), None

        return lax.scan(body, u_, jnp.arange(-(-b // k), dtype=jnp.int32))[0]

    return lax.cond(count > 0, chunks, _identity, u)


def step_batch(
    states: FilterState,
    frames: Frame,
    scenes: Scene,
    params: FilterParams,
    config: FilterConfig,
    mask: Array | None = None,
) -> tuple[FilterState, StepInfo]:
    """``step`` for B sequences at once (leading batch axis on states, frames, scenes).

    ``vmap(step)`` would turn the annealing and re-initialisation ``cond`` s into selects
    and run the expensive annealed update and re-seeding on every frame of every
    sequence; here each runs only for the sequences that need it, gathered into chunks
    (``_apply_where_needed``), and not at all on frames where none does.
    Same values as ``vmap(step)`` (to float32 round-off in a gathered chunk).

    ``mask`` (B,) bool, optional: the sequences whose frame is real.  A padded one never
    asks for the annealed update or the re-seed (its step is discarded by the caller);
    without the mask, a sequence that ended lost would run the re-seed for the whole
    batch on every padded frame.  Where ``mask`` is False the returned step is not
    ``step``'s.
    """
    frames = jax.vmap(presets.zero_invalid)(frames)
    u = jax.vmap(lambda st, fr, sc: _update(st, fr, sc, params, config, batched=True))(
        states, frames, scenes
    )
    real = jnp.ones(u.num_obs.shape, bool) if mask is None else jnp.asarray(mask, bool)
    b = real.shape[0]
    if _tempers(config):
        # Under vmap a cond is a select: tempered on every frame, its eleven reductions
        # over the particles were 3-5 % of a batched step on clean frames (B = 64 x
        # N = 1024, in-process A/B; benchmarks/README.md).
        u = _apply_where_needed(
            lambda a, f, c: _apply_temper(a, config),
            jax.vmap(_needs_temper)(u) & real,
            u,
            frames,
            scenes,
            b,
        )
    if _anneals(config):
        need_anneal = jax.vmap(lambda v: _needs_anneal(v, config))(u) & real
        u = _apply_where_needed(
            lambda a, f, c: _apply_anneal(a, f, c, params, config, batched=True),
            need_anneal,
            u,
            frames,
            scenes,
            -(-b // ANNEAL_CHUNKS) if b >= ANNEAL_GATHER_MIN_BATCH else b,
        )
    if config.reinit_after > 0:
        # RESEED_CHUNK sequences at a time (the candidates' eigh and LM solves are batched
        # LAPACK calls; see jaxneedle.chunked).
        u = _apply_where_needed(
            lambda a, f, c: _apply_reseed(a, f, c, params, config),
            _needs_reseed(u, config) & real,
            u,
            frames,
            scenes,
            RESEED_CHUNK,
        )
    return jax.vmap(lambda v: _finish(v, config))(u)


def _complete(state: FilterState) -> FilterState:
    """A state built by hand without ``jitter_cov`` or ``shift_stats`` gets zeros (nothing
    owed, no frame seen), so that a scan's carry keeps one structure."""
    lead = state.position.shape[:-2]  # () or (B,)
    dtype = state.position.dtype
    if state.jitter_cov is None:
        state = state._replace(jitter_cov=jnp.zeros(lead + (6, 6), dtype))
    if state.shift_stats is None:
        state = state._replace(shift_stats=jnp.zeros(lead + (4,), dtype))
    return state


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
    state = _complete(state)

    def body(carry, xs):
        frame, m = xs

        def skip(c, f):
            return c, empty_info(c.position.dtype)

        return lax.cond(m, lambda c, f: step(c, f, scene, params, config), skip, carry, frame)

    return lax.scan(body, state, (frames, mask))


def _first(tree):
    return jax.tree_util.tree_map(lambda a: a[0], tree)


def run_batch(
    states: FilterState,
    frames: Frame,
    scenes: Scene,
    params: FilterParams,
    config: FilterConfig,
    masks: Array | None = None,
) -> tuple[FilterState, StepInfo]:
    """``run`` for B sequences: states, scenes with a leading batch axis B; frames and
    ``masks`` (B, T, ...).  One ``lax.scan`` over time of ``step_batch``; masked frames
    leave their sequence's state untouched and zero its info, as in ``run``.

    Returns:
      (final states (B, ...), infos (B, T, ...)), as ``vmap(run)``.
    """
    b, t = frames.action.shape[:2]
    if masks is None:
        masks = jnp.ones((b, t), bool)
    states = _complete(states)
    if b == 1:
        # One sequence: ``run`` itself.  Same numbers (the PRNG streams do not depend on
        # vmap); a step vmapped over a batch of one compiles to slower loops.
        final, infos = run(*_first((states, frames, scenes)), params, config, masks[0])
        return jax.tree_util.tree_map(lambda a: a[None], (final, infos))
    frames_t = jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), frames)

    zero_info = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a, (b,) + a.shape), empty_info(states.position.dtype)
    )

    def real(c, f, m):
        new, info = step_batch(c, f, scenes, params, config, m)
        return _where_batch(m, new, c), _where_batch(m, info, zero_info)

    def skip(c, f, m):
        return c, zero_info

    def body(carry, xs):
        # A frame where every sequence is padding is skipped.  The cond also makes XLA
        # materialise this frame's slice of the stacked frames: fused into the particle
        # loops instead, the per-element dynamic slice made a batched step 1.3-1.7x
        # slower than the same step called on an unstacked frame.
        frame, m = xs
        return lax.cond(jnp.any(m), real, skip, carry, frame, m)

    final, infos = lax.scan(body, states, (frames_t, masks.T))
    return final, jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), infos)
