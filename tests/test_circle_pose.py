"""Tests for jaxneedle.geometry.circle_pose against float64 NumPy projections."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxneedle.geometry import so3
from jaxneedle.geometry.circle_pose import (
    best_pose_from_frame,
    chord_pose_candidates,
    circle_from_conic,
    needle_pose_candidates,
    pose_candidates_from_frame,
    triangulate_point,
)
from jaxneedle.geometry.ellipse_fit import fit_ellipse_direct, fit_ellipse_fitzgibbon

ARC_3_8 = 3 * np.pi / 4
ARC_1_2 = np.pi
NUM_CASES = 512
NUM_BODY = 5


# ---------------------------------------------------------------- NumPy references


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perpendicular_basis(v):
    """Two unit vectors completing v (..., 3) to an orthonormal basis."""
    helper = np.where(np.abs(v[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    e1 = _unit(np.cross(v, helper))
    return e1, np.cross(v, e1)


def random_scenes(rng, n, max_tilt_deg=70.0):
    """Random needles in front of a random pinhole camera (float64 NumPy).

    Returns K (n,3,3), R_cam_needle (n,3,3), centre (n,3), radius (n,), arc (n,).
    The normal makes an angle up to ``max_tilt_deg`` with the ray to the camera; the
    needle z axis faces the camera or away from it at random; the roll is random.
    """
    f = rng.uniform(600.0, 1200.0, n)
    k = np.zeros((n, 3, 3))
    k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2], k[:, 2, 2] = f, f * 1.01, 640, 480, 1
    k[:, 0, 1] = rng.uniform(-1.0, 1.0, n)  # a little skew, to exercise it
    uv1 = np.stack([rng.uniform(200, 1080, n), rng.uniform(150, 810, n), np.ones(n)], -1)
    depth = rng.uniform(0.05, 0.15, n)
    center = depth[:, None] * np.einsum("nij,nj->ni", np.linalg.inv(k), uv1)
    view = _unit(-center)
    e1, e2 = _perpendicular_basis(view)
    tilt = np.deg2rad(rng.uniform(0.0, max_tilt_deg, n))[:, None]
    az = rng.uniform(0.0, 2 * np.pi, n)[:, None]
    normal = np.cos(tilt) * view + np.sin(tilt) * (np.cos(az) * e1 + np.sin(az) * e2)
    z_axis = normal * rng.choice([-1.0, 1.0], n)[:, None]
    p1, p2 = _perpendicular_basis(z_axis)
    roll = rng.uniform(0.0, 2 * np.pi, n)[:, None]
    x_axis = np.cos(roll) * p1 + np.sin(roll) * p2
    rot = np.stack([x_axis, np.cross(z_axis, x_axis), z_axis], axis=-1)
    radius = rng.uniform(0.002, 0.012, n)
    arc = np.where(np.arange(n) % 2 == 0, ARC_3_8, ARC_1_2)
    return k, rot, center, radius, arc


def np_project(points_cam, k):
    """(..., 3) -> (..., 2) pixels (float64)."""
    uvw = np.einsum("...ij,...j->...i", k, points_cam)
    return uvw[..., :2] / uvw[..., 2:]


def np_needle_points(radius, angles):
    x, y = radius * np.cos(angles), radius * np.sin(angles)
    return np.stack([x, y, np.zeros_like(x)], -1)


def np_circle_conic(rot, center, radius, k):
    """Pixel conic K^-T M^-T diag(1, 1, -r^2) M^-1 K^-1 (explicit inverses, float64)."""
    m = np.stack([rot[:, 0], rot[:, 1], center], axis=1)
    m_inv = np.linalg.inv(m)
    k_inv = np.linalg.inv(k)
    conic = k_inv.T @ m_inv.T @ np.diag([1.0, 1.0, -radius * radius]) @ m_inv @ k_inv
    conic = conic / np.linalg.norm(conic)
    return conic * np.sign(conic[0, 0] + conic[1, 1])


def rotation_error_rad(r_a, r_b):
    """Geodesic angle between rotations (..., 3, 3), accurate for small angles."""
    diff = np.linalg.norm(np.asarray(r_a) - np.asarray(r_b), axis=(-2, -1))
    return 2 * np.arcsin(np.clip(diff / (2 * np.sqrt(2)), 0.0, 1.0))


def conic_error(conic_a, conic_b):
    """Distance between normalised conics up to sign."""
    a = conic_a / np.linalg.norm(conic_a)
    b = conic_b / np.linalg.norm(conic_b)
    return min(np.abs(a - b).max(), np.abs(a + b).max())


def scene_observations(rng, k, rot, center, radius, arc):
    """Noise-free tail, tip and NUM_BODY body pixels of one needle in one camera."""
    pts = np_needle_points(radius, np.array([0.0, arc]))
    ends = np_project(pts @ rot.T + center, k)
    body_angles = rng.uniform(0.05, 0.95, NUM_BODY) * arc
    body = np_project(np_needle_points(radius, body_angles) @ rot.T + center, k)
    return ends[0], ends[1], body


# ---------------------------------------------------------------- circle_from_conic


def test_true_circle_among_the_two_candidates(x64):
    rng = np.random.default_rng(10)
    k, rot, center, radius, _ = random_scenes(rng, NUM_CASES)
    conics = np.stack([np_circle_conic(*args) for args in zip(rot, center, radius, k, strict=True)])
    normals, centers, ok = jax.jit(jax.vmap(circle_from_conic))(
        jnp.asarray(conics), jnp.asarray(k), jnp.asarray(radius)
    )
    normals, centers = np.asarray(normals), np.asarray(centers)
    assert np.all(np.asarray(ok))
    assert np.all(centers[..., 2] > 0)
    assert np.all(np.einsum("nki,nki->nk", normals, centers) < 0)  # facing the camera
    true_n = rot[:, :, 2] * np.sign(-np.einsum("ni,ni->n", rot[:, :, 2], center))[:, None]
    c_err = np.linalg.norm(centers - center[:, None], axis=-1)  # (n, 2)
    n_err = np.arccos(np.clip(np.einsum("nki,ni->nk", normals, true_n), -1, 1))
    best = np.argmin(c_err + n_err, axis=1)
    rows = np.arange(NUM_CASES)
    assert np.max(c_err[rows, best]) < 1e-7
    assert np.max(n_err[rows, best]) < 1e-5
    # Both candidates reproduce the conic (any in-plane axes will do).
    for i in range(0, NUM_CASES, 4):
        for j in range(2):
            e1, e2 = _perpendicular_basis(normals[i, j])
            cand = np.stack([e1, e2, normals[i, j]], axis=1)
            assert (
                conic_error(np_circle_conic(cand, centers[i, j], radius[i], k[i]), conics[i]) < 1e-9
            )


def test_candidates_from_fitted_ellipse(x64):
    """The circle pose from a fit of many exact points (both fits)."""
    rng = np.random.default_rng(11)
    k, rot, center, radius, _ = random_scenes(rng, NUM_CASES)
    t = np.linspace(0.0, 2 * np.pi, 40, endpoint=False)
    pts = np_project(
        np.einsum("nij,nkj->nki", rot, np_needle_points(radius[:, None], t)) + center[:, None],
        k[:, None],
    )

    @jax.jit
    def poses(pts, k, radius):
        valid = jnp.ones(pts.shape[:2], bool)
        out = []
        for fit in (fit_ellipse_direct, fit_ellipse_fitzgibbon):
            conic = jax.vmap(fit)(pts, valid).conic
            out.append(jax.vmap(circle_from_conic)(conic, k, radius))
        return out

    true_n = rot[:, :, 2] * np.sign(-np.einsum("ni,ni->n", rot[:, :, 2], center))[:, None]
    for normals, centers, ok in poses(jnp.asarray(pts), jnp.asarray(k), jnp.asarray(radius)):
        assert np.all(np.asarray(ok))
        c_err = np.linalg.norm(np.asarray(centers) - center[:, None], axis=-1)
        n_err = np.arccos(np.clip(np.einsum("nki,ni->nk", np.asarray(normals), true_n), -1, 1))
        best = np.argmin(c_err / 1e-4 + n_err / 1e-3, axis=1)
        rows = np.arange(NUM_CASES)
        assert np.max(c_err[rows, best]) < 1e-4
        assert np.max(n_err[rows, best]) < 1e-3


def test_gradient_of_circle_from_conic_matches_finite_differences(x64):
    rng = np.random.default_rng(12)
    k, rot, center, radius, _ = random_scenes(rng, 1, max_tilt_deg=50.0)
    conic = np_circle_conic(rot[0], center[0], radius[0], k[0])
    # Differentiate w.r.t. the conic in normalised image coordinates (O(1) entries), which
    # maps linearly to the pixel conic: C = K^-T C_n K^-1.
    conic_n = k[0].T @ conic @ k[0]
    conic_n /= np.linalg.norm(conic_n)
    k_inv = np.linalg.inv(k[0])
    w_n, w_c = rng.normal(size=(2, 3)), rng.normal(size=(2, 3))

    def scalar(c_n):
        normals, centers, _ = circle_from_conic(k_inv.T @ c_n @ k_inv, k[0], radius[0])
        return jnp.sum(normals * w_n) + 100.0 * jnp.sum(centers * w_c)

    value_and_grad = jax.jit(jax.value_and_grad(scalar))
    grad = np.asarray(value_and_grad(jnp.asarray(conic_n))[1])
    assert np.all(np.isfinite(grad))
    h = 1e-6
    for idx in [(0, 0), (0, 1), (1, 2), (2, 2)]:
        dc = np.zeros((3, 3))
        dc[idx] = h
        fd = (value_and_grad(conic_n + dc)[0] - value_and_grad(conic_n - dc)[0]) / (2 * h)
        np.testing.assert_allclose(grad[idx], float(fd), rtol=1e-5, atol=1e-7)


def test_invalid_conics_are_flagged_and_finite():
    k = jnp.array([[800.0, 0.0, 640.0], [0.0, 800.0, 480.0], [0.0, 0.0, 1.0]])
    bad = jnp.stack([jnp.eye(3), jnp.zeros((3, 3)), jnp.full((3, 3), jnp.nan), -jnp.eye(3)])
    normals, centers, ok = jax.jit(jax.vmap(circle_from_conic, in_axes=(0, None, None)))(
        bad, k, 0.01
    )
    assert not np.any(np.asarray(ok))
    assert np.all(np.isfinite(np.asarray(normals))) and np.all(np.isfinite(np.asarray(centers)))
    rots, ctrs, ok2 = jax.jit(needle_pose_candidates)(
        bad[2], k, 0.01, ARC_3_8, jnp.array([600.0, 400.0]), jnp.array([650.0, 420.0]), True
    )
    assert not np.any(np.asarray(ok2))
    assert np.all(np.isfinite(np.asarray(rots))) and np.all(np.isfinite(np.asarray(ctrs)))
    with pytest.raises(ValueError, match="conic"):
        circle_from_conic(jnp.eye(2), k, 0.01)


# ---------------------------------------------------------------- needle_pose_candidates


def test_true_needle_pose_among_candidates(x64):
    rng = np.random.default_rng(13)
    k, rot, center, radius, arc = random_scenes(rng, NUM_CASES)
    conics = np.stack([np_circle_conic(*args) for args in zip(rot, center, radius, k, strict=True)])
    obs = [scene_observations(rng, *args) for args in zip(k, rot, center, radius, arc, strict=True)]
    tail, tip, body = (np.stack(x) for x in zip(*obs, strict=True))
    run = jax.jit(jax.vmap(needle_pose_candidates))
    rots, ctrs, ok = run(
        *map(jnp.asarray, (conics, k, radius, arc, tail, tip)),
        jnp.ones(NUM_CASES, bool),
        jnp.asarray(body),
        jnp.ones((NUM_CASES, NUM_BODY), bool),
    )
    rots, ctrs = np.asarray(rots), np.asarray(ctrs)
    assert np.all(np.asarray(ok))
    # Proper rotations.
    np.testing.assert_allclose(
        np.einsum("nkji,nkjl->nkil", rots, rots), np.broadcast_to(np.eye(3), rots.shape), atol=1e-9
    )
    np.testing.assert_allclose(np.linalg.det(rots), 1.0, atol=1e-9)
    r_err = rotation_error_rad(rots, rot[:, None])
    c_err = np.linalg.norm(ctrs - center[:, None], axis=-1)
    best = np.argmin(r_err + c_err / 1e-3, axis=1)
    rows = np.arange(NUM_CASES)
    assert np.max(r_err[rows, best]) < 1e-6 and np.max(c_err[rows, best]) < 1e-7
    # Both candidates reproduce the conic, tail on the tail pixel.
    for i in range(0, NUM_CASES, 4):
        for j in range(2):
            cand_conic = np_circle_conic(rots[i, j], ctrs[i, j], radius[i], k[i])
            assert conic_error(cand_conic, conics[i]) < 1e-9
            tail_px = np_project(rots[i, j] @ [radius[i], 0, 0] + ctrs[i, j], k[i])
            np.testing.assert_allclose(tail_px, tail[i], atol=1e-6)

    # 3/8 arc, tip only (no body): the tip decides the side.
    sel = arc == ARC_3_8
    run_tip = jax.jit(jax.vmap(needle_pose_candidates))
    rots_t, _, ok_t = run_tip(
        *map(jnp.asarray, (conics[sel], k[sel], radius[sel], arc[sel], tail[sel], tip[sel])),
        jnp.ones(int(sel.sum()), bool),
    )
    assert np.all(np.asarray(ok_t))
    np.testing.assert_allclose(
        np.asarray(rots_t)[np.arange(sel.sum()), best[sel]], rot[sel], atol=1e-6
    )
    # Half circle, tip only: the tip cannot tell the side; z faces the camera (documented).
    half = ~sel
    rots_h, ctrs_h, _ = run_tip(
        *map(jnp.asarray, (conics[half], k[half], radius[half], arc[half], tail[half], tip[half])),
        jnp.ones(int(half.sum()), bool),
    )
    z_dot_c = np.einsum("nki,nki->nk", np.asarray(rots_h)[..., 2], np.asarray(ctrs_h))
    assert np.all(z_dot_c < 0)


# ---------------------------------------------------------------- frames, stereo


def stereo_rig(baseline_m=0.005, toe_in_deg=2.0):
    """Two cameras, the reference frame is camera 0; camera 1 is baseline_m to the right."""
    a = np.deg2rad(toe_in_deg)
    r1 = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    ext = np.stack([np.eye(4), np.eye(4)])
    ext[1, :3, :3] = r1
    ext[1, :3, 3] = -r1 @ [baseline_m, 0.0, 0.0]
    return ext


def stereo_frames(rng, n):
    k, rot, center, radius, arc = random_scenes(rng, n)
    ext = stereo_rig()
    ks = np.stack([k, k], axis=1)  # (n, 2, 3, 3)
    tails, tips, bodies = [], [], []
    for i in range(n):
        t_i, p_i, b_i = [], [], []
        for c in range(2):
            r_c = ext[c, :3, :3] @ rot[i]
            c_c = ext[c, :3, :3] @ center[i] + ext[c, :3, 3]
            obs = scene_observations(rng, k[i], r_c, c_c, radius[i], arc[i])
            t_i.append(obs[0])
            p_i.append(obs[1])
            b_i.append(obs[2])
        tails.append(t_i)
        tips.append(p_i)
        bodies.append(b_i)
    exts = np.broadcast_to(ext, (n, 2, 4, 4))
    return ks, exts, radius, arc, np.array(tails), np.array(tips), np.array(bodies), rot, center


def _frame_inputs(frames, dtype):
    ks, exts, radius, arc, tails, tips, bodies, _, _ = frames
    n = len(radius)
    masks = (np.ones((n, 2), bool), np.ones((n, 2), bool), np.ones((n, 2, NUM_BODY), bool))
    return [jnp.asarray(x, dtype) for x in (ks, exts, radius, arc, tails, tips, bodies)], masks


def _best_errors(chosen, rot, center):
    r_best = np.asarray(jax.vmap(so3.exp)(jnp.asarray(chosen[:, 3:])))
    return rotation_error_rad(r_best, rot), np.linalg.norm(chosen[:, :3] - center, axis=-1)


def test_stereo_lowest_score_is_the_true_pose(x64):
    rng = np.random.default_rng(14)
    frames = stereo_frames(rng, NUM_CASES)
    rot, center = frames[-2], frames[-1]
    (ks, exts, radius, arc, tails, tips, bodies), (tail_ok, tip_ok, body_ok) = _frame_inputs(
        frames, jnp.float64
    )
    # The first 8 frames: camera 1 sees tail + tip + 2 body points only (no ellipse fit).
    body_ok[:8, 1, 2:] = False

    def one(k, e, r, a, tl, tl_ok, tp, tp_ok, b, b_ok):
        return pose_candidates_from_frame(k, e, r, a, tl, tl_ok, tp, tp_ok, b, b_ok)

    poses, score, ok = jax.jit(jax.vmap(one))(
        ks, exts, radius, arc, tails, tail_ok, tips, tip_ok, bodies, body_ok
    )
    poses, score, ok = np.asarray(poses), np.asarray(score), np.asarray(ok)
    assert poses.shape == (NUM_CASES, 4, 6) and score.shape == (NUM_CASES, 4)
    np.testing.assert_array_equal(ok[:8], np.tile([True, True, False, False], (8, 1)))
    assert np.all(ok[8:])
    assert np.all(np.isinf(score[:8, 2:])) and np.all(np.isfinite(poses))
    best = np.argmin(score, axis=1)
    r_err, c_err = _best_errors(poses[np.arange(NUM_CASES), best], rot, center)
    correct = (r_err < 1e-6) & (c_err < 1e-7)
    assert correct.mean() >= 0.99, correct.mean()
    assert np.all(correct[:8])  # camera 1's tail and tip still score camera 0's candidates
    assert np.min(score, axis=1).max() < 1e-12  # the true candidate explains everything


def test_stereo_float32_best_pose_with_fitzgibbon():
    """float32 path (the filter's default dtype), the ellipse-specific fit, best pose."""
    rng = np.random.default_rng(15)
    frames = stereo_frames(rng, 256)
    rot, center = frames[-2], frames[-1]
    (ks, exts, radius, arc, tails, tips, bodies), masks = _frame_inputs(frames, jnp.float32)

    def one(k, e, r, a, tl, tl_ok, tp, tp_ok, b, b_ok):
        return best_pose_from_frame(k, e, r, a, tl, tl_ok, tp, tp_ok, b, b_ok, fit="fitzgibbon")

    pose, ok = jax.jit(jax.vmap(one))(
        ks, exts, radius, arc, tails, masks[0], tips, masks[1], bodies, masks[2]
    )
    assert pose.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(pose)))
    assert np.asarray(ok).mean() > 0.99
    r_err, c_err = _best_errors(np.asarray(pose, np.float64), rot, center)
    correct = (r_err < 5e-3) & (c_err < 2e-4)  # observed max: 7e-4 rad, 5e-5 m
    assert correct.mean() >= 0.99, correct.mean()


