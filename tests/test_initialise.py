"""The automatic start (``jaxneedle.initialise``): its robust window refinement and its
choice among the first frames' candidates, against wrong detections."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxneedle as jn
from jaxneedle import api, initialise, metrics
from jaxneedle.simulator import simulate


def test_cauchy_factor_gives_the_cauchy_loss(x64):
    """factor(s)^2 s = c^2 log(1 + s / c^2) (float64 NumPy), across the series switch;
    the derivative matches central differences and is finite at 0."""
    c = initialise.ROBUST_SCALE
    s = np.concatenate([[0.0], np.logspace(-9, 20, 300), c**2 * np.array([0.99e-4, 1.01e-4])])
    f = np.asarray(initialise.cauchy_factor(jnp.asarray(s), c))
    np.testing.assert_allclose(f**2 * s, c**2 * np.log1p(s / c**2), rtol=1e-12, atol=1e-300)
    assert f[0] == 1.0
    grad = jax.vmap(jax.grad(lambda v: initialise.cauchy_factor(v, c)))
    for point in (0.0, 1e-6, c**2 * 1e-4, 1.0, 30.0, 1e6):
        h = max(1e-7, 1e-6 * point)
        lo = max(point - h, 0.0)
        fd = (
            float(initialise.cauchy_factor(jnp.asarray(point + h), c))
            - float(initialise.cauchy_factor(jnp.asarray(lo), c))
        ) / (point + h - lo)
        g = float(grad(jnp.asarray([point]))[0])
        assert np.isfinite(g)
        assert g == pytest.approx(fd, rel=1e-4, abs=1e-9), point
    # float32 stays finite for the largest pixels a detector could write
    f32 = initialise.cauchy_factor(jnp.asarray([0.0, 1.0, 1e18, 3e38], jnp.float32), c)
    assert np.all(np.isfinite(np.asarray(f32)))


def test_back_to_first_frame_undoes_the_actions(x64):
    """A pose at window frame j, moved back by actions 1..j, is frame 0's pose: float64
    NumPy composition of the action chain (Rodrigues via metrics)."""
    rng = np.random.default_rng(3)
    actions = np.concatenate([rng.normal(0, 0.01, (4, 3)), rng.normal(0, 0.3, (4, 3))], 1)
    pose0 = np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, 1.0, 3)])
    poses = [pose0]
    for i in range(1, 4):  # pose_i = E_i pose_{i-1}
        b = poses[-1][:3] + actions[i, :3]
        r = metrics.axis_angle_to_matrix(actions[i, 3:]) @ metrics.axis_angle_to_matrix(
            poses[-1][3:]
        )
        poses.append(np.concatenate([b, _rotvec(r)]))
    for j in range(4):
        back = initialise.back_to_first_frame(
            jnp.asarray(poses[j][None]), jnp.asarray(actions), jnp.asarray(j)
        )
        back = np.asarray(back)[0]
        np.testing.assert_allclose(back[:3], pose0[:3], atol=1e-12)
        err = metrics.rotation_error_rad(back[None], pose0[None])[0]
        assert err < 1e-10, (j, err)


def _rotvec(r: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(r)[0].reshape(3)


# Wrong detections in the automatic start's window: (frame, what).
_FAULTS = {
    "body at 1e9 px, frame 5": lambda s: s.body.__setitem__((5, 0, 0), 1e9),
    "body outside the image, frame 5": lambda s: s.body.__setitem__((5, 0, 0), (5e3, 5e3)),
    "tail 100 px off, frame 5": lambda s: s.tail.__setitem__((5, 1), s.tail[5, 1] + 100.0),
    "body 100 px off, frame 0": lambda s: s.body.__setitem__((0, 0, 0), s.body[0, 0, 0] + 100),
    "tail 100 px off, frame 0": lambda s: s.tail.__setitem__((0, 0), s.tail[0, 0] + 100.0),
}


@pytest.fixture(scope="module")
def window():
    sim = simulate(scene="paper", motion="moving", num_frames=10, sigma_px=1.0, seed=11)
    return sim.sequence


def _faulty(seq, fault):
    seq = seq._replace(body=seq.body.copy(), tail=seq.tail.copy())
    _FAULTS[fault](seq)
    return seq


def _heaviest_error(seq, **kwargs):
    """(mm, deg) of the prior's heaviest component from the frame-0 ground truth."""
    scene, frames = api.scene_from_sequence(seq), api.frames_from_sequence(seq)
    sigma = jnp.ones((seq.num_cameras,), jnp.float32)
    prior, ok = _prior_jit(frames, scene, sigma, **kwargs)
    assert bool(ok)
    return _heaviest_component_error(prior, seq.gt_pose[0])


