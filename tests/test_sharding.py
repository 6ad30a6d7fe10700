"""Scale-out: ``track_batch`` sharded over several (simulated CPU) devices.

XLA_FLAGS must be set before JAX initialises, so the multi-device checks run in a
subprocess with ``--xla_force_host_platform_device_count=4``; the parent process keeps
its single CPU device.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxneedle import api, sharding
from jaxneedle.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]

# Runs in a fresh interpreter with 4 CPU devices.  A tree of 3 elements (padded to 4) is
# placed one per device, typed PRNG keys included; track_batch runs B = 5 sequences of
# different lengths (not a multiple of 4: padded to 8, 2 per device).
_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, numpy as np
    from jaxneedle import api, sharding
    from jaxneedle.simulator import Faults, simulate

    assert len(jax.devices()) == 4, jax.devices()
    seqs = [
        simulate("paper", motion="moving", num_frames=t, seed=s, include_init_pose=True).sequence
        for s, t in ((0, 10), (1, 7), (2, 10), (3, 9), (4, 6))
    ]
    # The options and the batch shape of the re-initialisation check below (5 sequences,
    # one chunk of 14), so both checks run the same two compiled programs (4 devices and
    # 1): each compile is tens of seconds of this script.
    opts = dict(model="2pt+em", num_particles=64, seed=5, chunk_size=14, reinit_after=3)

    # The state really is sharded: padded to 4, one element per device.
    tree = {"x": np.arange(3.0), "key": jax.random.split(jax.random.key(0), 3)}
    placed = sharding.shard_batch(tree)
    shards = placed["x"].addressable_shards
    layout = sorted((str(s.device), s.data.shape[0]) for s in shards)
    key_devices = len(placed["key"].sharding.device_set)

    multi = api.track_batch(seqs, **opts)
    single = api.track_batch(seqs, devices=jax.devices()[:1], **opts)
    out = {"layout": layout, "key_devices": key_devices, "x": np.asarray(placed["x"]).tolist()}
    for name in ("pose", "pose_cov", "ess", "log_evidence", "mode_weight", "status"):
        a = [np.asarray(getattr(r, name), np.float64) for r in multi]
        b = [np.asarray(getattr(r, name), np.float64) for r in single]
        out[name] = {
            "shapes_equal": [x.shape == y.shape for x, y in zip(a, b)],
            "max_abs": max(float(np.max(np.abs(x - y), initial=0.0)) for x, y in zip(a, b)),
            "bitwise": all(np.array_equal(x, y) for x, y in zip(a, b)),
            "finite": all(bool(np.all(np.isfinite(x))) for x in a),
        }
    out["lengths"] = [int(r.pose.shape[0]) for r in multi]

    # Re-initialisation on its device only: sequence 0 is regrasped (a 4 mm, 0.5 rad
    # jump) and loses its track; 5 sequences on 4 devices (padded to 8, 2 per device).
    jump = Faults(jump_frame=12, jump_pose=(4e-3, 0.0, 0.0, 0.0, 0.0, 0.5))
    seqs = [
        simulate("paper", motion="moving", num_frames=28, seed=10 + s, include_init_pose=True,
                 faults=jump if s == 0 else None).sequence
        for s in range(5)
    ]
    ropts = dict(opts, seed=1)  # the programs compiled above
    multi = api.track_batch(seqs, **ropts)
    single = api.track_batch(seqs, devices=jax.devices()[:1], **ropts)
    out["reinit"] = [np.flatnonzero(r.status & 32).tolist() for r in multi]
    out["reinit_single"] = [np.flatnonzero(r.status & 32).tolist() for r in single]
    # Up to and including the first re-seed (later frames of the re-seeded sequence
    # diverge from its round-off: 64 particles, an ESS of 4 after the jump).
    t0 = (out["reinit"][0] or [27])[0] + 1
    out["reinit_pose_max_abs"] = max(
        float(np.max(np.abs(a.pose[:t0] - b.pose[:t0]))) for a, b in zip(multi, single)
    )
    # The others through six frames after it: later, round-off may flip one of their own
    # resampling indices (64 particles; on commit 961e77d sequence 2 parted at frame 24
    # by 1 mm, as README "Determinism" describes), which says nothing about re-seeding.
    t1 = t0 + 6
    out["others_pose_max_abs"] = max(
        float(np.max(np.abs(a.pose[:t1] - b.pose[:t1]))) for a, b in zip(multi[1:], single[1:])
    )
    print("RESULT " + json.dumps(out))
    """
)


