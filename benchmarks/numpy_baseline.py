"""A straightforward vectorised NumPy implementation of the ``2pt+em`` particle filter.

What a user would otherwise write: the paper's Algorithm 1 with NumPy arrays over the
N particles -- motion (eq. 1), the tail / tip point likelihood plus the Sampson form of
the points-to-ellipse term, normalisation in log space, stratified resampling with
``np.searchsorted`` when the ESS falls below N / 2, and the weighted mean (position
mean, Markley quaternion average).  It is the speed baseline of ``jaxneedle bench``
and an independent reference for the likelihood (``tests/test_bench.py``): the image
conic comes from the inverse of the plane-to-image homography ``[r1 r2 t]`` in float64,
not from the library's adjugate form.

It does less per frame than ``jaxneedle.filter.step`` (no mode split, covariance,
regularisation jitter or diagnostics), so the speed ratio is conservative.

Usage::

    python benchmarks/numpy_baseline.py [--particles 5000] [--frames 30] [--dtype float32]

prints a table (NumPy vs ``jaxneedle.track`` on the same sequence) and writes JSON to
``benchmarks/results/numpy_baseline.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

LOG_2PI = float(np.log(2.0 * np.pi))
MIN_DEPTH_M = 1e-6


class NumpyScene(NamedTuple):
    intrinsics: np.ndarray  # (C, 3, 3)
    extrinsics: np.ndarray  # (C, 4, 4)
    radius_m: float
    arc_rad: float


def scene_of(sequence) -> NumpyScene:
    """The cameras and needle of a ``jaxneedle.Sequence``."""
    return NumpyScene(
        np.asarray(sequence.intrinsics, np.float64),
        np.asarray(sequence.extrinsics, np.float64),
        float(sequence.needle_radius),
        float(sequence.needle_arc),
    )


# ----------------------------------------------------------------------------- rotations


def quat_from_rotvec(omega: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 4) unit quaternions (w, x, y, z)."""
    theta = np.linalg.norm(omega, axis=-1, keepdims=True)
    half = 0.5 * theta
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(theta > 1e-12, np.sin(half) / np.where(theta > 1e-12, theta, 1.0), 0.5)
    return np.concatenate([np.cos(half), k * omega], axis=-1)


def rotvec_from_quat(q: np.ndarray) -> np.ndarray:
    q = np.where(q[..., :1] < 0, -q, q)
    n = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(n, q[..., :1])
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(n > 1e-12, angle / np.where(n > 1e-12, n, 1.0), 2.0)
    return k * q[..., 1:]


