"""The speed benchmarks behind ``jaxneedle bench`` and ``benchmarks/run_all.py``.

Sections (each a function returning a JSON-able dict with an ``environment`` and a
list of ``rows``; ``run_suite`` runs them, prints the tables and writes
``<out>/<section>.json`` plus ``<out>/summary.md``):

- ``presets``: per-frame time of every preset at N = 5000 on the stereo paper scene:
  offline ``track`` (median of >= 5 repeats, after compilation) and the online
  ``Tracker.update`` latency (p50, p99), each as a ratio to the paper's 0.03 s budget;
  the compile time of each preset and the number of executables it added.
- ``recompile``: sequences of different lengths reuse one executable
  (``jaxneedle.api.compile_count()`` before / after each call).
- ``scaling``: time per frame and peak memory (XLA's buffer assignment of the compiled
  chunk) for N from 1e2 to 1e6.
- ``batched``: ``track_batch``'s computation (``filter.run_batch``) for B batched
  sequences at a constant N * B, in particle-updates per second (N B T / seconds).
- ``breakdown``: one frame split into noise generation, motion, likelihood, weights,
  estimate and resampling, each compiled alone.
- ``numpy_baseline``: ``benchmarks/numpy_baseline.py`` (a vectorised NumPy ``2pt+em``
  filter) against ``jaxneedle.track`` on the same sequence, in the same run.

Nothing here assumes a CPU: on a GPU the same code runs unchanged (timings block on
the results).  Times are wall-clock medians; a shared machine makes them noisy, so
every row records its repeats and the environment records the device and versions.
"""

from __future__ import annotations

import importlib.util
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxneedle import api, contract, metrics, motion, prng, resampling
from jaxneedle import estimate as estimate_lib
from jaxneedle import filter as pf
from jaxneedle.observations import presets as presets_lib
from jaxneedle.simulator import simulate

#: The paper's per-frame budget for 2 points + EM at 5000 particles (s).
PAPER_BUDGET_S = 0.03
#: The prior of every timed run: (position m, rotation rad) std around the sequence's
#: true first pose, as when a track is picked up from a previous one.  Tight enough that
#: the first frame is not annealed (``api.ANNEAL_BELOW``; the library default 2 mm /
#: 0.05 rad anneals it, a one-off few ms), so every timed frame is a tracking frame.
BENCH_INIT_STD = (2e-4, 5e-3)
SECTIONS = ("presets", "recompile", "scaling", "batched", "breakdown", "numpy_baseline")
#: What ``--quick`` runs by default (each compile costs seconds; batched adds one more).
QUICK_SECTIONS = ("presets", "recompile", "scaling", "breakdown", "numpy_baseline")
_BASELINE_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "numpy_baseline.py"


# --------------------------------------------------------------------------- helpers


