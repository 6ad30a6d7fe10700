"""Differentiability: likelihood gradients vs central finite differences (float64), the
filter's log marginal likelihood, MAP refinement (optax) and noise learning.

Finite differences are the independent reference: for every preset that is
differentiable, the gradient of ``frame_log_likelihood`` with respect to the pose, the
needle radius, the camera intrinsics and ``sigma_px`` is compared, in float64, with
central differences of the same function, at random poses, at rotation angles 0 and pi,
for an edge-on needle and with missing points.  The observations are projected in NumPy
(OpenCV's Rodrigues for the rotation), independently of the library's camera code.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import COMPILE_EVENT, jax_events

import jaxneedle as jn
from jaxneedle import api, initialise, refine
from jaxneedle.learn import learn_noise, log_marginal_likelihood
from jaxneedle.observations.params import default_obs_params
from jaxneedle.refine import (
    negative_log_posterior_frame,
    refine_frame,
    refine_window,
)
from jaxneedle.types import Frame


@pytest.fixture(autouse=True, scope="module")
def _x64():
    """float64 for this module only (a global switch would leak into other modules)."""
    with jax.enable_x64(True):
        yield


#: The presets whose likelihood is a smooth function of pose and parameters (``pose``
#: reconstructs a pose by root selection, ``nccs`` reads an image at rounded pixels).
DIFFERENTIABLE = ("2pt+em", "2pt+em-arc", "1pt+em", "fps", "robust", "1pt+ep", "2pt+ep")
EP_MODELS = ("1pt+ep", "2pt+ep")

CFG = jn.scene_config("paper")
SEQ = jn.simulate(scene="paper", num_frames=2, seed=0).sequence

# Central-difference steps: position (m), rotation (rad), radius (m), K entries (px),
# sigma (px).  Truncation error O(h^2 f''') and rounding O(eps |f| / h) are both far below
# the tolerance for likelihood values of order 10 - 100 at these scales.
H_POSE = np.r_[[1e-7] * 3, [1e-6] * 3]
H_RADIUS = 1e-8
H_K = 1e-5
H_SIGMA = 1e-6
BLOCKS = (slice(0, 3), slice(3, 6), slice(6, 7), slice(7, 16), slice(16, None))


def _scene64():
    return jn.scene_from_sequence(SEQ, dtype=jnp.float64)


def _rodrigues(rotvec) -> np.ndarray:
    rot, _ = cv2.Rodrigues(np.asarray(rotvec, np.float64).reshape(3, 1))
    return rot


def make_frame(pose, rng, *, noise_px=0.7, drop=0.0, num_body=3) -> Frame:
    """Detections of a needle at ``pose`` in the paper scene, projected in NumPy."""
    rot = _rodrigues(pose[3:])
    r, arc = CFG.radius_m, CFG.arc_rad
    angles = np.r_[0.0, arc, arc * rng.uniform(0.05, 0.95, num_body)]
    pts = np.stack([r * np.cos(angles), r * np.sin(angles), 0 * angles], -1) @ rot.T + pose[:3]
    px = []
    for c in range(CFG.num_cameras):
        ext, k = CFG.extrinsics[c], CFG.intrinsics[c]
        cam = pts @ ext[:3, :3].T + ext[:3, 3]
        uvw = cam @ k.T
        px.append(uvw[:, :2] / uvw[:, 2:])
    px = np.stack(px) + rng.normal(0.0, noise_px, (CFG.num_cameras, 2 + num_body, 2))
    valid = rng.uniform(size=px.shape[:2]) >= drop
    valid[0, 0] = True  # keep at least one detection
    return Frame(
        tail_px=jnp.asarray(px[:, 0]),
        tail_valid=jnp.asarray(valid[:, 0]),
        tip_px=jnp.asarray(px[:, 1]),
        tip_valid=jnp.asarray(valid[:, 1]),
        body_px=jnp.asarray(px[:, 2:]),
        body_valid=jnp.asarray(valid[:, 2:]),
        action=jnp.zeros(6),
        image=jnp.zeros((CFG.num_cameras, 1, 1)),
    )


def _random_rotvec(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    q = q if q[0] >= 0 else -q
    angle = 2.0 * np.arccos(np.clip(q[0], -1.0, 1.0))
    axis = q[1:] / max(np.linalg.norm(q[1:]), 1e-12)
    return angle * axis


def _cases():
    rng = np.random.default_rng(7)
    centre = np.asarray(CFG.nominal_pose[:3])
    cases = {}
    for i in range(2):
        b = centre + rng.uniform(-3e-3, 3e-3, 3)
        cases[f"random{i}"] = (np.r_[b, _random_rotvec(rng)], 0.0)
    cases["angle0"] = (np.r_[centre, 0.0, 0.0, 0.0], 0.0)
    cases["angle_pi"] = (np.r_[centre, np.pi, 0.0, 0.0], 0.0)
    cases["angle_pi_oblique"] = (np.r_[centre, 0.0, np.pi / np.sqrt(2), np.pi / np.sqrt(2)], 0.0)
    # Edge-on for camera 0: the needle plane contains camera 0's centre (the origin).
    cases["edge_on"] = (np.r_[0.0, 0.0, 0.07, np.pi / 2, 0.0, 0.0], 0.0)
    cases["edge_on_y"] = (np.r_[2.5e-3, 0.0, 0.07, 0.0, np.pi / 2, 0.0], 0.0)
    cases["missing"] = (np.r_[centre, CFG.nominal_pose[3:]], 0.5)
    return cases


CASES = _cases()


def _unpack(x, scene, params):
    pose = x[:6]
    radius = x[6]
    k = x[7:16].reshape(1, 3, 3)
    k = jnp.concatenate([k, scene.intrinsics[1:]], axis=0)
    sigma = x[16:]
    return pose, scene._replace(radius_m=radius, intrinsics=k), params._replace(sigma_px=sigma)


@functools.partial(jax.jit, static_argnames="model")
def _value_and_grad(x, frame, scene, params, model):
    """Likelihood and its gradient in x = [pose (6), radius, K of camera 0 (9), sigma (C)]."""

    def f(v):
        pose, sc, par = _unpack(v, scene, params)
        return jn.frame_log_likelihood(pose, frame, sc, model, par)

    return jax.value_and_grad(f)(x)


def _central_differences(x, h, frame, scene, params, model) -> np.ndarray:
    """Central differences of the same (compiled) function, one coordinate at a time."""
    fd = np.zeros(x.shape[0])
    for i in range(x.shape[0]):
        e = np.zeros(x.shape[0])
        e[i] = h[i]
        fp = _value_and_grad(jnp.asarray(x + e), frame, scene, params, model)[0]
        fm = _value_and_grad(jnp.asarray(x - e), frame, scene, params, model)[0]
        fd[i] = (float(fp) - float(fm)) / (2.0 * h[i])
    return fd


@pytest.mark.parametrize("model", DIFFERENTIABLE)
def test_frame_gradients_match_finite_differences(model):
    scene = _scene64()
    params = default_obs_params(CFG.num_cameras, 1.0, dtype=jnp.float64)
    c = CFG.num_cameras
    h = np.r_[H_POSE, H_RADIUS, [H_K] * 9, [H_SIGMA] * c]
    rng = np.random.default_rng(3)
    for name, (pose_true, drop) in CASES.items():
        frame = make_frame(pose_true, rng, drop=drop)
        # Evaluate off the truth (a non-zero gradient), 0 / pi angles kept exactly.
        pose = pose_true + np.r_[2e-4, -1e-4, 3e-4, 0.0, 0.0, 0.0]
        x = np.r_[pose, CFG.radius_m, CFG.intrinsics[0].ravel(), [1.3] * c]
        value, grad = _value_and_grad(jnp.asarray(x), frame, scene, params, model)
        grad = np.asarray(grad)
        assert np.isfinite(float(value)), (model, name)
        assert np.all(np.isfinite(grad)), (model, name, grad)
        if model in EP_MODELS and name.startswith("angle"):
            # Face-on the projected ellipse is nearly a circle: its major-axis angle, and
            # so the wrapped EP angle residual, jumps; the likelihood is discontinuous
            # there (finite differences see the jump).  Only finiteness is required.
            continue
        fd = _central_differences(x, h, frame, scene, params, model)
        # Per block (position, rotation, radius, K, sigma: different units), a relative
        # tolerance plus an absolute one at 1e-5 of the block's largest component.  1e-3
        # covers the O(h^2) truncation where the EP ellipse is thin (edge-on); a wrong
        # derivative term is off by O(1).
        for block in BLOCKS:
            atol = 1e-5 * np.max(np.abs(fd[block])) + 1e-9
            np.testing.assert_allclose(
                grad[block], fd[block], rtol=1e-3, atol=atol, err_msg=f"{model} {name}"
            )
    # Nothing valid: log-likelihood 0 and a gradient of exactly 0 (masked terms stay NaN-free).
    none = jnp.zeros((c,), bool)
    empty = frame._replace(tail_valid=none, tip_valid=none, body_valid=jnp.zeros((c, 3), bool))
    value, grad = _value_and_grad(jnp.asarray(x), empty, scene, params, model)
    assert float(value) == 0.0
    np.testing.assert_array_equal(np.asarray(grad), 0.0)


def _nan_where_invalid(frame: Frame) -> Frame:
    """What a detector writes for a missed point: NaN pixels in the invalid slots."""

    def nan(px, valid):
        return jnp.where(valid[..., None], px, jnp.nan)

    return frame._replace(
        tail_px=nan(frame.tail_px, frame.tail_valid),
        tip_px=nan(frame.tip_px, frame.tip_valid),
        body_px=nan(frame.body_px, frame.body_valid),
    )


@pytest.mark.parametrize("model", DIFFERENTIABLE)
def test_nan_in_invalid_slots_changes_neither_value_nor_gradient(model):
    """A device-side frame with NaN where ``*_valid`` is False (built by hand, not by the
    contract, which writes 0.0): the value was always finite (the terms mask with
    ``where``) but the gradient was NaN in every parameter, ``0 * f'(NaN)``.  Now the
    value and the gradient equal those of the same frame with finite garbage there."""
    scene = _scene64()
    params = default_obs_params(CFG.num_cameras, 1.0, dtype=jnp.float64)
    c = CFG.num_cameras
    rng = np.random.default_rng(11)
    pose_true, _ = CASES["random0"]
    frame = make_frame(pose_true, rng, drop=0.0)
    valid = np.ones((c, 5), bool)
    valid[0, 1] = False  # camera 0's tip
    valid[1, 0] = False  # camera 1's tail
    valid[0, 3] = False  # one body point in camera 0
    frame = frame._replace(
        tail_valid=jnp.asarray(valid[:, 0]),
        tip_valid=jnp.asarray(valid[:, 1]),
        body_valid=jnp.asarray(valid[:, 2:]),
    )
    pose = pose_true + np.r_[2e-4, -1e-4, 3e-4, 0.0, 0.0, 0.0]
    x = jnp.asarray(np.r_[pose, CFG.radius_m, CFG.intrinsics[0].ravel(), [1.3] * c])
    v_ref, g_ref = _value_and_grad(x, frame, scene, params, model)
    v_nan, g_nan = _value_and_grad(x, _nan_where_invalid(frame), scene, params, model)
    assert np.all(np.isfinite(np.asarray(g_ref)))
    assert float(v_nan) == float(v_ref)
    np.testing.assert_array_equal(np.asarray(g_nan), np.asarray(g_ref))


# --------------------------------------------------------------------------- marginal


def _small_filter(num_frames=4, num_particles=64, sigma_px=1.0, seed=0):
    sim = jn.simulate(scene="paper", num_frames=num_frames, sigma_px=sigma_px, seed=seed)
    seq = sim.sequence
    opts = api.make_options(seq.num_cameras, "2pt+em", num_particles, seed)
    scene = api.scene_from_sequence(seq, dtype=jnp.float64)
    frames = api.frames_from_sequence(seq, dtype=jnp.float64)
    prior = api.initial_prior(
        seq, api.scene_from_sequence(seq), api.frames_from_sequence(seq), opts
    )
    prior = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), prior)
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), opts.params)
    return seq, opts.config, prior, frames, scene, params


@pytest.mark.slow
def test_log_marginal_likelihood_gradient_without_resampling_matches_fd():
    """Without resampling (ess_threshold 0) the estimate is a smooth function of the
    parameters for a fixed key (reparameterised motion noise), so its gradient must equal
    central differences exactly, and it is the same whether a missed point's slot holds
    the contract's 0 or NaN (a frame built by hand: before ``presets.zero_invalid`` that
    made the score NaN in every parameter).  With resampling the gradient must at least be
    finite: ``test_learn_noise_recovers_sigma_on_a_small_case`` descends it (a NaN
    gradient would leave its sigma NaN); compiling it here too took 41 s of this test's
    70-140 s."""
    _, config, prior, frames, scene, params = _small_filter()
    body_valid = np.asarray(frames.body_valid).copy()
    body_valid[1, 0, 2] = False
    tip_valid = np.asarray(frames.tip_valid).copy()
    tip_valid[2, 1] = False
    frames = frames._replace(tip_valid=jnp.asarray(tip_valid), body_valid=jnp.asarray(body_valid))
    key = jax.random.key(1)
    no_resample = dataclasses.replace(config, ess_threshold=0.0)

    def lml(theta, cfg, fr=frames):
        p = params._replace(
            motion_std=jnp.exp(theta[1]) * jnp.asarray([1e-4] * 3 + [1e-3] * 3),
            obs=params.obs._replace(sigma_px=jnp.full((2,), jnp.exp(theta[0]))),
        )
        return log_marginal_likelihood(p, prior, fr, scene, cfg, key)

    # One compiled program gives the gradient, the values the differences use and both
    # frames' results (the frames an argument, never a constant: one signature).
    value_and_grad = jax.jit(jax.value_and_grad(functools.partial(lml, cfg=no_resample)))

    def f(th):
        return value_and_grad(th, fr=frames)[0]

    theta = jnp.asarray([np.log(1.2), 0.0])
    grad = np.asarray(value_and_grad(theta, fr=frames)[1])
    h = 1e-5
    fd = np.array([(f(theta + h * e) - f(theta - h * e)) / (2 * h) for e in np.eye(2)])
    assert np.all(np.isfinite(grad))
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6)
    value, grad_nan = value_and_grad(theta, fr=jax.vmap(_nan_where_invalid)(frames))
    assert float(value) == float(f(theta))
    np.testing.assert_array_equal(np.asarray(grad_nan), grad)


# --------------------------------------------------------------------------- refinement


def test_refine_frame_lowers_negative_log_posterior():
    """Both optimisers lower the negative log posterior to a stationary point, and without
    a prior they reach the maximum-likelihood pose of the library's independent
    Levenberg-Marquardt solver (``initialise.refine_pose``, same 2pt+em residuals)."""
    scene = _scene64()
    params = default_obs_params(CFG.num_cameras, 1.0, dtype=jnp.float64)
    rng = np.random.default_rng(11)
    pose_true = np.asarray(CFG.nominal_pose)
    frame = make_frame(pose_true, rng, noise_px=1.0)
    start = jnp.asarray(pose_true + np.r_[1e-3, -1e-3, 2e-3, 0.05, -0.04, 0.05])
    cov = jnp.diag(jnp.asarray([2e-3**2] * 3 + [0.1**2] * 3))

    @jax.jit
    def nlp_and_grad(p, prior_cov):
        def nlp(q):
            return negative_log_posterior_frame(
                q, frame, scene, "2pt+em", params, prior_mean=start, prior_cov=prior_cov
            )

        value, grad = jax.value_and_grad(nlp)(p)
        return value, jnp.linalg.norm(grad)

    before, g0 = (float(v) for v in nlp_and_grad(start, cov))
    for optimizer, steps in (("lbfgs", 30), ("adam", 150)):
        refined = refine_frame(
            start, frame, scene, "2pt+em", params, steps, prior_cov=cov, optimizer=optimizer
        )
        after, g1 = (float(v) for v in nlp_and_grad(refined, cov))
        assert after < before - 100.0, (optimizer, before, after)
        # Near a stationary point: the gradient norm drops by orders of magnitude.
        assert g1 < 1e-3 * g0, (optimizer, g0, g1)
    # No prior: maximum likelihood, against Levenberg-Marquardt (Gauss-Newton Hessian).
    ml = np.asarray(refine_frame(start, frame, scene, "2pt+em", params, 40))
    window = jax.tree_util.tree_map(lambda a: a[None], frame)
    lm, _, _ = jax.jit(initialise.refine_pose, static_argnames="iterations")(
        start, window, scene, params.sigma_px, iterations=30
    )
    np.testing.assert_allclose(ml[:3], np.asarray(lm[:3]), atol=1e-7)  # 0.1 um
    np.testing.assert_allclose(ml[3:], np.asarray(lm[3:]), atol=1e-5)  # 10 urad
    zero_cov = jnp.diag(jnp.full(6, 1e6))  # a flat prior: the likelihood alone
    assert (
        float(nlp_and_grad(jnp.asarray(ml), zero_cov)[0])
        <= float(nlp_and_grad(lm, zero_cov)[0]) + 1e-8
    )


def test_eager_refine_frame_compiles_once_per_configuration():
    """Called eagerly, ``refine_frame`` and ``negative_log_posterior_frame`` each run one
    compiled program, reused for other starting poses, frames and priors of the same
    shapes (before, every operation outside the optimiser's loop was dispatched on its
    own, and the loop compiled on every call)."""
    scene = _scene64()
    params = default_obs_params(CFG.num_cameras, 1.0, dtype=jnp.float64)
    rng = np.random.default_rng(5)
    pose_true = np.asarray(CFG.nominal_pose)
    cov = jnp.diag(jnp.asarray([2e-3**2] * 3 + [0.1**2] * 3))
    cases = [
        (
            jnp.asarray(pose_true + rng.normal(0.0, [1e-3] * 3 + [0.03] * 3)),
            make_frame(pose_true, rng),
        )
        for _ in range(3)
    ]

    def run(start, frame):
        refined = refine_frame(start, frame, scene, "2pt+em", params, 8, prior_cov=cov)
        before = negative_log_posterior_frame(start, frame, scene, "2pt+em", params, start, cov)
        after = negative_log_posterior_frame(refined, frame, scene, "2pt+em", params, start, cov)
        return float(before), float(after)

    first = run(*cases[0])
    programs = (
        refine._refine_frame._cache_size(),
        refine._negative_log_posterior_frame._cache_size(),
    )
    assert min(programs) >= 1  # (other tests of this worker may have added their own)
    with jax_events((COMPILE_EVENT,)) as events:
        later = [run(*c) for c in cases[1:]]
    assert events == []
    assert (
        refine._refine_frame._cache_size(),
        refine._negative_log_posterior_frame._cache_size(),
    ) == programs
    assert all(after < before for before, after in [first] + later)


def _window_nlp_numpy(poses, frames, scene, params, motion_std, prior_mean, prior_cov):
    """Independent objective: the library's per-frame likelihood plus the motion and
    prior terms in NumPy (OpenCV Rodrigues)."""
    total = 0.0
    for k in range(poses.shape[0]):
        fr = jax.tree_util.tree_map(lambda a, k=k: a[k], frames)
        total += float(negative_log_posterior_frame(poses[k], fr, scene, "2pt+em", params))
    for k in range(1, poses.shape[0]):
        a = np.asarray(frames.action[k])
        w_b = poses[k, :3] - poses[k - 1, :3] - a[:3]
        rel = _rodrigues(poses[k, 3:]) @ _rodrigues(poses[k - 1, 3:]).T
        w_q = cv2.Rodrigues(rel)[0].ravel() - a[3:]
        total += 0.5 * np.sum((np.r_[w_b, w_q] / motion_std) ** 2)
    rel0 = _rodrigues(poses[0, 3:]) @ _rodrigues(prior_mean[3:]).T
    r0 = np.r_[poses[0, :3] - prior_mean[:3], cv2.Rodrigues(rel0)[0].ravel()]
    total += 0.5 * r0 @ np.linalg.solve(prior_cov, r0)
    return total


def test_refine_window_lowers_negative_log_posterior():
    sim = jn.simulate(scene="paper", motion="moving", num_frames=3, sigma_px=1.0, seed=2)
    seq = sim.sequence
    scene = jn.scene_from_sequence(seq, dtype=jnp.float64)
    frames = jn.frames_from_sequence(seq, dtype=jnp.float64)
    params = default_obs_params(seq.num_cameras, 1.0, dtype=jnp.float64)
    rng = np.random.default_rng(5)
    start = seq.gt_pose + rng.normal(0.0, 1.0, (3, 6)) * np.r_[[3e-4] * 3, [0.01] * 3]
    motion_std = np.r_[[1e-4] * 3, [1e-3] * 3]
    prior_cov = np.diag([1e-3**2] * 3 + [0.03**2] * 3)
    refined = np.asarray(
        refine_window(
            jnp.asarray(start),
            frames,
            scene,
            "2pt+em",
            params,
            jnp.asarray(motion_std),
            jnp.asarray(prior_cov),
            30,
            prior_mean=jnp.asarray(start[0]),
        )
    )
    args = (frames, scene, params, motion_std, start[0], prior_cov)
    before = _window_nlp_numpy(start, *args)
    after = _window_nlp_numpy(refined, *args)
    assert after < before - 10.0, (before, after)


# --------------------------------------------------------------------------- learning


@pytest.mark.slow
def test_learn_noise_recovers_sigma_on_a_small_case():
    """True sigma 1.5 px, start 3.0: the learned value is within 25 % of the truth.

    Tolerance: 30 frames x 2 cameras x (2 + 2 + 3) residual dimensions give ~400
    residuals, about 6 per frame absorbed by the pose; the ML estimate's relative std is
    then ~1 / sqrt(2 * 400) ~ 4 %.  The particle filter adds Monte Carlo noise (200
    particles, reduced by averaging the last iterates) and an upward bias that shrinks
    with N (measured on this scene at 1.5 px with 300 particles: -0.3 % to +8 %).  25 %
    is met with a wide margin by a working estimator, while a broken one (stuck at the
    start of 3.0, diverging, or a wrong-sign gradient) fails.
    """
    # In float32, as a user runs it, not in this module's float64: notebooks/02 makes the
    # same call (another seed and step count), so the two share one compiled program
    # through the suite's compilation cache.
    with jax.enable_x64(False):
        sim = jn.simulate(scene="paper", num_frames=30, sigma_px=1.5, seed=1)
        res = learn_noise(sim.sequence, init_sigma_px=3.0, steps=40, num_particles=200, seed=1)
    assert abs(res.sigma_px / 1.5 - 1.0) < 0.25, res.sigma_px
    assert res.history.sigma_px.shape == (40,)
    assert np.all(np.isfinite(res.history.log_marginal))


def test_learn_noise_rejects_bad_arguments():
    sim = jn.simulate(scene="paper", num_frames=2, seed=0)
    with pytest.raises(ValueError, match="init_sigma_px"):
        learn_noise(sim.sequence, init_sigma_px=-1.0)
    with pytest.raises(ValueError, match="steps"):
        learn_noise(sim.sequence, steps=0)


def test_refinement_rejects_bad_arguments_before_tracing():
    """A bad optimiser, step count or model is refused by the public wrappers, before
    the compiled part is traced: the message names the argument, and nothing is traced
    or compiled."""
    scene = _scene64()
    params = default_obs_params(CFG.num_cameras, 1.0, dtype=jnp.float64)
    pose = jnp.asarray(CFG.nominal_pose)
    frame = make_frame(np.asarray(CFG.nominal_pose), np.random.default_rng(0))
    window = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), frame)
    poses = jnp.stack([pose, pose])
    with jax_events() as events:
        with pytest.raises(ValueError, match=r"^optimizer: expected one of \('lbfgs', 'adam'\)"):
            refine_frame(pose, frame, scene, "2pt+em", params, 5, optimizer="sgd")
        with pytest.raises(ValueError, match=r"^steps: "):
            refine_frame(pose, frame, scene, "2pt+em", params, -1)
        with pytest.raises(ValueError, match=r"^optimizer: "):
            refine_window(poses, window, scene, "2pt+em", params, optimizer="x")
        with pytest.raises(ValueError, match=r"^steps: "):
            refine_window(poses, window, scene, "2pt+em", params, steps=2.5)
        with pytest.raises(ValueError, match=r"^model: expected one of .*got 'nope'"):
            negative_log_posterior_frame(pose, frame, scene, "nope", params)
    assert events == []
