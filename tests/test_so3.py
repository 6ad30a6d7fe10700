"""Tests for jaxneedle.geometry.so3 against OpenCV's Rodrigues and float64 NumPy."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxneedle.geometry import so3

# One compiled version per function (eager dispatch of many tiny ops is slow).
exp_batch = jax.jit(jax.vmap(so3.exp))
log_batch = jax.jit(jax.vmap(so3.log))
compose_batch = jax.jit(jax.vmap(so3.compose))
quat_from_aa_batch = jax.jit(jax.vmap(so3.quat_from_axis_angle))
aa_from_quat_batch = jax.jit(jax.vmap(so3.axis_angle_from_quat))
matrix_from_quat_batch = jax.jit(jax.vmap(so3.matrix_from_quat))
quat_from_matrix_batch = jax.jit(jax.vmap(so3.quat_from_matrix))
quat_multiply_batch = jax.jit(jax.vmap(so3.quat_multiply))
angle_between_batch = jax.jit(jax.vmap(so3.angle_between))
_markley_jit = jax.jit(so3.markley_mean)
_MARKLEY_SLOTS = 64


def markley(quats, weights):
    """Markley mean padded to a fixed cloud size (one compile) with zero-weight members.

    The padding quaternions are arbitrary rotations: zero weights must ignore them.
    """
    quats, weights = np.asarray(quats), np.asarray(weights)
    pad = _MARKLEY_SLOTS - quats.shape[0]
    filler = random_quats(np.random.default_rng(99), pad)
    return _markley_jit(
        jnp.asarray(np.concatenate([quats, filler])),
        jnp.asarray(np.concatenate([weights, np.zeros(pad)])),
    )


PI = np.pi


# ---------------------------------------------------------------- references


def cv_exp(rotvec):
    """Rodrigues via OpenCV (float64), an independent reference."""
    R, _ = cv2.Rodrigues(np.asarray(rotvec, np.float64).reshape(3, 1))
    return R


def cv_log(R):
    q, _ = cv2.Rodrigues(np.asarray(R, np.float64))
    return q.reshape(3)


def np_quat_from_rotvec(rotvec):
    rotvec = np.asarray(rotvec, np.float64)
    theta = np.linalg.norm(rotvec)
    if theta == 0.0:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.concatenate([[np.cos(theta / 2)], np.sin(theta / 2) * rotvec / theta])


def np_rotvec_from_quat(q):
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q)
    n = np.linalg.norm(q[1:])
    if n == 0.0:
        return np.zeros(3)
    return 2.0 * np.arctan2(n, q[0]) * q[1:] / n


def rotation_distance(R_a, R_b):
    """Geodesic angle (rad) between rotation matrices, accurate at small angles."""
    return np.linalg.norm(cv_log(np.asarray(R_a, np.float64).T @ np.asarray(R_b, np.float64)))


def random_axes(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def singular_rotvecs(rng):
    """Axis-angle vectors at the numerically delicate angles, on random and basis axes."""
    axes = np.concatenate([np.eye(3), -np.eye(3), random_axes(rng, 6)])
    angles = [0.0, 1e-12, 1e-9, 1e-6, 1e-3, PI - 1e-3, PI - 1e-7, PI]
    return np.array([a * ax for a in angles for ax in axes])


def test_reference_helpers_agree_with_each_other():
    """The NumPy quaternion reference and OpenCV agree (guards the oracles themselves)."""
    rng = np.random.default_rng(0)
    for w in random_axes(rng, 5) * rng.uniform(0, PI, size=(5, 1)):
        q = np_quat_from_rotvec(w)
        np.testing.assert_allclose(np_rotvec_from_quat(q), w, atol=1e-14)


# ---------------------------------------------------------------- exp / log


def test_exp_matches_opencv_rodrigues(x64):
    rng = np.random.default_rng(1)
    rotvecs = np.concatenate(
        [
            random_axes(rng, 300) * rng.uniform(0.0, 2.0 * PI, size=(300, 1)),
            singular_rotvecs(rng),
        ]
    )
    got = np.asarray(exp_batch(jnp.asarray(rotvecs, jnp.float64)))
    want = np.stack([cv_exp(w) for w in rotvecs])
    np.testing.assert_allclose(got, want, atol=1e-14)
    # Proper rotations.
    np.testing.assert_allclose(
        got @ np.swapaxes(got, 1, 2), np.broadcast_to(np.eye(3), got.shape), atol=1e-14
    )
    np.testing.assert_allclose(np.linalg.det(got), 1.0, atol=1e-14)


def test_exp_float32_matches_opencv():
    rng = np.random.default_rng(2)
    rotvecs = np.concatenate(
        [random_axes(rng, 200) * rng.uniform(0.0, PI, size=(200, 1)), singular_rotvecs(rng)]
    )
    got = exp_batch(jnp.asarray(rotvecs, jnp.float32))
    assert got.dtype == jnp.float32
    want = np.stack([cv_exp(w.astype(np.float32)) for w in rotvecs])
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-6)


def test_log_round_trip_and_matches_opencv(x64):
    rng = np.random.default_rng(3)
    angles = np.concatenate([rng.uniform(0.0, PI - 1e-6, size=300), [0.0, 1e-9, 1e-6, PI - 1e-7]])
    rotvecs = random_axes(rng, angles.size) * angles[:, None]
    R = np.stack([cv_exp(w) for w in rotvecs])
    got = np.asarray(log_batch(jnp.asarray(R)))
    np.testing.assert_allclose(got, rotvecs, atol=1e-12)
    # OpenCV's inverse Rodrigues rounds angles below ~1e-5 to zero and is less accurate
    # right next to pi; compare where it is itself reliable.
    want = np.stack([cv_log(r) for r in R])
    reliable = (angles > 1e-5) & (angles < PI - 1e-6)
    np.testing.assert_allclose(got[reliable], want[reliable], atol=1e-12)
    np.testing.assert_allclose(got[~reliable], want[~reliable], atol=1e-5)


log_relative_batch = jax.jit(jax.vmap(so3.log_relative))
log_of_product_batch = jax.jit(jax.vmap(lambda r, f: so3.log(r @ f.T)))


def _relative_cases(rng):
    """(R, F, rotvec of R F^T): random references times random and singular relatives."""
    rel = np.concatenate(
        [random_axes(rng, 300) * rng.uniform(0.0, PI - 1e-6, size=(300, 1)),
         singular_rotvecs(rng)]
    )  # fmt: skip
    refs = random_axes(rng, rel.shape[0]) * rng.uniform(0.0, PI, size=(rel.shape[0], 1))
    F = np.stack([cv_exp(w) for w in refs])
    R = np.stack([cv_exp(w) @ f for w, f in zip(rel, F, strict=True)])
    return R, F, rel


def test_log_relative_equals_log_of_the_product_and_opencv(x64):
    R, F, rel = _relative_cases(np.random.default_rng(31))
    got = np.asarray(log_relative_batch(jnp.asarray(R), jnp.asarray(F)))
    np.testing.assert_allclose(
        got, np.asarray(log_of_product_batch(jnp.asarray(R), jnp.asarray(F))), atol=1e-14
    )
    # OpenCV on the product, where its inverse Rodrigues is reliable (see above); at pi
    # either sign is the rotation.
    angle = np.linalg.norm(rel, axis=1)
    want = np.stack([cv_log(r @ f.T) for r, f in zip(R, F, strict=True)])
    reliable = (angle > 1e-5) & (angle < PI - 1e-6)
    np.testing.assert_allclose(got[reliable], want[reliable], atol=1e-11)
    below_pi = angle < PI - 1e-6
    np.testing.assert_allclose(got[below_pi], rel[below_pi], atol=1e-11)
    np.testing.assert_allclose(np.linalg.norm(got[~below_pi], axis=1), angle[~below_pi], atol=1e-6)


def test_log_relative_float32_is_within_round_off_of_float64():
    R, F, rel = _relative_cases(np.random.default_rng(32))
    got = np.asarray(log_relative_batch(jnp.asarray(R, jnp.float32), jnp.asarray(F, jnp.float32)))
    assert got.dtype == np.float32
    below_pi = np.linalg.norm(rel, axis=1) < PI - 1e-3  # the sign at pi is round-off's
    np.testing.assert_allclose(got[below_pi], rel[below_pi], atol=2e-6)


def test_log_relative_jacobian_equals_that_of_log_of_the_product(x64):
    R, F, _ = _relative_cases(np.random.default_rng(33))
    R, F = jnp.asarray(R), jnp.asarray(F)
    got = jax.jit(jax.vmap(jax.jacrev(so3.log_relative)))(R, F)
    want = jax.jit(jax.vmap(jax.jacrev(lambda r, f: so3.log(r @ f.T))))(R, F)
    assert np.all(np.isfinite(np.asarray(got)))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_log_relative_jacobian_at_90_degree_ties(dtype):
    """A 90 deg rotation about an axis ties two Shepperd candidates (and |y| = |x| in the
    angle's arctan2): the Jacobian of log(exp(w)) must still be the identity (float32:
    the polynomial arctan2, whose min / max once dropped a derivative there)."""
    with jax.enable_x64(dtype == jnp.float64):  # float64 exists only with x64 on
        eye = jnp.eye(3, dtype=dtype)
        atol = 1e-5 if dtype == jnp.float32 else 1e-12
        for axis in range(3):
            for angle in (PI / 2, -PI / 2):
                w = np.zeros(3)
                w[axis] = angle
                jac = jax.jacfwd(lambda v: so3.log_relative(so3.exp(v), eye))(jnp.asarray(w, dtype))
                assert jac.dtype == dtype
                np.testing.assert_allclose(np.asarray(jac), np.eye(3), atol=atol)


def test_fast_arctan2_gradient_at_ties_matches_jnp():
    from jaxneedle.geometry import fastmath

    grad = jax.jit(jax.grad(fastmath.arctan2, argnums=(0, 1)))
    want = jax.grad(jnp.arctan2, argnums=(0, 1))
    for y, x in [(1.0, 1.0), (-1.0, 1.0), (3.0, -3.0), (-2.0, -2.0), (1.0, 2.0), (2.0, 1.0)]:
        got = grad(jnp.float32(y), jnp.float32(x))
        ref = want(jnp.float32(y), jnp.float32(x))
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-6, atol=1e-7)


def test_log_at_pi_returns_a_valid_angle_pi_vector(x64):
    """At exactly pi, log may return w or -w; both must reproduce the rotation."""
    rng = np.random.default_rng(4)
    axes = np.concatenate([np.eye(3), -np.eye(3), random_axes(rng, 20)])
    R = np.stack([cv_exp(PI * a) for a in axes])
    got = np.asarray(log_batch(jnp.asarray(R)))
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), PI, atol=1e-12)
    sign = np.sign(np.sum(got * axes, axis=1))
    np.testing.assert_allclose(got, sign[:, None] * PI * axes, atol=1e-7)
    np.testing.assert_allclose(np.asarray(exp_batch(jnp.asarray(got))), R, atol=1e-14)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_values_and_reverse_gradients_finite_at_zero_and_pi(dtype):
    with jax.enable_x64(dtype == jnp.float64):
        rotvecs = jnp.asarray(singular_rotvecs(np.random.default_rng(5)), dtype)
        R = exp_batch(rotvecs)
        quats = quat_from_aa_batch(rotvecs)
        # Quaternions at the identity (both signs; -1 is what compose(w, w) gives at pi),
        # at angle pi (w = 0), and just past pi (w slightly < 0).
        special_q = jnp.asarray(
            [
                [1, 0, 0, 0],
                [-1, 0, 0, 0],
                [0, 1, 0, 0],
                [0, 0, 1, 0],
                [0, 0, 0, 1],
                [-1e-8, 1, 0, 0],
            ],
            dtype,
        )
        quats = jnp.concatenate([quats, special_q])
        values, grads = _values_and_grads(rotvecs, R, quats)
        for name in values:
            assert values[name].dtype == dtype, name
            assert np.all(np.isfinite(np.asarray(values[name]))), name
            assert np.all(np.isfinite(np.asarray(grads[name]))), name


@jax.jit
def _values_and_grads(rotvecs, rotations, quats):
    """Values and reverse-mode derivatives of every conversion.

    Full Jacobians (jacrev) of the four primitive conversions: with them finite, exp,
    log and compose (their compositions) have finite derivatives by the chain rule.
    Plus the literal ``jax.grad`` of ``sum(exp(w))`` and ``sum(log(R))``.
    """
    primitives = {
        "quat_from_axis_angle": (so3.quat_from_axis_angle, rotvecs),
        "matrix_from_quat": (so3.matrix_from_quat, quats),
        "quat_from_matrix": (so3.quat_from_matrix, rotations),
        "axis_angle_from_quat": (so3.axis_angle_from_quat, quats),
    }
    values, grads = {}, {}
    for name, (fn, x) in primitives.items():
        values[name] = jax.vmap(fn)(x)
        grads[name] = jax.vmap(jax.jacrev(fn))(x)
    for name, fn, x in [("exp", so3.exp, rotvecs), ("log", so3.log, rotations)]:
        values[name] = jax.vmap(fn)(x)
        grads[name] = jax.vmap(jax.grad(lambda v, fn=fn: jnp.sum(fn(v))))(x)
    return values, grads


def test_values_near_zero_and_pi_are_accurate(x64):
    rotvecs = singular_rotvecs(np.random.default_rng(6))
    got_R = np.asarray(exp_batch(jnp.asarray(rotvecs)))
    np.testing.assert_allclose(got_R, np.stack([cv_exp(w) for w in rotvecs]), atol=1e-15)
    got_q = np.asarray(quat_from_aa_batch(jnp.asarray(rotvecs)))
    np.testing.assert_allclose(
        got_q, np.stack([np_quat_from_rotvec(w) for w in rotvecs]), atol=1e-15
    )
    back = np.asarray(aa_from_quat_batch(jnp.asarray(got_q)))
    below_pi = np.linalg.norm(rotvecs, axis=1) < PI - 1e-8
    # Relative accuracy is kept at tiny angles (1e-12 rad is recovered to ~1e-27 abs).
    np.testing.assert_allclose(back[below_pi], rotvecs[below_pi], rtol=1e-12, atol=1e-300)


def central_diff(fn, x, h):
    x = np.asarray(x, np.float64)
    cols = []
    for k in range(x.size):
        dx = np.zeros_like(x)
        dx.flat[k] = h
        cols.append((np.asarray(fn(x + dx)) - np.asarray(fn(x - dx))) / (2 * h))
    return np.stack(cols, axis=-1)


def hat(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def test_exp_jacobian_matches_finite_differences_at_zero_pi_and_random(x64):
    rng = np.random.default_rng(7)
    axis = random_axes(rng, 1)[0]
    points = [np.zeros(3), 1e-9 * axis, PI * axis, (PI - 1e-7) * axis, PI * np.array([1.0, 0, 0])]
    points += list(random_axes(rng, 4) * rng.uniform(0.1, 3.0, size=(4, 1)))
    jac_rev = jax.jit(jax.jacrev(so3.exp))
    jac_fwd = jax.jit(jax.jacfwd(so3.exp))
    for w in points:
        fd = central_diff(cv_exp, w, 1e-6)
        np.testing.assert_allclose(np.asarray(jac_rev(jnp.asarray(w))), fd, atol=1e-8)
        np.testing.assert_allclose(np.asarray(jac_fwd(jnp.asarray(w))), fd, atol=1e-8)
    # At the identity d exp / d w_k is the k-th generator exactly.
    jac0 = np.asarray(jac_rev(jnp.zeros(3)))
    for k in range(3):
        np.testing.assert_allclose(jac0[..., k], hat(np.eye(3)[k]), atol=1e-15)


def test_log_is_a_smooth_inverse_of_exp_below_pi(x64):
    """d log(exp(w)) / dw = I (reverse mode) at 0, tiny and random angles below pi."""
    rng = np.random.default_rng(8)
    points = [np.zeros(3), 1e-9 * random_axes(rng, 1)[0]]
    points += list(random_axes(rng, 5) * rng.uniform(0.1, PI - 0.1, size=(5, 1)))
    jac = jax.jit(jax.jacrev(lambda w: so3.log(so3.exp(w))))
    for w in points:
        np.testing.assert_allclose(np.asarray(jac(jnp.asarray(w))), np.eye(3), atol=1e-9)


# ---------------------------------------------------------------- quaternions, composition


def test_quaternion_matrix_conversions(x64):
    rng = np.random.default_rng(10)
    q = random_quats(rng, 300)
    # Quaternions that exercise every branch of Shepperd's method, incl. w = 0 exactly.
    special = np.array(
        [
            [1, 0, 0, 0],
            [0, 1, 0, 0],
            [0, 0, 1, 0],
            [0, 0, 0, 1],
            [0, 0.6, 0.8, 0],
            [1e-9, 0, 0.6, 0.8],
            [0.5, 0.5, 0.5, 0.5],
            [-0.5, 0.5, -0.5, 0.5],
        ]
    )
    q = np.concatenate([q, special / np.linalg.norm(special, axis=1, keepdims=True)])
    R = np.asarray(matrix_from_quat_batch(jnp.asarray(q)))
    want_R = np.stack([cv_exp(np_rotvec_from_quat(qq)) for qq in q])
    np.testing.assert_allclose(R, want_R, atol=1e-14)
    back = np.asarray(quat_from_matrix_batch(jnp.asarray(R)))
    canonical = q * np.where(q[:, :1] < 0, -1.0, 1.0)
    assert np.all(back[:, 0] >= 0.0)
    # At w = 0 (angle pi) q and -q both have w >= 0: compare up to sign there.
    sign = np.where(np.sum(back * canonical, axis=1) < 0, -1.0, 1.0)
    np.testing.assert_allclose(back, sign[:, None] * canonical, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-15)


def test_axis_angle_quaternion_conversions(x64):
    rng = np.random.default_rng(11)
    rotvecs = random_axes(rng, 200) * rng.uniform(0.0, PI, size=(200, 1))
    q = np.asarray(quat_from_aa_batch(jnp.asarray(rotvecs)))
    np.testing.assert_allclose(q, np.stack([np_quat_from_rotvec(w) for w in rotvecs]), atol=1e-15)
    assert np.all(q[:, 0] >= 0.0)
    # Sign invariance: -q is the same rotation.
    for quats in (q, -q):
        np.testing.assert_allclose(
            np.asarray(aa_from_quat_batch(jnp.asarray(quats))), rotvecs, atol=1e-13
        )
    # exp agrees with the quaternion path.
    np.testing.assert_allclose(
        np.asarray(matrix_from_quat_batch(jnp.asarray(q))),
        np.asarray(exp_batch(jnp.asarray(rotvecs))),
        atol=1e-15,
    )


def test_composition_matches_matrix_products(x64):
    rng = np.random.default_rng(12)
    n = 300
    a = random_axes(rng, n) * rng.uniform(0.0, PI, size=(n, 1))
    b = random_axes(rng, n) * rng.uniform(0.0, PI, size=(n, 1))
    b[:20] = -a[:20]  # compositions that land on the identity
    b[20:40] = a[20:40]  # and doubling (angles up to 2 pi, wrapped)
    got = np.asarray(compose_batch(jnp.asarray(a), jnp.asarray(b)))
    assert np.all(np.linalg.norm(got, axis=1) <= PI + 1e-12)
    for k in range(n):
        assert rotation_distance(cv_exp(got[k]), cv_exp(a[k]) @ cv_exp(b[k])) < 1e-12
    qa, qb = quat_from_aa_batch(jnp.asarray(a)), quat_from_aa_batch(jnp.asarray(b))
    np.testing.assert_allclose(
        np.asarray(matrix_from_quat_batch(quat_multiply_batch(qa, qb))),
        np.stack([cv_exp(x) @ cv_exp(y) for x, y in zip(a, b, strict=True)]),
        atol=1e-14,
    )
    v = rng.normal(size=(n, 3))
    got_v = np.asarray(jax.jit(jax.vmap(so3.rotate))(qa, jnp.asarray(v)))
    np.testing.assert_allclose(
        got_v, np.einsum("nij,nj->ni", np.stack([cv_exp(x) for x in a]), v), atol=1e-14
    )
    # Conjugate is the inverse.
    prod = np.asarray(quat_multiply_batch(qa, jax.vmap(so3.quat_conjugate)(qa)))
    np.testing.assert_allclose(prod, np.tile([1.0, 0, 0, 0], (n, 1)), atol=1e-15)


def test_quat_normalize_and_angle_between(x64):
    rng = np.random.default_rng(13)
    q = random_quats(rng, 200)
    scaled = q * rng.uniform(0.1, 10.0, size=(200, 1))
    np.testing.assert_allclose(
        np.asarray(jax.vmap(so3.quat_normalize)(jnp.asarray(scaled))), q, atol=1e-15
    )
    p = random_quats(rng, 200)
    p[:10] = q[:10]
    p[10:20] = -q[10:20]
    got = np.asarray(angle_between_batch(jnp.asarray(q), jnp.asarray(p)))
    want = np.array(
        [
            rotation_distance(cv_exp(np_rotvec_from_quat(x)), cv_exp(np_rotvec_from_quat(y)))
            for x, y in zip(q, p, strict=True)
        ]
    )
    np.testing.assert_allclose(got[20:], want[20:], atol=1e-10)
    # Identical rotations (either sign): arccos is flat at 1, so ~sqrt(eps) is the floor.
    assert np.all(got[:20] < 1e-7)
    np.testing.assert_allclose(
        got, np.asarray(angle_between_batch(jnp.asarray(-q), jnp.asarray(p))), atol=1e-12
    )


# ---------------------------------------------------------------- Markley mean


def symmetric_cloud(rng, center_q, num_pairs, spread_rad):
    """Pairs exp(+d) q0, exp(-d) q0 with equal weights per pair: the exact mean is q0."""
    d = random_axes(rng, num_pairs) * rng.uniform(0.0, spread_rad, size=(num_pairs, 1))
    left = np.concatenate([d, -d])
    qs = np.stack([quat_mul_np(np_quat_from_rotvec(x), center_q) for x in left])
    pair_w = rng.uniform(0.2, 2.0, size=num_pairs)
    weights = np.concatenate([pair_w, pair_w])
    signs = rng.choice([-1.0, 1.0], size=(2 * num_pairs, 1))
    return qs * signs, weights, left


def quat_mul_np(p, q):
    pw, pv, qw, qv = p[0], p[1:], q[0], q[1:]
    return np.concatenate([[pw * qw - pv @ qv], pw * qv + qw * pv + np.cross(pv, qv)])


def canonical(q):
    q = np.asarray(q, np.float64)
    return q if q[0] >= 0 else -q


def test_markley_mean_of_symmetric_clouds_is_exact_and_sign_invariant(x64):
    rng = np.random.default_rng(14)
    for _ in range(10):
        q0 = canonical(random_quats(rng, 1)[0])
        qs, w, _ = symmetric_cloud(rng, q0, 20, 1.0)
        got = np.asarray(markley(jnp.asarray(qs), jnp.asarray(w)))
        assert got[0] >= 0.0
        np.testing.assert_allclose(np.linalg.norm(got), 1.0, atol=1e-15)
        assert abs(abs(got @ q0) - 1.0) < 1e-12
        # Flipping the sign of any member changes nothing.
        flips = rng.choice([-1.0, 1.0], size=(qs.shape[0], 1))
        got_flipped = np.asarray(markley(jnp.asarray(qs * flips), jnp.asarray(w)))
        np.testing.assert_allclose(abs(got_flipped @ got), 1.0, atol=1e-12)


def test_markley_mean_near_pi_where_axis_angle_averaging_fails(x64):
    rng = np.random.default_rng(15)
    axis = random_axes(rng, 1)[0]
    q0 = np_quat_from_rotvec((PI - 0.02) * axis)
    qs, w, _ = symmetric_cloud(rng, q0, 30, 0.15)
    rotvecs = np.stack([np_rotvec_from_quat(q) for q in qs])
    assert np.any(rotvecs @ axis < 0), "the cloud must straddle angle pi"
    naive = np.sum(w[:, None] * rotvecs, axis=0) / np.sum(w)
    assert rotation_distance(cv_exp(naive), cv_exp(np_rotvec_from_quat(q0))) > 1.0
    got = np.asarray(markley(jnp.asarray(qs), jnp.asarray(w)))
    assert (
        rotation_distance(cv_exp(np_rotvec_from_quat(got)), cv_exp(np_rotvec_from_quat(q0))) < 1e-9
    )


def test_markley_mean_weighting(x64):
    rng = np.random.default_rng(16)
    q = random_quats(rng, 12)
    w = rng.uniform(0.0, 1.0, size=12)
    # Zero weights drop members; a single member is its own mean; scale does not matter.
    w_zero = w.copy()
    w_zero[6:] = 0.0
    np.testing.assert_allclose(
        abs(
            np.asarray(markley(jnp.asarray(q), jnp.asarray(w_zero)))
            @ np.asarray(markley(jnp.asarray(q[:6]), jnp.asarray(w[:6])))
        ),
        1.0,
        atol=1e-12,
    )
    one_hot = np.zeros(12)
    one_hot[3] = 5.0
    np.testing.assert_allclose(
        np.asarray(markley(jnp.asarray(q), jnp.asarray(one_hot))), canonical(q[3]), atol=1e-12
    )
    np.testing.assert_allclose(
        np.asarray(markley(jnp.asarray(q), jnp.asarray(7.0 * w))),
        np.asarray(markley(jnp.asarray(q), jnp.asarray(w))),
        atol=1e-12,
    )


def test_markley_mean_minimises_the_chordal_cost(x64):
    """For a generic weighted cloud the mean minimises sum_i w_i ||R_i - R||_F^2."""
    rng = np.random.default_rng(17)
    q0 = random_quats(rng, 1)[0]
    d = random_axes(rng, 15) * rng.uniform(0.0, 0.8, size=(15, 1))
    qs = np.stack([quat_mul_np(np_quat_from_rotvec(x), q0) for x in d])
    w = rng.uniform(0.1, 3.0, size=15)
    Rs = np.stack([cv_exp(np_rotvec_from_quat(q)) for q in qs])

    def cost(R):
        return np.sum(w * np.sum((Rs - R) ** 2, axis=(1, 2)))

    got = np.asarray(markley(jnp.asarray(qs), jnp.asarray(w)))
    R_mean = cv_exp(np_rotvec_from_quat(got))
    c0 = cost(R_mean)
    for delta in random_axes(rng, 30) * 1e-3:
        assert cost(cv_exp(delta) @ R_mean) > c0


# ---------------------------------------------------------------- group axioms (hypothesis)

rotvec_strategy = st.lists(
    st.floats(-3.5, 3.5, allow_nan=False, allow_infinity=False), min_size=3, max_size=3
).map(np.array)


@jax.jit
def _axiom_residuals(a, b, c):
    ra, rb, rc = so3.exp(a), so3.exp(b), so3.exp(c)
    eye = jnp.eye(3, dtype=a.dtype)
    ab_c = so3.exp(so3.compose(so3.compose(a, b), c))
    a_bc = so3.exp(so3.compose(a, so3.compose(b, c)))
    qa, qb = so3.quat_from_axis_angle(a), so3.quat_from_axis_angle(b)
    return {
        "orthonormal": ra.T @ ra - eye,
        "det": jnp.linalg.det(ra) - 1.0,
        "identity": so3.exp(so3.compose(a, jnp.zeros_like(a))) - ra,
        "inverse": so3.exp(so3.compose(a, -a)) - eye,
        "inverse_is_transpose": so3.exp(-a) - ra.T,
        "closure": so3.exp(so3.compose(a, b)) - ra @ rb,
        "associativity": ab_c - a_bc,
        "associativity_matrix": ab_c - ra @ rb @ rc,
        "homomorphism": so3.matrix_from_quat(so3.quat_multiply(qa, qb)) - ra @ rb,
        "exp_log": so3.exp(so3.log(ra)) - ra,
    }


@settings(max_examples=40, deadline=None)
@given(rotvec_strategy, rotvec_strategy, rotvec_strategy)
def test_group_axioms(a, b, c):
    with jax.enable_x64(True):
        res = _axiom_residuals(*(jnp.asarray(x, jnp.float64) for x in (a, b, c)))
        for name, r in res.items():
            assert np.max(np.abs(np.asarray(r))) < 1e-12, name


def test_markley_mean_equals_the_dominant_eigenvector_of_numpy_eigh(x64):
    """The power iteration against float64 ``numpy.linalg.eigh`` on diffuse clouds
    (random rotations, random weights) whose top two eigenvalues differ by >= 5%."""
    rng = np.random.default_rng(17)
    checked = 0
    for _ in range(200):
        q = random_quats(rng, 10)
        w = rng.uniform(0.0, 1.0, size=10)
        m = np.einsum("n,ni,nj->ij", w, q, q)
        vals, vecs = np.linalg.eigh(m)
        if vals[-2] > 0.95 * vals[-1]:
            continue
        checked += 1
        got = np.asarray(markley(jnp.asarray(q), jnp.asarray(w)))
        np.testing.assert_allclose(abs(got @ vecs[:, -1]), 1.0, atol=1e-10)
    assert checked > 100
