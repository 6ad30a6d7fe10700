"""Public entry points: ``track`` (offline), ``Tracker`` (online), ``track_batch``
(many sequences under ``vmap``) and ``frame_log_likelihood``.

Host-side validation happens here, before anything is traced; the compiled core lives
in ``jaxneedle.filter``.  One compilation per (model, N, shapes): ``track`` scans in
fixed-size chunks of frames, so sequences of different lengths reuse the executable.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxneedle import contract, initialise, motion, sharding
from jaxneedle import filter as pf
from jaxneedle.contract import Sequence, TrackResult
from jaxneedle.motion import default_motion_std
from jaxneedle.observations import nccs, presets
from jaxneedle.observations.params import ObsParams, default_obs_params
from jaxneedle.types import Frame, Scene

#: Library defaults.
DEFAULT_MOTION_STD = (1e-4, 1e-3)  # per frame: position (m), rotation (rad)
DEFAULT_INIT_STD = (2e-3, 0.05)  # around a given init_pose: position (m), rotation (rad)
DEFAULT_CHUNK = 64
#: Consecutive inconsistent frames before re-initialising from the detections, for
#: models with an outlier-robust likelihood (``robust``); ``reinit_after=None`` means this
#: for those models and 0 (off) for the others, where outliers alone make frames
#: inconsistent and a re-initialisation can replace a good cloud by a pose fitted to them.
DEFAULT_REINIT_AFTER = 3
#: Track-loss threshold (``FilterConfig.inconsistency_nats``, nats per observation below
#: the zero-residual reference) of the models whose point and body terms are all
#: Gaussian (``2pt+em``, ``1pt+em``, ``2pt+em-arc``, ``fps``).  Under their noise model a
#: frame's deficit is half a chi-square per observation (about 0.7 on average, at most
#: 2.2 in 3700 clean frames of the paper scene at sigma 0.5-1.5 px with the right
#: ``pixel_sigma``), so 3 is a false alarm in about 1e-7 of the frames of a stereo pair
#: (14 residual coordinates over 10 observations) and 1e-4 of one camera's.  A track lost to
#: a pose that explains the detections almost as well sits at 3-26; the outlier-robust
#: models keep ``FilterConfig``'s 8, whose outlier terms cost about 9 nats each.  With a
#: ``pixel_sigma`` half the real noise about a third of clean frames are flagged: the
#: detections disagree with the noise model.
GAUSSIAN_INCONSISTENCY_NATS = 3.0
#: The track-loss threshold of the ellipse-parameter models (``1pt+ep``, ``2pt+ep``): each
#: weighed ellipse fit counts as one observation.  Chosen under the Gaussian fit density
#: (before the Student t), whose deficit is half a chi-square with five degrees of
#: freedom under the linearised fit covariance, and more for the short arcs' wild fits:
#: clean frames of the paper scene (sigma 0.5-1.5 px, static and moving, N = 1000, 720
#: frames per model) sat at 1.4 on average, 4.5-5.5 at the 99th percentile, at most 13.9,
#: and 3 flagged 5-7 % of them.  Under the t (``benchmarks/ep_flags.py``, 960 other
#: clean frames per model), 8 flags none and 3 flags 18 of ``1pt+ep`` and 1 of
#: ``2pt+ep``; with either, every frame of a tail / tip swap is flagged (README,
#: Reliability).
EP_INCONSISTENCY_NATS = 8.0
#: Tempered update of a frame flagged inconsistent (``FilterConfig.inconsistent_ess_floor``)
#: for the same Gaussian models: the frame's likelihood is raised to the power that keeps
#: half the prediction's ESS.  One wrong detection then moves the cloud a little instead
#: of collapsing it onto the particles that fit the wrong point: in
#: ``benchmarks/start_faults.py`` a body point 100 px off in frame 5 left ``2pt+em``
#: 4.3 deg off (median over 8 seeds, frames 10-39), and one in frame 0 sent it to the
#: look-alike pose (96 deg); tempered, 1.1 and 1.2 deg, the clean run's 1.0.  Frames
#: within the threshold (every clean frame measured) get the full update.
INCONSISTENT_ESS_FLOOR = 0.5
#: Annealed update of a sharp frame (``FilterConfig.anneal_below``), for every model: a
#: frame whose one-shot update would keep fewer than 1 % of N effective particles gets
#: its likelihood in stages, with resampling and jitter between them.  In practice the
#: first frame after a prior around a given ``init_pose``: in
#: ``benchmarks/broad_prior.py`` (8 seeds, N = 5000, frames 10-39) a 3 mm / 0.15 rad
#: prior left ``2pt+em`` 3.9 deg off (median; worst seed 7.1), annealed 0.8 (1.5), as
#: from the automatic start.  There the automatic start never annealed, and a start
#: from a prior annealed its first frame (in one run of 32 also one more frame).
ANNEAL_BELOW = 0.01
DTYPE = jnp.float32
#: The largest seed: ``jax.random.key`` keeps a seed's low 32 bits (without x64).
MAX_SEED = 2**32 - 1


# --------------------------------------------------------------------------- conversion


def scene_from_sequence(seq: Sequence, dtype=DTYPE) -> Scene:
    """The device-side ``Scene`` of a (validated) sequence."""
    return Scene(
        intrinsics=jnp.asarray(seq.intrinsics, dtype),
        extrinsics=jnp.asarray(seq.extrinsics, dtype),
        image_size=jnp.asarray(seq.image_size, dtype),
        radius_m=jnp.asarray(seq.needle_radius, dtype),
        arc_rad=jnp.asarray(seq.needle_arc, dtype),
    )


def _check_images(seq: Sequence, needs_images: bool) -> None:
    if needs_images and seq.detection_image is None:
        raise ValueError(
            "detection_image: the nccs model needs the sequence's detection images "
            "(key detection_image, (T, C, H, W) uint8), got none"
        )


def _images(seq: Sequence, needs_images: bool) -> np.ndarray:
    t, c = seq.num_frames, seq.num_cameras
    if not needs_images:
        return np.zeros((t, c, 1, 1), np.float32)
    _check_images(seq, needs_images)
    return _image_intensities(seq.detection_image)


def _image_intensities(image: np.ndarray) -> np.ndarray:
    """uint8 detection image(s) as the float32 intensities in [0, 1] the model reads."""
    return image.astype(np.float32) / 255.0


def frames_from_sequence(seq: Sequence, needs_images: bool = False, dtype=DTYPE) -> Frame:
    """All frames of a (validated) sequence as one stacked ``Frame`` (leading axis T)."""
    actions = seq.actions if seq.actions is not None else np.zeros((seq.num_frames, 6))
    return Frame(
        tail_px=jnp.asarray(seq.tail, dtype),
        tail_valid=jnp.asarray(seq.tail_valid),
        tip_px=jnp.asarray(seq.tip, dtype),
        tip_valid=jnp.asarray(seq.tip_valid),
        body_px=jnp.asarray(seq.body, dtype),
        body_valid=jnp.asarray(seq.body_valid),
        action=jnp.asarray(actions, dtype),
        image=jnp.asarray(_images(seq, needs_images), dtype),
    )


def frame_at(frames: Frame, t: int) -> Frame:
    """Frame t of stacked frames."""
    return jax.tree_util.tree_map(lambda a: a[t], frames)


# --------------------------------------------------------------------------- options


def _pair(name: str, value, default) -> tuple[float, float]:
    if value is None:
        value = default
    try:
        if isinstance(value, str | bytes) or any(isinstance(v, str | bytes) for v in value):
            raise TypeError("text")
        pos, rot = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected (position_m, rotation_rad), got {value!r}") from None
    if not (math.isfinite(pos) and math.isfinite(rot) and pos >= 0 and rot >= 0):
        raise ValueError(f"{name}: expected two finite values >= 0, got {value!r}")
    if pos > contract.MAX_POSITION_M or rot > math.pi:
        raise ValueError(
            f"{name}: expected a position std <= {contract.MAX_POSITION_M:g} m and a "
            f"rotation std <= pi rad (a wider one is no longer a spread about a pose, and "
            f"overflows float32), got {value!r}"
        )
    return pos, rot


def _not_text(name: str, value) -> None:
    """NumPy turns ``"1.0"`` into 1.0; a number given as text is refused instead."""
    if isinstance(value, str | bytes) or (
        isinstance(value, np.ndarray) and value.dtype.kind in "USO"
    ):
        raise ValueError(f"{name}: expected a number, got {value!r}")


#: The pixel noise stds accepted (px).
PIXEL_SIGMA_RANGE_PX = (1e-3, 1e5)


def _check_sigma(pixel_sigma, num_cameras: int) -> np.ndarray:
    _not_text("pixel_sigma", pixel_sigma)
    try:
        sigma = np.asarray(pixel_sigma, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"pixel_sigma: expected numbers, got {pixel_sigma!r}") from None
    if sigma.ndim > 1 or (sigma.ndim == 1 and sigma.shape[0] != num_cameras):
        raise ValueError(
            f"pixel_sigma: expected a scalar or one value per camera ({num_cameras}), "
            f"got shape {sigma.shape}"
        )
    if not np.all(np.isfinite(sigma)) or np.any(sigma <= 0):
        raise ValueError(f"pixel_sigma: expected finite values > 0, got {pixel_sigma!r}")
    lo, hi = PIXEL_SIGMA_RANGE_PX
    if np.any(sigma < lo) or np.any(sigma > hi):
        raise ValueError(
            f"pixel_sigma: expected values in [{lo:g}, {hi:g}] px (the likelihood's "
            f"squared residuals overflow float32 beyond), got {pixel_sigma!r}"
        )
    return np.broadcast_to(sigma, (num_cameras,))


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def check_seed(seed) -> int:
    """``seed`` as an int in [0, MAX_SEED], else a ValueError naming ``seed``."""
    seed = _check_int("seed", seed, 0)
    if seed > MAX_SEED:  # jax.random.key keeps 32 bits: seed and seed + 2**32 would agree
        raise ValueError(f"seed: expected an integer in [0, {MAX_SEED}], got {seed}")
    return seed


class Options(NamedTuple):
    config: pf.FilterConfig
    params: pf.FilterParams
    init_std: tuple[float, float]
    seed: int


#: ``ObsParams`` fields: shape (``"C"``: one per camera) and the open / closed range
#: of valid values.
_OBS_PARAM_RULES: dict[str, tuple[tuple, str, float, float]] = {
    "sigma_px": (
        ("C",),
        f"[{PIXEL_SIGMA_RANGE_PX[0]:g}, {PIXEL_SIGMA_RANGE_PX[1]:g}]",
        *PIXEL_SIGMA_RANGE_PX,
    ),
    "ep_std": ((5,), "(0, inf)", 0.0, math.inf),
    "pose_std": ((6,), "(0, inf)", 0.0, math.inf),
    "outlier_prob": ((), "[0, 1)", 0.0, 1.0),
    "nccs_gain": ((), "[0, inf)", 0.0, math.inf),
    "nccs_width_px": ((), f"(0, {nccs.MAX_WIDTH_PX:.3g}]", 0.0, nccs.MAX_WIDTH_PX),
    "ep_dof": ((), "(0, inf]", 0.0, math.inf),  # inf: the Gaussian
    "ep_cov_scale": ((), "(0, inf)", 0.0, math.inf),
}


def check_obs_params(obs_params, num_cameras: int, *, values: bool = True) -> ObsParams:
    """Validates user-given observation parameters (host side, before anything is
    traced): an ``ObsParams`` whose fields have the expected shapes and finite values in
    range (``sigma_px`` one per camera).  Returns them as ``DTYPE`` arrays.  With
    ``values=False`` (parameters that are traced) only the type and the shapes are
    checked, and ``obs_params`` is returned as it is.

    Raises:
      ValueError: naming the field, e.g. ``"obs_params.sigma_px: expected shape (2,)
        (one per camera), got (3,)"``.
    """
    if not isinstance(obs_params, ObsParams):
        raise ValueError(
            "obs_params: expected an ObsParams (e.g. from "
            f"jaxneedle.observations.default_obs_params), got {type(obs_params).__name__}"
        )
    out = {}
    for name, (pattern, text, low, high) in _OBS_PARAM_RULES.items():
        field = f"obs_params.{name}"
        given = getattr(obs_params, name)
        if values:
            _not_text(field, given)
            try:
                value = np.asarray(given, np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{field}: expected numbers, got {given!r}") from None
        shape = tuple(num_cameras if d == "C" else d for d in pattern)
        got = value.shape if values else np.shape(given)
        if got != shape:
            per = " (one per camera)" if pattern == ("C",) else ""
            raise ValueError(f"{field}: expected shape {shape}{per}, got {got}")
        if not values:
            continue
        closed_low, closed_high = text[0] == "[", text[-1] == "]"
        allows_inf = closed_high and high == math.inf  # "(0, inf]": inf is a valid value
        ok = (np.isfinite(value) | (allows_inf & (value == math.inf))) & (
            value >= low if closed_low else value > low
        )
        ok &= value <= high if closed_high else value < high
        if not np.all(ok):
            kind = "values" if allows_inf else "finite values"
            raise ValueError(f"{field}: expected {kind} in {text}, got {value.tolist()}")
        out[name] = jnp.asarray(value, DTYPE)
    return ObsParams(**out) if values else obs_params


def make_options(
    num_cameras: int,
    model: str | presets.ObservationModel = "2pt+em",
    num_particles: int = 5000,
    seed: int = 0,
    pixel_sigma=1.0,
    motion_std=None,
    init_std=None,
    resampling: str = "stratified",
    ess_threshold: float = 0.5,
    obs_params: ObsParams | None = None,
    reinit_after: int | None = None,
    keypoint_check: bool = True,
    shift_check: bool = True,
) -> Options:
    """Validate the user's options (host side) and build config and parameters.

    ``reinit_after``: re-initialise from the detections after this many consecutive
    inconsistent frames (``jaxneedle.filter.STATUS_INCONSISTENT``); 0 disables it; None:
    ``DEFAULT_REINIT_AFTER`` for outlier-robust models, else 0.  ``keypoint_check``:
    run the frame-level keypoint test and the evidence-shift test of outlier-robust
    models (``filter.FilterConfig.keypoint_check`` and ``shift_check``);
    ``shift_check=False`` turns off the evidence-shift test alone (it runs only with the
    keypoint test).
    """
    model = presets.get_model(model)
    num_particles = _check_int("num_particles", num_particles, 1)
    seed = check_seed(seed)
    if reinit_after is None:
        reinit_after = DEFAULT_REINIT_AFTER if model.robust else 0
    reinit_after = _check_int("reinit_after", reinit_after, 0)
    for name, flag in (("keypoint_check", keypoint_check), ("shift_check", shift_check)):
        if not isinstance(flag, bool | np.bool_):
            raise ValueError(f"{name}: expected True or False, got {flag!r}")
    if model.robust:
        nats = pf.FilterConfig.inconsistency_nats
    elif model.ellipse:
        nats = EP_INCONSISTENCY_NATS
    else:
        nats = GAUSSIAN_INCONSISTENCY_NATS
    _not_text("ess_threshold", ess_threshold)
    try:
        ess_threshold = float(ess_threshold)
    except (TypeError, ValueError):
        raise ValueError(
            f"ess_threshold: expected a number in [0, 1], got {ess_threshold!r}"
        ) from None
    config = pf.FilterConfig(
        model=model,
        num_particles=num_particles,
        resampling=resampling,
        ess_threshold=ess_threshold,
        reinit_after=reinit_after,
        keypoint_check=bool(keypoint_check),
        shift_check=bool(keypoint_check) and bool(shift_check),
        inconsistency_nats=nats,
        inconsistent_ess_floor=0.0 if model.robust else INCONSISTENT_ESS_FLOOR,
        anneal_below=ANNEAL_BELOW,
    )
    pos, rot = _pair("motion_std", motion_std, DEFAULT_MOTION_STD)
    sigma = _check_sigma(pixel_sigma, num_cameras)
    if obs_params is None:
        obs_params = default_obs_params(num_cameras, sigma, dtype=DTYPE)
    else:
        obs_params = check_obs_params(obs_params, num_cameras)
    params = pf.FilterParams(motion_std=default_motion_std(pos, rot, DTYPE), obs=obs_params)
    return Options(config, params, _pair("init_std", init_std, DEFAULT_INIT_STD), seed)


# --------------------------------------------------------------------------- initialisation


def _first_initialisable_frame(seq: Sequence) -> int:
    return int(_initialisable_frames(seq)[0])


def _initialisable_frames(seq: Sequence) -> np.ndarray:
    """The frames the automatic start can begin from, in order (at least one)."""
    counts = (
        seq.tail_valid.astype(int) + seq.tip_valid.astype(int) + seq.body_valid.sum(axis=2)
    )  # (T, C)
    fits = ((counts >= 5) & seq.tail_valid).any(axis=1)  # an ellipse fit
    # Or the tail and the tip triangulated from two cameras, and a body point
    # (``circle_pose.chord_pose_candidates``).
    ends = (seq.tail_valid & seq.tip_valid).sum(axis=1) >= 2
    chord = ends & seq.body_valid.any(axis=(1, 2))
    frames = np.flatnonzero(fits | chord)
    if frames.size == 0:
        raise ValueError(
            "init_pose: the sequence has no init_pose and no frame in which a camera sees "
            "the tail and at least 5 points, or two cameras see the tail and the tip and "
            "a body point is seen (needed to initialise from the detections)"
        )
    return frames


def _transport_back(prior: pf.Prior, actions: np.ndarray, upto: int) -> pf.Prior:
    """Move a prior from frame ``upto`` to before frame 0 by undoing actions[0..upto]
    (``initialise.back_to_first_frame`` with "before frame 0" as its frame 0).

    The covariances move too: a left rotation perturbation ``exp(d) R`` at frame
    ``upto`` is ``exp(B d) B R`` before frame 0 (B the undoing rotation), so the rotation
    block becomes ``B S B^T`` and its cross term with the position ``S_pr B^T``; the
    replayed actions then rotate it back."""
    dtype = prior.means.dtype
    rows = jnp.asarray(np.concatenate([np.zeros((1, 6)), np.asarray(actions[: upto + 1])]), dtype)
    means = initialise.back_to_first_frame(prior.means, rows, jnp.asarray(upto + 1))
    _, rot_back = initialise.undo_actions(rows, jnp.asarray(upto + 1), dtype)
    t = jnp.zeros((6, 6), dtype).at[:3, :3].set(jnp.eye(3, dtype=dtype)).at[3:, 3:].set(rot_back)
    moved = jnp.einsum("ij,kjl->kil", t, prior.chol)  # T L: a square root of T S T^T
    chol = jax.vmap(motion.psd_cholesky)(jnp.einsum("kij,klj->kil", moved, moved))
    return prior._replace(means=means, chol=chol)


_prior_from_frames_jit = jax.jit(initialise.prior_from_frames)

#: Frames used to sharpen the automatic initialisation (see initialise.prior_from_frames).
DEFAULT_INIT_WINDOW = 10
#: Usable frames the automatic start tries, in order, until one gives a candidate pose.
START_ATTEMPTS = 8


def initial_prior(
    seq: Sequence, scene: Scene, frames: Frame, opts: Options, window: int = DEFAULT_INIT_WINDOW
) -> pf.Prior:
    """The prior: around ``init_pose`` if given, else from the first usable frame
    (its candidates refined over up to ``window`` frames)."""
    pos_std, rot_std = opts.init_std
    if seq.init_pose is not None:
        std = jnp.asarray([pos_std] * 3 + [rot_std] * 3, DTYPE)
        return pf.prior_from_pose(jnp.asarray(seq.init_pose, DTYPE), std)
    # The first usable frame whose detections give a candidate pose (an ellipse fit can
    # fail, a triangulated tail can lie behind a camera), trying up to START_ATTEMPTS.
    tried = _initialisable_frames(seq)[:START_ATTEMPTS]
    for t0 in tried:
        prior, ok = _automatic_prior(seq, scene, frames, opts, int(t0), window)
        if bool(ok):
            return prior
    raise ValueError(
        "init_pose: could not reconstruct a needle pose from the detections of frames "
        f"{', '.join(str(int(t)) for t in tried)} (the first usable ones); pass init_pose"
    )


def _automatic_prior(
    seq: Sequence, scene: Scene, frames: Frame, opts: Options, t0: int, window: int
) -> tuple[pf.Prior, jax.Array]:
    """The automatic start from frame ``t0`` (its window of up to ``window`` frames),
    moved back to before frame 0; and whether any candidate was found."""
    k = max(1, min(window, seq.num_frames - t0))
    win = jax.tree_util.tree_map(lambda a: a[t0 : t0 + k], frames)
    prior, ok = _prior_from_frames_jit(win, scene, opts.params.obs.sigma_px)
    actions = seq.actions if seq.actions is not None else np.zeros((seq.num_frames, 6))
    if t0 > 0 or np.any(actions[0] != 0):
        prior = _transport_back(prior, actions, t0)
    return prior, ok


# --------------------------------------------------------------------------- offline


def _run_chunk_impl(state, frames, mask, scene, params, config):
    return pf.run(state, frames, scene, params, config, mask)


_run_chunk = jax.jit(_run_chunk_impl, static_argnames=("config",))


def _pad_frames(frames: Frame, total: int) -> tuple[Frame, jnp.ndarray]:
    t = frames.action.shape[0]
    pad = total - t

    def padded(a):
        return jnp.concatenate([a, jnp.zeros((pad,) + a.shape[1:], a.dtype)], axis=0)

    mask = jnp.arange(total) < t
    return jax.tree_util.tree_map(padded, frames), mask


@contextlib.contextmanager
def _naming_sequence(index: int):
    """A ValueError about one sequence of a batch says which: ``sequences[2]: ...``."""
    try:
        yield
    except contract.ContractError as err:
        raise contract.ContractError(f"sequences[{index}]: {err}") from None
    except ValueError as err:
        raise ValueError(f"sequences[{index}]: {err}") from None


def _load(sequence) -> Sequence:
    if isinstance(sequence, (str, os.PathLike)):
        return contract.load_sequence(sequence)
    if not isinstance(sequence, Sequence):
        raise ValueError(
            f"sequence: expected a jaxneedle.Sequence or a path to a .npz, got "
            f"{type(sequence).__name__}"
        )
    return contract.validate_sequence(sequence)


def _result_from_infos(infos: pf.StepInfo, t: int, seconds: float, opts: Options) -> TrackResult:
    def host(a):
        return np.asarray(a)[:t]

    return TrackResult(
        pose=host(infos.pose).astype(np.float64),
        pose_cov=host(infos.pose_cov).astype(np.float64),
        ess=host(infos.ess).astype(np.float64),
        log_evidence=host(infos.log_evidence).astype(np.float64),
        mode_weight=host(infos.mode_weight).astype(np.float64),
        resampled=host(infos.resampled).astype(bool),
        status=host(infos.status).astype(np.int32),
        seconds_per_frame=float(seconds),
        model=opts.config.model.name,
        num_particles=opts.config.num_particles,
    )


def track(
    sequence: Sequence | str | os.PathLike,
    model: str | presets.ObservationModel = "2pt+em",
    num_particles: int = 5000,
    seed: int = 0,
    pixel_sigma=1.0,
    motion_std=None,
    init_std=None,
    resampling: str = "stratified",
    ess_threshold: float = 0.5,
    obs_params: ObsParams | None = None,
    chunk_size: int = DEFAULT_CHUNK,
    reinit_after: int | None = None,
    keypoint_check: bool = True,
    shift_check: bool = True,
) -> TrackResult:
    """Track the needle through a whole sequence (Algorithm 1, offline).

    Args:
      sequence: a ``Sequence`` or the path of a sequence ``.npz``.
      model: a preset name (``jaxneedle.PRESETS``) or an ``ObservationModel``.
      num_particles: N.
      seed: PRNG seed (same seed, same machine: bit-identical results).
      pixel_sigma: detection noise std (px), scalar or one per camera.
      motion_std: (position_m, rotation_rad) per-frame motion noise std.
      init_std: (position_m, rotation_rad) prior std around ``init_pose`` (ignored when
        initialising from the detections, which uses the Laplace covariance).  A broad
        prior is fine: the first frame's update is annealed (``ANNEAL_BELOW``).
      resampling: "stratified" (the paper's) or "systematic".
      ess_threshold: resample when ESS < ess_threshold * N.
      obs_params: full observation parameters (overrides ``pixel_sigma``).
      chunk_size: frames per compiled scan chunk.
      reinit_after: re-initialise from the detections after this many consecutive
        inconsistent frames (status bit ``STATUS_INCONSISTENT``; the re-seeded frame has
        ``STATUS_REINITIALISED``); 0 disables it; None (default): 3 for the
        outlier-robust ``robust`` preset, 0 for the others (see ``DEFAULT_REINIT_AFTER``).
      keypoint_check: for outlier-robust models, flag a frame whose tail or tip the
        cloud explains in none of the cameras that see it (status bit
        ``STATUS_KEYPOINTS_UNEXPLAINED``, ``filter.keypoints_unexplained``), and frames
        while the evidence deficit stays above the track's own level (status bit
        ``STATUS_EVIDENCE_SHIFT``, ``filter.shift_test``: a CUSUM that catches a
        regrasp turning the cloud to a wrong pose); both count toward
        ``reinit_after``.  False turns both tests off (with detections much noisier
        than ``pixel_sigma`` the keypoint test fires on chance deviations).  Other
        models never run them.
      shift_check: False turns off the evidence-shift test alone, keeping the keypoint
        test (for a track whose evidence drifts with the view: a slow drift of the
        deficit can raise the CUSUM's alarm on a clean run, README, Reliability).

    Returns:
      A ``TrackResult`` (the contract's result fields).

    Raises:
      ValueError: bad options or sequence (message names the field), before tracing.

    Example:
      >>> import jaxneedle
      >>> sim = jaxneedle.simulate(scene="paper", num_frames=10, seed=0)
      >>> result = jaxneedle.track(sim.sequence, num_particles=500)
      >>> result.pose.shape
      (10, 6)
    """
    seq = _load(sequence)
    opts = make_options(
        seq.num_cameras,
        model,
        num_particles,
        seed,
        pixel_sigma,
        motion_std,
        init_std,
        resampling,
        ess_threshold,
        obs_params,
        reinit_after,
        keypoint_check,
        shift_check,
    )
    chunk_size = _check_int("chunk_size", chunk_size, 1)
    scene = scene_from_sequence(seq)
    frames = frames_from_sequence(seq, opts.config.model.needs_images)
    prior = initial_prior(seq, scene, frames, opts)
    key = jax.random.key(opts.seed)
    state = pf.init(key, prior, opts.config)
    t = seq.num_frames
    n_chunks = -(-t // chunk_size)
    frames_p, mask = _pad_frames(frames, n_chunks * chunk_size)
    chunks = [
        (
            jax.tree_util.tree_map(
                lambda a, i=i: a[i * chunk_size : (i + 1) * chunk_size], frames_p
            ),
            mask[i * chunk_size : (i + 1) * chunk_size],
        )
        for i in range(n_chunks)
    ]
    compiled = _compiled(state, chunks[0][0], chunks[0][1], scene, opts)
    jax.block_until_ready(state)
    start = time.perf_counter()
    infos = []
    for fr, m in chunks:
        state, info = compiled(state, fr, m, scene, opts.params)
        infos.append(info)
    jax.block_until_ready(infos)
    seconds = (time.perf_counter() - start) / t
    infos = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=0), *infos)
    return _result_from_infos(infos, t, seconds, opts)


_COMPILED: dict = {}


def _signature(tree) -> tuple:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return (treedef, tuple((np.shape(x), jnp.result_type(x)) for x in leaves))


def _aot(key, lower):
    """The executable ``lower().compile()`` for ``key``, compiled once per process
    (``_COMPILED``): compiled apart from its first run, so that every run can be timed.
    It takes the function's arguments without the static ones."""
    exe = _COMPILED.get(key)
    if exe is None:
        exe = _COMPILED[key] = lower().compile()
    return exe


def _compiled(state, frames, mask, scene, opts: Options):
    """Ahead-of-time compiled chunk runner, cached per (config, shapes, dtypes)."""
    args = (state, frames, mask, scene, opts.params)
    key = (opts.config, _signature(args))
    return _aot(key, lambda: _run_chunk.lower(*args, opts.config))


def compile_count() -> int:
    """How many chunk executables ``track`` and ``track_batch`` have compiled in this
    process."""
    return len(_COMPILED)


# --------------------------------------------------------------------------- batched


def _pad_body(seq: Sequence, m: int) -> Sequence:
    extra = m - seq.num_body
    if extra == 0:
        return seq
    t, c = seq.num_frames, seq.num_cameras
    return seq._replace(
        body=np.concatenate([seq.body, np.zeros((t, c, extra, 2))], axis=2),
        body_valid=np.concatenate([seq.body_valid, np.zeros((t, c, extra), bool)], axis=2),
    )


def _run_batch_impl(states, frames, masks, scenes, params, config):
    return pf.run_batch(states, frames, scenes, params, config, masks)


_run_batch = jax.jit(_run_batch_impl, static_argnames=("config",))


def _run_batch_sharded_impl(states, frames, masks, scenes, params, config, mesh):
    def per_device(batched, p):
        return _run_batch_impl(*batched, p, config)

    return sharding.map_batch(per_device, mesh)((states, frames, masks, scenes), params)


# One executable per (config, mesh): every device runs the scan on its own slice.
_run_batch_sharded = jax.jit(_run_batch_sharded_impl, static_argnames=("config", "mesh"))


def _compiled_batch(states, frames, masks, scenes, opts: Options, devices: list):
    """Ahead-of-time compiled batch chunk runner, cached per (config, devices, shapes,
    dtypes), as ``_compiled`` for ``track``: no second run of a one-chunk batch to time
    it."""
    args = (states, frames, masks, scenes, opts.params)
    key = ("batch", opts.config, tuple(devices), _signature(args))
    if len(devices) > 1:
        mesh = sharding.batch_mesh(devices)
        return _aot(key, lambda: _run_batch_sharded.lower(*args, opts.config, mesh))
    return _aot(key, lambda: _run_batch.lower(*args, opts.config))


def track_batch(
    sequences,
    model: str | presets.ObservationModel = "2pt+em",
    num_particles: int = 5000,
    seed: int = 0,
    pixel_sigma=1.0,
    motion_std=None,
    init_std=None,
    resampling: str = "stratified",
    ess_threshold: float = 0.5,
    obs_params: ObsParams | None = None,
    chunk_size: int = DEFAULT_CHUNK,
    devices=None,
    reinit_after: int | None = None,
    keypoint_check: bool = True,
    shift_check: bool = True,
) -> list[TrackResult]:
    """Track many sequences at once (``vmap`` over sequences), same options as ``track``.

    Sequences may differ in length and number of body slots (padded and masked); they
    must have the same number of cameras.  Sequence ``b`` uses seed ``seed + b``.
    With several devices (``devices``, default all of ``jax.devices()``) the batch is
    sharded over them (``jax.sharding``, see ``jaxneedle.sharding``; a batch that does
    not divide evenly is padded), and each device runs its slice on its own, with no
    communication (``jax.shard_map``); results equal the single-device run to float32
    round-off.  ``seconds_per_frame`` is the batch wall time divided by the total number
    of frames.  The batch runs as one ``lax.scan`` over time of ``filter.step_batch``:
    resampling is computed for every sequence on every frame (under ``vmap`` its
    ``lax.cond`` is a select), the re-initialisation (``reinit_after`` > 0) only on the
    frames where some sequence has lost its track.
    """
    if isinstance(sequences, Sequence | str | os.PathLike):
        raise ValueError(
            "sequences: expected a list of sequences (Sequence objects or .npz paths), got "
            f"one {type(sequences).__name__}; pass [sequence]"
        )
    seqs = []
    for b, s in enumerate(sequences):
        with _naming_sequence(b):
            seqs.append(_load(s))
    if not seqs:
        raise ValueError("sequences: expected at least one sequence, got none")
    num_cams = {s.num_cameras for s in seqs}
    if len(num_cams) != 1:
        raise ValueError(f"sequences: expected the same number of cameras, got {sorted(num_cams)}")
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices: expected at least one device, got none")
    opts = make_options(
        seqs[0].num_cameras,
        model,
        num_particles,
        seed,
        pixel_sigma,
        motion_std,
        init_std,
        resampling,
        ess_threshold,
        obs_params,
        reinit_after,
        keypoint_check,
        shift_check,
    )
    chunk_size = _check_int("chunk_size", chunk_size, 1)
    if opts.seed + len(seqs) - 1 > MAX_SEED:
        raise ValueError(
            f"seed: sequence b uses seed + b, expected seed <= {MAX_SEED - len(seqs) + 1} "
            f"for {len(seqs)} sequences, got {opts.seed}"
        )
    m = max(s.num_body for s in seqs)
    seqs = [_pad_body(s, m) for s in seqs]
    needs_images = opts.config.model.needs_images
    if (
        needs_images
        and len({s.detection_image.shape[2:] for s in seqs if s.detection_image is not None}) > 1
    ):
        raise ValueError("detection_image: expected the same image size in every sequence")
    for b, seq in enumerate(seqs):  # every host-side check before any start compiles
        with _naming_sequence(b):
            _check_images(seq, needs_images)
            if seq.init_pose is None:
                _first_initialisable_frame(seq)
    t_max = max(s.num_frames for s in seqs)
    total = -(-t_max // chunk_size) * chunk_size
    scenes, frames, masks, states = [], [], [], []
    for b, seq in enumerate(seqs):
        scene = scene_from_sequence(seq)
        with _naming_sequence(b):
            fr = frames_from_sequence(seq, needs_images)
            prior = initial_prior(seq, scene, fr, opts)
        states.append(pf.init(jax.random.key(opts.seed + b), prior, opts.config))
        fr_p, mask = _pad_frames(fr, total)
        scenes.append(scene)
        frames.append(fr_p)
        masks.append(mask)

    def stack(xs):
        return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)

    states, frames, masks, scenes = stack(states), stack(frames), stack(masks), stack(scenes)
    states, frames, masks, scenes = sharding.shard_batch((states, frames, masks, scenes), devices)
    n_chunks = total // chunk_size

    def chunk(i):  # sliced when needed: detection images make the frames large
        sl = slice(i * chunk_size, (i + 1) * chunk_size)
        return jax.tree_util.tree_map(lambda a: a[:, sl], frames), masks[:, sl]

    run_chunk = _compiled_batch(states, *chunk(0), scenes, opts, devices)
    jax.block_until_ready(states)
    start = time.perf_counter()
    infos = []
    for i in range(n_chunks):
        states, info = run_chunk(states, *chunk(i), scenes, opts.params)
        infos.append(info)
    jax.block_until_ready(infos)
    real_frames = sum(s.num_frames for s in seqs)
    seconds = (time.perf_counter() - start) / max(real_frames, 1)
    infos = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=1), *infos)
    return [
        _result_from_infos(
            jax.tree_util.tree_map(lambda a, b=b: a[b], infos), s.num_frames, seconds, opts
        )
        for b, s in enumerate(seqs)
    ]


