"""Pose-error metrics (host side, NumPy float64).

Poses are ``(T, 6)`` arrays ``[b (m), q (axis-angle, rad)]`` as everywhere in
jaxneedle.  These functions are the reference used by the CLI, the experiments and
the tests; they do not depend on JAX.
"""

from __future__ import annotations

from typing import Any

import numpy as np

_SMALL_ANGLE_RAD = 1e-4  # below this, Taylor series for sin(t)/t and (1 - cos t)/t^2


def _hat(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices ``[v]_x`` of ``(..., 3)`` vectors, shape ``(..., 3, 3)``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    return np.stack(
        [
            np.stack([zero, -z, y], axis=-1),
            np.stack([z, zero, -x], axis=-1),
            np.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def axis_angle_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices from axis-angle vectors (Rodrigues' formula).

    ``R = I + a [q]_x + b [q]_x^2`` with ``a = sin(t)/t`` and ``b = (1 - cos t)/t^2``,
    ``t = |q|``; below ``t = 1e-4`` both coefficients use their Taylor series, so the
    result is accurate to float64 round-off at and near zero.

    Args:
      rotvec: ``(..., 3)`` axis-angle vectors in radians.

    Returns:
      ``(..., 3, 3)`` float64 rotation matrices.

    Raises:
      ValueError: if the last axis is not of size 3.

    Example:
      >>> axis_angle_to_matrix(np.array([0.0, 0.0, np.pi / 2])).round(12)
      array([[ 0., -1.,  0.],
             [ 1.,  0.,  0.],
             [ 0.,  0.,  1.]])
    """
    q = np.asarray(rotvec, dtype=np.float64)
    if q.ndim < 1 or q.shape[-1] != 3:
        raise ValueError(f"rotvec: expected shape (..., 3), got {q.shape}")
    theta2 = np.sum(q * q, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < _SMALL_ANGLE_RAD
    safe_theta = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, np.sin(safe_theta) / safe_theta)
    b = np.where(
        small,
        0.5 - theta2 / 24.0 + theta2**2 / 720.0,
        (1.0 - np.cos(safe_theta)) / (safe_theta * safe_theta),
    )
    K = _hat(q)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def rotation_angle_rad(R: np.ndarray) -> np.ndarray:
    """The rotation angle in ``[0, pi]`` of ``(..., 3, 3)`` rotation matrices.

    Uses ``atan2(|vee(R - R^T)| / 2, (trace R - 1) / 2)``, accurate at every angle
    (``arccos`` of the trace loses half the digits near 0 and near pi).
    """
    R = np.asarray(R, dtype=np.float64)
    vee = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    sin_t = 0.5 * np.linalg.norm(vee, axis=-1)
    cos_t = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(sin_t, cos_t)


def _check_poses(est: Any, gt: Any) -> tuple[np.ndarray, np.ndarray]:
    est_arr = np.asarray(est, dtype=np.float64)
    gt_arr = np.asarray(gt, dtype=np.float64)
    if est_arr.ndim != 2 or est_arr.shape[1] != 6:
        raise ValueError(f"est: expected shape (T, 6), got {est_arr.shape}")
    if gt_arr.ndim != 2 or gt_arr.shape[1] != 6:
        raise ValueError(f"gt: expected shape (T, 6), got {gt_arr.shape}")
    if est_arr.shape[0] != gt_arr.shape[0]:
        raise ValueError(
            f"est: expected the same number of frames as gt ({gt_arr.shape[0]}), "
            f"got {est_arr.shape[0]}"
        )
    return est_arr, gt_arr


def position_error_m(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Euclidean distance between estimated and true needle centres.

    Args:
      est: ``(T, 6)`` estimated poses.
      gt: ``(T, 6)`` ground-truth poses.

    Returns:
      ``(T,)`` errors in metres.
    """
    est_arr, gt_arr = _check_poses(est, gt)
    return np.linalg.norm(est_arr[:, :3] - gt_arr[:, :3], axis=-1)


def rotation_error_rad(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Geodesic angle between estimated and true orientations.

    The angle of ``R_est^T R_gt`` (equal to that of ``R_gt R_est^T``), in ``[0, pi]``.

    Args:
      est: ``(T, 6)`` estimated poses.
      gt: ``(T, 6)`` ground-truth poses.

    Returns:
      ``(T,)`` errors in radians.
    """
    est_arr, gt_arr = _check_poses(est, gt)
    R_est = axis_angle_to_matrix(est_arr[:, 3:])
    R_gt = axis_angle_to_matrix(gt_arr[:, 3:])
    return rotation_angle_rad(np.swapaxes(R_est, -1, -2) @ R_gt)


def pose_errors(est: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame position (mm) and rotation (deg) errors.

    Args:
      est: ``(T, 6)`` estimated poses ``[b (m), q (rad)]``.
      gt: ``(T, 6)`` ground-truth poses.

    Returns:
      ``{"position_mm": (T,), "rotation_deg": (T,)}`` float64 arrays.

    Example:
      >>> gt = np.zeros((2, 6))
      >>> est = gt + [[0.001, 0, 0, 0, 0, 0]]
      >>> pose_errors(est, gt)["position_mm"]
      array([1., 1.])
    """
    return {
        "position_mm": 1e3 * position_error_m(est, gt),
        "rotation_deg": np.degrees(rotation_error_rad(est, gt)),
    }


def summary(errors: dict[str, np.ndarray], skip: int = 0) -> dict[str, dict[str, float]]:
    """Mean, median, RMSE, max and final value of each per-frame error series.

    Args:
      errors: name -> ``(T,)`` array, e.g. the output of `pose_errors`.
      skip: number of leading frames to leave out (burn-in), ``0 <= skip < T``.

    Returns:
      name -> ``{"mean", "median", "rmse", "max", "final", "frames"}`` (Python
      floats; ``frames`` is the number of frames summarised).  NaN errors propagate.

    Raises:
      ValueError: on a negative ``skip``, ``skip >= T``, or a non-1-D series.
    """
    if isinstance(skip, bool) or not isinstance(skip, int | np.integer) or skip < 0:
        raise ValueError(f"skip: expected a non-negative integer, got {skip!r}")
    out: dict[str, dict[str, float]] = {}
    for name, values in errors.items():
        arr = np.asarray(values, dtype=np.float64)
        if arr.ndim != 1:
            raise ValueError(f"{name}: expected a (T,) series, got shape {arr.shape}")
        if skip >= arr.shape[0]:
            raise ValueError(f"skip: expected fewer than the {arr.shape[0]} frames, got {skip}")
        kept = arr[skip:]
        out[name] = {
            "mean": float(np.mean(kept)),
            "median": float(np.median(kept)),
            "rmse": float(np.sqrt(np.mean(kept * kept))),
            "max": float(np.max(kept)),
            "final": float(kept[-1]),
            "frames": int(kept.shape[0]),
        }
    return out