def _heaviest_component_error(prior, pose) -> tuple[float, float]:
    """(mm, deg) of a prior's heaviest component from ``pose``."""
    best = np.asarray(prior.means, np.float64)[int(np.argmax(np.asarray(prior.weights)))]
    e = metrics.pose_errors(best[None], np.asarray(pose)[None])
    return float(e["position_mm"][0]), float(e["rotation_deg"][0])


_prior_jit = jax.jit(initialise.prior_from_frames, static_argnames=("robust_scale", "start_frames"))


@pytest.mark.parametrize("fault", list(_FAULTS))
def test_one_wrong_detection_does_not_move_the_start(window, fault):
    """One wrong detection anywhere in the 10-frame window (first frame included) leaves
    the heaviest prior component where it is on clean detections (within 0.15 mm and
    0.5 deg; measured: at most 0.05 mm and 0.07 deg); the plain least-squares start from the first
    frame alone is dragged away by it (by > 1 mm or > 5 deg; measured: 1.9 mm and more,
    11 deg and more), so the case is a real test."""
    clean_mm, clean_deg = _heaviest_error(window)
    assert clean_mm < 1.0 and clean_deg < 3.0
    seq = _faulty(window, fault)
    mm, deg = _heaviest_error(seq)
    assert abs(mm - clean_mm) < 0.15 and abs(deg - clean_deg) < 0.5, (fault, mm, deg)
    old_mm, old_deg = _heaviest_error(seq, robust_scale=None, start_frames=1)
    assert old_mm > clean_mm + 1.0 or old_deg > clean_deg + 5.0, (fault, old_mm, old_deg)


def test_track_survives_a_wrong_detection_in_the_start_window():
    """End to end (regression): one body point at 1e9 px in frame 5 used to drag the
    automatic start, and every frame after it, hundreds of kilometres away.  Now the
    error after the window is that of a clean run (0.65 mm there, 1.04 mm here with 300
    particles; the bound leaves room for the small cloud's spread)."""
    sim = simulate(scene="paper", motion="moving", num_frames=30, sigma_px=1.0, seed=4)
    seq = sim.sequence
    body = seq.body.copy()
    body[5, 0, 0] = 1e9
    r = jn.track(seq._replace(body=body), model="2pt+em", num_particles=300)
    assert np.all(np.isfinite(r.pose)) and np.all(np.isfinite(r.pose_cov))
    e = metrics.pose_errors(r.pose, seq.gt_pose)
    assert np.mean(e["position_mm"][10:]) < 2.0, e["position_mm"]
    assert np.mean(e["rotation_deg"][10:]) < 10.0, e["rotation_deg"]


def test_gaussian_models_use_the_tighter_track_loss_threshold():
    for model in ("2pt+em", "1pt+em", "2pt+em-arc", "fps"):
        cfg = api.make_options(2, model, 16).config
        assert cfg.inconsistency_nats == api.GAUSSIAN_INCONSISTENCY_NATS == 3.0, model
    assert api.make_options(2, "robust", 16).config.inconsistency_nats == 8.0


@pytest.mark.parametrize("seed", [4, 5])
def test_a_wrong_first_detection_is_tracked_or_flagged(seed):
    """The tail 100 px off in the FIRST frame can mislead the Gaussian 2pt+em (the first
    cloud follows it), but never silently: either the track stays within 1.5 mm after
    the window, or most later frames are flagged inconsistent.  The clean run is never
    flagged.  (With the tempered update of inconsistent frames both seeds stay on the
    needle, 1.05 and 0.30 mm; with the full update they ended 5-6 mm off, flagged in
    every frame after the window, and with the robust models' 8 nats per observation
    those were flagged in only 10 % and 5 % of them.)"""
    from jaxneedle import filter as pf

    seq = simulate(scene="paper", motion="moving", num_frames=30, sigma_px=1.0, seed=seed).sequence
    tail = seq.tail.copy()
    tail[0, 0] += 100.0
    for name, s in (("clean", seq), ("fault", seq._replace(tail=tail))):
        r = jn.track(s, model="2pt+em", num_particles=300)
        err = float(np.mean(metrics.pose_errors(r.pose, seq.gt_pose)["position_mm"][10:]))
        flagged = float(np.mean((r.status[10:] & pf.STATUS_INCONSISTENT) != 0))
        if name == "clean":
            assert err < 1.0 and flagged == 0.0, (err, flagged)
        else:
            assert err < 1.5 or flagged >= 0.5, (err, flagged)