# --------------------------------------------------------------------------- online


class Estimate(NamedTuple):
    """What ``Tracker.update`` returns (NumPy, host side)."""

    pose: np.ndarray  # (6,)
    pose_cov: np.ndarray  # (6, 6)
    ess: float
    log_evidence: float
    mode_weight: float
    resampled: bool
    status: int


def _step_impl(state, frame, scene, params, config):
    return pf.step(state, frame, scene, params, config)


_step = jax.jit(_step_impl, static_argnames=("config",))

# Where the fields of ``StepInfo`` sit in the online step's packed result.
_PACKED_INFO = (
    ("pose", 0, 6),
    ("pose_cov", 6, 42),
    ("ess", 42, 43),
    ("log_evidence", 43, 44),
    ("mode_weight", 44, 45),
    ("resampled", 45, 46),
    ("status", 46, 47),
)


def _unpack_info(packed) -> Estimate:
    """The ``Estimate`` (float64) of one packed step result (``_PACKED_INFO``)."""
    out = np.asarray(packed, np.float64)
    f = {name: out[a:b] for name, a, b in _PACKED_INFO}
    return Estimate(
        pose=f["pose"],
        pose_cov=f["pose_cov"].reshape(6, 6),
        ess=float(f["ess"][0]),
        log_evidence=float(f["log_evidence"][0]),
        mode_weight=float(f["mode_weight"][0]),
        resampled=bool(f["resampled"][0]),
        status=int(f["status"][0]),
    )


