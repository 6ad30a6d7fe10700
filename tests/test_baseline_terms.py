"""The EP term's covariance (derived from the pixel noise) and the FPS registration."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxneedle.geometry import ellipse_fit
from jaxneedle.observations import default_obs_params, ep
from jaxneedle.types import Frame


def _arc_points(t):
    """Five points (float64 NumPy) on a 40 x 25 px ellipse at (128, 120), 0.4 rad."""
    c, s = np.cos(0.4), np.sin(0.4)
    x, y = 40.0 * np.cos(t), 25.0 * np.sin(t)
    return np.stack([128.0 + c * x - s * y, 120.0 + s * x + c * y], axis=-1)


@jax.jit
def _fit_vector(pts):
    fit = ellipse_fit.fit_ellipse_direct(pts, jnp.ones(pts.shape[0], bool))
    return ep._as_vector(fit.ellipse)


def _fit_np_vector(pts):
    return np.asarray(_fit_vector(jnp.asarray(pts)))


# Compiled once per shape: called eagerly, the Jacobian's operations were dispatched one
# by one (13-17 s per test).
_fit_covariance = jax.jit(ep.fit_covariance)


def test_fit_covariance_is_sigma_squared_j_jt_with_a_finite_difference_jacobian(x64):
    pts = _arc_points(np.linspace(0.2, 2.4, 5))
    cov = np.asarray(
        _fit_covariance(jnp.asarray(pts), jnp.ones(5, bool), jnp.asarray(0.7), jnp.zeros(5))
    )
    jac = np.empty((5, 10))
    h = 1e-5
    for i in range(10):
        d = np.zeros(10)
        d[i] = h
        plus = _fit_np_vector(pts + d.reshape(5, 2))
        minus = _fit_np_vector(pts - d.reshape(5, 2))
        jac[:, i] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(cov, 0.49 * jac @ jac.T, rtol=1e-5, atol=1e-9)


def test_invalid_points_do_not_enter_the_covariance(x64):
    pts = _arc_points(np.linspace(0.2, 2.4, 6))
    valid = jnp.asarray([True] * 5 + [False])
    garbage = pts.copy()
    garbage[5] = (1e4, -3e3)
    got = _fit_covariance(jnp.asarray(garbage), valid, jnp.asarray(1.0), jnp.zeros(5))
    want = _fit_covariance(jnp.asarray(pts[:5]), jnp.ones(5, bool), jnp.asarray(1.0), jnp.zeros(5))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-9)


def test_whitened_fit_error_is_chi_squared_with_five_dof(x64):
    """Monte Carlo: at small pixel noise the whitened error of the 5-point fit has the
    chi-squared(5) mean (5) within 4 standard errors."""
    rng = np.random.default_rng(0)
    sigma = 0.02
    truth = _arc_points(np.linspace(0.2, 2.4, 5))
    want = _fit_np_vector(truth)
    params = default_obs_params(1, sigma, ep_std=(1e-6,) * 5, dtype=jnp.float64)
    draws = 2000
    noisy = truth[None] + sigma * rng.standard_normal((draws, 5, 2))

    def one(px):
        frame = Frame(
            tail_px=px[None, 0],
            tail_valid=jnp.ones(1, bool),
            tip_px=px[None, 1],
            tip_valid=jnp.ones(1, bool),
            body_px=px[None, 2:],
            body_valid=jnp.ones((1, 3), bool),
            action=jnp.zeros(6),
            image=jnp.zeros((1, 1, 1)),
        )
        feats = ep.prepare_ep(frame, params)
        res = feats.params[0] - jnp.asarray(want)
        res = res.at[4].set(ep.wrap_half_pi(res[4]))
        return jnp.sum((feats.whitening[0] @ res) ** 2), feats.ok[0]

    # In chunks of 250 draws: one call over all 2000 hits jaxlib 0.10's batched-LAPACK
    # deadlock on a 2-thread pool (two large batched triangular solves at once).
    chi2, ok = jax.jit(lambda x: jax.lax.map(one, x, batch_size=250))(jnp.asarray(noisy))
    assert bool(jnp.all(ok))
    chi2 = np.asarray(chi2)
    assert abs(chi2.mean() - 5.0) < 4.0 * np.sqrt(10.0 / draws), chi2.mean()
    # The unwhitened errors are far larger than any fixed few-pixel std would allow for
    # a short arc: the covariance carries the arc's geometry.
    short = _arc_points(np.linspace(0.2, 1.0, 5))
    cov_short = _fit_covariance(jnp.asarray(short), jnp.ones(5, bool), 1.0, jnp.zeros(5))
    cov_long = _fit_covariance(jnp.asarray(truth), jnp.ones(5, bool), 1.0, jnp.zeros(5))
    assert float(cov_short[2, 2]) > 10.0 * float(cov_long[2, 2])


@pytest.mark.parametrize(
    "dof, cov_scale",
    [
        (3.0, 2.0),
        (0.7, 1.0),
        (30.0, 0.5),
        (1999.0, 1.3),
        (2001.0, 1.3),
        (1e7, 1.0),
        (np.inf, 1.0),
        (np.inf, 2.0),
    ],
)
def test_ep_term_is_the_log_density_of_a_multivariate_t(x64, dof, cov_scale):
    """``ep_log_likelihood`` per camera is SciPy's multivariate t log density (Gaussian
    for ``dof = inf``) of the fitted minus the particle's ellipse, with scale matrix
    ``cov_scale * S`` (``S`` from the features' whitening), on both sides of the
    normaliser's switch to its series (``dof / 2`` = 1000)."""
    import scipy.stats

    import jaxneedle as jn
    from jaxneedle.geometry import conic, so3
    from jaxneedle.observations.view import conic_entries, needle_view

    seq = jn.simulate(scene="paper", motion="static", num_frames=1, sigma_px=1.0, seed=3).sequence
    scene = jn.scene_from_sequence(seq, dtype=jnp.float64)
    frame = jn.frame_at(jn.frames_from_sequence(seq, dtype=jnp.float64), 0)
    params = default_obs_params(
        seq.num_cameras, 1.0, ep_dof=dof, ep_cov_scale=cov_scale, dtype=jnp.float64
    )
    feats = jax.jit(ep.prepare_ep)(frame, params)
    assert bool(jnp.all(feats.ok))

    @jax.jit
    def term_and_ellipses(pose, feats, params):
        view = needle_view(pose[:3], so3.exp(pose[3:]), scene)
        ellipses = [
            conic.ellipse_from_entries(
                conic.pixel_conic_entries(conic_entries(view, c), scene.intrinsics[c])
            )
            for c in range(seq.num_cameras)
        ]
        predicted = jnp.stack([jnp.stack(e[0]) for e in ellipses])
        is_ell = jnp.stack([e[1] for e in ellipses])
        return ep.ep_log_likelihood(view, feats, scene, params), predicted, is_ell

    rng = np.random.default_rng(4)
    for k in range(3):  # the true pose and two others
        step = (k > 0) * rng.normal(0, 1, 6) * np.r_[[5e-4] * 3, [0.05] * 3]
        got, predicted, is_ell = term_and_ellipses(
            jnp.asarray(seq.gt_pose[0] + step), feats, params
        )
        assert bool(jnp.all(is_ell))
        want = 0.0
        for c in range(seq.num_cameras):
            res = np.asarray(feats.params[c]) - np.asarray(predicted[c])
            res[4] = float(ep.wrap_half_pi(res[4]))
            w = np.asarray(feats.whitening[c])
            shape = cov_scale * np.linalg.inv(w.T @ w)
            if np.isinf(dof):
                want += scipy.stats.multivariate_normal.logpdf(res, cov=shape)
            else:
                want += scipy.stats.multivariate_t.logpdf(res, shape=shape, df=dof)
        np.testing.assert_allclose(float(got), want, rtol=1e-9, atol=1e-8)


def test_ep_t_normaliser_is_continuous_at_its_series_switch(x64):
    """The normaliser's series (``dof / 2`` >= 1000) meets ``lgamma``'s value (float64
    ``math.lgamma``, itself good to about 1e-9 here: its two terms of 1e4-1e7 cancel),
    and is the Gaussian's at ``dof = inf``."""
    import math

    def reference(dof, c):
        return math.lgamma((dof + 5) / 2) - math.lgamma(dof / 2) - 2.5 * math.log(dof * math.pi * c)

    for dof in (1999.999, 2000.0, 2000.001, 5e4, 3e6):
        got = float(ep.student_t_log_norm(jnp.asarray(dof), jnp.asarray(1.7)))
        assert abs(got - reference(dof, 1.7)) < 5e-9, (dof, got - reference(dof, 1.7))
    got = float(ep.student_t_log_norm(jnp.asarray(np.inf), jnp.asarray(1.7)))
    assert math.isclose(got, -2.5 * math.log(2 * math.pi * 1.7), rel_tol=1e-14)


def test_ep_t_penalty_in_float32_matches_float64_for_any_dof():
    """The t's shape term and its derivative in float32 (the filter's dtype) against
    float64 ``log1p`` and the analytic derivative, from 3 to 1e7 degrees of freedom and
    from tiny to large residuals: a float32 ``log(1 + x)`` keeps no digit of ``x`` below
    6e-8, and scored the small residuals of a t with many degrees of freedom 0."""
    quad = np.r_[0.0, 1e-6, 1e-3, 0.02, 0.5, 2.0, 5.0, 30.0, 1e3, 1e6]
    for dof in (3.0, 30.0, 1e4, 1e6, 1e7, np.inf):
        for scale in (1.0, 8.0):
            got = np.asarray(
                ep.student_t_penalty(
                    jnp.asarray(quad, jnp.float32), jnp.float32(dof), jnp.float32(scale)
                ),
                np.float64,
            )
            if np.isinf(dof):
                want = 0.5 * quad / scale
            else:
                want = 0.5 * (dof + 5.0) * np.log1p(quad / (dof * scale))
            np.testing.assert_allclose(got, want, rtol=2e-6, atol=1e-12, err_msg=str(dof))
            # d/dquad, against the analytic (dof + 5) / (2 (dof scale + quad)).
            grad = jax.vmap(jax.grad(ep.student_t_penalty), (0, None, None))(
                jnp.asarray(quad, jnp.float32), jnp.float32(dof), jnp.float32(scale)
            )
            want_grad = (
                np.full_like(quad, 0.5 / scale)
                if np.isinf(dof)
                else 0.5 * (dof + 5.0) / (dof * scale + quad)
            )
            np.testing.assert_allclose(np.asarray(grad, np.float64), want_grad, rtol=2e-6)
            # An infinite residual (an overflowing particle) costs inf, not NaN.
            at_inf = ep.student_t_penalty(jnp.float32(np.inf), jnp.float32(dof), jnp.float32(scale))
            assert float(at_inf) == np.inf


def test_ep_features_stay_finite_for_a_wild_fit_on_clean_data():
    """A clean simulated frame (paper scene, moving, seed 2, frame 6) whose camera-1 fit
    has semi-axes of 1459 x 111 px: its covariance's float32 Cholesky gave NaN, so every
    particle scored NaN (then -inf) and the frame's tail and tip were lost too.  Now a
    camera whose Cholesky fails is switched off, the features are finite, and the true
    pose has a finite log-likelihood and gradient.  Whether this covariance's float32
    Cholesky fails depends on the host's rounding: it did where the test was written,
    and not on the 2026-12-18 CI host (NumPy 2.4.6, OpenCV 5.1), where the camera stays
    on with finite features."""
    import jaxneedle as jn
    from jaxneedle import api

    seq = jn.simulate(scene="paper", motion="moving", num_frames=7, seed=2).sequence
    frame = jn.frame_at(jn.frames_from_sequence(seq), 6)
    params = api.make_options(seq.num_cameras, "2pt+ep", 100).params.obs
    feats = jax.jit(ep.prepare_ep)(frame, params)
    assert float(feats.params[1, 2]) > 1000.0  # the wild fit
    assert int(feats.status[1]) == 0
    if not bool(feats.ok[1]):  # switched off: the fallback whitening, diag(1 / ep_std)
        expected = np.diag(1.0 / np.asarray(params.ep_std, np.float64))
        np.testing.assert_allclose(np.asarray(feats.whitening[1]), expected, rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(feats.whitening)))
    assert np.all(np.isfinite(np.asarray(feats.log_norm)))
    scene = jn.scene_from_sequence(seq)
    pose = jnp.asarray(seq.gt_pose[6], jnp.float32)
    ll, grad = jax.value_and_grad(lambda q: jn.frame_log_likelihood(q, frame, scene, "2pt+ep"))(
        pose
    )
    assert np.isfinite(float(ll)) and np.all(np.isfinite(np.asarray(grad)))


