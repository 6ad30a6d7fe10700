"""Shared test fixtures and the hypothesis profile.

`make_sequence` builds a small, geometrically consistent `Sequence` (a needle moving
at constant velocity, seen by a ring of cameras that look at the origin), usable by
every test module::

    from conftest import make_sequence

    seq = make_sequence(num_frames=4, num_cameras=2, num_body=3)

The pixels are exact projections (plus optional Gaussian noise), the actions are the
exact per-frame increments of the ground truth, and ``init_pose`` is the pose one
step before frame 0, so ``actions[0]`` moves it onto ``gt_pose[0]``.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys

#: Compile for tests, not for speed: the suite is dominated by XLA:CPU compile time (each
#: test builds its own filter configuration).  On a 2-core machine with two test workers,
#: splitting one module's code generation over threads, LLVM's optimisation passes and
#: XLA's newer fusion emitters cost more compile time than the faster machine code saves
#: in these small runs.  The flags change how the machine code is generated (one codegen
#: thread, LLVM at -O0 without its expensive passes, the older fusion emitters), not the
#: HLO XLA builds.  ``tests/test_codegen.py`` checks, in a subprocess under XLA's default
#: code generation (what users run), that every preset gives the same log-likelihoods
#: and a short track its accuracy; the four-device subprocess of
#: ``tests/test_sharding.py`` runs under the defaults too.  The last two flags halve the
#: suite's time (README, Quickstart, has the runs).  Set XLA_FLAGS to choose others
#: (``XLA_FLAGS=`` for XLA's defaults).
TEST_XLA_FLAGS = (
    "--xla_cpu_parallel_codegen_split_count=1",
    "--xla_llvm_disable_expensive_passes=true",
    "--xla_backend_optimization_level=0",
    "--xla_cpu_use_fusion_emitters=false",
)


def _set_test_xla_flags() -> None:
    """``TEST_XLA_FLAGS`` unless XLA_FLAGS is set, if this jaxlib knows them.

    XLA aborts the process on a flag it does not know, and jax is not pinned: a jaxlib
    that dropped one of these flags would fail every test.  So a subprocess tries them
    first (about 1.5 s, once: the xdist workers inherit the controller's environment),
    and the suite falls back to XLA's defaults, with a note on stderr, when it fails."""
    if "XLA_FLAGS" in os.environ:
        return
    flags = " ".join(TEST_XLA_FLAGS)
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    try:
        probe = subprocess.run(
            [sys.executable, "-c", "import jax; jax.devices()"],
            env=env,
            capture_output=True,
            timeout=300,
        )
        known = probe.returncode == 0
    except (OSError, subprocess.SubprocessError):
        known = False
    if not known:
        print(f"conftest: this jaxlib refused XLA_FLAGS={flags!r}; XLA's defaults", file=sys.stderr)
    os.environ["XLA_FLAGS"] = flags if known else ""


_set_test_xla_flags()

import cv2  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

from jaxneedle.contract import Sequence  # noqa: E402

#: JAX's monitoring events for tracing a function and for compiling it.
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"
COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


@contextlib.contextmanager
def jax_events(names=(TRACE_EVENT, COMPILE_EVENT)):
    """The list of JAX's monitoring events named in ``names`` that happen inside the
    block: empty after it means the block traced and compiled nothing."""
    events = []

    def listen(name, seconds, **kwargs):
        if name in names:
            events.append(name)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield events
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


@pytest.fixture
def x64():
    """Run one test in float64 and restore the previous setting afterwards."""
    with jax.enable_x64(True):
        yield


# Fixed seeds everywhere (derandomize): a failure reproduces on every run and machine.
settings.register_profile(
    "jaxneedle",
    deadline=None,
    derandomize=True,
    max_examples=50,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("jaxneedle")


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues via OpenCV (an independent reference for the library's own code)."""
    R, _ = cv2.Rodrigues(np.asarray(rotvec, dtype=np.float64).reshape(3, 1))
    return R


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Inverse Rodrigues via OpenCV."""
    q, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    return q.reshape(3)


def look_at_extrinsics(centre_ref: np.ndarray, target_ref: np.ndarray) -> np.ndarray:
    """A (4, 4) OpenCV camera (x right, y down, z forward) at ``centre_ref``."""
    z = target_ref - centre_ref
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in the reference frame
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ centre_ref
    return T


def project(K: np.ndarray, T: np.ndarray, points_ref: np.ndarray) -> np.ndarray:
    """Pinhole projection of (..., 3) reference-frame points to (..., 2) pixels."""
    cam = points_ref @ T[:3, :3].T + T[:3, 3]
    uvw = cam @ K.T
    return uvw[..., :2] / uvw[..., 2:3]


def needle_points(radius_m: float, angles_rad: np.ndarray) -> np.ndarray:
    """Needle-frame points on the circle at the given angles, (N, 3)."""
    return np.stack(
        [radius_m * np.cos(angles_rad), radius_m * np.sin(angles_rad), 0.0 * angles_rad], axis=-1
    )


def make_sequence(
    num_frames: int = 4,
    num_cameras: int = 2,
    num_body: int = 3,
    *,
    seed: int = 0,
    radius_m: float = 0.012,
    arc_rad: float = 3.0 * np.pi / 4.0,
    image_size: tuple[int, int] = (640, 480),
    distance_m: float = 0.15,
    noise_px: float = 0.0,
    with_actions: bool = True,
    with_init_pose: bool = True,
    with_gt_pose: bool = True,
    with_detection_image: bool = False,
) -> Sequence:
    """A small valid sequence (see the module docstring).

    Args:
      num_frames: T >= 1.
      num_cameras: C >= 1 (camera 0 on the optical axis, the others on a ring).
      num_body: M >= 0 body points, evenly spread strictly inside the arc.
      seed: seeds the trajectory's velocity and the pixel noise.
      radius_m: needle radius.
      arc_rad: needle arc from tail to tip.
      image_size: (width, height) of every camera.
      distance_m: distance of the cameras from the origin.
      noise_px: standard deviation of Gaussian pixel noise.
      with_actions: include exact ``actions``.
      with_init_pose: include ``init_pose`` (the pose one step before frame 0).
      with_gt_pose: include ``gt_pose``.
      with_detection_image: include a (T, C, H, W) uint8 image with the arc drawn.

    Returns:
      A `Sequence` that passes `validate_sequence`.
    """
    rng = np.random.default_rng(seed)
    width, height = image_size
    f_px = 1.25 * width
    K = np.array([[f_px, 0.0, (width - 1) / 2.0], [0.0, f_px, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    intrinsics = np.stack([K] * num_cameras)
    extrinsics = []
    for c in range(num_cameras):
        if c == 0:
            offset = np.zeros(2)
        else:
            phi = 2.0 * np.pi * (c - 1) / max(num_cameras - 1, 1)
            offset = 0.2 * distance_m * np.array([np.cos(phi), np.sin(phi)])
        centre = np.array([offset[0], offset[1], -distance_m])
        extrinsics.append(look_at_extrinsics(centre, np.zeros(3)))
    extrinsics = np.stack(extrinsics)

    # Constant-velocity trajectory: b_t = b_0 + t v, R_t = exp(w) R_{t-1}.
    b0 = np.array([0.002, -0.001, 0.003])
    R0 = rotvec_to_matrix(np.array([0.5, 0.2, 0.3]))
    v = rng.normal(0.0, 5e-4, size=3)
    w = rng.normal(0.0, 0.02, size=3)
    Rw = rotvec_to_matrix(w)
    gt = np.zeros((num_frames, 6))
    R = R0
    for t in range(num_frames):
        gt[t, :3] = b0 + t * v
        gt[t, 3:] = matrix_to_rotvec(R)
        R = Rw @ R
    init_pose = np.concatenate([b0 - v, matrix_to_rotvec(Rw.T @ R0)])
    actions = np.tile(np.concatenate([v, w]), (num_frames, 1))

    body_angles = arc_rad * (np.arange(num_body) + 1.0) / (num_body + 1.0)
    local = needle_points(radius_m, np.concatenate([[0.0, arc_rad], body_angles]))
    tail = np.zeros((num_frames, num_cameras, 2))
    tip = np.zeros((num_frames, num_cameras, 2))
    body = np.zeros((num_frames, num_cameras, num_body, 2))
    for t in range(num_frames):
        pts_ref = local @ rotvec_to_matrix(gt[t, 3:]).T + gt[t, :3]
        for c in range(num_cameras):
            px = project(intrinsics[c], extrinsics[c], pts_ref)
            px = px + rng.normal(0.0, noise_px, size=px.shape) if noise_px > 0 else px
            tail[t, c], tip[t, c], body[t, c] = px[0], px[1], px[2:]

    detection_image = None
    if with_detection_image:
        detection_image = np.zeros((num_frames, num_cameras, height, width), dtype=np.uint8)
        arc_local = needle_points(radius_m, np.linspace(0.0, arc_rad, 64))
        for t in range(num_frames):
            pts_ref = arc_local @ rotvec_to_matrix(gt[t, 3:]).T + gt[t, :3]
            for c in range(num_cameras):
                px = project(intrinsics[c], extrinsics[c], pts_ref)
                poly = np.round(px * 16).astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(detection_image[t, c], [poly], False, 255, 2, cv2.LINE_AA, shift=4)

    return Sequence(
        intrinsics=intrinsics,
        extrinsics=extrinsics,
        image_size=np.tile(np.array([width, height], dtype=np.int64), (num_cameras, 1)),
        needle_radius=float(radius_m),
        needle_arc=float(arc_rad),
        tail=tail,
        tail_valid=np.ones((num_frames, num_cameras), dtype=bool),
        tip=tip,
        tip_valid=np.ones((num_frames, num_cameras), dtype=bool),
        body=body,
        body_valid=np.ones((num_frames, num_cameras, num_body), dtype=bool),
        actions=actions if with_actions else None,
        init_pose=init_pose if with_init_pose else None,
        gt_pose=gt if with_gt_pose else None,
        detection_image=detection_image,
    )


@pytest.fixture
def sequence() -> Sequence:
    """The default `make_sequence()` (2 cameras, 4 frames, 3 body slots)."""
    return make_sequence()


def batch_inputs(seqs, options):
    """(states, frames, scenes) of sequences stacked on a leading batch axis, as
    ``filter.run_batch`` takes them: sequence b's state drawn with key b from its
    ``api.initial_prior``; ``options`` is one ``api.Options`` for all or one per sequence."""
    import jax.numpy as jnp

    from jaxneedle import api
    from jaxneedle import filter as pf

    if isinstance(options, api.Options):
        options = [options] * len(seqs)
    states, frames, scenes = [], [], []
    for b, (seq, opts) in enumerate(zip(seqs, options, strict=True)):
        scene = api.scene_from_sequence(seq)
        fr = api.frames_from_sequence(seq)
        prior = api.initial_prior(seq, scene, fr, opts)
        states.append(pf.init(jax.random.key(b), prior, opts.config))
        frames.append(fr)
        scenes.append(scene)

    def stack(xs):
        return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)

    return stack(states), stack(frames), stack(scenes)


def _enable_compilation_cache() -> None:
    """Share XLA executables between the test workers, and keep them for later runs,
    through JAX's persistent compilation cache in the temp directory (subprocesses
    compile on their own; the notebook kernels get this cache, tests/test_notebooks.py)."""
    import os
    import tempfile

    import jax

    cache = os.environ.get(
        "JAXNEEDLE_TEST_CACHE", os.path.join(tempfile.gettempdir(), "jaxneedle-xla-cache")
    )
    if cache.strip().lower() in ("", "off", "0", "none"):  # every worker compiles afresh
        # The in-process CLI tests turn on the command line's own cache; keep it out of
        # the home folder (jaxneedle.xla_cache.default_dir honours this variable first).
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        os.environ.setdefault(
            "JAXNEEDLE_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"jaxneedle-cli-{worker}")
        )
        return
    # Without a size limit JAX's cache takes no lock, and its writes are not atomic: a
    # worker reading an entry while another writes it could load a truncated one.  A
    # limit turns on its file lock (the ``filelock`` package, a dependency); without
    # that package each xdist worker gets its own folder.  (A worker aborted inside
    # ``deserialize_executable`` twice, in the same test, once before the lock and once
    # with it, and the test passed when rerun: README, Command line.)
    try:
        import filelock  # noqa: F401

        jax.config.update("jax_compilation_cache_max_size", 16 * 2**30)
    except ImportError:
        cache = os.path.join(cache, os.environ.get("PYTEST_XDIST_WORKER", "main"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


_enable_compilation_cache()