def _online_step_impl(state, frame, scene, params, config):
    """``filter.step`` with its ``StepInfo`` packed into one vector of the pose's
    dtype (layout ``_PACKED_INFO``; the flags and the status bits are small integers,
    exact in float32): one device-to-host copy per frame instead of one per field,
    about 0.25 ms less per update on a CPU."""
    state, info = pf.step(state, frame, scene, params, config)
    dtype = info.pose.dtype
    packed = jnp.concatenate(
        [
            info.pose,
            info.pose_cov.reshape(36),
            jnp.stack(
                [info.ess, info.log_evidence, info.mode_weight, info.resampled, info.status]
            ).astype(dtype),
        ]
    )
    return state, packed


# The Tracker owns its state, so the old particle buffers are donated to the new ones
# (``Tracker.state`` hands out copies).
_online_step = jax.jit(_online_step_impl, static_argnames=("config",), donate_argnums=(0,))


class Tracker:
    """Online tracker: one compiled ``step`` per frame, no retrace across frames.

    Args:
      scene: a ``Sequence`` (its cameras, needle, M and ``init_pose`` are used; its
        detections ignored) or a dict with ``intrinsics``, ``extrinsics``,
        ``image_size``, ``needle_radius``, ``needle_arc``.
      num_body: body-point slots per camera per frame (M); None (default): the
        sequence's M, or 3 for a dict scene.
      init_pose: prior mean; None (default): the sequence's ``init_pose``; without one
        (a dict scene, or a sequence without ``init_pose``) the tracker initialises from
        the first usable detections (pass ``sequence._replace(init_pose=None)`` for that
        with a sequence that has one).
      Other options as in ``track``: ``Tracker(sequence)`` fed
      ``frame_detections(sequence, t)`` gives the estimates of ``track(sequence)`` when
      the sequence has an ``init_pose`` (without one, the online start reads only the
      first usable frame, the offline one a window of frames).

    Models that read images (``nccs``) take each frame's detection image in
    ``update(..., detection_image=...)``; every camera must then have the same
    ``image_size``, as in the sequence contract.

    Example:
      >>> tracker = jaxneedle.Tracker(sim.sequence, num_particles=1000)
      >>> est = tracker.update({"tail": ..., "tail_valid": ..., ...}, action=np.zeros(6))
    """

    def __init__(
        self,
        scene,
        model: str | presets.ObservationModel = "2pt+em",
        num_particles: int = 5000,
        seed: int = 0,
        pixel_sigma=1.0,
        motion_std=None,
        init_pose=None,
        init_std=None,
        num_body: int | None = None,
        resampling: str = "stratified",
        ess_threshold: float = 0.5,
        obs_params: ObsParams | None = None,
        reinit_after: int | None = None,
        keypoint_check: bool = True,
        shift_check: bool = True,
    ):
        self._template = _scene_template(scene, num_body, init_pose)
        self._opts = make_options(
            self._template.num_cameras,
            model,
            num_particles,
            seed,
            pixel_sigma,
            motion_std,
            init_std,
            resampling,
            ess_threshold,
            obs_params,
            reinit_after,
            keypoint_check,
            shift_check,
        )
        sizes = self._template.image_size
        if self._opts.config.model.needs_images and np.any(sizes != sizes[0]):
            raise ValueError(
                f"image_size: model {self._opts.config.model.name!r} reads one detection "
                "image per camera, stacked (C, H, W), so every camera needs the same "
                f"image_size, got {sizes.tolist()}"
            )
        self._scene = scene_from_sequence(self._template)
        self._no_image = np.zeros((self._template.num_cameras, 1, 1), np.dtype(DTYPE))
        self._state: pf.FilterState | None = None
        self.frames_seen = 0

    @property
    def state(self) -> pf.FilterState | None:
        """A copy of the filter state after the last update (None before the first
        usable frame). A copy, because ``update`` reuses the tracker's own buffers."""
        if self._state is None:
            return None
        return jax.tree_util.tree_map(jnp.copy, self._state)

    def reset(self, init_pose=None, init_std=None, *, automatic: bool = False) -> None:
        """Start over: the next ``update`` initialises the filter again (``frames_seen``
        back to 0), e.g. after a regrasp or when the track was lost.

        Args:
          init_pose: (6,) ``[b (m), q (rad)]``, the new prior mean (say, where the
            robot's kinematics put the needle after a handoff); None: the tracker's
            current one (the construction's, or the last reset's).
          init_std: ``(position_m, rotation_rad)``, the new prior's spread; None: keep.
          automatic: drop the prior mean and start from the detections of the next
            usable frame, as a tracker built without ``init_pose``.  That start is
            compiled on first use (call ``warmup`` again before a control loop).

        Raises:
          ValueError: naming ``init_pose`` or ``init_std``; the tracker is unchanged.
        """
        if automatic and init_pose is not None:
            raise ValueError("init_pose: expected None with automatic=True, got a pose")
        template = self._template
        if automatic:
            template = template._replace(init_pose=None)
        elif init_pose is not None:
            _not_text("init_pose", init_pose)
            template = contract.validate_sequence(template._replace(init_pose=init_pose))
        opts = self._opts
        if init_std is not None:
            opts = opts._replace(init_std=_pair("init_std", init_std, DEFAULT_INIT_STD))
        self._template, self._opts = template, opts
        self._state = None
        self.frames_seen = 0

    @property
    def noise(self) -> pf.FilterParams:
        """The noise the next ``update`` assumes: ``motion_std`` (6,) and ``obs`` (an
        ``ObsParams``, ``obs.sigma_px`` (C,)), as set at construction or by
        ``set_noise``."""
        return self._opts.params

    def set_noise(self, pixel_sigma=None, motion_std=None, obs_params=None) -> None:
        """Change the noise the filter assumes, from the next ``update`` on, keeping the
        particle cloud: say, the values ``jaxneedle.learn.learn_noise`` found on a
        recorded sequence, or a larger pixel noise while the detector is unsure.

        The noise is an argument of the compiled step, not part of its configuration:
        nothing is traced or compiled again.  Arguments left as None keep their value.

        Args:
          pixel_sigma: a scalar or one value per camera (px); replaces
            ``obs.sigma_px`` and keeps the other observation parameters.
          motion_std: ``(position_m, rotation_rad)``, the motion noise per frame.
          obs_params: every observation parameter at once (an ``ObsParams``, checked as
            in ``track``); not together with ``pixel_sigma``.

        Raises:
          ValueError: naming the argument or field; the tracker is unchanged.
        """
        if pixel_sigma is not None and obs_params is not None:
            raise ValueError(
                "pixel_sigma: expected None when obs_params is given (obs_params.sigma_px "
                f"sets it), got {pixel_sigma!r}"
            )
        c = self._template.num_cameras
        params = self._opts.params
        if obs_params is not None:
            params = params._replace(obs=check_obs_params(obs_params, c))
        if pixel_sigma is not None:
            sigma = jnp.asarray(_check_sigma(pixel_sigma, c), DTYPE)
            params = params._replace(obs=params.obs._replace(sigma_px=sigma))
        if motion_std is not None:
            pos, rot = _pair("motion_std", motion_std, DEFAULT_MOTION_STD)
            params = params._replace(motion_std=default_motion_std(pos, rot, DTYPE))
        self._opts = self._opts._replace(params=params)

    def _image(self, detection_image) -> np.ndarray:
        model = self._opts.config.model
        if not model.needs_images:
            if detection_image is not None:
                raise ValueError(
                    f"detection_image: model {model.name!r} does not read images (nccs "
                    "does); pass None"
                )
            return self._no_image
        if detection_image is None:
            w, h = (int(v) for v in self._template.image_size[0])
            raise ValueError(
                f"detection_image: model {model.name!r} needs each frame's detection image, "
                f"(C, H, W) uint8 with C={self._template.num_cameras}, H={h}, W={w}, got "
                "none (an all-zero image means no image this frame)"
            )
        image = contract.validate_detection_image(detection_image, self._template.image_size)
        return _image_intensities(image)

    def _frame(self, detections, action, detection_image=None) -> tuple[dict, np.ndarray, Frame]:
        """Validate one frame on the host (NumPy only: nothing is traced or transferred
        here) and build the device-side ``Frame`` from it."""
        c, m = self._template.num_cameras, self._template.num_body
        if not isinstance(detections, dict) and hasattr(detections, "_asdict"):
            detections = detections._asdict()
        if not isinstance(detections, dict):
            raise ValueError(
                "detections: expected a dict or NamedTuple with tail, tail_valid, "
                f"tip, tip_valid, body, body_valid, got {type(detections).__name__}"
            )
        det = contract.validate_detections(detections, c, m, self._template.image_size)
        if action is None:
            act = np.zeros(6)
        else:
            try:
                act = np.array(action, dtype=float)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"action: expected 6 numbers, got {action!r} ({exc})") from None
            if act.shape != (6,) or not np.all(np.isfinite(act)):
                raise ValueError(
                    f"action: expected 6 finite values [dx, dy, dz (m), axis-angle (rad)], "
                    f"got shape {act.shape}"
                    + ("" if act.shape != (6,) else " with non-finite entries")
                )
            contract._check_pose_range("action", act)  # overflows in the float32 step
        dtype = np.dtype(DTYPE)
        frame = Frame(
            tail_px=det["tail"].astype(dtype),
            tail_valid=det["tail_valid"],
            tip_px=det["tip"].astype(dtype),
            tip_valid=det["tip_valid"],
            body_px=det["body"].astype(dtype),
            body_valid=det["body_valid"],
            action=act.astype(dtype),
            image=self._image(detection_image).astype(dtype, copy=False),
        )
        return det, act, frame

    def _first_frame_sequence(self, det: dict, act: np.ndarray) -> Sequence:
        """The one-frame sequence the automatic initialisation reads."""
        one = self._template._replace(
            **{key: value[None] for key, value in det.items()},
            actions=act[None],
            gt_pose=None,
        )
        return contract.validate_sequence(one)

    def warmup(self) -> float:
        """Compile what the first ``update`` runs, on stand-in data, so that no update in
        a control loop waits for the compiler (10-40 s on a CPU; less with the
        compiled-filter cache, ``jaxneedle.xla_cache``).

        Runs the start (the prior around ``init_pose``, or the automatic start from one
        frame's detections, moved back by the frame's action) and one step of a
        throwaway filter.  The tracker itself is untouched: the next ``update`` is still
        its first frame.

        Returns:
          The seconds it took.
        """
        begin = time.perf_counter()
        image = None
        if self._opts.config.model.needs_images:
            w, h = (int(v) for v in self._template.image_size[0])
            image = np.zeros((self._template.num_cameras, h, w), np.uint8)
        # No detections (missing keys: zeros, all invalid, ``contract.validate_detections``)
        # and a non-zero action, so that the automatic start's transport back runs too.
        det, act, frame = self._frame({}, np.full(6, 1e-6), image)
        one = self._first_frame_sequence(det, act)
        frames = frames_from_sequence(one)
        if one.init_pose is not None:
            prior = initial_prior(one, self._scene, frames, self._opts)
        else:  # no candidates from an empty frame, but the same programs
            prior, _ = _automatic_prior(one, self._scene, frames, self._opts, 0, 1)
        state = pf.init(jax.random.key(self._opts.seed), prior, self._opts.config)
        out = _online_step(state, frame, self._scene, self._opts.params, self._opts.config)
        # The copies ``state`` hands out (one small program per leaf; 0.1 s on first use).
        jax.block_until_ready(jax.tree_util.tree_map(jnp.copy, out[0]))
        return time.perf_counter() - begin

    def update(self, detections, action=None, detection_image=None) -> Estimate:
        """Fuse one frame of detections (per-camera arrays, no T axis) and an action (6,).

        ``detection_image``: for models that read images (``nccs``) the frame's
        detection image, (C, H, W) uint8 as one frame of the contract's
        ``detection_image`` (an all-zero image: none this frame); None otherwise.

        Before the first usable frame (no init_pose: a camera must see the tail and >= 5
        points, or two cameras the tail and the tip, with a body point seen) nothing is
        tracked: the prior comes from that frame's detections, so
        earlier actions do not matter, and the returned estimate has status
        ``STATUS_NO_DETECTIONS``, zeros as pose and an infinite covariance.
        """
        det, act, frame = self._frame(detections, action, detection_image)
        if self._state is None:
            one = self._first_frame_sequence(det, act)
            try:
                prior = initial_prior(one, self._scene, frames_from_sequence(one), self._opts)
            except ValueError:
                self.frames_seen += 1
                return Estimate(
                    np.zeros(6),
                    np.full((6, 6), np.inf),
                    0.0,
                    0.0,
                    0.0,
                    False,
                    pf.STATUS_NO_DETECTIONS,
                )
            self._state = pf.init(jax.random.key(self._opts.seed), prior, self._opts.config)
        self._state, packed = _online_step(
            self._state, frame, self._scene, self._opts.params, self._opts.config
        )
        self.frames_seen += 1
        return _unpack_info(packed)