def test_fps_orders_body_points_from_the_tail_and_spaces_the_valid_ones():
    from jaxneedle.observations import fps

    tail = jnp.asarray([[0.0, 0.0], [5.0, 5.0]])
    body = jnp.asarray(
        [[[30.0, 0.0], [10.0, 0.0], [20.0, 0.0]], [[9.0, 9.0], [7.0, 7.0], [1e3, 1e3]]]
    )
    valid = jnp.asarray([[True, True, True], [True, True, False]])
    px, ok = fps.order_along_arc(body, valid, tail, jnp.asarray([True, True]))
    np.testing.assert_array_equal(np.asarray(px[0, :, 0]), [10.0, 20.0, 30.0])
    np.testing.assert_array_equal(np.asarray(px[1, :2]), [[7.0, 7.0], [9.0, 9.0]])
    np.testing.assert_array_equal(np.asarray(ok), [[True] * 3, [True, True, False]])
    arc = 3.0
    angles = np.asarray(fps.registered_angles(ok, arc))
    np.testing.assert_allclose(angles[0], [0.75, 1.5, 2.25])
    np.testing.assert_allclose(angles[1, :2], [1.0, 2.0])  # two valid points: thirds
    # Without a tail the detector's order is kept.
    px2, _ = fps.order_along_arc(body, valid, tail, jnp.asarray([False, True]))
    np.testing.assert_array_equal(np.asarray(px2[0]), np.asarray(body[0]))


