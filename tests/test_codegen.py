"""The library under XLA's default code generation, which is what users run.

The suite compiles with flags that make compiling fast and the machine code slow
(``tests/conftest.py``: LLVM at -O0, XLA's older fusion emitters).  They change the code
generator, not the HLO, but a code generator can be wrong on its own.  So a subprocess
with XLA's defaults computes the per-particle log-likelihoods of every preset on the
same particles and frame, and tracks a short sequence; this process (the suite's
flags) computes the same, and the two must agree.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxneedle import api, metrics
from jaxneedle import filter as pf
from jaxneedle.geometry import so3
from jaxneedle.observations import presets
from jaxneedle.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]
FRAME, NUM_PARTICLES, TRACK_PARTICLES = 5, 256, 256


def _sequence():
    # Rendered, for nccs's detection image.
    return simulate(
        "paper", motion="moving", num_frames=12, seed=4, include_init_pose=True, render=True
    ).sequence


def _particles(seq):
    """Particles around the true pose of ``FRAME`` (float32 positions and quaternions)."""
    rng = np.random.default_rng(0)
    pose = seq.gt_pose[FRAME]
    pos = pose[:3] + rng.normal(size=(NUM_PARTICLES, 3)) * 1e-3
    rotvec = jax.vmap(so3.compose, in_axes=(0, None))(
        jnp.asarray(rng.normal(size=(NUM_PARTICLES, 3)) * 0.05), jnp.asarray(pose[3:])
    )
    quats = jax.vmap(so3.quat_from_axis_angle)(rotvec)
    return np.asarray(pos, np.float32), np.asarray(quats, np.float32)


def log_likelihoods(seq, pos, quats) -> dict[str, np.ndarray]:
    """Every preset's (N,) log-likelihoods of the particles at frame ``FRAME``."""
    scene = api.scene_from_sequence(seq)
    frame = api.frame_at(api.frames_from_sequence(seq, needs_images=True), FRAME)
    out = {}
    for name in presets.PRESETS:
        opts = api.make_options(seq.num_cameras, name, NUM_PARTICLES)
        ll, _ = jax.jit(
            lambda p, q, m=opts.config.model, o=opts.params.obs: pf.particle_log_likelihoods(
                p, q, frame, scene, o, m
            )
        )(jnp.asarray(pos), jnp.asarray(quats))
        out[name] = np.asarray(ll, np.float64)
    return out


def track_pose(seq) -> np.ndarray:
    return np.asarray(api.track(seq, model="2pt+em", num_particles=TRACK_PARTICLES, seed=0).pose)


_SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    sys.path.insert(0, sys.argv[1])
    import test_codegen as t

    seq = t._sequence()
    pos, quats = t._particles(seq)
    out = {"ll_" + k: v for k, v in t.log_likelihoods(seq, pos, quats).items()}
    np.savez(sys.argv[2], pose=t.track_pose(seq), **out)
    """
)


def test_default_codegen_gives_the_suites_numbers(tmp_path):
    env = dict(os.environ, XLA_FLAGS="", JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    out = tmp_path / "default.npz"
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT, str(Path(__file__).parent), str(out)],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    default = np.load(out)

    seq = _sequence()
    pos, quats = _particles(seq)
    ours = log_likelihoods(seq, pos, quats)
    for name, ll in ours.items():
        ref = default["ll_" + name]
        assert np.array_equal(np.isfinite(ll), np.isfinite(ref)), name
        fin = np.isfinite(ll)
        assert fin.mean() > 0.9, name
        spread = float(np.ptp(ll[fin]))
        assert spread > 1.0, (name, spread)  # the particles are told apart
        np.testing.assert_allclose(ll[fin], ref[fin], rtol=1e-5, atol=1e-3, err_msg=name)

    # The tracks: each accurate, and equal on frame 0 (the same particles, weighed by
    # the same likelihoods).  Later frames part: a last-digit difference in a weight
    # moves a resampling boundary, and the clouds differ from then on (measured: 1e-5 mm
    # apart at frame 0, 0.4 mm at frame 10; the suite's track within 0.4 mm / 2.6 deg
    # of the truth from frame 3 on).
    ours_pose = track_pose(seq)
    for pose in (ours_pose, default["pose"]):
        err = metrics.pose_errors(pose.astype(np.float64), seq.gt_pose)
        assert np.max(err["position_mm"][3:]) < 1.5 and np.max(err["rotation_deg"][3:]) < 5.0, err
    gap = metrics.pose_errors(ours_pose[:1].astype(np.float64), default["pose"][:1])
    assert gap["position_mm"][0] < 1e-3 and gap["rotation_deg"][0] < 1e-3, gap