#: ``Tracker``'s body-point slots (M) for a dict scene.
DEFAULT_NUM_BODY = 3


def _scene_template(scene, num_body: int | None, init_pose) -> Sequence:
    """The tracker's one-frame template sequence: ``scene``'s cameras and needle, no
    detections; a ``Sequence`` scene's M and ``init_pose`` are the defaults."""
    if isinstance(scene, Sequence):
        c = scene.num_cameras
        get = scene._asdict().get
        num_body = scene.num_body if num_body is None else num_body
        init_pose = scene.init_pose if init_pose is None else init_pose
    elif isinstance(scene, dict):
        get = scene.get
        try:  # a malformed value is named by the contract's checks below
            c = int(np.shape(get("intrinsics"))[0])
        except (IndexError, ValueError, TypeError):
            c = 0
        num_body = DEFAULT_NUM_BODY if num_body is None else num_body
    else:
        raise ValueError(f"scene: expected a Sequence or a dict, got {type(scene).__name__}")
    num_body = _check_int("num_body", num_body, 0)
    tmpl = Sequence(
        intrinsics=get("intrinsics"),
        extrinsics=get("extrinsics"),
        image_size=get("image_size"),
        needle_radius=get("needle_radius"),
        needle_arc=get("needle_arc"),
        tail=np.zeros((1, c, 2)),
        tail_valid=np.zeros((1, c), bool),
        tip=np.zeros((1, c, 2)),
        tip_valid=np.zeros((1, c), bool),
        body=np.zeros((1, c, num_body, 2)),
        body_valid=np.zeros((1, c, num_body), bool),
        init_pose=init_pose,  # converted (and named when malformed) by the contract
    )
    for key in ("intrinsics", "extrinsics", "image_size", "needle_radius", "needle_arc"):
        if get(key) is None:
            raise ValueError(f"{key}: required in the scene, got none")
    return contract.validate_sequence(tmpl)


