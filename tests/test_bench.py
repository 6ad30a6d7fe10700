"""The benchmark suite (smoke, tiny sizes; no timing assertions), the NumPy baseline as
an independent float64 reference for the likelihood, and the fast hot-path kernels
against their plain references (``np.searchsorted``, ``jax.random``, ``so3``, libm)."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxneedle as jn
from jaxneedle import api, bench, estimate, metrics, motion, prng, resampling
from jaxneedle import filter as pf
from jaxneedle.geometry import fastmath, so3

baseline = bench.load_numpy_baseline()
needs_baseline = pytest.mark.skipif(baseline is None, reason="benchmarks/ not in this checkout")


# ----------------------------------------------------------------------------- suite


def test_headline_leaves_out_a_slope_from_a_single_size():
    """Quick mode times one N: no slope to report (it was printed as nan)."""
    assert "time slope in N" not in bench._headline({"scaling": {"time_slope": math.nan}})
    assert bench._headline({"scaling": {"time_slope": 0.98}}) == {"time slope in N": 0.98}


def test_suite_quick_smoke(tmp_path):
    """``run_suite`` in quick mode (two cheap sections) writes JSON and a summary."""
    summary = bench.run_suite(tmp_path, quick=True, sections=("recompile", "numpy_baseline"))
    rec = json.loads((tmp_path / "recompile.json").read_text())
    assert rec["recompiled_after_first"] == 0
    assert [r["num_frames"] for r in rec["rows"]] == [20, 45]
    assert all(r["ms_per_frame"] > 0 for r in rec["rows"])
    assert rec["environment"]["jax_version"] == jax.__version__
    assert (tmp_path / "summary.md").exists()
    assert "recompiles for new lengths" in summary["headline"]
    with pytest.raises(ValueError, match="sections"):
        bench.run_suite(tmp_path, sections=("nope",))


def test_write_json_is_strict_json(tmp_path):
    """A NaN timing (e.g. a section that did not run) is null in the JSON; objects that
    JSON has no type for are written as their str, as before."""
    path = tmp_path / "s.json"
    bench.write_json(path, {"ms": np.float64(np.nan), "rows": [{"x": math.inf}], "d": jax.numpy})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    data = json.loads(text)
    assert data["ms"] is None and data["rows"] == [{"x": None}]
    assert data["d"] == str(jax.numpy)


def test_sections_tiny(tmp_path):
    """Every other section runs at tiny sizes and reports what its table shows."""
    pre = bench.bench_presets(
        ("2pt+em",), num_particles=64, num_frames=6, repeats=2, online_frames=4
    )
    row = pre["rows"][0]
    assert row["recompiles"] == 0 and row["online_updates"] == 4
    assert row["online_p99_ms"] >= row["online_p50_ms"] > 0
    sc = bench.bench_scaling((64, 128), repeats=2)
    assert [r["num_particles"] for r in sc["rows"]] == [64, 128]
    assert all(r["peak_bytes"] is None or r["peak_bytes"] > 0 for r in sc["rows"])
    ba = bench.bench_batched((2,), particles_total=128, num_frames=4, repeats=2)
    assert ba["rows"][0]["num_particles"] == 64 and ba["rows"][0]["particle_updates_per_s"] > 0
    br = bench.bench_breakdown(num_particles=64, repeats=2)
    assert br["rows"][-1]["stage"] == "full step" and br["rows"][-1]["percent_of_step"] == 100.0
    for name, result in [("presets", pre), ("scaling", sc), ("batched", ba), ("breakdown", br)]:
        table = bench.format_table(name, result)
        assert table.count("\n") == len(result["rows"]) + 1
        bench.write_json(tmp_path / f"{name}.json", result)
        assert json.loads((tmp_path / f"{name}.json").read_text())["rows"]


# ----------------------------------------------------------------------------- baseline


def _cloud(seq, t: int, n: int, seed: int):
    rng = np.random.default_rng(seed)
    pose = seq.gt_pose[t]
    pos = pose[:3] + rng.normal(size=(n, 3)) * 1.5e-3
    q = baseline.quat_multiply(
        baseline.quat_from_rotvec(rng.normal(size=(n, 3)) * 0.05),
        baseline.quat_from_rotvec(pose[3:]),
    )
    return pos, q


@needs_baseline
@pytest.mark.parametrize("scene", ["paper", "mono"])
def test_numpy_baseline_log_likelihood_matches_jax(scene):
    """Float64 NumPy (conic from the homography inverse) vs the float32 JAX kernels."""
    sim = jn.simulate(scene=scene, motion="moving", num_frames=5, seed=3, include_init_pose=True)
    seq = sim.sequence
    pos, q = _cloud(seq, 2, 500, seed=1)
    ll_np = baseline.log_likelihood(
        pos, q, baseline.frame_dict(seq, 2), baseline.scene_of(seq), 1.5
    )
    opts = api.make_options(seq.num_cameras, "2pt+em", 500, pixel_sigma=1.5)
    frame = api.frame_at(api.frames_from_sequence(seq), 2)
    ll_jax, _ = jax.jit(
        lambda p, r: pf.particle_log_likelihoods(
            p, r, frame, api.scene_from_sequence(seq), opts.params.obs, opts.config.model
        )
    )(jnp.asarray(pos, jnp.float32), jnp.asarray(q, jnp.float32))
    ll_jax = np.asarray(ll_jax, np.float64)
    assert np.array_equal(np.isfinite(ll_np), np.isfinite(ll_jax))
    fin = np.isfinite(ll_np)
    assert fin.mean() > 0.9
    np.testing.assert_allclose(ll_jax[fin], ll_np[fin], rtol=2e-5, atol=2e-3)


@needs_baseline
def test_numpy_baseline_tracks():
    sim = jn.simulate(scene="paper", motion="moving", num_frames=15, seed=4, include_init_pose=True)
    poses, seconds = baseline.track(sim.sequence, num_particles=1000, seed=0)
    err = metrics.pose_errors(poses, sim.sequence.gt_pose)
    assert seconds > 0 and err["position_mm"][-1] < 2.0 and err["rotation_deg"][-1] < 5.0


# ----------------------------------------------------------------------------- hot path


@pytest.mark.parametrize("shape", [(1,), (7, 3), (5000, 6)])
def test_prng_matches_jax_random(shape):
    """``prng`` reproduces ``jax.random``'s partitionable threefry streams."""
    key = jax.random.key(11)
    bits = jax.jit(lambda k: prng.random_bits(k, shape))(key)
    np.testing.assert_array_equal(bits, jax.random.bits(key, shape))
    uni = jax.jit(lambda k: prng.uniform(k, shape))(key)
    np.testing.assert_array_equal(uni, jax.random.uniform(key, shape))
    nor = jax.jit(lambda k: prng.normal(k, shape))(key)
    np.testing.assert_allclose(nor, jax.random.normal(key, shape), rtol=1e-5, atol=1e-5)
    keys = jax.random.split(key, 3)
    batched = jax.vmap(lambda k: prng.uniform(k, shape))(keys)
    np.testing.assert_array_equal(batched, jax.vmap(lambda k: jax.random.uniform(k, shape))(keys))


