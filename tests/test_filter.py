"""The particle filter: resampling, estimates, convergence, compilation, bad frames."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import COMPILE_EVENT, jax_events

import jaxneedle as jn
from jaxneedle import api, contract, metrics, motion, resampling
from jaxneedle import estimate as estimate_lib
from jaxneedle import filter as pf
from jaxneedle.geometry import so3
from jaxneedle.simulator import Faults, simulate

# ----------------------------------------------------------------------------- resampling


@pytest.mark.parametrize("name", ["stratified", "systematic"])
def test_offspring_counts_unbiased(name):
    """Mean offspring count of particle i over seeds equals N w_i within 4 sigma."""
    n, seeds = 50, 4000
    rng = np.random.default_rng(0)
    logw = rng.normal(size=n).astype(np.float32) * 1.5
    w = np.exp(logw - logw.max())
    w /= w.sum()
    fn = resampling.get_resampler(name)
    keys = jax.random.split(jax.random.key(1), seeds)
    idx = np.asarray(jax.jit(jax.vmap(lambda k: fn(k, jnp.asarray(logw))))(keys))
    counts = np.stack([np.bincount(row, minlength=n) for row in idx])
    mean = counts.mean(axis=0)
    # Per-draw count variance is at most N w (1 - N w) + 1/4 for these schemes; use the
    # empirical std, floored, for the bound.
    std = np.maximum(counts.std(axis=0), 0.5) / np.sqrt(seeds)
    assert np.all(np.abs(mean - n * w) <= 4 * std + 1e-3), np.max(np.abs(mean - n * w) / std)


@pytest.mark.parametrize("name", ["stratified", "systematic"])
def test_resampling_edge_cases(name):
    fn = jax.jit(resampling.get_resampler(name))  # one program, not one per operation
    key = jax.random.key(0)
    n = 1000
    # All weight on one particle.
    lw = jnp.full((n,), -jnp.inf).at[17].set(0.0)
    assert np.all(np.asarray(fn(key, lw)) == 17)
    # All weight on the LAST particle: float32 cumsum shortfall must not index past the end.
    lw = jnp.full((n,), -jnp.inf).at[n - 1].set(0.0)
    assert np.all(np.asarray(fn(key, lw)) == n - 1)
    # Many tiny float32 weights whose cumsum falls short of 1.
    lw = jnp.log(jnp.full((n,), 1.0 / n, jnp.float32) * 0.999)
    idx = np.asarray(fn(key, lw))
    assert idx.min() >= 0 and idx.max() <= n - 1
    # NaN and -inf log-weights are never selected; all -inf means uniform.
    lw = jnp.zeros(n).at[:500].set(jnp.nan).at[500:900].set(-jnp.inf)
    idx = np.asarray(fn(key, lw))
    assert idx.min() >= 900
    idx = np.asarray(fn(key, jnp.full((n,), -jnp.inf)))
    assert len(np.unique(idx)) == n  # uniform weights: stratified/systematic keep all


@pytest.mark.parametrize("name", ["stratified", "systematic"])
def test_a_last_uniform_rounding_to_one_never_picks_a_zero_weight_particle(name):
    """(N - 1 + U) / N rounds to 1.0 in float32 for about 6e-5 of keys at N = 2000: such
    a uniform lay past the cdf and went to the last particle even with weight 0.  Keys
    that do it are searched for, and the zero-weight last particle is never picked."""
    n = 2000
    keys = jax.random.split(jax.random.key(0), 200_000)
    if name == "stratified":  # the last stratum's own uniform

        def offset(k):
            return jax.random.uniform(k, (n,))[-1]
    else:  # the shared offset

        def offset(k):
            return jax.random.uniform(k, ())

    u = np.asarray(jax.jit(jax.vmap(offset))(keys), np.float32)
    hits = np.flatnonzero((np.float32(n - 1) + u) / np.float32(n) >= np.float32(1.0))
    assert hits.size > 0  # such keys exist
    lw = np.zeros(n, np.float32)
    lw[-1] = -np.inf
    resampler = jax.jit(resampling.get_resampler(name))
    for k in hits[:3]:
        idx = np.asarray(resampler(keys[k], jnp.asarray(lw)))
        assert not np.any(idx == n - 1)
        assert np.all(np.diff(idx) >= 0) and np.bincount(idx, minlength=n)[n - 2] >= 1


def test_psd_cholesky_matches_numpy_and_handles_zero_axes():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.normal(size=(6, 6))
        a = a @ a.T + 1e-3 * np.eye(6)
        got = np.asarray(motion.psd_cholesky(jnp.asarray(a, jnp.float32)), np.float64)
        want = np.linalg.cholesky(a)
        np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-4 * np.abs(want).max())
    # A motion std of 0 on one axis: a zero column, not NaN; NaN input stays visible.
    a = jnp.diag(jnp.asarray([1e-8, 0.0, 1e-8, 1e-6, 1e-6, 0.0]))
    np.testing.assert_allclose(np.asarray(motion.psd_cholesky(a)), np.sqrt(np.asarray(a)))
    assert np.isnan(np.asarray(motion.psd_cholesky(jnp.full((6, 6), jnp.nan)))).any()
    # The motion noise is differentiated w.r.t. motion_std (noise learning): finite
    # gradients with a zero-std axis too.
    std = jnp.asarray([1e-3, 0.0, 1e-3, 1e-2, 1e-2, 1e-2])
    jit = 1e-8 * jnp.eye(6).at[1, 1].set(0.0)
    grad = jax.grad(lambda s: jnp.sum(motion.psd_cholesky(jnp.diag(s * s) + jit)))(std)
    assert np.all(np.isfinite(np.asarray(grad)))


def test_ess_from_log_weights():
    assert float(resampling.ess(jnp.zeros(100))) == pytest.approx(100.0, rel=1e-5)
    lw = jnp.full((100,), -jnp.inf).at[3].set(5.0)
    assert float(resampling.ess(lw)) == pytest.approx(1.0, rel=1e-5)
    w = np.array([0.5, 0.25, 0.25])
    assert float(resampling.ess(jnp.log(jnp.asarray(w)) + 7.0)) == pytest.approx(
        1.0 / np.sum(w**2), rel=1e-5
    )


# ----------------------------------------------------------------------------- estimate


def _quat(omega):
    return so3.quat_from_axis_angle(jnp.asarray(omega, jnp.float32))


def test_markley_mean_symmetric_cloud_sign_and_pi():
    centre = np.array([0.3, -1.2, 0.5])
    q0 = _quat(centre)
    offsets = 0.2 * np.concatenate([np.eye(3), -np.eye(3)])
    qs = jnp.stack([so3.quat_multiply(_quat(d), q0) for d in offsets])
    signs = jnp.asarray([1, -1, 1, -1, -1, 1], jnp.float32)[:, None]
    m = so3.markley_mean(qs * signs, jnp.ones(6))
    assert float(so3.angle_between(m, q0)) < 1e-5
    # Near pi: rotations of angle pi - 0.05 and about the same axis at -(pi - 0.05) + ...
    axis = np.array([0.0, 0.0, 1.0])
    a = _quat(axis * (np.pi - 0.05))
    b = _quat(-axis * (np.pi - 0.05))  # = rotation by pi + 0.05: mean is the rotation by pi
    m = so3.markley_mean(jnp.stack([a, b]), jnp.ones(2))
    assert float(so3.angle_between(m, _quat(axis * np.pi))) < 1e-4


def test_estimate_dominant_mode_not_average():
    """Two clouds 60 deg apart: the estimate is the heavier one and mode_weight its mass."""
    rng = np.random.default_rng(0)
    n = 400
    mode_a = np.array([0.0, 0.0, 0.0])
    mode_b = np.array([np.pi / 3, 0.0, 0.0])
    qs, pos, lw = [], [], []
    for i in range(n):
        base = mode_a if i < 300 else mode_b
        qs.append(so3.quat_multiply(_quat(rng.normal(size=3) * 0.01), _quat(base)))
        pos.append(rng.normal(size=3) * 1e-4)
        lw.append(0.0)
    est = estimate_lib.weighted_estimate(
        jnp.asarray(np.array(pos), jnp.float32), jnp.stack(qs), jnp.asarray(lw, jnp.float32)
    )
    assert bool(est.bimodal)
    assert float(est.mode_weight) == pytest.approx(0.75, abs=1e-3)
    err = so3.angle_between(so3.quat_from_axis_angle(est.pose[3:]), _quat(mode_a))
    assert float(err) < np.radians(1.0)
    # Unimodal cloud: everything is averaged, mode_weight 1.
    est1 = estimate_lib.weighted_estimate(
        jnp.asarray(np.array(pos[:300]), jnp.float32), jnp.stack(qs[:300]), jnp.zeros(300)
    )
    assert not bool(est1.bimodal)
    assert float(est1.mode_weight) == 1.0
    # The covariance of the unimodal cloud matches its sample covariance.
    sd = np.sqrt(np.diag(np.asarray(est1.pose_cov)))
    assert np.allclose(sd[3:], 0.01, rtol=0.25) and np.allclose(sd[:3], 1e-4, rtol=0.25)


def test_a_cloud_of_identical_particles_is_never_bimodal():
    """All particles at one orientation: the 2-means' dots with its two seeds tie up to
    round-off, one cluster can come out empty, and its centre used to become the zero
    vector, 90 deg from every normal (a false second mode in some of these clouds;
    ``track(seq, num_particles=1)`` flagged frames bimodal)."""
    rng = np.random.default_rng(0)
    quats = jax.vmap(_quat)(rng.normal(size=(100, 3)))
    for n in (1, 7, 64, 299):
        clouds = jnp.repeat(quats[:, None, :], n, axis=1)
        weights = jnp.full((len(quats), n), 1.0 / n)
        in_dom, dom_weight, bimodal = jax.jit(jax.vmap(estimate_lib.split_modes))(clouds, weights)
        assert not bool(jnp.any(bimodal)), int(jnp.sum(bimodal))
        assert bool(jnp.all(in_dom)) and bool(jnp.all(dom_weight == 1.0))


def _split_reference(normals: np.ndarray, w: np.ndarray) -> tuple[bool, float]:
    """Float64 NumPy statement of ``estimate.split_modes`` (weighted 2-means on the
    normals from the heaviest particle and the significant one least aligned with it;
    two modes when the centres are farther apart than 0.02 rad and than 4 times the
    larger cluster's RMS angle to its own centre): (bimodal, dominant weight)."""
    m_a = normals[np.argmax(w)]
    significant = w > 1e-4 * w.max()
    m_b = normals[np.argmax(np.where(significant, -(normals @ m_a), -np.inf))]
    for _ in range(estimate_lib.KMEANS_ITERATIONS):
        in_a = normals @ m_a >= normals @ m_b
        m_a = (w[in_a] @ normals[in_a]) / np.linalg.norm(w[in_a] @ normals[in_a])
        m_b = (w[~in_a] @ normals[~in_a]) / np.linalg.norm(w[~in_a] @ normals[~in_a])
    in_a = normals @ m_a >= normals @ m_b
    spreads = [
        np.sqrt(w[m] @ np.arccos(np.clip(normals[m] @ c, -1, 1)) ** 2 / w[m].sum())
        for m, c in ((in_a, m_a), (~in_a, m_b))
    ]
    sep = np.arccos(np.clip(m_a @ m_b, -1, 1))
    bimodal = sep > estimate_lib.MIN_MODE_SEPARATION_RAD and sep > (
        estimate_lib.SEPARATION_IN_SPREADS * max(spreads)
    )
    mass_a = w[in_a].sum() / w.sum()
    return bool(bimodal), float(max(mass_a, 1 - mass_a)) if bimodal else 1.0


def test_split_modes_matches_a_float64_reference_across_the_separation_threshold():
    """Two clusters of needle normals (0.7 and 0.3 of the weight, 0.01 rad RMS spread)
    at separations on both sides of the split's threshold: ``split_modes`` (float32,
    each particle's angle to its own cluster's centre) decides as the float64 reference
    does, and finds two modes exactly where the reference does."""
    rng = np.random.default_rng(3)
    n_a, n_b = 140, 60
    z = np.array([0.0, 0.0, 1.0])
    outcomes = []
    # Closest to the threshold: separation / (4 x spread) = 0.86 and 1.06 (0.035 and 0.04
    # here), far from float32 round-off.
    for sep in np.linspace(0.01, 0.09, 17):
        centre_b = np.array([np.sin(sep), 0.0, np.cos(sep)])
        tilt = rng.normal(size=(n_a + n_b, 2)) * 0.01 / np.sqrt(2)  # 0.01 rad RMS angle
        centres = np.concatenate([np.tile(z, (n_a, 1)), np.tile(centre_b, (n_b, 1))])
        normals = centres + np.concatenate([tilt, np.zeros((n_a + n_b, 1))], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        w = np.concatenate([np.full(n_a, 0.7 / n_a), np.full(n_b, 0.3 / n_b)])
        w *= 1 + 0.01 * rng.random(n_a + n_b)
        # The quaternion that turns z onto each normal (its third rotation column).
        axis = np.cross(z, normals)
        angle = np.arccos(np.clip(normals[:, 2], -1, 1))
        rotvec = axis / np.linalg.norm(axis, axis=1, keepdims=True) * angle[:, None]
        quats = jax.vmap(so3.quat_from_axis_angle)(jnp.asarray(rotvec, jnp.float32))
        want_bimodal, want_weight = _split_reference(normals, w)
        got = jax.jit(estimate_lib.split_modes)(quats, jnp.asarray(w, jnp.float32))
        assert bool(got[2]) == want_bimodal, sep
        assert float(got[1]) == pytest.approx(want_weight, abs=1e-5), sep
        outcomes.append(want_bimodal)
    assert any(outcomes) and not all(outcomes)


# ----------------------------------------------------------------------------- convergence


def test_static_stereo_convergence_40_seeds():
    """Issue 3: 2pt+em, N=2000, sigma 1 px, static stereo paper scene, 30 frames:
    position < 1 mm and rotation < 3 deg at the end in >= 95% of 40 seeds (measured:
    40/40).  The 1/2-circle needle has a look-alike turned 180 deg about its tail-tip
    diameter (same tail, tip and ellipse), which 2pt+em's Sampson term cannot tell
    apart; the automatic start separates them with arc-aware window residuals."""
    sims = [
        simulate(scene="paper", motion="static", num_frames=30, sigma_px=1.0, seed=100 + i)
        for i in range(40)
    ]
    results = jn.track_batch([s.sequence for s in sims], model="2pt+em", num_particles=2000)
    ok = []
    for s, r in zip(sims, results, strict=True):
        e = metrics.pose_errors(r.pose, s.sequence.gt_pose)
        ok.append(e["position_mm"][-1] < 1.0 and e["rotation_deg"][-1] < 3.0)
        assert np.all(np.isfinite(r.pose)) and np.all(np.isfinite(r.pose_cov))
    assert np.mean(ok) >= 0.95, f"converged in {np.mean(ok):.0%} of 40 seeds"


def test_window_residuals_use_the_requested_body_term_in_every_frame():
    """Regression: an inner function once shadowed ``body``, so frames after the first
    (and the whole LM refinement) silently used Sampson distances.  For the look-alike
    pose the arc residual must be larger than the Sampson one in EVERY frame."""
    from jaxneedle import initialise

    sim = simulate(scene="paper", motion="moving", num_frames=6, sigma_px=0.5, seed=7)
    seq = sim.sequence
    scene, frames = api.scene_from_sequence(seq), api.frames_from_sequence(seq)
    sigma = jnp.full((seq.num_cameras,), 0.5)
    gt = jnp.asarray(seq.gt_pose[0], jnp.float32)
    twin_rot = so3.exp(gt[3:]) @ jnp.diag(jnp.asarray([1.0, -1.0, -1.0]))
    per_frame = {}
    for body in ("sampson", "arc"):
        r = initialise.window_residuals(gt[:3], twin_rot, frames, scene, sigma, body)
        per_frame[body] = np.sum(np.asarray(r).reshape(6, -1) ** 2, axis=1)
    assert np.all(per_frame["arc"] > per_frame["sampson"] + 10.0), per_frame
    # The refinement's reported cost is the arc cost of the pose it returns.
    pose, cost, _ = initialise.refine_pose(gt, frames, scene, sigma, iterations=3, body="arc")
    r = initialise.window_residuals(pose[:3], so3.exp(pose[3:]), frames, scene, sigma, "arc")
    np.testing.assert_allclose(float(cost), float(jnp.sum(r**2)), rtol=1e-3)
    with pytest.raises(ValueError, match="body"):
        first = jax.tree_util.tree_map(lambda a: a[0], frames)
        initialise.frame_residuals(gt[:3], so3.exp(gt[3:]), first, scene, sigma, "ellipse")


# ----------------------------------------------------------------------------- compilation


def test_no_recompile_for_other_lengths_and_seeds():
    a = simulate(scene="paper", motion="moving", num_frames=12, seed=1, include_init_pose=True)
    b = simulate(scene="paper", motion="moving", num_frames=19, seed=2, include_init_pose=True)
    api.track(a.sequence, num_particles=64, chunk_size=8)
    before = api.compile_count()
    api.track(b.sequence, num_particles=64, chunk_size=8, seed=5)
    api.track(a.sequence, num_particles=64, chunk_size=8, seed=6, pixel_sigma=2.0)
    assert api.compile_count() == before


def test_tracker_update_does_not_retrace():
    sim = simulate(scene="paper", motion="moving", num_frames=6, seed=3, include_init_pose=True)
    seq = sim.sequence
    tracker = jn.Tracker(seq, num_particles=64, init_pose=seq.init_pose)
    tracker.update(contract.frame_detections(seq, 0), seq.actions[0])
    size = api._online_step._cache_size()
    assert size >= 1
    for t in range(1, 6):
        est = tracker.update(contract.frame_detections(seq, t), seq.actions[t])
        assert np.all(np.isfinite(est.pose))
    assert api._online_step._cache_size() == size


def test_tracker_online_equals_offline_track():
    """Online ``Tracker.update`` frame by frame and offline ``track`` run the same step
    on the same key stream: identical estimates.  ``Tracker(sequence)`` takes the
    sequence's M (5 here, not the dict scenes' 3) and its init_pose."""
    sim = simulate(
        scene="paper", motion="moving", num_frames=12, seed=3, num_body=5, include_init_pose=True
    )
    seq = sim.sequence
    offline = jn.track(seq, num_particles=128, seed=4, chunk_size=8)
    tracker = jn.Tracker(seq, num_particles=128, seed=4)
    assert tracker._template.num_body == 5
    np.testing.assert_array_equal(tracker._template.init_pose, seq.init_pose)
    keys = ("intrinsics", "extrinsics", "image_size", "needle_radius", "needle_arc")
    from_dict = jn.Tracker({k: getattr(seq, k) for k in keys}, num_particles=128)
    assert from_dict._template.num_body == 3 and from_dict._template.init_pose is None
    online = [tracker.update(contract.frame_detections(seq, t), seq.actions[t]) for t in range(12)]
    np.testing.assert_allclose(np.stack([e.pose for e in online]), offline.pose, atol=1e-6)
    np.testing.assert_allclose(np.stack([e.ess for e in online]), offline.ess, rtol=1e-5)


def _nccs_sequence(num_frames: int):
    sim = simulate(
        scene="paper",
        motion="moving",
        num_frames=num_frames,
        seed=3,
        include_init_pose=True,
        render=True,
        detection_image="keypoints",
    )
    return sim.sequence


def test_tracker_online_nccs_equals_offline_track():
    """``nccs`` online: each update takes the frame's detection image and gives the
    offline estimates (same step, same key stream)."""
    seq = _nccs_sequence(8)
    offline = jn.track(seq, model="nccs", num_particles=128, seed=4, chunk_size=8)
    tracker = jn.Tracker(seq, model="nccs", num_particles=128, seed=4, init_pose=seq.init_pose)
    online = [
        tracker.update(
            contract.frame_detections(seq, t),
            seq.actions[t],
            detection_image=seq.detection_image[t],
        )
        for t in range(8)
    ]
    np.testing.assert_allclose(np.stack([e.pose for e in online]), offline.pose, atol=1e-6)
    np.testing.assert_allclose(np.stack([e.ess for e in online]), offline.ess, rtol=1e-5)


@pytest.mark.parametrize("start", ["init_pose", "automatic"])
def test_tracker_warmup_leaves_nothing_to_compile(start):
    """After ``warmup`` the first updates (the start, then steps) trace and compile
    nothing (JAX's monitoring events), and give a fresh tracker's estimates."""
    sim = simulate(scene="paper", motion="moving", num_frames=3, seed=3, include_init_pose=True)
    seq = sim.sequence if start == "init_pose" else sim.sequence._replace(init_pose=None)
    tracker = jn.Tracker(seq, num_particles=128, seed=4)
    assert tracker.warmup() > 0.0
    assert tracker.state is None and tracker.frames_seen == 0
    with jax_events() as events:
        warm = [tracker.update(contract.frame_detections(seq, t), seq.actions[t]) for t in range(3)]
        copied = tracker.state  # the copies it hands out are compiled by warmup too
    assert events == []
    assert copied.position.shape == (128, 3)
    fresh = jn.Tracker(seq, num_particles=128, seed=4)
    for t, est in enumerate(warm):
        want = fresh.update(contract.frame_detections(seq, t), seq.actions[t])
        np.testing.assert_array_equal(est.pose, want.pose)
        np.testing.assert_array_equal(est.pose_cov, want.pose_cov)
    assert tracker.frames_seen == 3


def test_tracker_checks_the_detection_image():
    seq = _nccs_sequence(2)
    det, image = contract.frame_detections(seq, 0), seq.detection_image[0]
    tracker = jn.Tracker(seq, model="nccs", num_particles=64, init_pose=seq.init_pose)
    with pytest.raises(ValueError, match=r"detection_image: model 'nccs' needs .* H=256, W=256"):
        tracker.update(det, seq.actions[0])
    with pytest.raises(ValueError, match="detection_image: expected dtype uint8, got float32"):
        tracker.update(det, seq.actions[0], detection_image=image.astype(np.float32))
    with pytest.raises(ValueError, match=r"detection_image: expected shape \(C, H, W\) with C=2"):
        tracker.update(det, seq.actions[0], detection_image=image[:1])
    with pytest.raises(ValueError, match="detection_image: camera 0: image is 256x10"):
        tracker.update(det, seq.actions[0], detection_image=image[:, :10])
    assert tracker.frames_seen == 0
    # an all-zero image: no image this frame, prediction only
    est = tracker.update(det, seq.actions[0], detection_image=np.zeros_like(image))
    assert est.status & pf.STATUS_NO_DETECTIONS and np.all(np.isfinite(est.pose))
    est = tracker.update(contract.frame_detections(seq, 1), seq.actions[1], detection_image=image)
    assert not est.status & pf.STATUS_NO_DETECTIONS and np.all(np.isfinite(est.pose_cov))
    points_only = jn.Tracker(seq, num_particles=64, init_pose=seq.init_pose)
    with pytest.raises(ValueError, match="detection_image: model '2pt\\+em' does not read"):
        points_only.update(det, seq.actions[0], detection_image=image)
    sizes = seq.image_size.copy()
    sizes[1] = (320, 240)
    with pytest.raises(ValueError, match="image_size: model 'nccs' .* same image_size"):
        jn.Tracker(seq._replace(image_size=sizes), model="nccs", num_particles=64)


def test_tracker_estimate_unpacks_every_step_info_field():
    """The online step packs ``StepInfo`` into one vector; the Estimate it unpacks
    equals the fields of ``filter.step`` run on the same state and frame."""
    sim = simulate(scene="paper", motion="moving", num_frames=4, seed=3, include_init_pose=True)
    seq = sim.sequence
    tracker = jn.Tracker(seq, num_particles=64, seed=2, init_pose=seq.init_pose)
    for t in range(3):
        tracker.update(contract.frame_detections(seq, t), seq.actions[t])
    state = tracker.state  # a copy: the update below reuses the tracker's buffers
    _, _, frame = tracker._frame(contract.frame_detections(seq, 3), seq.actions[3])
    _, info = api._step(state, frame, tracker._scene, tracker._opts.params, tracker._opts.config)
    est = tracker.update(contract.frame_detections(seq, 3), seq.actions[3])
    np.testing.assert_array_equal(est.pose, np.asarray(info.pose, np.float64))
    np.testing.assert_array_equal(est.pose_cov, np.asarray(info.pose_cov, np.float64))
    assert est.pose.shape == (6,) and est.pose_cov.shape == (6, 6)
    assert est.ess == float(info.ess) and est.mode_weight == float(info.mode_weight)
    assert est.log_evidence == float(info.log_evidence)
    assert est.resampled is bool(info.resampled) and est.status == int(info.status)
    assert isinstance(est.status, int) and isinstance(est.resampled, bool)
    # the copy handed out before the update is still readable
    assert np.all(np.isfinite(np.asarray(state.position)))


def test_tracker_rejects_bad_detections_and_treats_nan_as_missing():
    sim = simulate(scene="paper", motion="moving", num_frames=3, seed=3, include_init_pose=True)
    seq = sim.sequence
    tracker = jn.Tracker(seq, num_particles=64, init_pose=seq.init_pose)
    det = contract.frame_detections(seq, 0)
    with pytest.raises(ValueError, match=r"body: expected shape \(C, M, 2\)"):
        tracker.update({**det, "body": det["body"][:, :2]}, seq.actions[0])
    with pytest.raises(ValueError, match="tail_valid: expected a bool array"):
        tracker.update({**det, "tail_valid": np.array([0.5, 1.0])}, seq.actions[0])
    with pytest.raises(ValueError, match="unknown key 'tails'"):
        tracker.update({**det, "tails": det["tail"]}, seq.actions[0])
    with pytest.raises(ValueError, match="action: expected 6 finite values"):
        tracker.update(det, np.array([0.0, 0.0, np.nan, 0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="detections: expected a dict"):
        tracker.update([1, 2, 3], seq.actions[0])
    with pytest.raises(ValueError, match="action: expected positions within 100 m"):
        tracker.update(det, np.array([1e39, 0.0, 0.0, 0.0, 0.0, 0.0]))  # inf in float32
    with pytest.raises(ValueError, match="action: expected an axis-angle rotation of norm"):
        tracker.update(det, np.array([0.0, 0.0, 0.0, 1e20, 0.0, 0.0]))  # NaN in float32
    no_masks = {k: det[k] for k in ("tail", "tip", "body")}
    with pytest.raises(ValueError, match="tail_valid: missing, but tail was given"):
        tracker.update(no_masks, seq.actions[0])
    assert tracker.frames_seen == 0  # nothing was consumed by the rejected calls
    nan_tail = det["tail"].copy()
    nan_tail[0] = np.nan
    est = tracker.update({**det, "tail": nan_tail}, seq.actions[0])
    assert np.all(np.isfinite(est.pose)) and np.all(np.isfinite(est.pose_cov))
    est = tracker.update({}, seq.actions[1])  # nothing detected: prediction only
    assert est.status & pf.STATUS_NO_DETECTIONS and np.all(np.isfinite(est.pose))


def test_tracker_reset_to_a_new_pose_or_to_the_automatic_start():
    """``reset(init_pose=...)`` starts the next update from that pose (as a tracker built
    with it), ``init_std`` changes the prior's spread, ``automatic=True`` starts from the
    detections; bad arguments leave the tracker as it was."""
    sim = simulate(scene="paper", motion="moving", num_frames=8, seed=5, include_init_pose=True)
    seq = sim.sequence
    tracker = jn.Tracker(seq, num_particles=128, seed=2)
    for t in range(4):
        tracker.update(contract.frame_detections(seq, t), seq.actions[t])
    new_pose, std = seq.gt_pose[4], (1e-3, 0.02)
    with pytest.raises(ValueError, match=r"^init_pose: "):
        tracker.reset(init_pose=new_pose[:5])
    with pytest.raises(ValueError, match=r"^init_std: "):
        tracker.reset(init_pose=new_pose, init_std=(-1.0, 0.1))
    with pytest.raises(ValueError, match=r"^init_pose: expected None with automatic=True"):
        tracker.reset(init_pose=new_pose, automatic=True)
    assert tracker.frames_seen == 4  # unchanged by the refused resets
    tracker.reset(init_pose=new_pose, init_std=std)
    assert tracker.frames_seen == 0 and tracker.state is None
    fresh = jn.Tracker(seq, num_particles=128, seed=2, init_pose=new_pose, init_std=std)
    for t in range(4, 8):
        det, act = contract.frame_detections(seq, t), seq.actions[t]
        np.testing.assert_array_equal(tracker.update(det, act).pose, fresh.update(det, act).pose)
    tracker.reset(automatic=True)  # from the detections of the next usable frame
    auto = jn.Tracker(seq._replace(init_pose=None), num_particles=128, seed=2)
    for t in range(2):
        det, act = contract.frame_detections(seq, t), seq.actions[t]
        np.testing.assert_array_equal(tracker.update(det, act).pose, auto.update(det, act).pose)


def test_tracker_set_noise_takes_effect_at_the_next_update_without_compiling():
    """``set_noise`` mid-stream: the next update is the functional step of the kept cloud
    with the new noise (an independent call of ``api._online_step``), nothing traces or
    compiles, and set before the first update it equals a tracker built with that noise.
    Bad values are refused by name and leave the noise as it was."""
    sim = simulate(scene="paper", motion="moving", num_frames=6, seed=5, include_init_pose=True)
    seq = sim.sequence
    tracker = jn.Tracker(seq, num_particles=128, seed=2)
    tracker.warmup()
    for t in range(3):
        tracker.update(contract.frame_detections(seq, t), seq.actions[t])
    before = tracker.noise
    with pytest.raises(ValueError, match=r"^pixel_sigma: expected finite values > 0"):
        tracker.set_noise(pixel_sigma=-1.0)
    with pytest.raises(ValueError, match=r"^pixel_sigma: expected a scalar or one value"):
        tracker.set_noise(pixel_sigma=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match=r"^motion_std: "):
        tracker.set_noise(motion_std=(1e-4,))
    # Finite but beyond what a float32 step survives (NaN poses before these checks).
    with pytest.raises(ValueError, match=r"^motion_std: expected a position std <= 100 m"):
        tracker.set_noise(motion_std=(0.0, 1e19))
    with pytest.raises(ValueError, match=r"^motion_std: expected a position std <= 100 m"):
        tracker.set_noise(motion_std=(1e30, 0.0))
    with pytest.raises(ValueError, match=r"^pixel_sigma: expected values in \[0.001, 100000\]"):
        tracker.set_noise(pixel_sigma=[1.0, 1e-30])
    with pytest.raises(ValueError, match=r"^init_std: expected a position std <= 100 m"):
        tracker.reset(init_pose=seq.gt_pose[3], init_std=(0.0, 4.0))
    with pytest.raises(ValueError, match=r"^obs_params.outlier_prob: "):
        tracker.set_noise(obs_params=before.obs._replace(outlier_prob=1.5))
    # The pixel_sigma range holds for obs_params too (1e-20 px made every frame a
    # rejected update, 1e20 px ignored the detections unflagged), and text is refused.
    for sigma in (np.full(2, 1e-20), np.full(2, 1e20)):
        with pytest.raises(
            ValueError,
            match=r"^obs_params.sigma_px: expected finite values in "
            r"\[0.001, 100000\]",
        ):
            tracker.set_noise(obs_params=before.obs._replace(sigma_px=sigma))
    with pytest.raises(ValueError, match=r"^obs_params.outlier_prob: expected a number"):
        tracker.set_noise(obs_params=before.obs._replace(outlier_prob="0.1"))
    with pytest.raises(ValueError, match=r"^pixel_sigma: expected None when obs_params"):
        tracker.set_noise(pixel_sigma=2.0, obs_params=before.obs)
    jax.tree_util.tree_map(np.testing.assert_array_equal, tracker.noise, before)

    det, act = contract.frame_detections(seq, 3), seq.actions[3]
    with jax_events() as events:
        tracker.set_noise(pixel_sigma=[2.0, 1.5], motion_std=(3e-4, 4e-3))
        kept, kept_too = tracker.state, tracker.state  # copies: the step donates its state
        got = tracker.update(det, act)
    assert events == []
    np.testing.assert_array_equal(np.asarray(tracker.noise.obs.sigma_px), [2.0, 1.5])
    np.testing.assert_allclose(np.asarray(tracker.noise.motion_std), [3e-4] * 3 + [4e-3] * 3)
    assert float(tracker.noise.obs.outlier_prob) == float(before.obs.outlier_prob)
    _, _, frame = tracker._frame(det, act)
    want_params = before._replace(
        motion_std=jnp.asarray([3e-4] * 3 + [4e-3] * 3, jnp.float32),
        obs=before.obs._replace(sigma_px=jnp.asarray([2.0, 1.5], jnp.float32)),
    )
    _, packed = api._online_step(kept, frame, tracker._scene, want_params, tracker._opts.config)
    want = api._unpack_info(packed)  # the Tracker's own reading of the packed step info
    np.testing.assert_array_equal(got.pose, want.pose)
    np.testing.assert_array_equal(got.pose_cov, want.pose_cov)
    assert got.log_evidence == want.log_evidence
    # The same step of the same cloud with the old noise: another evidence.
    _, old = api._online_step(kept_too, frame, tracker._scene, before, tracker._opts.config)
    assert api._unpack_info(old).log_evidence != got.log_evidence

    fresh = jn.Tracker(seq, num_particles=128, seed=2, pixel_sigma=1.7, motion_std=(2e-4, 2e-3))
    early = jn.Tracker(seq, num_particles=128, seed=2)
    early.set_noise(pixel_sigma=1.7, motion_std=(2e-4, 2e-3))
    for t in range(3):
        d, a = contract.frame_detections(seq, t), seq.actions[t]
        np.testing.assert_array_equal(early.update(d, a).pose, fresh.update(d, a).pose)


# ----------------------------------------------------------------------------- bad frames


def test_nan_empty_and_outlier_frames_stay_finite():
    sim = simulate(
        scene="paper",
        motion="moving",
        num_frames=30,
        seed=4,
        faults=Faults(outlier_rate=0.1, missing_frames=((10, 14),)),
    )
    seq = sim.sequence
    tail = seq.tail.copy()
    tail[5, 0] = np.nan  # a detector writing NaN for a missed point
    body = seq.body.copy()
    body[6, :, 1] = np.inf
    seq = seq._replace(tail=tail, body=body)
    # N = 200 (and the default 64-frame chunk) as tests/test_reliability.py's runs of
    # these models: the three compiled chunks are shared through the suite's cache.
    for model in ("2pt+em", "robust", "1pt+ep"):
        r = jn.track(seq, model=model, num_particles=200)
        assert np.all(np.isfinite(r.pose)), model
        assert np.all(np.isfinite(r.pose_cov)), model
        assert np.all(r.status[10:14] & pf.STATUS_NO_DETECTIONS)


def _filter_setup(seq, num_particles: int):
    """(options, scene, frames, initial state) of ``2pt+em`` for a sequence with
    ``init_pose``: what the step-level tests below start from."""
    opts = api.make_options(seq.num_cameras, "2pt+em", num_particles, 0)
    scene, frames = api.scene_from_sequence(seq), api.frames_from_sequence(seq)
    prior = api.initial_prior(seq, scene, frames, opts)
    return opts, scene, frames, pf.init(jax.random.key(0), prior, opts.config)


def test_weight_collapse_rejected_without_nan():
    sim = simulate(scene="paper", motion="static", num_frames=2, seed=5, include_init_pose=True)
    opts, scene, frames, state = _filter_setup(sim.sequence, 128)
    frame = api.frame_at(frames, 0)
    # A NaN detection marked valid (a frame that bypassed validation): every particle's
    # log-likelihood is NaN, i.e. the update carries no usable weight.
    frame = frame._replace(tail_px=frame.tail_px.at[0, 0].set(jnp.nan))
    bad_params = opts.params
    new, info = api._step(state, frame, scene, bad_params, opts.config)  # compiled, as run
    assert int(info.status) & pf.STATUS_WEIGHT_COLLAPSE
    assert np.all(np.isfinite(np.asarray(info.pose)))
    assert np.all(np.isfinite(np.asarray(new.log_weight)))


def test_tracker_names_a_malformed_init_pose_or_scene():
    """Before, NumPy's own errors came out (``could not convert string to float``, an
    inhomogeneous shape, ``tuple index out of range`` for a scalar intrinsics)."""
    seq = simulate("paper", num_frames=3, seed=0, include_init_pose=True).sequence
    ragged = [[0.0, 0.0, 0.05], [0.0, 0.0]]
    for bad, match in (("abc", "got dtype <U3"), (ragged, "cannot convert to an array")):
        with pytest.raises(ValueError, match=rf"^init_pose: .*{match}"):
            jn.Tracker(seq, num_particles=10, init_pose=bad)
    keys = ("intrinsics", "extrinsics", "image_size", "needle_radius", "needle_arc")
    scene = {k: getattr(seq, k) for k in keys}
    for value, match in ((5, r"expected shape \(C, 3, 3\), got \(\)"), ([[1.0]], r"got \(1, 1\)")):
        with pytest.raises(ValueError, match=rf"^intrinsics: .*{match}"):
            jn.Tracker({**scene, "intrinsics": value}, num_particles=10)


def test_bad_options_rejected_before_tracing():
    sim = simulate(scene="paper", num_frames=2, seed=0, include_init_pose=True)
    for kwargs, field in [
        ({"model": "nope"}, "model"),
        ({"num_particles": 0}, "num_particles"),
        ({"pixel_sigma": -1.0}, "pixel_sigma"),
        ({"motion_std": (1.0,)}, "motion_std"),
        ({"resampling": "multinomialx"}, "resampling"),
        ({"ess_threshold": 2.0}, "ess_threshold"),
        ({"seed": 2**32}, "seed"),  # jax.random.key keeps 32 bits: 2**32 would equal 0
        ({"seed": 2**63}, "seed"),
        ({"pixel_sigma": "1.0"}, "pixel_sigma: expected a number"),  # NumPy would take it
        ({"ess_threshold": "0.5"}, "ess_threshold: expected a number"),
        ({"ess_threshold": None}, r"ess_threshold: expected a number in \[0, 1\], got None"),
        ({"ess_threshold": [0.5]}, r"ess_threshold: expected a number in \[0, 1\]"),
        ({"motion_std": ("1e-4", "1e-3")}, "motion_std"),
        ({"keypoint_check": "no"}, "keypoint_check: expected True or False"),
        ({"keypoint_check": 0}, "keypoint_check"),
        ({"shift_check": "no"}, "shift_check: expected True or False"),
    ]:
        with pytest.raises(ValueError, match=field):
            jn.track(sim.sequence, **kwargs)
    # The switches reach the option checks from every entry point, each by its own name.
    for kwargs in ({"keypoint_check": None}, {"shift_check": None}):
        (name,) = kwargs
        with pytest.raises(ValueError, match=f"^{name}: expected True or False"):
            jn.track_batch([sim.sequence], num_particles=16, **kwargs)
        with pytest.raises(ValueError, match=f"^{name}: expected True or False"):
            jn.Tracker(sim.sequence, num_particles=16, **kwargs)
    with pytest.raises(ValueError, match=r"^seed: sequence b uses seed \+ b"):
        jn.track_batch([sim.sequence] * 2, seed=api.MAX_SEED, num_particles=16)


def test_track_batch_errors_say_which_sequence(monkeypatch):
    good = simulate(scene="paper", num_frames=3, seed=0, include_init_pose=True).sequence
    no_start = good._replace(
        init_pose=None,
        tail_valid=np.zeros_like(good.tail_valid),
        tip_valid=np.zeros_like(good.tip_valid),
        body_valid=np.zeros_like(good.body_valid),
    )
    with pytest.raises(
        ValueError,
        match=r"^sequences: expected a list of sequences .*"
        r"got one Sequence; pass \[sequence\]",
    ):
        jn.track_batch(good, num_particles=16)
    with pytest.raises(ValueError, match=r"^sequences\[2\]: init_pose: "):
        jn.track_batch([good, good, no_start], num_particles=16)
    # ... before any sequence's start is built (the automatic start of sequences[0]
    # compiled for 24 s before sequences[1]'s error, in a review's run).
    started = []
    monkeypatch.setattr(api, "initial_prior", lambda *a: started.append(a) or 1 / 0)
    auto = good._replace(init_pose=None)
    with pytest.raises(ValueError, match=r"^sequences\[1\]: init_pose: "):
        jn.track_batch([auto, no_start], num_particles=16)
    with pytest.raises(ValueError, match=r"^sequences\[1\]: detection_image: "):
        jn.track_batch(
            [good._replace(detection_image=np.zeros((3, 2, 256, 256), np.uint8)), good],
            num_particles=16,
            model="nccs",
        )
    assert started == []
    bad = good._replace(needle_radius=-1.0)
    with pytest.raises(contract.ContractError, match=r"^sequences\[1\]: needle_radius: "):
        jn.track_batch([good, bad], num_particles=16)


def test_frame_log_likelihood_takes_a_list_pose():
    sim = simulate(scene="paper", num_frames=2, seed=0)
    scene = api.scene_from_sequence(sim.sequence)
    frame = api.frame_at(api.frames_from_sequence(sim.sequence), 1)
    pose = [float(v) for v in sim.sequence.gt_pose[1]]
    from_list = float(jn.frame_log_likelihood(pose, frame, scene))
    from_array = float(jn.frame_log_likelihood(np.asarray(pose, np.float32), frame, scene))
    assert np.isfinite(from_list) and from_list == from_array


def test_frame_log_likelihood_compiles_once_per_model_and_shape():
    """An eager call (or its ``jax.grad``) runs one compiled program, reused for other
    poses, frames and noise values of the same shapes (before, every call dispatched each
    operation on its own: 0.35 s per 2pt+em gradient), and gives the operation-by-operation
    value to float32 round-off."""
    sim = simulate(scene="paper", num_frames=3, seed=0)
    scene = api.scene_from_sequence(sim.sequence)
    frames = api.frames_from_sequence(sim.sequence)
    cases = [
        (jnp.asarray(sim.sequence.gt_pose[t]), api.frame_at(frames, t), s)
        for t, s in ((0, 1.0), (1, 1.5), (2, 0.7))
    ]
    grad = jax.grad(jn.frame_log_likelihood)

    def run(case):
        pose, frame, sigma = case
        return float(jn.frame_log_likelihood(pose, frame, scene, pixel_sigma=sigma)), np.asarray(
            grad(pose, frame, scene, pixel_sigma=sigma)
        )

    first = run(cases[0])
    programs = api._frame_log_likelihood._cache_size()  # the value's, on the fast path
    assert programs >= 1
    with jax_events((COMPILE_EVENT,)) as events:
        later = [run(c) for c in cases[1:]]
    assert events == [] and api._frame_log_likelihood._cache_size() == programs
    with jax.disable_jit():
        eager = [float(jn.frame_log_likelihood(p, f, scene, pixel_sigma=s)) for p, f, s in cases]
    values = [first[0]] + [v for v, _ in later]
    np.testing.assert_allclose(values, eager, rtol=1e-5)
    assert all(np.all(np.isfinite(g)) and np.any(g != 0) for _, g in [first] + later)


def test_frame_log_likelihood_rejects_bad_input_with_the_field_named():
    """Shapes and counts that the per-particle code would silently mis-read (a pose of 5
    or 7 numbers gave -inf, the stacked frames a vmap error, an nccs frame without its
    image 0.0), and a non-positive pixel_sigma (it gave -inf)."""
    sim = simulate(scene="paper", num_frames=2, seed=0)
    scene = api.scene_from_sequence(sim.sequence)
    frames = api.frames_from_sequence(sim.sequence)
    frame = api.frame_at(frames, 1)
    pose = np.asarray(sim.sequence.gt_pose[1], np.float32)
    for bad, match in [
        ((np.zeros(5), frame, scene), r"^pose: expected shape \(6,\)"),
        ((np.zeros(7), frame, scene), r"^pose: expected shape \(6,\)"),
        ((pose, frames, scene), r"^frame: expected one frame .*frame_at"),
        ((pose, frame, scene, "nccs"), r"^frame: the nccs model needs the detection images"),
    ]:
        with pytest.raises(ValueError, match=match):
            jn.frame_log_likelihood(*bad)
    for sigma in (0.0, -1.0, [1.0, 1.0, 1.0], "1"):
        with pytest.raises(ValueError, match="^pixel_sigma: "):
            jn.frame_log_likelihood(pose, frame, scene, pixel_sigma=sigma)
    mono = scene._replace(intrinsics=scene.intrinsics[:1], extrinsics=scene.extrinsics[:1])
    with pytest.raises(ValueError, match="^frame: 2 cameras, the scene has 1"):
        jn.frame_log_likelihood(pose, frame, mono)
    # Other types and the params' checks (a sigma_px of 3 for 2 cameras was cut to 2, a
    # negative one gave -inf, a pixel_sigma beside params was ignored).
    det = contract.frame_detections(sim.sequence, 1)
    with pytest.raises(ValueError, match=r"^frame: expected a Frame .*got dict"):
        jn.frame_log_likelihood(pose, det, scene)
    with pytest.raises(ValueError, match=r"^scene: expected a Scene .*got Sequence"):
        jn.frame_log_likelihood(pose, frame, sim.sequence)
    obs = jn.observations.default_obs_params(2)
    for bad, match in [
        (obs._replace(sigma_px=jnp.asarray([1.0, 2.0, 3.0])), r"^obs_params.sigma_px: .*shape"),
        (obs._replace(sigma_px=jnp.asarray([1.0, -1.0])), r"^obs_params.sigma_px: expected"),
        (obs._replace(outlier_prob=jnp.asarray(1.5)), r"^obs_params.outlier_prob: expected"),
    ]:
        with pytest.raises(ValueError, match=match):
            jn.frame_log_likelihood(pose, frame, scene, "robust", bad)
    with pytest.raises(ValueError, match=r"^pixel_sigma: expected None when params is given"):
        jn.frame_log_likelihood(pose, frame, scene, "2pt+em", obs, pixel_sigma=2.0)
    given = jn.frame_log_likelihood(pose, frame, scene, "2pt+em", obs)
    assert float(given) == float(jn.frame_log_likelihood(pose, frame, scene))  # sigma 1 px
    # under jax.grad w.r.t. the params only their shapes are checked
    with pytest.raises(ValueError, match=r"^obs_params.sigma_px: expected shape \(2,\)"):
        jax.grad(
            lambda s: jn.frame_log_likelihood(
                pose, frame, scene, "2pt+em", obs._replace(sigma_px=s)
            )
        )(jnp.ones(3))
    # under jax.grad the checks that need shapes only still run, and the value is unchanged
    grad = jax.grad(lambda p: jn.frame_log_likelihood(p, frame, scene))(jnp.asarray(pose))
    assert np.all(np.isfinite(np.asarray(grad)))
    # A NaN or infinite pixel in a valid slot (it gave -inf and a NaN gradient); in an
    # invalid slot it is fine (tests/test_differentiable.py).
    assert bool(frame.body_valid[1, 2])
    for field, value, match in [
        ("tail_px", frame.tail_px.at[0, 1].set(jnp.nan), r"^frame.tail_px: .*index \(0,\)"),
        ("body_px", frame.body_px.at[1, 2, 0].set(jnp.inf), r"^frame.body_px: .*index \(1, 2\)"),
    ]:
        with pytest.raises(ValueError, match=match):
            jn.frame_log_likelihood(pose, frame._replace(**{field: value}), scene)
    hidden = frame._replace(
        tip_px=frame.tip_px.at[1].set(jnp.nan), tip_valid=frame.tip_valid.at[1].set(False)
    )
    assert np.isfinite(float(jn.frame_log_likelihood(pose, hidden, scene)))


def test_empty_info_matches_step_structure():
    sim = simulate(scene="paper", motion="static", num_frames=2, seed=5, include_init_pose=True)
    opts, scene, frames, state = _filter_setup(sim.sequence, 16)
    shape = jax.eval_shape(
        lambda s, f: pf.step(s, f, scene, opts.params, opts.config)[1],
        state,
        api.frame_at(frames, 0),
    )
    empty = pf.empty_info(jnp.float32)
    assert jax.tree_util.tree_structure(shape) == jax.tree_util.tree_structure(empty)
    leaves = zip(jax.tree_util.tree_leaves(shape), jax.tree_util.tree_leaves(empty), strict=True)
    for a, b in leaves:
        assert a.shape == b.shape and a.dtype == b.dtype


def test_a_state_built_without_jitter_cov_runs():
    """``FilterState`` built by hand (five fields, as before ``jitter_cov`` existed) still
    runs through ``run`` and ``step``: nothing is owed."""
    sim = simulate(scene="paper", motion="moving", num_frames=5, seed=1, include_init_pose=True)
    opts, scene, frames, full = _filter_setup(sim.sequence, 32)
    bare = pf.FilterState(full.position, full.quat, full.log_weight, full.key, full.lost_frames)
    final, infos = pf.run(bare, frames, scene, opts.params, opts.config)
    want_final, want = pf.run(full, frames, scene, opts.params, opts.config)
    np.testing.assert_array_equal(np.asarray(infos.pose), np.asarray(want.pose))
    assert final.jitter_cov.shape == (6, 6)
