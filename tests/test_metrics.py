"""Tests for jaxneedle.metrics against OpenCV and closed-form references."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxneedle import metrics


def cv_rodrigues(q: np.ndarray) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(q, dtype=np.float64).reshape(3, 1))
    return R


def random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("angle_rad", [0.0, 1e-12, 1e-8, 1e-5, 9.9e-5, 1e-4, 1e-3, 0.5, 3.0, np.pi])
def test_axis_angle_matches_opencv_at_all_scales(angle_rad):
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = angle_rad * random_unit(rng)
        np.testing.assert_allclose(metrics.axis_angle_to_matrix(q), cv_rodrigues(q), atol=2e-15)


@settings(max_examples=40, deadline=None)
@given(
    q=st.lists(st.floats(-6.0, 6.0, allow_nan=False), min_size=3, max_size=3).map(np.array),
)
def test_axis_angle_matches_opencv_property(q):
    R = metrics.axis_angle_to_matrix(q)
    np.testing.assert_allclose(R, cv_rodrigues(q), atol=1e-14)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)


def test_axis_angle_small_angle_is_first_order_exact():
    q = np.array([1e-7, -2e-7, 3e-7])
    R = metrics.axis_angle_to_matrix(q)
    K = np.array([[0, -q[2], q[1]], [q[2], 0, -q[0]], [-q[1], q[0], 0]])
    np.testing.assert_allclose(R, np.eye(3) + K + 0.5 * K @ K, atol=1e-20, rtol=0)


def test_axis_angle_batches_and_shape_errors():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(2, 4, 3))
    R = metrics.axis_angle_to_matrix(q)
    assert R.shape == (2, 4, 3, 3)
    np.testing.assert_allclose(R[1, 2], cv_rodrigues(q[1, 2]), atol=1e-14)
    with pytest.raises(ValueError, match=r"^rotvec: "):
        metrics.axis_angle_to_matrix(np.zeros(4))


def perturbed(gt: np.ndarray, pos_err_m: np.ndarray, rot_err_rad: np.ndarray, seed: int = 0):
    """Poses at known distances from ``gt``: random directions, left rotation errors."""
    rng = np.random.default_rng(seed)
    est = gt.copy()
    for t in range(gt.shape[0]):
        est[t, :3] += pos_err_m[t] * random_unit(rng)
        R = cv_rodrigues(rot_err_rad[t] * random_unit(rng)) @ cv_rodrigues(gt[t, 3:])
        est[t, 3:] = cv2.Rodrigues(R)[0].reshape(3)
    return est


def test_errors_of_known_perturbations():
    rng = np.random.default_rng(2)
    T = 6
    gt = np.concatenate([rng.normal(0, 0.05, (T, 3)), rng.normal(0, 1.0, (T, 3))], axis=1)
    pos = np.array([0.0, 1e-4, 1e-3, 2e-3, 5e-3, 0.02])
    rot = np.array([0.0, 1e-6, 0.01, 0.3, 2.0, 3.1])
    est = perturbed(gt, pos, rot)
    np.testing.assert_allclose(metrics.position_error_m(est, gt), pos, atol=1e-15)
    np.testing.assert_allclose(metrics.rotation_error_rad(est, gt), rot, atol=1e-9)
    errors = metrics.pose_errors(est, gt)
    np.testing.assert_allclose(errors["position_mm"], 1e3 * pos, atol=1e-12)
    np.testing.assert_allclose(errors["rotation_deg"], np.degrees(rot), atol=1e-7)
    # symmetric in its arguments
    np.testing.assert_allclose(metrics.rotation_error_rad(gt, est), rot, atol=1e-9)


def test_rotation_error_near_pi_and_axis_angle_sign_ambiguity():
    axis = np.array([0.0, 0.6, 0.8])
    # pi about axis and pi about -axis are the same rotation: zero error
    a = np.concatenate([np.zeros(3), np.pi * axis])[None]
    b = np.concatenate([np.zeros(3), -np.pi * axis])[None]
    assert metrics.rotation_error_rad(a, b)[0] == pytest.approx(0.0, abs=1e-7)
    c = np.concatenate([np.zeros(3), (np.pi - 1e-3) * axis])[None]
    assert metrics.rotation_error_rad(c, np.zeros((1, 6)))[0] == pytest.approx(np.pi - 1e-3)


def test_pose_shape_errors():
    with pytest.raises(ValueError, match=r"^est: expected shape \(T, 6\)"):
        metrics.position_error_m(np.zeros((3, 5)), np.zeros((3, 6)))
    with pytest.raises(ValueError, match=r"^gt: "):
        metrics.rotation_error_rad(np.zeros((3, 6)), np.zeros(6))
    with pytest.raises(ValueError, match=r"^est: expected the same number of frames"):
        metrics.pose_errors(np.zeros((3, 6)), np.zeros((4, 6)))


def test_summary_against_numpy():
    rng = np.random.default_rng(3)
    errors = {"position_mm": rng.uniform(0, 5, 11), "rotation_deg": rng.uniform(0, 9, 11)}
    out = metrics.summary(errors, skip=3)
    for name, values in errors.items():
        kept = values[3:]
        assert out[name]["mean"] == pytest.approx(kept.mean(), rel=1e-15)
        middle = np.sort(kept)[3:5]  # 8 values: the median is the mean of the middle two
        assert out[name]["median"] == pytest.approx(0.5 * (middle[0] + middle[1]), rel=1e-15)
        assert out[name]["rmse"] == pytest.approx(np.sqrt(np.sum(kept**2) / 8), rel=1e-14)
        assert out[name]["max"] == kept.max()
        assert out[name]["final"] == values[-1]
        assert out[name]["frames"] == 8
    simple = metrics.summary({"e": np.array([1.0, 2.0, 3.0, 4.0])})["e"]
    assert simple["mean"] == 2.5 and simple["median"] == 2.5
    assert simple["rmse"] == pytest.approx(np.sqrt(7.5)) and simple["final"] == 4.0


@pytest.mark.parametrize("skip", [-1, 4, 10, 1.5, True])
def test_summary_rejects_bad_skip(skip):
    with pytest.raises(ValueError, match=r"^skip: "):
        metrics.summary({"e": np.ones(4)}, skip=skip)