def test_fps_registration_std_is_the_uniform_order_statistics_spread():
    """Monte Carlo: m points uniform on the arc, sorted; the j-th has mean j/(m+1) arc
    (the registered slot) and the std ``registration_std_rad`` gives, within 5 standard
    errors (the std's standard error is about std / sqrt(2 n))."""
    from jaxneedle.observations import fps

    rng = np.random.default_rng(1)
    arc, draws = 3.0, 20000
    for m in (1, 2, 3, 5):
        valid = jnp.asarray([[True] * m + [False]])
        slots = np.asarray(fps.registered_angles(valid, arc))[0, :m]
        std = np.asarray(fps.registration_std_rad(valid, arc))[0, :m]
        angles = np.sort(rng.uniform(0.0, arc, (draws, m)), axis=1)
        np.testing.assert_array_less(np.abs(angles.mean(0) - slots), 5 * std / np.sqrt(draws))
        np.testing.assert_array_less(np.abs(angles.std(0) - std), 5 * std / np.sqrt(2 * draws))


def _fps_scene_and_pose(tilt_rad: float):
    from conftest import look_at_extrinsics

    from jaxneedle.types import Scene

    # No skew: cv2.projectPoints ignores K[0, 1].
    K = np.array([[500.0, 0.0, 320.0], [0.0, 510.0, 240.0], [0.0, 0.0, 1.0]])
    exts = [look_at_extrinsics(np.array([x, 0.0, -0.15]), np.zeros(3)) for x in (-0.004, 0.004)]
    scene = Scene(
        intrinsics=jnp.asarray(np.stack([K, K])),
        extrinsics=jnp.asarray(np.stack(exts)),
        image_size=jnp.asarray([[640.0, 480.0]] * 2),
        radius_m=jnp.asarray(0.012),
        arc_rad=jnp.asarray(3.0 * np.pi / 4.0),
    )
    position = np.array([0.002, -0.001, 0.0])
    rotvec = np.array([tilt_rad, 0.3 * tilt_rad, 0.4])
    return scene, K, exts, position, rotvec