@pytest.mark.parametrize("shape", [(1, 1), (7, 3), (5000, 6)])
def test_normal_columns_is_the_transposed_draw_bit_for_bit(shape):
    """``prng.normal_columns`` lays the (n, m) stream out as (m, n), same bits."""
    key = jax.random.key(5)
    want = jax.jit(lambda k: prng.normal(k, shape))(key)
    got = jax.jit(lambda k: prng.normal_columns(k, shape))(key)
    assert got.shape == shape[::-1]
    np.testing.assert_array_equal(got, want.T)
    keys = jax.random.split(key, 3)
    batched = jax.jit(jax.vmap(lambda k: prng.normal_columns(k, shape)))(keys)
    want_batched = jax.jit(jax.vmap(lambda k: prng.normal(k, shape)))(keys)
    np.testing.assert_array_equal(batched, jnp.swapaxes(want_batched, 1, 2))
    with pytest.raises(ValueError, match=r"shape: expected a 2-D shape \(n, m\)"):
        prng.normal_columns(key, shape + (1,))
    with jax.enable_x64(True):  # other dtypes defer to jax.random
        got64 = prng.normal_columns(key, shape, jnp.float64)
        assert got64.dtype == jnp.float64
        np.testing.assert_array_equal(got64, jax.random.normal(key, shape, jnp.float64).T)