def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """(..., 4) -> (..., 3, 3)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


# ----------------------------------------------------------------------------- likelihood


def log_likelihood(
    positions: np.ndarray,
    quats: np.ndarray,
    frame: dict,
    scene: NumpyScene,
    sigma_px: float | np.ndarray = 1.0,
) -> np.ndarray:
    """(N,) ``2pt+em`` log-likelihoods of particles (positions (N, 3), quats (N, 4)).

    ``frame``: ``tail`` (C, 2), ``tail_valid`` (C,), ``tip``, ``tip_valid``, ``body``
    (C, M, 2), ``body_valid`` (C, M).  Tail / tip: ``log N(obs; proj, sigma^2 I)``; body:
    ``log N(d; 0, sigma^2)`` with ``d`` the Sampson distance (px) to the image conic; a
    needle behind a camera that saw something gets -inf.
    """
    dtype = positions.dtype
    c = scene.intrinsics.shape[0]
    sigma = np.broadcast_to(np.asarray(sigma_px, dtype), (c,))
    r = scene.radius_m
    rot = matrix_from_quat(quats)  # (N, 3, 3)
    e_rot = scene.extrinsics[:, :3, :3].astype(dtype)  # (C, 3, 3)
    e_t = scene.extrinsics[:, :3, 3].astype(dtype)
    k = scene.intrinsics.astype(dtype)
    rot_c = np.einsum("cij,njk->ncik", e_rot, rot)  # (N, C, 3, 3)
    ctr_c = np.einsum("cij,nj->nci", e_rot, positions) + e_t  # (N, C, 3)
    tail_n = np.array([r, 0.0, 0.0], dtype)
    tip_n = np.array([r * np.cos(scene.arc_rad), r * np.sin(scene.arc_rad), 0.0], dtype)
    pts = np.stack([ctr_c, rot_c @ tail_n + ctr_c, rot_c @ tip_n + ctr_c], axis=2)  # (N,C,3,3)
    z = pts[..., 2]
    in_front = np.all(z > MIN_DEPTH_M, axis=2)  # (N, C)
    zs = np.where(z > MIN_DEPTH_M, z, 1.0)
    uvw = np.einsum("cij,ncpj->ncpi", k, pts / zs[..., None])
    px = uvw[..., :2]  # (N, C, 3, 2): centre, tail, tip

    ll = np.zeros(positions.shape[0], dtype)
    point_norm = -LOG_2PI - 2.0 * np.log(sigma)  # (C,)
    for key, slot in (("tail", 1), ("tip", 2)):
        res2 = np.sum((np.asarray(frame[key], dtype) - px[:, :, slot]) ** 2, axis=-1)  # (N, C)
        term = -0.5 * res2 / sigma**2 + point_norm
        ll += np.sum(np.where(frame[f"{key}_valid"], term, 0.0), axis=1)

    # Image conic of the circle: plane (x, y, 1) -> normalised image m = [r1 r2 t] (x, y, 1),
    # circle x^2 + y^2 = r^2, so C_n = M^-T diag(1, 1, -r^2) M^-1 and C_px = K^-T C_n K^-1.
    m_hom = np.concatenate([rot_c[..., :2], ctr_c[..., None]], axis=-1)  # (N, C, 3, 3)
    m_inv = np.linalg.inv(m_hom)
    q_plane = np.diag(np.array([1.0, 1.0, -r * r], dtype))
    conic_n = np.swapaxes(m_inv, -1, -2) @ q_plane @ m_inv
    k_inv = np.linalg.inv(k)  # (C, 3, 3)
    conic_px = np.swapaxes(k_inv, -1, -2) @ conic_n @ k_inv  # (N, C, 3, 3)
    body = np.asarray(frame["body"], dtype)  # (C, M, 2)
    u = np.concatenate([body, np.ones(body.shape[:-1] + (1,), dtype)], axis=-1)  # (C, M, 3)
    cu = np.einsum("ncij,cmj->ncmi", conic_px, u)  # (N, C, M, 3)
    f = np.einsum("cmi,ncmi->ncm", u, cu)
    grad = 2.0 * cu[..., :2]
    d = f / np.sqrt(np.maximum(np.sum(grad * grad, axis=-1), np.finfo(dtype).tiny))
    term = -0.5 * d**2 / sigma[:, None] ** 2 - 0.5 * LOG_2PI - np.log(sigma)[:, None]
    ll += np.sum(np.where(frame["body_valid"], term, 0.0), axis=(1, 2))

    saw = (
        np.asarray(frame["tail_valid"])
        | np.asarray(frame["tip_valid"])
        | np.any(frame["body_valid"], axis=1)
    )
    impossible = np.any(saw & ~in_front, axis=1)
    return np.where(impossible | np.isnan(ll), -np.inf, ll)


# ----------------------------------------------------------------------------- filter


def frame_dict(sequence, t: int) -> dict:
    return {
        "tail": sequence.tail[t],
        "tail_valid": sequence.tail_valid[t],
        "tip": sequence.tip[t],
        "tip_valid": sequence.tip_valid[t],
        "body": sequence.body[t],
        "body_valid": sequence.body_valid[t],
    }


def logsumexp(x: np.ndarray) -> float:
    m = np.max(x)
    if not np.isfinite(m):
        return float(m)
    return float(m + np.log(np.sum(np.exp(x - m))))


def stratified_indices(rng: np.random.Generator, weights: np.ndarray) -> np.ndarray:
    n = weights.shape[0]
    cdf = np.cumsum(weights)
    cdf /= cdf[-1]
    u = (np.arange(n) + rng.random(n)) / n
    return np.minimum(np.searchsorted(cdf, u, side="right"), n - 1)


def markley_mean(quats: np.ndarray, weights: np.ndarray) -> np.ndarray:
    m = (quats * weights[:, None]).T @ quats
    q = np.linalg.eigh(m)[1][:, -1]
    return q if q[0] >= 0 else -q


def track(
    sequence,
    num_particles: int = 5000,
    seed: int = 0,
    pixel_sigma: float = 1.0,
    motion_std: tuple[float, float] = (1e-4, 1e-3),
    init_std: tuple[float, float] = (2e-3, 0.05),
    dtype=np.float64,
) -> tuple[np.ndarray, float]:
    """Run the filter over a sequence with ``init_pose``.

    Returns:
      (poses (T, 6) [b (m), axis-angle (rad)], seconds per frame (the loop only)).
    """
    if sequence.init_pose is None:
        raise ValueError("init_pose: the NumPy baseline needs a sequence with init_pose")
    rng = np.random.default_rng(seed)
    scene = scene_of(sequence)
    n = num_particles
    pose0 = np.asarray(sequence.init_pose, np.float64)
    pos = (pose0[:3] + init_std[0] * rng.standard_normal((n, 3))).astype(dtype)
    q0 = quat_from_rotvec(pose0[3:])
    quats = quat_multiply(quat_from_rotvec(init_std[1] * rng.standard_normal((n, 3))), q0)
    quats = quats.astype(dtype)
    log_w = np.full(n, -np.log(n), dtype)
    std = np.array([motion_std[0]] * 3 + [motion_std[1]] * 3, dtype)
    t_max = sequence.num_frames
    actions = sequence.actions if sequence.actions is not None else np.zeros((t_max, 6))
    poses = np.zeros((sequence.num_frames, 6))
    start = time.perf_counter()
    for t in range(sequence.num_frames):
        # sampleMotion (eq. 1): b += a_b + w_b, R = exp(a_q + w_q) R.
        w = actions[t].astype(dtype) + std * rng.standard_normal((n, 6)).astype(dtype)
        pos = pos + w[:, :3]
        quats = quat_multiply(quat_from_rotvec(w[:, 3:]), quats)
        quats /= np.linalg.norm(quats, axis=1, keepdims=True)
        # probObsModel, normalizeWeights.
        ll = log_likelihood(pos, quats, frame_dict(sequence, t), scene, pixel_sigma)
        lw = log_w + ll
        total = logsumexp(lw)
        if np.isfinite(total):
            log_w = lw - total
        weights = np.exp(log_w)
        # The estimate: weighted mean position, Markley quaternion average.
        poses[t, :3] = weights @ pos
        poses[t, 3:] = rotvec_from_quat(markley_mean(quats, weights))
        # Resample when the ESS drops below N / 2.
        if 1.0 / np.sum(weights**2) < 0.5 * n:
            idx = stratified_indices(rng, weights)
            pos, quats = pos[idx], quats[idx]
            log_w = np.full(n, -np.log(n), dtype)
    seconds = (time.perf_counter() - start) / sequence.num_frames
    return poses, seconds


# ----------------------------------------------------------------------------- script


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=5000)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = parser.parse_args(argv)
    from jaxneedle import bench

    result = bench.bench_numpy_baseline(
        args.particles, args.frames, repeats=args.repeats, dtypes=(args.dtype,)
    )
    bench.print_section("numpy_baseline", result, " ".join(["python"] + sys.argv))
    bench.write_json(Path(args.out) / "numpy_baseline.json", result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