def test_triangulated_point_matches_opencv(x64):
    """Noise-free stereo tails: the midpoint triangulation gives the true point, as
    ``cv2.triangulatePoints`` (linear DLT) does; one camera, or none, is not enough."""
    frames = stereo_frames(np.random.default_rng(17), 64)
    ks, exts, radius, _, tails, _, _, rot, center = frames
    run = jax.jit(jax.vmap(triangulate_point))
    point, ok = run(*map(jnp.asarray, (tails, np.ones((64, 2), bool), ks, exts)))
    truth = center + radius[:, None] * rot[:, :, 0]  # the tail, (r, 0, 0) in the needle
    assert np.all(np.asarray(ok))
    np.testing.assert_allclose(np.asarray(point), truth, atol=1e-9)
    for i in range(0, 64, 8):
        proj = [ks[i, c] @ exts[i, c, :3] for c in range(2)]
        hom = cv2.triangulatePoints(proj[0], proj[1], tails[i, 0, :, None], tails[i, 1, :, None])
        np.testing.assert_allclose(np.asarray(point[i]), hom[:3, 0] / hom[3, 0], atol=1e-9)
    for valid in ([True, False], [False, False]):
        v = np.tile(valid, (64, 1))
        pt, ok = run(*map(jnp.asarray, (tails, v, ks, exts)))
        assert not np.any(np.asarray(ok)) and np.all(np.asarray(pt) == 0.0)