def test_erfinv_inverts_erf():
    x = np.concatenate([np.linspace(-0.999999, 0.999999, 20001), 1 - 2.0 ** -np.arange(1, 24)])
    y = np.asarray(prng.erfinv(jnp.asarray(x, jnp.float32)), np.float64)
    erf = np.vectorize(math.erf)(y)
    assert np.max(np.abs(erf - x.astype(np.float32))) < 3e-7


@pytest.mark.parametrize("name", ["stratified", "systematic"])
@pytest.mark.parametrize("kind", ["normal", "peaked", "sparse", "dead"])
def test_resampling_equals_searchsorted(name, kind):
    """The O(N) counting resampler gives ``np.searchsorted(cummax(cdf), u)``.

    The reference cdf is computed in the same compiled function; where fusion rounds it
    differently by an ulp, a uniform sitting on a breakpoint may pick the neighbouring
    index -- allowed only there.
    """
    rng = np.random.default_rng(hash((name, kind)) % 2**32)
    resampler = resampling.get_resampler(name)

    @jax.jit
    def run(key, lw):
        cdf = resampling.cdf(resampling.relative_weights(lw))
        r = prng.uniform(key, (lw.shape[0],) if name == "stratified" else ())
        u = (jnp.arange(lw.shape[0], dtype=jnp.float32) + r) / lw.shape[0]
        return resampler(key, lw), cdf, u

    for n in (1, 3, 1000, 20000):
        lw = {
            "normal": rng.normal(size=n) * 3,
            "peaked": np.where(np.arange(n) == n // 2, 40.0, rng.normal(size=n)),
            "sparse": np.where(rng.random(n) < 0.9, -np.inf, rng.normal(size=n)),
            "dead": np.full(n, -np.inf),
        }[kind]
        idx, cdf, u = (np.asarray(a) for a in run(jax.random.key(n), jnp.asarray(lw, jnp.float32)))
        cdf = np.maximum.accumulate(cdf)
        expected = np.minimum(np.searchsorted(cdf, u, side="right"), n - 1)
        assert np.all(np.diff(idx) >= 0) and idx.min() >= 0 and idx.max() <= n - 1
        bad = np.flatnonzero(idx != expected)
        assert bad.size <= max(1, n // 1000)
        for j in bad:
            lo, hi = sorted((int(idx[j]), int(expected[j])))
            assert np.all(np.abs(cdf[lo:hi] - u[j]) <= 4 * np.finfo(np.float32).eps)


def test_ess_and_relative_weights():
    """ESS against float64 1 / sum(w^2) of the normalised weights; dead clouds give N."""
    rng = np.random.default_rng(4)
    for lw in (rng.normal(size=500) * 4, np.where(rng.random(500) < 0.5, -np.inf, 0.0)):
        w = np.exp(lw - lw.max())
        w /= w.sum()
        got = float(resampling.ess(jnp.asarray(lw, jnp.float32)))
        assert abs(got - 1.0 / np.sum(w**2)) <= 1e-5 * got
    dead = jnp.full((7,), -jnp.inf)
    assert float(resampling.ess(dead)) == 7.0
    assert float(resampling.ess(dead.at[0].set(jnp.nan))) == 7.0
    assert np.all(np.asarray(resampling.relative_weights(dead)) == 1.0)
    grad = jax.grad(lambda lw: jnp.sum(resampling.relative_weights(lw)))(dead)
    assert np.all(np.asarray(grad) == 0.0)  # zero, not NaN, for a dead cloud


def test_first_argmax_matches_numpy_argmax():
    """The first maximum, ties and all -inf included, as ``np.argmax``."""
    rng = np.random.default_rng(5)
    cases = (
        rng.normal(size=1000),
        np.array([3.0, 1.0, 3.0, 3.0]),
        np.full(5, -np.inf),
        rng.integers(0, 4, 50).astype(float),
        np.array([-np.inf, 2.0, np.inf, np.inf]),
    )
    for v in cases:
        v32 = v.astype(np.float32)
        assert int(fastmath.first_argmax(jnp.asarray(v32))) == int(np.argmax(v32))


def test_weighted_outer_sum_matches_a_float64_einsum():
    """The scatter matrix by separate reductions against float64 NumPy, alone and under
    vmap over sequences (the batched filter's case), and exactly symmetric."""
    rng = np.random.default_rng(8)
    for n, k in ((1, 4), (64, 6), (5000, 6), (300, 3)):
        w = rng.exponential(size=n)
        x = rng.normal(size=(n, k))
        want = np.einsum("n,ni,nj->ij", w, x, x)
        got = np.asarray(
            fastmath.weighted_outer_sum(jnp.asarray(w, jnp.float32), jnp.asarray(x, jnp.float32))
        )
        np.testing.assert_allclose(got, want, rtol=2e-5 * np.sqrt(n), atol=1e-5 * np.sqrt(n))
        np.testing.assert_array_equal(got, got.T)
    ws, xs = rng.exponential(size=(3, 64)), rng.normal(size=(3, 64, 4))
    batched = jax.vmap(fastmath.weighted_outer_sum)(jnp.asarray(ws), jnp.asarray(xs))
    np.testing.assert_allclose(
        np.asarray(batched), np.einsum("bn,bni,bnj->bij", ws, xs, xs), rtol=1e-4, atol=1e-5
    )


def test_resampling_cdf_matches_float64_cumsum():
    """The pairwise-tree cdf against a float64 cumulative sum: O(log N) ulp."""
    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 1000, 20000):
        w = rng.exponential(size=n) * (rng.random(n) < 0.7)
        w[0] += 1e-3  # a positive total
        got = np.asarray(jax.jit(resampling.cdf)(jnp.asarray(w, jnp.float32)), np.float64)
        ref = np.cumsum(w.astype(np.float32).astype(np.float64))
        ref /= ref[-1]
        assert got[-1] == 1.0
        assert np.max(np.abs(got - ref)) <= 4 * np.log2(n + 1) * np.finfo(np.float32).eps


def test_fast_rotations_match_so3_and_libm():
    rng = np.random.default_rng(0)
    x = jnp.linspace(-200.0, 200.0, 200001, dtype=jnp.float32)
    s, c, _ = fastmath.sin_cos_reduced(x)
    xd = np.asarray(x, np.float64)
    assert np.max(np.abs(np.asarray(s) - np.sin(xd))) < 2e-7
    assert np.max(np.abs(np.asarray(c) - np.cos(xd))) < 2e-7
    for scale in (1e-7, 1e-3, 0.5, 3.0):
        om = jnp.asarray(rng.normal(size=(2000, 3)) * scale, jnp.float32)
        np.testing.assert_allclose(
            motion.quat_from_axis_angle_fast(om),
            jax.vmap(so3.quat_from_axis_angle)(om),
            atol=5e-7,
        )
        q = jax.vmap(so3.quat_from_axis_angle)(om) * jnp.where(
            jnp.asarray(rng.random((2000, 1)) < 0.5), -1.0, 1.0
        )
        np.testing.assert_allclose(
            estimate._log_quats(q), jax.vmap(so3.axis_angle_from_quat)(q), atol=1e-6
        )
    grad = jax.grad(lambda o: jnp.sum(motion.quat_from_axis_angle_fast(o)))(jnp.zeros(3))
    assert np.all(np.isfinite(grad))
    cos = jnp.asarray(np.linspace(-1.0, 1.0, 100001), jnp.float32)
    np.testing.assert_allclose(
        fastmath.arccos(cos), np.arccos(np.asarray(cos, np.float64)), atol=5e-7
    )


def test_fast_arctan2_matches_float64_libm_in_every_quadrant():
    rng = np.random.default_rng(4)
    scale = np.exp(rng.uniform(-20.0, 20.0, size=(200000, 1)))
    yx = (rng.normal(size=(200000, 2)) * scale).astype(np.float32)
    axes = np.array([[0, 0], [0, 1], [0, -1], [1, 0], [-1, 0], [1, 1], [-1, -1]], np.float32)
    yx = np.concatenate([yx, axes])
    got = np.asarray(fastmath.arctan2(jnp.asarray(yx[:, 0]), jnp.asarray(yx[:, 1])))
    want = np.arctan2(yx[:, 0].astype(np.float64), yx[:, 1].astype(np.float64))
    assert np.max(np.abs(got - want)) < 5e-7
    # float64 defers to jnp.arctan2
    with jax.enable_x64(True):
        y64, x64 = jnp.asarray(yx[:, 0], jnp.float64), jnp.asarray(yx[:, 1], jnp.float64)
        np.testing.assert_array_equal(fastmath.arctan2(y64, x64), jnp.arctan2(y64, x64))


def test_sample_motion_equals_propagate():
    rng = np.random.default_rng(1)
    n = 300
    pos = jnp.asarray(rng.normal(size=(n, 3)) * 0.01, jnp.float32)
    quats = jax.vmap(so3.quat_from_axis_angle)(jnp.asarray(rng.normal(size=(n, 3)), jnp.float32))
    action = jnp.asarray(rng.normal(size=6) * 0.01, jnp.float32)
    std = jnp.asarray([1e-4] * 3 + [1e-3] * 3, jnp.float32)
    key = jax.random.key(2)
    new_pos, new_q = jax.jit(motion.sample_motion)(key, pos, quats, action, std)
    noise = prng.normal(key, (n, 6))
    ref_pos, ref_q = jax.vmap(motion.propagate, in_axes=(0, 0, None, 0, None))(
        pos, quats, action, noise, std
    )
    np.testing.assert_allclose(new_pos, ref_pos, atol=1e-7)
    np.testing.assert_allclose(new_q, ref_q, atol=5e-7)


@pytest.mark.parametrize("vmapped", [False, True])
def test_sample_motion_with_jitter_equals_a_float64_reference(vmapped):
    """With the owed jitter (``extra_cov``) the increment is ``action + L z`` (L the
    Cholesky factor of diag(std^2) + extra_cov, z = ``prng.normal(key, (N, 6))``),
    applied as ``b + d[:3]``, ``exp(d[3:]) R``; both noise layouts, against float64."""
    rng = np.random.default_rng(3)
    n = 257
    pos = rng.normal(size=(n, 3)) * 0.01
    quats = np.asarray(jax.vmap(so3.quat_from_axis_angle)(jnp.asarray(rng.normal(size=(n, 3)))))
    action = rng.normal(size=6) * 0.01
    std = np.array([1e-4] * 3 + [1e-3] * 3)
    a = rng.normal(size=(6, 6)) * np.array([1e-4] * 3 + [1e-3] * 3)
    extra = a @ a.T
    key = jax.random.key(4)
    args = [jnp.asarray(x, jnp.float32) for x in (pos, quats, action, std, extra)]
    new_pos, new_q = jax.jit(lambda *a: motion.sample_motion(*a, vmapped=vmapped))(key, *args)
    z = np.asarray(prng.normal(key, (n, 6)), np.float64)
    delta = action + z @ np.linalg.cholesky(np.diag(std**2) + extra).T
    with jax.enable_x64(True):
        dq = jax.vmap(so3.quat_from_axis_angle)(jnp.asarray(delta[:, 3:]))
        ref_q = np.asarray(jax.vmap(so3.quat_multiply)(dq, jnp.asarray(quats, np.float64)))
    ref_q = ref_q / np.linalg.norm(ref_q, axis=1, keepdims=True)
    np.testing.assert_allclose(new_pos, pos + delta[:, :3], atol=1e-7)
    np.testing.assert_allclose(new_q, ref_q, atol=5e-7)


def test_sample_motion_under_vmap_draws_each_sequence_its_own_stream():
    """``vmapped=True`` under ``jax.vmap`` over sequences (the batched step's call):
    sequence b moves by ``prng.normal(key_b, (N, 6))`` exactly as one sequence does,
    however the draw is laid out inside (rows, materialised, then transposed)."""
    rng = np.random.default_rng(5)
    b, n = 3, 130
    pos = jnp.asarray(rng.normal(size=(b, n, 3)) * 0.01, jnp.float32)
    quats = jax.vmap(jax.vmap(so3.quat_from_axis_angle))(
        jnp.asarray(rng.normal(size=(b, n, 3)), jnp.float32)
    )
    action = jnp.asarray(rng.normal(size=(b, 6)) * 0.01, jnp.float32)
    std = jnp.asarray([1e-4] * 3 + [1e-3] * 3, jnp.float32)
    keys = jax.random.split(jax.random.key(6), b)
    batched = jax.jit(
        jax.vmap(lambda k, p, q, a: motion.sample_motion(k, p, q, a, std, vmapped=True))
    )(keys, pos, quats, action)
    for i in range(b):
        z = prng.normal(keys[i], (n, 6))
        want = motion.perturb_left(pos[i], quats[i], action[i] + z * std)
        np.testing.assert_allclose(batched[0][i], want[0], atol=1e-8)
        np.testing.assert_allclose(batched[1][i], want[1], atol=1e-7)