def test_fps_body_log_likelihood_matches_a_float64_opencv_reference(x64):
    """The FPS body term against an independent float64 evaluation: slot pixels by
    cv2.projectPoints, their angle derivatives by central differences of it."""
    import cv2
    from conftest import needle_points, rotvec_to_matrix

    from jaxneedle.observations import default_obs_params, fps
    from jaxneedle.observations.view import needle_view

    scene, K, exts, position, rotvec = _fps_scene_and_pose(0.7)
    R = rotvec_to_matrix(rotvec)
    arc, radius = float(scene.arc_rad), float(scene.radius_m)
    rng = np.random.default_rng(2)
    body_valid = np.array([[True, True, True], [True, False, True]])
    body_px = rng.uniform(100.0, 400.0, (2, 3, 2))
    params = default_obs_params(2, (0.8, 1.3), dtype=jnp.float64)

    def pixels(c, angles):
        pts = needle_points(radius, np.asarray(angles)) @ R.T + position
        T = exts[c]
        out, _ = cv2.projectPoints(pts, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, None)
        return out.reshape(-1, 2)

    want = 0.0
    for c in range(2):
        m = int(body_valid[c].sum())
        j = np.arange(1, m + 1)
        slots = j / (m + 1) * arc
        spread = arc * np.sqrt(j * (m + 1 - j) / ((m + 1) ** 2 * (m + 2)))
        h = 1e-6
        d_px = (pixels(c, slots + h) - pixels(c, slots - h)) / (2 * h)
        var = (0.8, 1.3)[c] ** 2 + spread**2 * np.sum(d_px**2, axis=1)
        r = body_px[c][body_valid[c]] - pixels(c, slots)
        want += np.sum(-0.5 * np.sum(r**2, axis=1) / var - np.log(2 * np.pi) - np.log(var))

    view = needle_view(jnp.asarray(position), jnp.asarray(R), scene)
    got = fps.fps_body_log_likelihood(
        view, jnp.asarray(body_px), jnp.asarray(body_valid), scene, params
    )
    np.testing.assert_allclose(float(got), want, rtol=1e-9)