def test_a_prior_moved_back_through_the_actions_keeps_its_covariance():
    """api._transport_back (the automatic start at a frame t0 > 0): after the filter
    replays the undone actions (noise-free here), the prior at t0 has its mean AND its
    anisotropic rotation covariance (the means alone used to move: with 0.015 rad per
    frame over 20 frames the 0.2 rad axis leaked into the next, covariance 0.012)."""
    from jaxneedle import filter as pf
    from jaxneedle import motion
    from jaxneedle.geometry import so3

    t0 = 20
    actions = np.zeros((t0 + 1, 6))
    actions[:, 3:] = [0.0, 0.0, 0.015]
    mean = np.array([0.0, 0.0, 0.1, 0.3, -0.2, 0.5])
    chol = np.diag([1e-3, 1e-3, 1e-3, 0.2, 0.01, 0.01])
    prior = pf.Prior(
        jnp.asarray(mean[None], jnp.float32), jnp.asarray(chol[None], jnp.float32), jnp.ones(1)
    )
    back = api._transport_back(prior, actions, t0)
    assert np.allclose(np.triu(np.asarray(back.chol[0]), 1), 0.0)  # still lower triangular
    pos, q = pf.sample_prior(jax.random.key(0), back, 5000)
    zero = jnp.zeros(6)

    def replay(p, qq):
        for t in range(t0 + 1):
            p, qq = motion.propagate(p, qq, jnp.asarray(actions[t], jnp.float32), zero, zero)
        return p, qq

    pos, q = jax.jit(jax.vmap(replay))(pos, q)
    r_mean = np.asarray(so3.exp(jnp.asarray(mean[3:], jnp.float32)), np.float64)
    r = np.asarray(jax.vmap(so3.matrix_from_quat)(q), np.float64)
    d = np.asarray(jax.vmap(so3.log)(jnp.asarray(r @ r_mean.T)))  # left perturbations
    np.testing.assert_allclose(d.std(axis=0), [0.2, 0.01, 0.01], rtol=0.05)
    cov = np.cov(d.T)
    assert abs(cov[0, 1]) < 5e-4 and abs(cov[0, 2]) < 5e-4, cov
    np.testing.assert_allclose(np.asarray(pos).mean(axis=0), mean[:3], atol=1e-4)


def _start_error(seq) -> tuple[float, float]:
    """(mm, deg) of ``api.initial_prior``'s heaviest component (moved back to frame 0 by
    the actions; the simulator's first action is zero) from ``gt_pose[0]``."""
    opts = api.make_options(seq.num_cameras, "2pt+em", 64)
    scene, frames = api.scene_from_sequence(seq), api.frames_from_sequence(seq)
    return _heaviest_component_error(api.initial_prior(seq, scene, frames, opts), seq.gt_pose[0])


def test_a_stereo_start_needs_no_ellipse_fit():
    """Two body points per camera (four points: no camera can fit an ellipse).  Such a
    sequence had no frame to start from (``init_pose: ... no frame``); the tail and tip
    triangulated from the two cameras now give the start (``chord_pose_candidates``):
    its heaviest component is the needle (measured: 0.50 mm, 1.17 deg; ``track`` from it,
    N = 256, ended 0.46 mm / 0.69 deg off).  One camera alone still cannot start, and
    says so."""
    sim = simulate(scene="paper", motion="moving", num_frames=16, sigma_px=1.0, seed=2, num_body=2)
    seq = sim.sequence
    assert api._first_initialisable_frame(seq) == 0
    mm, deg = _start_error(seq)
    assert mm < 1.0 and deg < 3.0, (mm, deg)
    mono = simulate(scene="mono", num_frames=4, seed=2, num_body=2).sequence
    with pytest.raises(ValueError, match=r"^init_pose: .*or two cameras see the tail and the tip"):
        jn.track(mono, num_particles=16)


