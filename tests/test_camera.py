"""Tests for jaxneedle.geometry.camera and jaxneedle.needle against OpenCV and NumPy."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxneedle import needle
from jaxneedle.geometry import camera, so3

IMAGE_SIZES = np.array([(256, 256), (512, 512), (640, 480), (1024, 768), (1280, 720), (1920, 1080)])

# One compiled version for the whole batch of random cameras.
project_ref_batch = jax.jit(jax.vmap(camera.project_ref))


def random_rotations(rng, n, max_angle=np.pi):
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rotvecs = axes * rng.uniform(0.0, max_angle, size=(n, 1))
    return np.stack([cv2.Rodrigues(w)[0] for w in rotvecs])


def random_intrinsics(rng, n):
    """Pinhole K with realistic focal lengths (horizontal FOV ~37-90 deg) per image size.

    Returns:
      (K (n, 3, 3), image sizes (n, 2) as width, height).
    """
    wh = IMAGE_SIZES[rng.integers(0, len(IMAGE_SIZES), size=n)].astype(np.float64)
    fx = wh[:, 0] * rng.uniform(0.5, 1.5, size=n)
    K = np.zeros((n, 3, 3))
    K[:, 0, 0] = fx
    K[:, 1, 1] = fx * rng.uniform(0.97, 1.03, size=n)
    K[:, 0, 2] = (wh[:, 0] - 1.0) / 2.0 + rng.uniform(-0.05, 0.05, size=n) * wh[:, 0]
    K[:, 1, 2] = (wh[:, 1] - 1.0) / 2.0 + rng.uniform(-0.05, 0.05, size=n) * wh[:, 1]
    K[:, 2, 2] = 1.0
    return K, wh


def random_cases(rng, n, points_per_case=8):
    """Random cameras, random extrinsics (|t| <= 0.3 m), and reference-frame points that
    land in (or slightly beyond) each image at depths 5-50 cm."""
    K, wh = random_intrinsics(rng, n)
    R = random_rotations(rng, n)
    t = rng.normal(size=(n, 3))
    t *= rng.uniform(0.0, 0.3, size=(n, 1)) / np.linalg.norm(t, axis=1, keepdims=True)
    z = rng.uniform(0.05, 0.5, size=(n, points_per_case))
    u = rng.uniform(-0.2, 1.2, size=(n, points_per_case)) * wh[:, None, 0]
    v = rng.uniform(-0.2, 1.2, size=(n, points_per_case)) * wh[:, None, 1]
    y = (v - K[:, None, 1, 2]) / K[:, None, 1, 1] * z
    x = (u - K[:, None, 0, 2]) / K[:, None, 0, 0] * z
    points_cam = np.stack([x, y, z], axis=-1)
    points_ref = np.einsum("nji,npj->npi", R, points_cam - t[:, None])  # R^T (p - t)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    return points_ref, K, T


def cv_project(points_ref, K, T):
    """cv2.projectPoints (float64, no distortion) of (P, 3) points for one camera."""
    px, _ = cv2.projectPoints(
        np.asarray(points_ref, np.float64).reshape(-1, 1, 3),
        np.asarray(T[:3, :3], np.float64),
        np.asarray(T[:3, 3], np.float64),
        np.asarray(K, np.float64),
        None,
    )
    return px.reshape(-1, 2)


def test_projection_matches_opencv_float64(x64):
    rng = np.random.default_rng(0)
    points_ref, K, T = random_cases(rng, 1000)
    px, in_front = project_ref_batch(jnp.asarray(points_ref), jnp.asarray(K), jnp.asarray(T))
    assert px.dtype == jnp.float64
    assert bool(jnp.all(in_front))
    want = np.stack([cv_project(p, k, t) for p, k, t in zip(points_ref, K, T, strict=True)])
    np.testing.assert_allclose(np.asarray(px), want, rtol=0, atol=1e-6)


def test_projection_matches_opencv_float32():
    """float32 inputs, float32 arithmetic, within 1e-3 px of OpenCV in float64.

    The reference gets the same float32-rounded inputs: what is tested is the
    arithmetic, not the (unavoidable) rounding of the inputs themselves.
    """
    rng = np.random.default_rng(1)
    points_ref, K, T = (a.astype(np.float32) for a in random_cases(rng, 1000))
    px, in_front = project_ref_batch(jnp.asarray(points_ref), jnp.asarray(K), jnp.asarray(T))
    assert px.dtype == jnp.float32
    assert bool(jnp.all(in_front))
    want = np.stack([cv_project(p, k, t) for p, k, t in zip(points_ref, K, T, strict=True)])
    np.testing.assert_allclose(np.asarray(px), want, rtol=0, atol=1e-3)


@jax.jit
def _project_with_grad(points, K):
    px, in_front = camera.project(points, K)
    grad = jax.grad(lambda p: jnp.sum(camera.project(p, K)[0]))(points)
    return px, in_front, grad


def test_points_behind_the_camera_are_flagged_and_finite(x64):
    K = np.array([[800.0, 0.0, 320.0], [0.0, 780.0, 240.0], [0.0, 0.0, 1.0]])
    depths = np.array([-1.0, -1e-3, 0.0, 5e-7, camera.MIN_DEPTH_M, 2e-6, 1e-3, 1.0])
    points = np.stack([0.01 * np.ones_like(depths), -0.02 * np.ones_like(depths), depths], -1)
    for dtype in (jnp.float64, jnp.float32):
        px, in_front, grad = _project_with_grad(jnp.asarray(points, dtype), jnp.asarray(K, dtype))
        np.testing.assert_array_equal(np.asarray(in_front), depths > camera.MIN_DEPTH_M)
        assert np.all(np.isfinite(np.asarray(px)))
        # Gradients stay finite for the flagged points too.
        assert np.all(np.isfinite(np.asarray(grad)))
    # Through the extrinsics: a camera looking along -z of the reference frame.
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, 0.5]
    pts_ref = np.array([[0.0, 0.0, 0.2], [0.0, 0.0, 0.7], [0.01, 0.02, 0.5]])
    _, in_front = camera.project_ref(jnp.asarray(pts_ref), jnp.asarray(K), jnp.asarray(T))
    np.testing.assert_array_equal(np.asarray(in_front), [True, False, False])


def test_skewed_intrinsics_and_inverse(x64):
    """Skew (which OpenCV's model lacks) against plain NumPy ``K x / z``."""
    rng = np.random.default_rng(2)
    K, _ = random_intrinsics(rng, 200)
    K[:, 0, 1] = rng.uniform(-5.0, 5.0, size=200)
    points = np.stack(
        [rng.uniform(-0.1, 0.1, 200), rng.uniform(-0.1, 0.1, 200), rng.uniform(0.05, 1.0, 200)], -1
    )
    px, _ = jax.jit(jax.vmap(camera.project))(jnp.asarray(points), jnp.asarray(K))
    uvw = np.einsum("nij,nj->ni", K, points)
    np.testing.assert_allclose(np.asarray(px), uvw[:, :2] / uvw[:, 2:], rtol=0, atol=1e-9)
    k_inv = np.asarray(jax.jit(jax.vmap(camera.inverse_intrinsics))(jnp.asarray(K)))
    np.testing.assert_allclose(k_inv, np.linalg.inv(K), rtol=1e-12, atol=1e-15)
    # normalized_from_pixel inverts the projection: K^-1 [u, v, 1] = [x/z, y/z, 1].
    m = np.asarray(jax.jit(jax.vmap(camera.normalized_from_pixel))(px, jnp.asarray(K)))
    np.testing.assert_allclose(m, points[:, :2] / points[:, 2:], rtol=0, atol=1e-12)
    # ... and broadcasts over leading point axes.
    grid = rng.uniform(0.0, 1000.0, size=(4, 5, 2))
    m_grid = np.asarray(camera.normalized_from_pixel(jnp.asarray(grid), jnp.asarray(K[0])))
    homog = np.concatenate([grid, np.ones((4, 5, 1))], axis=-1)
    np.testing.assert_allclose(m_grid, (homog @ np.linalg.inv(K[0]).T)[..., :2], atol=1e-12)


def test_to_camera_matches_numpy_and_broadcasts(x64):
    rng = np.random.default_rng(3)
    R = random_rotations(rng, 1)[0]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.normal(size=3)
    pts = rng.normal(size=(2, 7, 3))
    got = np.asarray(camera.to_camera(jnp.asarray(pts), jnp.asarray(T)))
    np.testing.assert_allclose(got, pts @ R.T + T[:3, 3], atol=1e-14)


# ---------------------------------------------------------------- needle model


def test_needle_points(x64):
    r, arc = 0.0125, 3.0 * np.pi / 4.0
    np.testing.assert_allclose(np.asarray(needle.tail_point(jnp.asarray(r))), [r, 0.0, 0.0])
    np.testing.assert_allclose(
        np.asarray(needle.tip_point(jnp.asarray(r), jnp.asarray(arc))),
        [r * np.cos(arc), r * np.sin(arc), 0.0],
        atol=1e-17,
    )
    angles = np.asarray(needle.arc_angles(jnp.asarray(arc), 7))
    np.testing.assert_allclose(angles, np.linspace(0.0, arc, 7), atol=1e-15)
    pts = np.asarray(needle.needle_points(jnp.asarray(r), jnp.asarray(np.linspace(0, arc, 50))))
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), r, rtol=1e-15)
    np.testing.assert_array_equal(pts[:, 2], 0.0)
    # Counter-clockwise about +z: (p_k x p_{k+1}) . z > 0.
    assert np.all(np.cross(pts[:-1], pts[1:])[:, 2] > 0)
    assert needle.needle_points(jnp.asarray(r), jnp.zeros((3, 4))).shape == (3, 4, 3)
    np.testing.assert_allclose(float(needle.ARC_3_8), 3 * np.pi / 4)
    np.testing.assert_allclose(float(needle.ARC_1_2), np.pi)