def test_fps_reference_is_the_peak_for_a_needle_facing_the_camera(x64):
    """Facing the camera, |d pixel / d angle| is the image radius everywhere and the
    tail-tip chord gives it exactly: body detections on their slots then score the
    track-loss reference's body peak, no more and no less."""
    from jaxneedle.observations import default_obs_params, fps
    from jaxneedle.observations.view import needle_view
    from jaxneedle.types import Scene

    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    scene = Scene(
        intrinsics=jnp.asarray(K[None]),
        extrinsics=jnp.asarray(np.eye(4)[None]),
        image_size=jnp.asarray([[640.0, 480.0]]),
        radius_m=jnp.asarray(0.012),
        arc_rad=jnp.asarray(3.0 * np.pi / 4.0),
    )
    view = needle_view(jnp.asarray([0.003, 0.001, 0.15]), jnp.eye(3), scene)
    valid = jnp.asarray([[True, True, True]])
    angles = fps.registered_angles(valid, scene.arc_rad)
    slots_px, d_px = (
        jnp.stack(a, axis=-1)
        for a in jax.vmap(fps.slot_pixel, in_axes=(None, None, None, None, 0))(
            view.rotation_cam[0], view.center_cam[0], scene.intrinsics[0], scene.radius_m, angles[0]
        )
    )
    np.testing.assert_allclose(np.linalg.norm(d_px, axis=1), 500.0 * 0.012 / 0.15, rtol=1e-12)
    params = default_obs_params(1, 0.7, dtype=jnp.float64)
    got = fps.fps_body_log_likelihood(view, slots_px[None], valid, scene, params)

    def reference_std(tip_valid):
        ok = jnp.asarray([True])
        return fps.reference_body_std_px(
            view.tail_px,
            ok,
            view.tip_px,
            jnp.asarray([tip_valid]),
            valid,
            params.sigma_px,
            scene.arc_rad,
        )

    peak = jnp.sum(-np.log(2 * np.pi) - 2 * jnp.log(reference_std(True)))
    np.testing.assert_allclose(float(got), float(peak))
    # Without the tip the reference falls back to the pixel noise alone (an upper bound).
    np.testing.assert_allclose(np.asarray(reference_std(False)), 0.7)