def _chord_inputs(frames, dtype, body_per_camera):
    (ks, exts, radius, arc, tails, tips, bodies), (tail_ok, tip_ok, body_ok) = _frame_inputs(
        frames, dtype
    )
    body_ok[:, :, body_per_camera:] = False  # at most 4 points per camera: no ellipse fit
    return ks, exts, radius, arc, tails, tail_ok, tips, tip_ok, bodies, body_ok


def test_chord_candidates_contain_the_true_pose(x64):
    """Noise-free stereo frames whose cameras see the tail, the tip and one or two body
    points (too few for an ellipse fit): in 99 % of them one of the two candidates is
    the true pose up to the grid's step, on a fine grid (720 angles, a quarter degree
    apart) and on the default one (180; measured: 99th percentiles 0.004 and 0.02 rad),
    for the refinement to finish.  (With one body point per camera a few frames have
    a second pose that explains them as well: 1.4 rad away.)"""
    frames = stereo_frames(np.random.default_rng(18), NUM_CASES)
    rot, center = frames[-2], frames[-1]
    for body_per_camera in (1, 2):
        args = _chord_inputs(frames, jnp.float64, body_per_camera)
        _, _, _, _, _, _, _, _, _, body_ok = args
        ellipse_ok = np.asarray(jax.jit(jax.vmap(pose_candidates_from_frame))(*args)[2])
        assert not np.any(ellipse_ok)  # no camera has five points
        for num_angles, max_rad, max_m in ((720, 0.006, 1e-4), (180, 0.03, 5e-4)):
            run = jax.jit(
                jax.vmap(lambda *a, n=num_angles: chord_pose_candidates(*a, num_angles=n))
            )
            poses, score, ok = map(np.asarray, run(*args))
            assert poses.shape == (NUM_CASES, 2, 6) and np.all(ok) and np.all(np.isfinite(poses))
            r_err = np.stack(
                [_best_errors(poses[:, k], rot, center)[0] for k in range(2)], axis=1
            ).min(axis=1)
            c_err = np.stack(
                [_best_errors(poses[:, k], rot, center)[1] for k in range(2)], axis=1
            ).min(axis=1)
            assert np.quantile(r_err, 0.99) < max_rad, (body_per_camera, num_angles, r_err.max())
            assert np.quantile(c_err, 0.99) < max_m, (body_per_camera, num_angles, c_err.max())
            assert np.all(score[:, 0] <= score[:, 1])  # the best grid angle comes first