# ---------------------------------------------------------------- gradients w.r.t. the pose


def needle_pixels(pose, K, T, radius_m, angles):
    """Pixels of needle points for a pose [b, q] (JAX)."""
    local = needle.needle_points(radius_m, angles)
    points_ref = local @ so3.exp(pose[3:]).T + pose[:3]
    return camera.project_ref(points_ref, K, T)[0]


def needle_pixels_np(pose, K, T, radius_m, angles):
    """The same with OpenCV (float64), the finite-difference reference."""
    R, _ = cv2.Rodrigues(np.asarray(pose[3:], np.float64).reshape(3, 1))
    local = np.stack([radius_m * np.cos(angles), radius_m * np.sin(angles), 0 * angles], -1)
    return cv_project(local @ R.T + pose[:3], K, T)


def pose_test_points(rng):
    """Random poses plus poses at rotation angles 0 and pi (several axes)."""
    axes = rng.normal(size=(3, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rotvecs = [np.zeros(3), np.pi * np.array([1.0, 0, 0]), np.pi * axes[0], np.pi * axes[1]]
    rotvecs += list(axes * rng.uniform(0.1, 3.0, size=(3, 1)))
    return [np.concatenate([rng.uniform(-0.01, 0.01, size=3), w]) for w in rotvecs]


def central_diff(fn, x, h):
    cols = []
    for k in range(x.size):
        dx = np.zeros_like(x)
        dx[k] = h
        cols.append((fn(x + dx) - fn(x - dx)) / (2 * h))
    return np.stack(cols, axis=-1)


def test_projection_gradients_match_finite_differences(x64):
    rng = np.random.default_rng(4)
    K = np.array([[900.0, 0.0, 639.5], [0.0, 905.0, 359.5], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = random_rotations(rng, 1, max_angle=0.3)[0]
    T[:3, 3] = [0.002, -0.003, 0.12]
    radius_m = 0.012
    angles = np.linspace(0.0, 3.0 * np.pi / 4.0, 5)
    args = (jnp.asarray(K), jnp.asarray(T), jnp.asarray(radius_m), jnp.asarray(angles))
    jac_rev = jax.jit(jax.jacrev(needle_pixels))
    jac_fwd = jax.jit(jax.jacfwd(needle_pixels))
    for pose in pose_test_points(rng):
        fd = central_diff(lambda p: needle_pixels_np(p, K, T, radius_m, angles), pose, 1e-7)
        scale = np.max(np.abs(fd))
        for jac in (jac_rev, jac_fwd):
            got = np.asarray(jac(jnp.asarray(pose), *args))
            assert np.all(np.isfinite(got))
            np.testing.assert_allclose(got, fd, rtol=0, atol=1e-6 * scale)


def test_project_components_equals_project():
    """The scalar form (three components in, [u, v] out) is ``project``, behind the
    camera included."""
    rng = np.random.default_rng(8)
    pts = rng.normal(size=(500, 3)) * [0.05, 0.05, 0.1] + [0.0, 0.0, 0.05]
    pts[:5, 2] = [-0.1, 0.0, 1e-7, -1e-9, 0.2]
    K = jnp.asarray([[600.0, 0.4, 320.0], [0.0, 590.0, 240.0], [0.0, 0.0, 1.0]], jnp.float32)
    p = jnp.asarray(pts, jnp.float32)
    want_px, want_front = camera.project(p, K)
    got_px, got_front = camera.project_components([p[:, 0], p[:, 1], p[:, 2]], K)
    np.testing.assert_array_equal(np.stack(got_px, axis=-1), want_px)
    np.testing.assert_array_equal(got_front, want_front)