def test_fps_tracking_does_not_lock_onto_the_registered_slots():
    """Paper scene, body points anywhere on the arc: trusting the slots to the pixel
    noise put the filter on a wrong pose in 3-6 of 10 trials per Table I cell (one of
    these 4 seeds ended 82 deg off); with the registration spread in the variance every
    trial ends within 20 deg."""
    import jaxneedle
    from jaxneedle.experiments import pose_errors

    final = []
    for seed in range(4):
        sim = jaxneedle.simulate("paper", motion="static", num_frames=20, sigma_px=1.0, seed=seed)
        res = jaxneedle.track(sim.sequence, model="fps", num_particles=1000, seed=seed)
        final.append(pose_errors(res.pose, sim.sequence.gt_pose)["rotation_deg"][-1])
    assert max(final) < 20.0, final


# --------------------------------------------------------------------------- NCCS


def _nccs_frame(image: np.ndarray) -> Frame:
    c = image.shape[0]
    return Frame(
        tail_px=jnp.zeros((c, 2)),
        tail_valid=jnp.zeros(c, bool),
        tip_px=jnp.zeros((c, 2)),
        tip_valid=jnp.zeros(c, bool),
        body_px=jnp.zeros((c, 0, 2)),
        body_valid=jnp.zeros((c, 0), bool),
        action=jnp.zeros(6),
        image=jnp.asarray(image),
    )