def _run_script(script: str, num_devices: int) -> dict:
    env = dict(os.environ)
    # XLA's default code generation, not the suite's faster-compiling flags
    # (tests/conftest.py).  With those, the re-seed frame's pose on four devices parted
    # from one device's by 0.017 (m or rad) instead of a few 1e-5: the batched solves
    # round differently in slices of 2 and in a batch of 5, and 64 particles amplify
    # it.  The tolerances below were measured under the defaults.
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={num_devices}"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    try:
        proc = subprocess.run(
            [sys.executable, "-c", script],
            env=env,
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=600,  # ~15 s here; a stuck device rendezvous shows its log below
        )
    except subprocess.TimeoutExpired as exc:
        err = exc.stderr.decode() if isinstance(exc.stderr, bytes) else exc.stderr or ""
        pytest.fail(f"{num_devices}-device script did not finish in 600 s: {err[-4000:]}")
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


@pytest.fixture(scope="module")
def four_devices() -> dict:
    return _run_script(_SCRIPT, 4)


def test_batch_is_padded_and_spread_over_four_devices(four_devices):
    # 3 elements -> padded to 4 (copy of the last), one per device; keys sharded too.
    assert four_devices["layout"] == [(f"TFRT_CPU_{i}", 1) for i in range(4)] or (
        sorted(n for _, n in four_devices["layout"]) == [1, 1, 1, 1]
        and len({d for d, _ in four_devices["layout"]}) == 4
    )
    assert four_devices["key_devices"] == 4
    assert four_devices["x"] == [0.0, 1.0, 2.0, 2.0]


def test_sharded_results_equal_the_single_device_run(four_devices):
    assert four_devices["lengths"] == [10, 7, 10, 9, 6]
    # pose_cov: 1.0e-8 seen once N = 64 anneals (ANNEAL_MIN_ESS): float32 round-off of
    # the annealed frames' covariances, computed in slices of 2 against one batch
    tol = {"pose": 1e-5, "pose_cov": 1e-7, "ess": 1e-2, "log_evidence": 1e-3, "mode_weight": 1e-5}
    for name, atol in tol.items():
        stats = four_devices[name]
        assert all(stats["shapes_equal"]), name
        assert stats["finite"], name
        assert stats["max_abs"] <= atol, (name, stats)
    assert four_devices["status"]["bitwise"]


def test_sharded_reinitialisation_is_per_device(four_devices):
    # Each device decides on its own slice whether to re-seed (no all-reduce): the
    # regrasped sequence is re-seeded on the same frame as on one device, the others
    # never.  The re-seed's batched LAPACK solves round differently in a slice of 2
    # than in a batch of 5 (a few 1e-5), which a 64-particle cloud then amplifies, so
    # poses are compared up to that frame and for the sequences not re-seeded.
    reinit = four_devices["reinit"]
    assert reinit[0] and reinit[1:] == [[], [], [], []], reinit
    assert reinit[0][0] == four_devices["reinit_single"][0][0]
    assert four_devices["reinit_pose_max_abs"] <= 1e-4
    assert four_devices["others_pose_max_abs"] <= 1e-5


def test_shard_batch_is_a_no_op_on_one_device():
    tree = {"a": jnp.arange(5.0), "key": jax.random.split(jax.random.key(1), 5)}
    out = sharding.shard_batch(tree, devices=jax.devices()[:1])
    assert out is tree


def test_padded_size():
    assert [sharding.padded_size(b, 4) for b in (1, 3, 4, 5, 8, 9)] == [4, 4, 4, 8, 8, 12]
    assert sharding.padded_size(7, 1) == 7


def test_shard_batch_rejects_ragged_leading_axes():
    devices = jax.devices()
    if len(devices) < 2:
        # One device: nothing is placed, so nothing is checked; use a fake second device.
        devices = [devices[0], devices[0]]
    with pytest.raises(ValueError, match="tree: expected one leading batch size"):
        sharding.shard_batch({"a": np.zeros(3), "b": np.zeros(4)}, devices=devices)


def test_batch_mesh_needs_a_device():
    with pytest.raises(ValueError, match="devices"):
        sharding.batch_mesh([])


def test_mesh_axis_name():
    mesh = sharding.batch_mesh()
    assert mesh.axis_names == ("batch",)
    assert mesh.devices.size == len(jax.devices())
    np.testing.assert_array_equal(mesh.devices.ravel(), np.array(jax.devices()))


def test_track_batch_rejects_an_empty_device_list():
    seq = simulate("paper", num_frames=3, seed=0, include_init_pose=True).sequence
    compiled_before = api.compile_count()
    with pytest.raises(ValueError, match="^devices: expected at least one device, got none$"):
        api.track_batch([seq], num_particles=8, devices=[])
    assert api.compile_count() == compiled_before