def test_a_camera_without_a_fit_takes_the_chord_candidates():
    """30 % of the detections dropped (seed 0): in the start window only one camera of one
    frame has five points, and its ellipse's candidates are 94 and 169 deg off (asserted:
    every ellipse candidate of the start frames is more than 30 deg off); the start
    followed the better one (``robust``, N = 500: 75-92 deg off in all 20 frames).
    With the triangulated chord's candidates in the slots of the cameras without a fit,
    the heaviest component is the needle (measured: 0.09 mm, 1.2 deg)."""
    from jaxneedle.geometry import circle_pose

    seq = simulate("paper", num_frames=20, sigma_px=1.0, seed=0, drop_rate=0.3).sequence
    t0 = api._first_initialisable_frame(seq)
    window = seq._replace(
        **{k: getattr(seq, k)[t0 : t0 + 10] for k in ("tail", "tail_valid", "tip", "tip_valid")},
        body=seq.body[t0 : t0 + 10],
        body_valid=seq.body_valid[t0 : t0 + 10],
        actions=seq.actions[t0 : t0 + 10],
        gt_pose=seq.gt_pose[t0 : t0 + 10],
    )
    mm, deg = _heaviest_error(window)
    assert mm < 1.0 and deg < 3.0, (mm, deg)
    frames = api.frames_from_sequence(window)
    scene = api.scene_from_sequence(window)
    ellipse = jax.jit(
        jax.vmap(
            lambda f: circle_pose.pose_candidates_from_frame(
                scene.intrinsics, scene.extrinsics, scene.radius_m, scene.arc_rad,
                f.tail_px, f.tail_valid, f.tip_px, f.tip_valid, f.body_px, f.body_valid,
                fit="fitzgibbon",
            )
        )
    )  # fmt: skip
    start = jax.tree_util.tree_map(lambda a: a[: initialise.START_FRAMES], frames)
    poses, _, ok = map(np.asarray, ellipse(start))
    assert ok.any()  # there is a fit ...
    for j, k in zip(*np.nonzero(ok), strict=True):
        e = metrics.pose_errors(poses[j, k][None].astype(np.float64), window.gt_pose[j : j + 1])
        assert e["rotation_deg"][0] > 30.0, (j, k, e)  # ... and it is wrong


def test_the_start_moves_on_when_the_first_usable_frames_give_no_pose():
    """Frames 0-2 pass the host's rule (tail and tip in both cameras, a body point) but
    give no candidate: one body point per camera (no ellipse fit), and camera 1's tail
    and tip at camera 0's pixels, so that the rays are parallel and nothing is
    triangulated.  The start used to stop at frame 0 (``init_pose: could not
    reconstruct ...``); it now tries the next usable frame, whose window reaches frame
    3, and starts on the needle (measured: 0.24 mm, 1.70 deg; ``track`` from it, N = 256, ended
    0.18 mm / 1.70 deg off)."""
    from jaxneedle.geometry import circle_pose

    seq = simulate("paper", motion="moving", num_frames=14, sigma_px=1.0, seed=3).sequence
    tail, tip, body_valid = seq.tail.copy(), seq.tip.copy(), seq.body_valid.copy()
    tail[:3, 1], tip[:3, 1] = tail[:3, 0], tip[:3, 0]
    body_valid[:3, :, 1:] = False
    seq = seq._replace(tail=tail, tip=tip, body_valid=body_valid)
    _, ok = circle_pose.triangulate_point(
        jnp.asarray(tail[0], jnp.float32),
        jnp.ones(2, bool),
        jnp.asarray(seq.intrinsics, jnp.float32),
        jnp.asarray(seq.extrinsics, jnp.float32),
    )
    assert not bool(ok)  # the case is real: parallel rays
    assert list(api._initialisable_frames(seq)[:4]) == [0, 1, 2, 3]
    opts = api.make_options(2, "2pt+em", 64)
    scene, frames = api.scene_from_sequence(seq), api.frames_from_sequence(seq)
    _, ok0 = api._automatic_prior(seq, scene, frames, opts, 0, api.DEFAULT_INIT_WINDOW)
    assert not bool(ok0)  # where the start used to stop
    mm, deg = _start_error(seq)
    assert mm < 1.0 and deg < 3.0, (mm, deg)