def test_nccs_blur_matches_opencv_sepfilter(x64):
    """The detection image's blur (shifted sums, zero padding; float32, as the model
    computes it) against ``cv2.sepFilter2D`` in float64 with a constant (zero) border."""
    import cv2

    from jaxneedle.observations import nccs

    rng = np.random.default_rng(3)
    image = rng.random((2, 40, 56))
    params = default_obs_params(2, 1.0, dtype=jnp.float64)
    feats = nccs.prepare_nccs(_nccs_frame(image), params)
    kernel = np.exp(-0.5 * np.arange(-5.0, 6.0) ** 2 / 1.5**2)
    r = nccs.BLUR_RADIUS_PX
    assert feats.blurred.shape == (2, 40 + 2 * r, 56 + 2 * r)
    for c in range(2):
        ref = cv2.sepFilter2D(image[c], cv2.CV_64F, kernel, kernel, borderType=cv2.BORDER_CONSTANT)
        inner = np.asarray(feats.blurred[c, r:-r, r:-r])
        np.testing.assert_allclose(inner, ref, rtol=1e-5, atol=1e-6)
        # the margin: the blur of the zero-padded image, where splats just outside read
        padded = np.pad(image[c], r)
        ref = cv2.sepFilter2D(padded, cv2.CV_64F, kernel, kernel, borderType=cv2.BORDER_CONSTANT)
        np.testing.assert_allclose(np.asarray(feats.blurred[c]), ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(feats.sum_d), image.sum(axis=(1, 2)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(feats.sum_d2), (image**2).sum(axis=(1, 2)), rtol=1e-5)


def _render_splats_np(centers: np.ndarray, h: int, w: int, width: float) -> np.ndarray:
    """The (h, w) splat image ``sum_k g(x - s_k)`` over the image's pixels, in float64
    NumPy: the reference the closed form is tested against."""
    ys, xs = np.mgrid[0:h, 0:w]
    d2 = (xs[..., None] - centers[:, 0]) ** 2 + (ys[..., None] - centers[:, 1]) ** 2
    return np.exp(-0.5 * d2 / width**2).sum(axis=-1)


def test_nccs_closed_form_equals_the_ncc_of_the_rendered_image(x64):
    """The closed-form NCC (no per-particle image) against the NCC computed over the
    pixels of the explicitly rendered splat image, in float64 NumPy.  At integer splat
    centres the closed form is exact up to float32 and the kernel's truncation at 3.3
    std (1.1e-4 here); between pixels it interpolates the blurred image bilinearly
    (0.016-0.021 here, on an NCC of 0.62)."""
    from jaxneedle.observations import nccs

    rng = np.random.default_rng(5)
    h, w, width = 48, 64, 1.5

    def render_np(centers):
        return _render_splats_np(centers, h, w, width)

    integer = rng.integers(10, [w - 10, h - 10], size=(12, 2)).astype(float)
    # a detection image that resembles the splats: shifted ones, blobs elsewhere, noise
    decoys = rng.uniform(5, [w - 5, h - 5], size=(6, 2))
    shifted = integer + rng.normal(0.0, 1.0, integer.shape)
    image = render_np(np.concatenate([shifted, decoys]))[None] + 0.2 * rng.random((1, h, w))
    params = default_obs_params(1, 1.0, dtype=jnp.float64)
    feats = nccs.prepare_nccs(_nccs_frame(image), params)

    def ncc_np(centers):
        return np.corrcoef(image[0].ravel(), render_np(centers).ravel())[0, 1]

    def ncc_jax(centers):
        return float(
            nccs.ncc_closed_form(
                jnp.asarray(centers), jnp.ones(len(centers), bool), feats, 0, jnp.float64(width)
            )
        )

    assert 0.3 < ncc_np(integer) < 0.95
    assert abs(ncc_jax(integer) - ncc_np(integer)) < 3e-4
    between = integer + rng.uniform(-0.5, 0.5, size=integer.shape)
    assert abs(ncc_jax(between) - ncc_np(between)) < 0.03
    assert abs(ncc_jax(shifted) - ncc_np(shifted)) < 0.03
    # the explicit rendering helper is the NumPy rendering
    rendered = np.asarray(nccs.render_splats(jnp.asarray(integer), h, w, jnp.float64(width)))
    np.testing.assert_allclose(rendered, render_np(integer), rtol=1e-12)


def test_nccs_closed_form_is_the_ncc_of_the_rendering_inside_the_image(x64):
    """A needle that leaves the image: the closed form against the NCC of the splat
    image as a renderer draws it, inside the image only (float64 NumPy).  Splats across
    the left and bottom edges, in the corner, and a few pixels outside (they still read
    the detections their tails cover); splats behind the camera are not drawn.  Here the
    closed form is within 0.011 of the rendering's NCC (about 0.5; centres between
    pixels, so bilinear sampling is part of it).  Before the in-image shares it counted
    every splat's whole mass and was 0.12-0.16 too low in these four cases."""
    from jaxneedle.observations import nccs

    rng = np.random.default_rng(8)
    h, w, width = 48, 64, 1.5

    def render_np(centers):
        return _render_splats_np(centers, h, w, width)

    t = np.linspace(0.0, 1.0, 16)
    # an arc of 16 splats about 1.6 px apart, from (-8, 30) into the image
    cut_left = np.stack([-8.0 + 24.0 * t, 30.0 - 6.0 * np.sin(np.pi * t)], axis=-1)
    cut_bottom = np.stack([20.0 + 24.0 * t, 40.0 + 12.0 * t], axis=-1)
    corner = np.stack([-4.0 + 12.0 * t, 52.0 - 12.0 * t], axis=-1)
    image = render_np(np.concatenate([cut_left, cut_bottom, corner]) + rng.normal(0, 0.7, (48, 2)))
    image = (image + 0.1 * rng.random((h, w)))[None]
    params = default_obs_params(1, 1.0, dtype=jnp.float64)
    feats = nccs.prepare_nccs(_nccs_frame(image), params)

    def ncc_np(centers):
        return np.corrcoef(image[0].ravel(), render_np(centers).ravel())[0, 1]

    def ncc_jax(centers, in_front=None):
        if in_front is None:
            in_front = np.ones(len(centers), bool)
        return float(
            nccs.ncc_closed_form(
                jnp.asarray(centers), jnp.asarray(in_front), feats, 0, jnp.float64(width)
            )
        )

    for centers in (cut_left, cut_bottom, corner, cut_left + [-3.0, 0.0]):
        want = ncc_np(centers)
        assert 0.2 < want < 0.98
        assert abs(ncc_jax(centers) - want) < 0.02, (ncc_jax(centers), want)
    # Behind the camera: those splats are not drawn.  Their (meaningless) pixels sit
    # on the detections, so counting them would raise the NCC.
    behind = np.arange(16) < 6
    moved = np.where(behind[:, None], cut_bottom, cut_left)
    want = ncc_np(cut_left[~behind])
    assert abs(ncc_jax(moved, ~behind) - want) < 0.02
    assert ncc_jax(moved) > want + 0.05
    # Wholly outside (beyond the margin): no overlap, a finite NCC of about 0.
    assert abs(ncc_jax(cut_left - [80.0, 0.0])) < 0.02
    assert abs(ncc_jax(cut_left, np.zeros(16, bool))) < 1e-6


def _four_read_bilinear(image, px):
    """Bilinear sample of an (H, W) image at (K, 2) pixels, zero outside: four gathers,
    one per corner (the form ``nccs`` used before its corner stack)."""
    h, w = image.shape
    x, y = px[:, 0], px[:, 1]
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0

    def at(xi, yi):
        inside = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
        xc = jnp.clip(xi, 0, w - 1).astype(jnp.int32)
        yc = jnp.clip(yi, 0, h - 1).astype(jnp.int32)
        return jnp.where(inside, image[yc, xc], 0.0)

    return (
        at(x0, y0) * (1 - fx) * (1 - fy)
        + at(x0 + 1, y0) * fx * (1 - fy)
        + at(x0, y0 + 1) * (1 - fx) * fy
        + at(x0 + 1, y0 + 1) * fx * fy
    )


def test_nccs_corner_gather_equals_the_four_pixel_bilinear_sample():
    """One gather from ``corner_stack`` gives the four-read bilinear sample, at the
    borders and outside the image (zero) too."""
    from jaxneedle.observations import nccs

    rng = np.random.default_rng(11)
    image = jnp.asarray(rng.random((9, 13)), jnp.float32)
    px = np.concatenate(
        [
            rng.uniform(-2.0, 15.0, (200, 2)),
            [[0.0, 0.0], [12.0, 8.0], [-0.5, 4.0], [12.5, 4.0], [6.0, -0.99], [6.0, 8.99]],
            [[-1.0, 3.0], [13.0, 3.0], [-30.0, 3.0], [3.0, 40.0]],
        ]
    ).astype(np.float32)
    corners = nccs.corner_stack(image)
    assert corners.shape == (10, 14, 4)
    got = nccs.bilinear_from_corners(corners, jnp.asarray(px))[:, 0]
    want = _four_read_bilinear(image, jnp.asarray(px))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert np.all(np.asarray(got)[-2:] == 0.0)