# --------------------------------------------------------------------------- likelihood


def _check_valid_pixels_finite(frame: Frame) -> None:
    """A concrete frame whose valid slot holds a NaN or infinite pixel is refused (its
    log-likelihood would be -inf with a NaN gradient); traced frames are not checked.
    ``frames_from_sequence`` never builds one: the contract marks such pixels invalid."""
    for name in ("tail", "tip", "body"):
        px, valid = getattr(frame, f"{name}_px"), getattr(frame, f"{name}_valid")
        if isinstance(px, jax.core.Tracer) or isinstance(valid, jax.core.Tracer):
            continue
        bad = np.asarray(valid, bool)[..., None] & ~np.isfinite(np.asarray(px))
        if np.any(bad):
            where = tuple(int(i) for i in np.argwhere(bad)[0][:-1])
            raise ValueError(
                f"frame.{name}_px: expected finite pixels where {name}_valid is True, got "
                f"{np.asarray(px)[where].tolist()} at index {where}; mark the point invalid "
                "(frames_from_sequence does)"
            )


def frame_log_likelihood(
    pose,
    frame: Frame,
    scene: Scene,
    model: str | presets.ObservationModel = "2pt+em",
    params: ObsParams | None = None,
    pixel_sigma=None,
):
    """log p(o_t | pose) of one pose (6,) for one frame; differentiable (jax.grad) with
    respect to the pose, the scene (radius, intrinsics, ...) and the parameters.

    The noise is ``params`` (an ``ObsParams``, e.g. ``default_obs_params``), or, without
    it, ``pixel_sigma`` (px; None: 1.0) with the other parameters' defaults.

    ``frame`` and ``scene`` are device-side NamedTuples (``frames_from_sequence`` /
    ``frame_at`` / ``scene_from_sequence``); for ``nccs`` the frames must carry the
    detection images (``frames_from_sequence(seq, needs_images=True)``).

    Raises:
      ValueError: a pose that is not (6,), a stacked sequence of frames instead of one,
        camera counts that differ, an ``nccs`` frame without its image, a ``frame`` or
        ``scene`` of another type, a NaN or infinite pixel in a valid slot of a concrete
        frame, both ``params`` and ``pixel_sigma``, or parameters
        of the wrong shape or out of range (the ranges of ``check_obs_params`` and
        ``pixel_sigma``, checked where the values are concrete, not traced).
    """
    model = presets.get_model(model)
    if not isinstance(frame, Frame):
        raise ValueError(
            f"frame: expected a Frame (frame_at(frames_from_sequence(seq), t)), got "
            f"{type(frame).__name__}"
        )
    if not isinstance(scene, Scene):
        raise ValueError(
            f"scene: expected a Scene (scene_from_sequence(seq)), got {type(scene).__name__}"
        )
    pose = jnp.asarray(pose)  # first: a list has no dtype of its own
    pose = pose.astype(jnp.result_type(pose.dtype, jnp.float32))  # integers: float32
    if pose.shape != (6,):
        raise ValueError(
            f"pose: expected shape (6,) [b (m), axis-angle (rad)], got {tuple(pose.shape)}"
        )
    num_cameras = scene.intrinsics.shape[0]
    if np.ndim(frame.tail_px) != 2:
        raise ValueError(
            "frame: expected one frame (tail_px (C, 2)), got tail_px of shape "
            f"{tuple(np.shape(frame.tail_px))}; pick one with frame_at(frames, t)"
        )
    if np.shape(frame.tail_px)[0] != num_cameras:
        raise ValueError(
            f"frame: {np.shape(frame.tail_px)[0]} cameras, the scene has {num_cameras}"
        )
    if model.needs_images and np.shape(frame.image)[1:] == (1, 1):
        raise ValueError(
            "frame: the nccs model needs the detection images; build the frames with "
            "frames_from_sequence(seq, needs_images=True)"
        )
    _check_valid_pixels_finite(frame)
    if params is None:
        pixel_sigma = 1.0 if pixel_sigma is None else pixel_sigma
        if not isinstance(pixel_sigma, jax.core.Tracer):
            _check_sigma(pixel_sigma, num_cameras)
        params = default_obs_params(num_cameras, pixel_sigma, dtype=pose.dtype)
    elif pixel_sigma is not None:
        raise ValueError("pixel_sigma: expected None when params is given (params.sigma_px)")
    else:  # a check only: the caller's params (and dtypes) are used
        traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(params))
        check_obs_params(params, num_cameras, values=not traced)
    return _frame_log_likelihood(model, pose, frame, scene, params)


@functools.partial(jax.jit, static_argnames="model")
def _frame_log_likelihood(model, pose, frame, scene, params):
    """The computation of ``frame_log_likelihood``, after its host-side checks: compiled
    once per model, shapes and dtypes, so an eager call (or ``jax.grad`` of one) runs one
    program instead of dispatching every operation (2pt+ep: 15.5 s for the first eager
    call, then 0.1-0.2 s per call and 0.7 s per gradient, before)."""
    from jaxneedle.geometry import so3

    feats = presets.prepare(model, frame, scene, params)
    return presets.log_likelihood(model, pose[:3], so3.exp(pose[3:]), frame, feats, scene, params)
