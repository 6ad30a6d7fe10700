"""The tempered update of an inconsistent frame (``FilterConfig.inconsistent_ess_floor``).

References: a float64 NumPy ESS and a dense float64 grid of exponents; the effect on a
track is measured against the untempered filter on the same sequence and seed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import batch_inputs

import jaxneedle as jn
from jaxneedle import api, metrics, resampling
from jaxneedle import filter as pf
from jaxneedle.simulator import simulate


def _ess64(log_w: np.ndarray) -> float:
    w = np.exp(log_w - np.max(log_w))
    return float(w.sum() ** 2 / (w * w).sum())


def _exponent(log_prior, log_lik, min_ess, active=True) -> float:
    return float(
        jax.jit(resampling.tempering_exponent)(
            jnp.asarray(log_prior, jnp.float32),
            jnp.asarray(log_lik, jnp.float32),
            jnp.float32(min_ess),
            jnp.asarray(active),
        )
    )


@pytest.mark.parametrize("spread", [3.0, 300.0, 3e6])
@pytest.mark.parametrize("equal_prior", [True, False])
def test_exponent_is_the_largest_that_keeps_the_floor(spread, equal_prior):
    """beta meets the floor (float64 ESS), and a beta 1 % larger does not (equal prior
    weights: the ESS falls monotonically in beta); sharp likelihoods of every scale."""
    rng = np.random.default_rng(int(spread))
    n = 400
    log_prior = np.zeros(n) if equal_prior else rng.normal(0.0, 0.3, n)
    log_lik = -spread * rng.chisquare(2, n)
    floor = 0.5 * _ess64(log_prior)
    assert _ess64(log_prior + log_lik) < floor  # the full update would collapse
    beta = _exponent(log_prior, log_lik, floor)
    assert 0.0 < beta < 1.0
    assert _ess64(log_prior + beta * log_lik) >= floor * (1 - 1e-4)
    if equal_prior:
        assert _ess64(log_prior + 1.01 * beta * log_lik) < floor
        grid = np.geomspace(beta / 4, 1.0, 2000)
        ok = [b for b in grid if _ess64(log_prior + b * log_lik) >= floor]
        assert max(ok) == pytest.approx(beta, rel=0.01)


def test_exponent_is_one_when_inactive_or_not_needed():
    rng = np.random.default_rng(0)
    log_lik = -300.0 * rng.chisquare(2, 200)
    assert _exponent(np.zeros(200), log_lik, 100.0, active=False) == 1.0
    mild = -0.01 * rng.chisquare(2, 200)  # ESS stays near N
    assert _exponent(np.zeros(200), mild, 100.0) == 1.0


def test_exponent_with_impossible_particles_and_nan():
    """-inf / NaN likelihoods stay impossible at any beta; the others are tempered."""
    rng = np.random.default_rng(1)
    log_lik = -1e3 * rng.chisquare(2, 300)
    log_lik[:50] = -np.inf
    log_lik[50:60] = np.nan
    clean = np.where(np.isnan(log_lik), -np.inf, log_lik)
    beta = _exponent(np.zeros(300), log_lik, 100.0)
    assert 0.0 < beta < 1.0
    assert _ess64(beta * clean) >= 100.0 * (1 - 1e-4)
    # most particles impossible: no beta keeps 100, the smallest is returned
    log_lik[:250] = -np.inf
    assert _exponent(np.zeros(300), log_lik, 100.0) == pytest.approx(2.0**-64, rel=1e-5)


def test_exponent_under_vmap_equals_one_by_one():
    rng = np.random.default_rng(2)
    log_lik = -np.array([0.01, 30.0, 3e4])[:, None] * rng.chisquare(2, (3, 256))
    active = np.array([True, True, False])
    batched = jax.jit(jax.vmap(resampling.tempering_exponent))(
        jnp.zeros((3, 256), jnp.float32),
        jnp.asarray(log_lik, jnp.float32),
        jnp.full((3,), 128.0, jnp.float32),
        jnp.asarray(active),
    )
    single = [_exponent(np.zeros(256), log_lik[i], 128.0, active[i]) for i in range(3)]
    np.testing.assert_array_equal(np.asarray(batched), np.asarray(single, np.float32))
    assert single[0] == 1.0 and single[2] == 1.0 and single[1] < 1.0


def test_config_floor_validated():
    cfg = api.make_options(2, "2pt+em", 16).config
    assert cfg.inconsistent_ess_floor == api.INCONSISTENT_ESS_FLOOR == 0.5
    assert api.make_options(2, "robust", 16).config.inconsistent_ess_floor == 0.0
    with pytest.raises(ValueError, match="inconsistent_ess_floor: expected in"):
        pf.FilterConfig(model=cfg.model, num_particles=16, inconsistent_ess_floor=1.5)


def _fault_run(seq, monkeypatch, floor):
    monkeypatch.setattr(api, "INCONSISTENT_ESS_FLOOR", floor)
    r = jn.track(seq, model="2pt+em", num_particles=500, seed=1)
    e = metrics.pose_errors(r.pose, seq.gt_pose)
    return r, float(np.mean(e["position_mm"][10:])), float(np.mean(e["rotation_deg"][10:]))


def test_one_wrong_detection_no_longer_derails_a_gaussian_track(monkeypatch):
    """A body point 100 px off in frame 5 (benchmarks/start_faults.py, seed 1): the full
    update collapses the cloud onto poses that bend toward it and the track stays about
    6 deg off, unflagged after that frame; the tempered update keeps it as good as the
    clean run.  Clean frames are never tempered: the clean run is the same either way."""
    clean = simulate("paper", motion="moving", num_frames=40, sigma_px=1.0, seed=1).sequence
    body = clean.body.copy()
    body[5, 0, 0] += 100.0
    fault = clean._replace(body=body)
    r_clean, mm_clean, deg_clean = _fault_run(clean, monkeypatch, 0.5)
    r_clean0, _, _ = _fault_run(clean, monkeypatch, 0.0)
    np.testing.assert_array_equal(r_clean.pose, r_clean0.pose)
    r_full, mm_full, deg_full = _fault_run(fault, monkeypatch, 0.0)
    r_temp, mm_temp, deg_temp = _fault_run(fault, monkeypatch, 0.5)
    assert r_temp.status[5] & pf.STATUS_INCONSISTENT and r_full.status[5] & pf.STATUS_INCONSISTENT
    assert deg_full > 4.0, (mm_full, deg_full)
    assert deg_temp < max(2.0, 1.5 * deg_clean), (mm_temp, deg_temp, deg_clean)
    assert mm_temp < max(0.6, 1.5 * mm_clean), (mm_temp, mm_clean)
    assert np.all(np.isfinite(r_temp.pose)) and np.all(np.isfinite(r_temp.pose_cov))


def test_run_batch_tempers_the_inconsistent_sequence_as_run_does():
    """``step_batch`` tempers outside the vmapped update, only on frames where some
    sequence needs it (``filter._apply_where_needed``): the values of ``vmap(run)``,
    where the update's ``cond`` is a select computed on every frame.  A batch of a
    sequence with one wrong detection (frame 5, flagged and tempered) and a clean one."""
    clean = simulate("paper", motion="moving", num_frames=12, sigma_px=1.0, seed=1).sequence
    body = clean.body.copy()
    body[5, 0, 0] += 100.0
    seqs = [clean._replace(body=body), clean]
    opts = api.make_options(2, "2pt+em", 256)
    assert opts.config.inconsistent_ess_floor > 0.0
    states, frames, scenes = batch_inputs(seqs, opts)
    cfg, params = opts.config, opts.params
    got_state, got = jax.jit(lambda s, f, sc: pf.run_batch(s, f, sc, params, cfg))(
        states, frames, scenes
    )
    want_state, want = jax.jit(jax.vmap(lambda s, f, sc: pf.run(s, f, sc, params, cfg)))(
        states, frames, scenes
    )
    flagged = (np.asarray(got.status) & pf.STATUS_INCONSISTENT) != 0
    assert flagged[0, 5] and not flagged[1].any()
    np.testing.assert_array_equal(np.asarray(got.status), np.asarray(want.status))
    # Tempered: frame 4 resampled, so the prediction's ESS is N, and the tempered update
    # keeps at least the floor's share of it (to the bisection's resolution).
    assert bool(got.resampled[0, 4])
    assert float(got.ess[0, 5]) >= 0.99 * cfg.inconsistent_ess_floor * cfg.num_particles
    np.testing.assert_allclose(np.asarray(got.ess), np.asarray(want.ess), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(got.pose), np.asarray(want.pose), atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(got_state.position), np.asarray(want_state.position), atol=1e-6
    )