def test_chord_candidates_need_both_ends_in_two_cameras_and_a_body_point():
    frames = stereo_frames(np.random.default_rng(19), 4)
    args = list(_chord_inputs(frames, jnp.float32, 2))
    run = jax.jit(jax.vmap(chord_pose_candidates))
    assert np.all(np.asarray(run(*args)[2]))
    for index, column in ((5, 1), (7, 0)):  # the tail or the tip missing in one camera
        bad = list(args)
        bad[index] = np.asarray(bad[index]).copy()
        bad[index][:, column] = False
        poses, score, ok = map(np.asarray, run(*bad))
        assert not np.any(ok) and np.all(np.isinf(score)) and np.all(poses == 0.0)
    no_body = list(args)
    no_body[9] = np.zeros_like(np.asarray(args[9]))
    assert not np.any(np.asarray(run(*no_body)[2]))
    mono = [a[:, :1] if i not in (2, 3) else a for i, a in enumerate(args)]
    poses, _, ok = map(np.asarray, run(*mono))
    assert not np.any(ok) and np.all(np.isfinite(poses))


def test_bad_frame_inputs_raise():
    frames = stereo_frames(np.random.default_rng(16), 1)
    (ks, exts, radius, arc, tails, tips, bodies), masks = _frame_inputs(frames, jnp.float32)
    args = [ks[0], exts[0], radius[0], arc[0], tails[0], masks[0][0], tips[0], masks[1][0]]
    rest = [bodies[0], masks[2][0]]
    with pytest.raises(ValueError, match="fit"):
        pose_candidates_from_frame(*args, *rest, fit="ransac")
    with pytest.raises(ValueError, match="body_cost"):
        pose_candidates_from_frame(*args, *rest, body_cost="chamfer")
    args[4] = tails[0, :1]
    with pytest.raises(ValueError, match="tail_px"):
        pose_candidates_from_frame(*args, *rest)
