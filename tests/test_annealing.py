"""The annealed update of a sharp frame (``FilterConfig.anneal_below``).

References: plain importance sampling of the same frame with 40x the particles (the
posterior the annealed cloud must approximate), the filter without annealing on the
same sequence and seed, and ``vmap(filter.run)`` for the batched step.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import batch_inputs

import jaxneedle as jn
from jaxneedle import api, metrics
from jaxneedle import filter as pf
from jaxneedle.simulator import simulate

#: A broad prior around the true first pose: 3 mm and 0.15 rad (8.6 deg) per axis.
BROAD = (3e-3, 0.15)


def _broad_start(seed: int, num_frames: int):
    sim = simulate("paper", motion="moving", num_frames=num_frames, sigma_px=1.0, seed=seed)
    seq = sim.sequence
    return seq._replace(init_pose=np.asarray(seq.gt_pose[0]))


def test_config_validated_and_set_by_the_api():
    cfg = api.make_options(2, "2pt+em", 16).config
    assert cfg.anneal_below == api.ANNEAL_BELOW == 0.01
    assert api.make_options(2, "robust", 16).config.anneal_below == api.ANNEAL_BELOW
    assert pf.FilterConfig(model=cfg.model, num_particles=16).anneal_below == 0.0
    with pytest.raises(ValueError, match="anneal_below: expected in"):
        dataclasses.replace(cfg, anneal_below=-0.1)
    with pytest.raises(ValueError, match="anneal_stages: expected an integer >= 1"):
        dataclasses.replace(cfg, anneal_stages=0)
    with pytest.raises(ValueError, match="anneal_stages"):
        dataclasses.replace(cfg, anneal_stages=2.5)
    assert pf.STATUS_NAMES[pf.STATUS_ANNEALED] == "annealed"


def _first_step(seq, num_particles, anneal_below, init_std, key=0):
    opts = api.make_options(seq.num_cameras, "2pt+em", num_particles, init_std=init_std)
    cfg = dataclasses.replace(opts.config, anneal_below=anneal_below)
    scene = api.scene_from_sequence(seq)
    frames = api.frames_from_sequence(seq)
    prior = api.initial_prior(seq, scene, frames, opts)
    state = pf.init(jax.random.key(key), prior, cfg)
    frame0 = jax.tree_util.tree_map(lambda a: a[0], frames)
    step = jax.jit(lambda s, f: pf.step(s, f, scene, opts.params, cfg))
    return step(state, frame0)


def test_annealed_first_frame_matches_importance_sampling_with_100x_the_particles():
    """Frame 0 under a 1 mm / 0.04 rad prior (narrow enough for plain importance
    sampling to be a reference: with 200 000 particles its ESS is about 500): the
    one-shot update of 2 000 particles keeps about 6 of them; annealed, 2 000 particles
    give the reference's posterior, the mean within half a posterior std on every axis,
    the std within a factor 1.6."""
    seq = _broad_start(seed=2, num_frames=2)
    prior_std = (1e-3, 0.04)
    _, ref = _first_step(seq, 200_000, 0.0, prior_std, key=7)
    _, plain = _first_step(seq, 2_000, 0.0, prior_std)
    _, ann = _first_step(seq, 2_000, 0.01, prior_std)
    assert not int(ref.status) & pf.STATUS_ANNEALED and not int(plain.status) & pf.STATUS_ANNEALED
    assert int(ann.status) & pf.STATUS_ANNEALED
    assert float(ref.ess) > 200.0, float(ref.ess)  # the reference is itself well sampled
    assert float(plain.ess) < 0.01 * 2_000
    assert float(ann.ess) > 0.2 * 2_000, float(ann.ess)
    ref_std = np.sqrt(np.diag(np.asarray(ref.pose_cov)))
    ann_std = np.sqrt(np.diag(np.asarray(ann.pose_cov)))
    diff = np.abs(np.asarray(ann.pose) - np.asarray(ref.pose))
    assert np.all(diff < 0.5 * ref_std), diff / ref_std
    assert np.all(ann_std < 1.6 * ref_std) and np.all(ann_std > ref_std / 1.6), ann_std / ref_std
    # Both report the one-shot log-evidence of the frame.
    assert np.isfinite(float(ann.log_evidence))


def _run(seq, monkeypatch, anneal_below, model="2pt+em"):
    monkeypatch.setattr(api, "ANNEAL_BELOW", anneal_below)
    r = jn.track(seq, model=model, num_particles=500, seed=1, init_std=BROAD)
    e = metrics.pose_errors(r.pose, seq.gt_pose)
    return r, float(np.mean(e["position_mm"][10:])), float(np.mean(e["rotation_deg"][10:]))


@pytest.mark.parametrize("seed", [0, 2])
def test_a_broad_prior_no_longer_leaves_the_track_degrees_off(monkeypatch, seed):
    """A 3 mm / 8.6 deg prior around the true start: without annealing the first frame
    keeps a few particles and the track stays several degrees off (the motion noise is
    0.06 deg per frame); annealed, it tracks about as well as from the automatic start
    (N = 500, seeds 0-5, frames 10-39: annealed 0.6-2.1 deg, plain 3.5-11.8, automatic
    start 0.5-2.6)."""
    seq = _broad_start(seed=seed, num_frames=40)
    r_plain, mm_plain, deg_plain = _run(seq, monkeypatch, 0.0)
    r_ann, mm_ann, deg_ann = _run(seq, monkeypatch, 0.01)
    annealed = (np.asarray(r_ann.status) & pf.STATUS_ANNEALED) > 0
    assert annealed[0] and annealed.sum() <= 3, np.flatnonzero(annealed)
    assert not np.any(np.asarray(r_plain.status) & pf.STATUS_ANNEALED)
    assert deg_plain > 3.0, (mm_plain, deg_plain)
    assert deg_ann < min(2.0, 0.5 * deg_plain) and mm_ann < 0.6, (mm_ann, deg_ann, deg_plain)
    assert np.all(np.isfinite(r_ann.pose)) and np.all(np.isfinite(r_ann.pose_cov))


def test_a_sequence_that_never_anneals_is_unchanged(monkeypatch):
    """The automatic start at 5 000 particles keeps more than 1 % of them in frame 0
    here: no frame anneals, and the track is bit-identical with annealing off."""
    sim = simulate("paper", motion="moving", num_frames=12, sigma_px=1.0, seed=4)
    tracks = []
    for below in (0.01, 0.0):
        monkeypatch.setattr(api, "ANNEAL_BELOW", below)
        tracks.append(jn.track(sim.sequence, num_particles=5000, seed=0))
    assert not np.any(np.asarray(tracks[0].status) & pf.STATUS_ANNEALED)
    np.testing.assert_array_equal(tracks[0].pose, tracks[1].pose)
    np.testing.assert_array_equal(tracks[0].ess, tracks[1].ess)


def test_run_batch_anneals_only_the_sequences_that_need_it(monkeypatch):
    """``run_batch`` (annealing only the sequences that need it, gathered into a chunk:
    ``filter._apply_where_needed``) gives the values of ``vmap(filter.run)`` (annealing
    computed and selected per sequence), for a batch in which one sequence starts from a
    broad prior and one from a tight one.  The gathering, which ``step_batch`` uses for
    batches of ``ANNEAL_GATHER_MIN_BATCH`` or more, is switched on here for a batch of 2
    (chunks of 1); smaller batches anneal the whole batch under one ``cond``
    (``tests/test_where_needed.py`` checks both branches)."""
    monkeypatch.setattr(pf, "ANNEAL_GATHER_MIN_BATCH", 2)
    monkeypatch.setattr(pf, "ANNEAL_CHUNKS", 2)
    seqs = [_broad_start(seed=5, num_frames=6), _broad_start(seed=6, num_frames=6)]
    options = [api.make_options(2, "2pt+em", 128, init_std=std) for std in (BROAD, (1e-5, 1e-4))]
    states, frames, scenes = batch_inputs(seqs, options)
    opts = options[-1]
    cfg, params = opts.config, opts.params
    masks = jnp.ones((2, 6), bool)
    got_state, got = jax.jit(lambda s, f, sc, m: pf.run_batch(s, f, sc, params, cfg, m))(
        states, frames, scenes, masks
    )
    want_state, want = jax.jit(jax.vmap(lambda s, f, sc, m: pf.run(s, f, sc, params, cfg, m)))(
        states, frames, scenes, masks
    )
    annealed = (np.asarray(got.status) & pf.STATUS_ANNEALED) > 0
    assert annealed[0, 0] and not annealed[1].any()
    np.testing.assert_array_equal(np.asarray(got.status), np.asarray(want.status))
    np.testing.assert_allclose(np.asarray(got.pose), np.asarray(want.pose), atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(got_state.position), np.asarray(want_state.position), atol=1e-6
    )


def test_gradients_flow_through_an_annealed_frame():
    """The annealed branch is a ``fori_loop`` of ``cond`` s: reverse differentiable.  The
    gradient of the first frame's reported position with respect to the pixel noise is
    finite and not zero, and matches the forward-mode derivative."""
    seq = _broad_start(seed=2, num_frames=1)
    opts = api.make_options(seq.num_cameras, "2pt+em", 256, init_std=BROAD)
    cfg, params = opts.config, opts.params
    scene = api.scene_from_sequence(seq)
    frames = api.frames_from_sequence(seq)
    frame0 = jax.tree_util.tree_map(lambda a: a[0], frames)
    state = pf.init(jax.random.key(0), api.initial_prior(seq, scene, frames, opts), cfg)

    def reported(log_sigma):
        p = params._replace(obs=params.obs._replace(sigma_px=jnp.exp(log_sigma) * jnp.ones(2)))
        _, info = pf.step(state, frame0, scene, p, cfg)
        return info.pose[0], info.status

    x = jnp.asarray(0.0)
    assert int(jax.jit(reported)(x)[1]) & pf.STATUS_ANNEALED
    g_rev = float(jax.jit(jax.grad(lambda t: reported(t)[0]))(x))
    g_fwd = float(jax.jit(lambda t: jax.jvp(lambda s: reported(s)[0], (t,), (1.0,))[1])(x))
    assert np.isfinite(g_rev) and g_rev != 0.0
    # float32 through up to 8 annealing stages of 256 particles: the two modes accumulate
    # in different orders (2.7e-4 relative seen with the jitter at 0.7, 961e77d).
    np.testing.assert_allclose(g_rev, g_fwd, rtol=1e-3, atol=1e-9)


def test_a_small_cloud_anneals_its_first_frame_too():
    """1 % of N is at most one particle for N <= 100, and an ESS is never below 1: the
    threshold has a floor (``pf.ANNEAL_MIN_ESS``).  Before it, a 100-particle cloud met
    the first frame of a clean sequence with an ESS of 1.0-1.3, and three seeds of four
    flagged it inconsistent."""
    cfg = api.make_options(2, "2pt+em", 100).config
    assert pf.anneal_threshold(cfg) == pf.ANNEAL_MIN_ESS == 3.0
    assert pf.anneal_threshold(api.make_options(2, "2pt+em", 5000).config) == 50.0
    seq = simulate(num_frames=5, seed=1, num_body=1, include_init_pose=True).sequence
    for seed in range(4):
        r = jn.track(seq, num_particles=100, seed=seed)
        assert r.status[0] & pf.STATUS_ANNEALED, r.status
        assert not np.any(r.status & pf.STATUS_INCONSISTENT), r.status
        assert r.ess[0] > 10.0