def environment() -> dict:
    """Device, versions and host: recorded with every table."""
    import jaxlib

    devices = jax.devices()
    return {
        "devices": [str(d) for d in devices],
        "device_kind": devices[0].device_kind,
        "platform": devices[0].platform,
        "jax_version": jax.__version__,
        "jaxlib_version": jaxlib.__version__,
        "numpy_version": np.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        # The CPUs this process may run on (``taskset``, cgroups): XLA sizes its thread
        # pool by them.
        "usable_cpus": (
            len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        ),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def _block(tree):
    return jax.block_until_ready(tree)


def _timed(fn: Callable, *args, repeats: int = 5, warmup: int = 1) -> list[float]:
    """Wall seconds of ``repeats`` calls of ``fn(*args)`` (results blocked on)."""
    for _ in range(warmup):
        _block(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        _block(fn(*args))
        times.append(time.perf_counter() - start)
    return times


def _median(xs) -> float:
    return float(np.median(np.asarray(xs, float)))


def _paper_sequence(num_frames: int, seed: int = 0, render: bool = False):
    return simulate(
        scene="paper",
        motion="moving",
        num_frames=num_frames,
        seed=seed,
        include_init_pose=True,
        render=render,
    ).sequence


def _initial_state(seq, opts: api.Options, key=None) -> pf.FilterState:
    scene = api.scene_from_sequence(seq)
    frames = api.frames_from_sequence(seq, opts.config.model.needs_images)
    prior = api.initial_prior(seq, scene, frames, opts)
    key = jax.random.key(opts.seed) if key is None else key
    return pf.init(key, prior, opts.config)


def _run_chunk(state, frames, mask, scene, params, config):
    return pf.run(state, frames, scene, params, config, mask)


_run_chunk_jit = jax.jit(_run_chunk, static_argnames=("config",))


def _run_batch(states, frames, masks, scenes, params, config):
    return pf.run_batch(states, frames, scenes, params, config, masks)


_run_batch_jit = jax.jit(_run_batch, static_argnames=("config",))


def _peak_bytes(compiled) -> int | None:
    """Arguments + outputs + temporaries - aliased, from XLA's buffer assignment."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None
    if m is None:
        return None
    return int(
        m.argument_size_in_bytes
        + m.output_size_in_bytes
        + m.temp_size_in_bytes
        - m.alias_size_in_bytes
    )


def _loglog_slope(xs, ys) -> float:
    x, y = np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float))
    return float(np.polyfit(x, y, 1)[0]) if len(x) >= 2 else float("nan")


# --------------------------------------------------------------------------- presets


def bench_presets(
    models: Iterable[str] = tuple(presets_lib.PRESETS),
    num_particles: int = 5000,
    num_frames: int = 64,
    repeats: int = 5,
    online_frames: int = 200,
) -> dict:
    """Offline ``track`` and online ``Tracker.update`` per preset (paper stereo scene).

    Compile time: wall time of the first ``track`` call minus the median of the warm
    ones (the executable is built on the first call); ``compiles`` is how many
    executables that call added (``api.compile_count()``) and ``recompiles`` how many
    the warm calls added (0).  Online: the first update (which compiles) is reported
    apart; p50 / p99 are over the remaining updates, each one frame end to end (host
    input validation, the compiled step, the device-to-host copy of the estimate), on
    a separate simulation of ``online_frames + 1`` frames of the same scene; for
    ``nccs`` each update also validates and converts the frame's detection images.
    """
    rows = []
    for name in models:
        model = presets_lib.get_model(name)
        seq = _paper_sequence(num_frames, render=model.needs_images)
        before = api.compile_count()
        start = time.perf_counter()
        api.track(seq, model=name, num_particles=num_particles, init_std=BENCH_INIT_STD)
        first_wall = time.perf_counter() - start
        compiles = api.compile_count() - before
        walls, spf = [], []
        for _ in range(repeats):
            start = time.perf_counter()
            result = api.track(
                seq, model=name, num_particles=num_particles, init_std=BENCH_INIT_STD
            )
            walls.append(time.perf_counter() - start)
            spf.append(result.seconds_per_frame)
        row = {
            "model": name,
            "num_particles": num_particles,
            "num_frames": num_frames,
            "repeats": repeats,
            "offline_ms_per_frame": _median(spf) * 1e3,
            "offline_ms_per_frame_min": float(np.min(spf)) * 1e3,
            "offline_budget_ratio": PAPER_BUDGET_S / _median(spf),
            "compile_s": max(first_wall - _median(walls), 0.0),
            "compiles": compiles,
            "recompiles": api.compile_count() - before - compiles,
        }
        row.update(_online_latency(name, num_particles, online_frames))
        rows.append(row)
    return {"environment": environment(), "rows": rows}


def _online_latency(model: str, num_particles: int, num_frames: int) -> dict:
    """``Tracker.update`` latency over one coherent sequence of ``num_frames + 1``
    frames (its own simulation, so the loop never jumps back to the first frame and
    the tracker measured is a tracker that tracks: the row carries its median error and
    how many frames were resampled, inconsistent or re-seeded)."""
    needs_images = presets_lib.get_model(model).needs_images
    seq = _paper_sequence(num_frames + 1, render=needs_images)
    tracker = api.Tracker(
        seq,
        model=model,
        num_particles=num_particles,
        init_pose=seq.init_pose,
        init_std=BENCH_INIT_STD,
    )
    latencies, poses, statuses = [], [], []
    first = None
    for t in range(seq.num_frames):
        detections = contract.frame_detections(seq, t)
        action = seq.actions[t] if seq.actions is not None else None
        image = seq.detection_image[t] if needs_images else None
        start = time.perf_counter()
        est = tracker.update(detections, action, detection_image=image)
        elapsed = time.perf_counter() - start
        poses.append(est.pose)
        statuses.append(est.status)
        if first is None:
            first = elapsed
        else:
            latencies.append(elapsed)
    p50 = float(np.percentile(latencies, 50))
    counts = pf.status_counts(statuses)
    errors = metrics.pose_errors(np.stack(poses), seq.gt_pose)
    return {
        "online_first_update_s": first,
        "online_p50_ms": p50 * 1e3,
        "online_p99_ms": float(np.percentile(latencies, 99)) * 1e3,
        "online_budget_ratio": PAPER_BUDGET_S / p50,
        "online_updates": len(latencies),
        "online_median_error_mm": float(np.median(errors["position_mm"])),
        "online_median_error_deg": float(np.median(errors["rotation_deg"])),
        "online_resampled_frames": counts["resampled"],
        "online_inconsistent_frames": counts["inconsistent"],
        "online_reinitialised_frames": counts["reinitialised"],
    }


# --------------------------------------------------------------------------- recompile


def bench_recompile(
    lengths: Iterable[int] = (37, 64, 100, 150),
    num_particles: int = 5000,
    model: str = "2pt+em",
) -> dict:
    """``track`` on sequences of different lengths: one executable for all of them."""
    rows = []
    for i, length in enumerate(lengths):
        seq = _paper_sequence(length, seed=i)
        before = api.compile_count()
        start = time.perf_counter()
        result = api.track(seq, model=model, num_particles=num_particles, init_std=BENCH_INIT_STD)
        rows.append(
            {
                "num_frames": length,
                "compile_count_before": before,
                "compile_count_after": api.compile_count(),
                "new_compiles": api.compile_count() - before,
                "wall_s": time.perf_counter() - start,
                "ms_per_frame": result.seconds_per_frame * 1e3,
            }
        )
    return {
        "environment": environment(),
        "model": model,
        "num_particles": num_particles,
        "chunk_size": api.DEFAULT_CHUNK,
        "rows": rows,
        "recompiled_after_first": int(sum(r["new_compiles"] for r in rows[1:])),
    }


# --------------------------------------------------------------------------- scaling


def _frames_for(num_particles: int) -> int:
    return 16 if num_particles <= 100_000 else 4


def bench_scaling(
    particle_counts: Iterable[int] = (100, 1_000, 10_000, 100_000, 1_000_000),
    model: str = "2pt+em",
    repeats: int = 5,
) -> dict:
    """Time per frame and peak memory against N (one compiled chunk of frames each).

    The chunk is ``filter.run`` under ``jit``, as in ``track``; each repeat runs it from
    the same initial state.  ``slope`` is the log-log slope of time against N over the
    rows with N >= 1e4 (1: linear; below that, fixed per-frame overheads dominate).
    """
    rows = []
    for n in particle_counts:
        frames_n = _frames_for(n)
        seq = _paper_sequence(frames_n)
        opts = api.make_options(seq.num_cameras, model, n, init_std=BENCH_INIT_STD)
        scene = api.scene_from_sequence(seq)
        frames = api.frames_from_sequence(seq, opts.config.model.needs_images)
        state = _initial_state(seq, opts)
        mask = jnp.ones((frames_n,), bool)
        start = time.perf_counter()
        compiled = _run_chunk_jit.lower(
            state, frames, mask, scene, opts.params, opts.config
        ).compile()
        compile_s = time.perf_counter() - start
        times = _timed(compiled, state, frames, mask, scene, opts.params, repeats=repeats)
        spf = _median(times) / frames_n
        peak = _peak_bytes(compiled)
        rows.append(
            {
                "num_particles": n,
                "num_frames": frames_n,
                "repeats": repeats,
                "ms_per_frame": spf * 1e3,
                "ns_per_particle_update": spf / n * 1e9,
                "particle_updates_per_s": n / spf,
                "peak_bytes": peak,
                "bytes_per_particle": None if peak is None else peak / n,
                "compile_s": compile_s,
            }
        )
        del compiled, state, frames
    big = [r for r in rows if r["num_particles"] >= 10_000]
    slope = _loglog_slope([r["num_particles"] for r in big], [r["ms_per_frame"] for r in big])
    mem = [r for r in big if r["peak_bytes"] is not None]
    mem_slope = _loglog_slope([r["num_particles"] for r in mem], [r["peak_bytes"] for r in mem])
    return {
        "environment": environment(),
        "model": model,
        "rows": rows,
        "time_slope": slope,
        "memory_slope": mem_slope,
    }


# --------------------------------------------------------------------------- batched


def bench_batched(
    batch_sizes: Iterable[int] = (1, 4, 16, 64, 256, 1024),
    particles_total: int = 65_536,
    num_frames: int = 16,
    model: str = "2pt+em",
    repeats: int = 5,
    distinct_sequences: int = 8,
) -> dict:
    """``track_batch``'s computation for B sequences of N = particles_total / B each.

    B sequences (``distinct_sequences`` simulated ones, repeated) are stacked and run
    through ``filter.run_batch`` under ``jit`` -- exactly ``track_batch``'s compiled
    chunk; the host-side preparation is left out.  For B > 1, under ``vmap``,
    ``lax.cond`` becomes a select, so resampling is computed every frame; B = 1 runs
    ``filter.run`` itself, which resamples only when the ESS drops.
    """
    seqs = [_paper_sequence(num_frames, seed=s) for s in range(distinct_sequences)]
    rows = []
    for b in batch_sizes:
        n = max(1, particles_total // b)
        opts = api.make_options(seqs[0].num_cameras, model, n, init_std=BENCH_INIT_STD)
        per_seq = []
        for i in range(distinct_sequences):
            seq = seqs[i]
            scene = api.scene_from_sequence(seq)
            frames = api.frames_from_sequence(seq, opts.config.model.needs_images)
            per_seq.append((scene, frames, api.initial_prior(seq, scene, frames, opts)))

        def stack(xs):
            return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)

        picks = [per_seq[i % distinct_sequences] for i in range(b)]
        scenes = stack([p[0] for p in picks])
        frames = stack([p[1] for p in picks])
        keys = jax.random.split(jax.random.key(opts.seed), b)
        states = stack([pf.init(keys[i], picks[i][2], opts.config) for i in range(b)])
        masks = jnp.ones((b, num_frames), bool)
        start = time.perf_counter()
        compiled = _run_batch_jit.lower(
            states, frames, masks, scenes, opts.params, opts.config
        ).compile()
        compile_s = time.perf_counter() - start
        times = _timed(compiled, states, frames, masks, scenes, opts.params, repeats=repeats)
        seconds = _median(times)
        rows.append(
            {
                "batch": b,
                "num_particles": n,
                "num_frames": num_frames,
                "repeats": repeats,
                "ms_per_batched_frame": seconds / num_frames * 1e3,
                "particle_updates_per_s": n * b * num_frames / seconds,
                "peak_bytes": _peak_bytes(compiled),
                "compile_s": compile_s,
            }
        )
        del compiled, states, frames, scenes
    return {
        "environment": environment(),
        "model": model,
        "particles_total": particles_total,
        "rows": rows,
        "min_particle_updates_per_s": min(r["particle_updates_per_s"] for r in rows),
    }


# --------------------------------------------------------------------------- breakdown


def bench_breakdown(num_particles: int = 5000, model: str = "2pt+em", repeats: int = 20) -> dict:
    """One frame, stage by stage, each stage compiled on its own (medians of repeats),
    from the cloud the filter holds after frames 0-3.

    Stages: the 6 N motion normals alone; the motion step (normals included, with the
    regularisation jitter owed from the last resampling folded into its noise); the
    likelihood of all particles; normalisation, evidence and ESS; the estimate (mode
    split, Markley mean, covariance); resampling indices; the resampling branch
    (indices and gather); and the whole ``filter.step``.  Separately compiled stages
    lose fusion across stage boundaries, so their sum is near, not equal to, the step.
    """
    seq = _paper_sequence(8, render=presets_lib.get_model(model).needs_images)
    opts = api.make_options(seq.num_cameras, model, num_particles, init_std=BENCH_INIT_STD)
    cfg, params = opts.config, opts.params
    scene = api.scene_from_sequence(seq)
    frames = api.frames_from_sequence(seq, cfg.model.needs_images)
    frame = api.frame_at(frames, 4)
    # A tracking cloud: the prior run through frames 0-3, then frame 4 is timed.
    head = jax.tree_util.tree_map(lambda a: a[:4], frames)
    state, _ = jax.jit(lambda st, fr: pf.run(st, fr, scene, params, cfg))(
        _initial_state(seq, opts), head
    )
    key = jax.random.key(1)
    n = num_particles
    lw = jax.jit(
        lambda s: pf.particle_log_likelihoods(
            s.position, s.quat, frame, scene, params.obs, cfg.model
        )[0]
    )(state)
    lw = resampling.normalize(resampling.sanitize(lw))[0]
    cov = estimate_lib.weighted_estimate(state.position, state.quat, lw).pose_cov
    resampler = resampling.get_resampler(cfg.resampling)
    jitter = pf.jitter_covariance(cov, pf.kernel_bandwidth(n, cfg.jitter_scale))

    def weights(lw_prev, ll):
        lw_ = resampling.normalize(lw_prev)[0] + resampling.sanitize(ll)
        log_z = jax.scipy.special.logsumexp(lw_)
        lw_ = lw_ - log_z
        return lw_, log_z, resampling.ess(lw_)

    def resample_branch(k, s, lw_):
        idx = resampler(k, lw_)
        return s.position[idx], s.quat[idx]

    stages = [
        ("noise: 6N normals", lambda k, s: prng.normal_columns(k, (n, 6))),
        (
            "motion (incl. noise and jitter)",
            lambda k, s: motion.sample_motion(
                k, s.position, s.quat, frame.action, params.motion_std, jitter
            ),
        ),
        (
            "likelihood",
            lambda k, s: pf.particle_log_likelihoods(
                s.position, s.quat, frame, scene, params.obs, cfg.model
            ),
        ),
        ("weights: normalise, evidence, ESS", lambda k, s: weights(s.log_weight, lw)),
        ("estimate", lambda k, s: estimate_lib.weighted_estimate(s.position, s.quat, lw)),
        ("resampling indices", lambda k, s: resampler(k, lw)),
        ("resampling: indices + gather", lambda k, s: resample_branch(k, s, lw)),
        ("full step", lambda k, s: pf.step(s._replace(key=k), frame, scene, params, cfg)),
    ]
    rows = []
    for name, fn in stages:
        f = jax.jit(fn)
        times = _timed(f, key, state, repeats=repeats, warmup=2)
        rows.append({"stage": name, "ms": _median(times) * 1e3, "ms_min": min(times) * 1e3})
    step_ms = rows[-1]["ms"]
    for r in rows:
        r["percent_of_step"] = 100.0 * r["ms"] / step_ms
    return {
        "environment": environment(),
        "model": model,
        "num_particles": num_particles,
        "repeats": repeats,
        "rows": rows,
    }


# --------------------------------------------------------------------------- baseline


def load_numpy_baseline():
    """The ``benchmarks/numpy_baseline.py`` module (None when not in a source checkout)."""
    if not _BASELINE_PATH.exists():
        return None
    name = "jaxneedle_numpy_baseline"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, _BASELINE_PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def bench_numpy_baseline(
    num_particles: int = 5000,
    num_frames: int = 30,
    repeats: int = 5,
    dtypes: Iterable[str] = ("float64", "float32"),
    seed: int = 0,
) -> dict:
    """The vectorised NumPy ``2pt+em`` filter vs ``jaxneedle.track``, same sequence."""
    from jaxneedle import metrics

    baseline = load_numpy_baseline()
    if baseline is None:
        return {"environment": environment(), "rows": [], "skipped": str(_BASELINE_PATH)}
    seq = _paper_sequence(num_frames, seed=seed)
    kwargs = dict(num_particles=num_particles, seed=seed, init_std=BENCH_INIT_STD)
    api.track(seq, **kwargs)  # compile (or cache hit)
    jax_runs = [api.track(seq, **kwargs) for _ in range(repeats)]
    jax_spf = _median([r.seconds_per_frame for r in jax_runs])
    err = metrics.pose_errors(jax_runs[0].pose, seq.gt_pose)
    rows = [
        {
            "implementation": "jaxneedle.track (float32)",
            "ms_per_frame": jax_spf * 1e3,
            "speedup_vs_this": 1.0,
            "final_position_mm": float(err["position_mm"][-1]),
            "final_rotation_deg": float(err["rotation_deg"][-1]),
        }
    ]
    for dtype in dtypes:
        spf = []
        poses = None
        for _ in range(max(1, min(repeats, 3))):
            poses, s = baseline.track(
                seq, num_particles, seed=seed, dtype=np.dtype(dtype), init_std=BENCH_INIT_STD
            )
            spf.append(s)
        err = metrics.pose_errors(poses, seq.gt_pose)
        rows.append(
            {
                "implementation": f"NumPy baseline ({dtype})",
                "ms_per_frame": _median(spf) * 1e3,
                "speedup_vs_this": _median(spf) / jax_spf,
                "final_position_mm": float(err["position_mm"][-1]),
                "final_rotation_deg": float(err["rotation_deg"][-1]),
            }
        )
    return {
        "environment": environment(),
        "num_particles": num_particles,
        "num_frames": num_frames,
        "rows": rows,
        "jax_speedup": min(r["speedup_vs_this"] for r in rows[1:]) if len(rows) > 1 else None,
    }


# --------------------------------------------------------------------------- tables


_COLUMNS = {
    "presets": [
        ("model", "model", "{}"),
        ("offline_ms_per_frame", "offline ms/frame", "{:.3f}"),
        ("offline_budget_ratio", "x budget", "{:.0f}"),
        ("online_p50_ms", "online p50 ms", "{:.3f}"),
        ("online_p99_ms", "online p99 ms", "{:.3f}"),
        ("online_budget_ratio", "x budget", "{:.0f}"),
        ("online_median_error_mm", "online err mm", "{:.2f}"),
        ("online_reinitialised_frames", "online re-seeds", "{}"),
        ("compile_s", "compile s", "{:.1f}"),
        ("compiles", "compiles", "{}"),
        ("recompiles", "recompiles", "{}"),
    ],
    "recompile": [
        ("num_frames", "frames", "{}"),
        ("compile_count_before", "count before", "{}"),
        ("compile_count_after", "count after", "{}"),
        ("ms_per_frame", "ms/frame", "{:.3f}"),
    ],
    "scaling": [
        ("num_particles", "N", "{:.0e}"),
        ("num_frames", "frames", "{}"),
        ("ms_per_frame", "ms/frame", "{:.3f}"),
        ("ns_per_particle_update", "ns/particle", "{:.1f}"),
        ("peak_bytes", "peak MiB", "mib"),
        ("bytes_per_particle", "B/particle", "{:.0f}"),
        ("compile_s", "compile s", "{:.1f}"),
    ],
    "batched": [
        ("batch", "B", "{}"),
        ("num_particles", "N", "{}"),
        ("ms_per_batched_frame", "ms/frame (all B)", "{:.3f}"),
        ("particle_updates_per_s", "particle-updates/s", "{:.2e}"),
        ("peak_bytes", "peak MiB", "mib"),
        ("compile_s", "compile s", "{:.1f}"),
    ],
    "breakdown": [
        ("stage", "stage", "{}"),
        ("ms", "ms (median)", "{:.3f}"),
        ("ms_min", "ms (min)", "{:.3f}"),
        ("percent_of_step", "% of step", "{:.0f}"),
    ],
    "numpy_baseline": [
        ("implementation", "implementation", "{}"),
        ("ms_per_frame", "ms/frame", "{:.3f}"),
        ("speedup_vs_this", "jaxneedle speed-up", "{:.1f}x"),
        ("final_position_mm", "final err mm", "{:.2f}"),
        ("final_rotation_deg", "final err deg", "{:.2f}"),
    ],
}


def _cell(value, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if fmt == "mib":
        return f"{value / 2**20:.1f}"
    return fmt.format(value)


def format_table(section: str, result: dict) -> str:
    """A Markdown table of a section's rows."""
    cols = _COLUMNS[section]
    lines = [
        "| " + " | ".join(title for _, title, _ in cols) + " |",
        "|" + "|".join("---" for _ in cols) + "|",
    ]
    for row in result.get("rows", []):
        lines.append("| " + " | ".join(_cell(row.get(k), f) for k, _, f in cols) + " |")
    return "\n".join(lines)


def section_header(section: str, result: dict, command: str) -> str:
    env = result.get("environment", {})
    extra = {
        k: result[k]
        for k in (
            "model",
            "num_particles",
            "num_frames",
            "particles_total",
            "chunk_size",
            "time_slope",
            "memory_slope",
            "recompiled_after_first",
            "min_particle_updates_per_s",
            "jax_speedup",
        )
        if k in result
    }
    return "\n".join(
        [
            f"### {section}",
            "",
            f"command: `{command}`",
            f"device: {', '.join(env.get('devices', []))} ({env.get('device_kind')}); "
            f"JAX {env.get('jax_version')}, jaxlib {env.get('jaxlib_version')}; "
            f"{env.get('cpu_count')} CPUs ({env.get('usable_cpus')} usable), "
            f"load {env.get('load_average')}",
            "" if not extra else "; ".join(f"{k} = {_fmt_extra(v)}" for k, v in extra.items()),
        ]
    )


def _fmt_extra(v) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def print_section(section: str, result: dict, command: str, stream=None) -> str:
    text = section_header(section, result, command) + "\n\n" + format_table(section, result)
    print(text + "\n", file=stream or sys.stdout, flush=True)
    return text


def write_json(path: Path, result: dict) -> None:
    """``result`` as strict JSON at ``path`` (NaN: ``null``), written atomically."""
    contract.write_text_atomic(path, contract.to_json(result, indent=2, default=str) + "\n")


# --------------------------------------------------------------------------- suite


def suite_config(quick: bool) -> dict:
    """Arguments of every section in full and quick mode."""
    if quick:
        return {
            "presets": {"models": ("2pt+em",), "num_frames": 32, "online_frames": 30},
            "recompile": {"lengths": (20, 45)},
            "scaling": {"particle_counts": (1_000,), "repeats": 5},
            "batched": {"batch_sizes": (4,), "particles_total": 4096, "num_frames": 8},
            "breakdown": {"repeats": 10},
            "numpy_baseline": {"num_frames": 10, "repeats": 5, "dtypes": ("float64",)},
        }
    return {
        "presets": {},
        "recompile": {},
        "scaling": {},
        "batched": {},
        "breakdown": {},
        "numpy_baseline": {},
    }


_FUNCTIONS = {
    "presets": bench_presets,
    "recompile": bench_recompile,
    "scaling": bench_scaling,
    "batched": bench_batched,
    "breakdown": bench_breakdown,
    "numpy_baseline": bench_numpy_baseline,
}


def run_section(name: str, **kwargs) -> dict:
    """One section by name (``SECTIONS``), with its keyword arguments."""
    if name not in _FUNCTIONS:
        raise ValueError(f"section: expected one of {SECTIONS}, got {name!r}")
    return _FUNCTIONS[name](**kwargs)


def run_suite(out_dir, quick: bool = False, sections=None, stream=None) -> dict:
    """Run the benchmark sections, print their tables, write JSON and a summary.

    Args:
      out_dir: folder for ``<section>.json`` and ``summary.md`` (created).
      quick: a reduced configuration for smoke runs (about 1.5 CPU-minutes, mostly
        compilation: 2pt+em only, one N, no batched section unless asked for).
      sections: names from ``SECTIONS`` (default: all, or ``QUICK_SECTIONS``).
      stream: where the tables go (default ``sys.stderr``, so that ``jaxneedle bench
        --json`` keeps stdout for its JSON line).

    Returns:
      A summary dict: ``summary_line``, the headline figures, the files written, the
      wall time of each section.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stream = sys.stderr if stream is None else stream
    if sections is None:
        sections = QUICK_SECTIONS if quick else SECTIONS
    names = tuple(sections)
    for name in names:
        if name not in _FUNCTIONS:
            raise ValueError(f"sections: expected names from {SECTIONS}, got {name!r}")
    config = suite_config(quick)
    command = "jaxneedle bench" + (" --quick" if quick else "") + f" --out {out}"
    results, texts, files, walls = {}, [], [], {}
    for name in names:
        start = time.perf_counter()
        results[name] = _FUNCTIONS[name](**config[name])
        walls[name] = time.perf_counter() - start
        results[name]["wall_s"] = walls[name]
        results[name]["quick"] = quick
        path = out / f"{name}.json"
        write_json(path, results[name])
        files.append(str(path))
        texts.append(print_section(name, results[name], command, stream))
    headline = _headline(results)
    summary_path = out / "summary.md"
    contract.write_text_atomic(
        summary_path,
        "# jaxneedle benchmarks\n\n"
        + "\n".join(f"- {k}: {_fmt_extra(v)}" for k, v in headline.items())
        + "\n\n"
        + "\n\n".join(texts)
        + "\n",
    )
    files.append(str(summary_path))
    line = "bench: " + ", ".join(f"{k} {_fmt_extra(v)}" for k, v in headline.items())
    return {
        "summary_line": line + f" (results in {out})",
        "headline": headline,
        "files": files,
        "section_wall_s": walls,
        "quick": quick,
    }


def _headline(results: dict) -> dict:
    head = {}
    rows = {r["model"]: r for r in results.get("presets", {}).get("rows", [])}
    if "2pt+em" in rows:
        head["2pt+em offline ms/frame"] = rows["2pt+em"]["offline_ms_per_frame"]
        if "online_p50_ms" in rows["2pt+em"]:
            head["2pt+em online p50 ms"] = rows["2pt+em"]["online_p50_ms"]
    if "nccs" in rows:
        head["nccs offline ms/frame"] = rows["nccs"]["offline_ms_per_frame"]
    if results.get("numpy_baseline", {}).get("jax_speedup") is not None:
        head["speed-up vs NumPy"] = results["numpy_baseline"]["jax_speedup"]
    if "scaling" in results and math.isfinite(results["scaling"]["time_slope"]):
        head["time slope in N"] = results["scaling"]["time_slope"]  # needs two N or more
    if "batched" in results:
        head["min batched particle-updates/s"] = results["batched"]["min_particle_updates_per_s"]
    if "recompile" in results:
        head["recompiles for new lengths"] = results["recompile"]["recompiled_after_first"]
    return head
