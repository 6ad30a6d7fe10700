"""Cramér–Rao bounds (jaxneedle.crlb) against an independent float64 NumPy reference."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rotvec_to_matrix

from jaxneedle import api, crlb
from jaxneedle.simulator import simulate

SIGMA = 1.0


@pytest.fixture(scope="module")
def paper_sim():
    return simulate("paper", motion="static", num_frames=12, sigma_px=SIGMA, seed=3)


def _numpy_fisher(pose, seq, t, angles, sigma):
    """Central-difference Jacobian of the whitened pixels, Schur complement (NumPy)."""
    r0 = rotvec_to_matrix(pose[3:])
    radius, arc = seq.needle_radius, seq.needle_arc
    c_num, m_num = seq.body_valid.shape[1:]
    mask_body = seq.body_valid[t] & np.isfinite(angles)
    phi0 = np.where(mask_body, angles, 0.0).ravel()

    def pixels(x):
        rot = rotvec_to_matrix(x[3:6]) @ r0
        centre = pose[:3] + x[:3]
        phi = (phi0 + x[6:]).reshape(c_num, m_num)
        out = []
        for c in range(c_num):
            k, e = seq.intrinsics[c], seq.extrinsics[c]

            def proj(p_needle, k=k, e=e):
                cam = e[:3, :3] @ (rot @ p_needle + centre) + e[:3, 3]
                uvw = k @ cam
                return uvw[:2] / uvw[2]

            tail = proj(np.array([radius, 0.0, 0.0]))
            tip = proj(np.array([radius * np.cos(arc), radius * np.sin(arc), 0.0]))
            out.append((tail * seq.tail_valid[t, c], tip * seq.tip_valid[t, c]))
            body = [
                proj(np.array([radius * np.cos(a), radius * np.sin(a), 0.0])) * mask_body[c, j]
                for j, a in enumerate(phi[c])
            ]
            out[-1] = out[-1] + tuple(body)
        return np.concatenate([np.concatenate(o) for o in out]) / sigma

    n = 6 + c_num * m_num
    jac = np.zeros((pixels(np.zeros(n)).size, n))
    for i in range(n):
        h = 1e-6
        e = np.zeros(n)
        e[i] = h
        jac[:, i] = (pixels(e) - pixels(-e)) / (2 * h)
    f = jac.T @ jac
    f_pp, f_pf, f_ff = f[:6, :6], f[:6, 6:], f[6:, 6:]
    keep = mask_body.ravel()
    f_pf, f_ff = f_pf[:, keep], f_ff[np.ix_(keep, keep)]
    return f_pp - f_pf @ np.linalg.solve(f_ff, f_pf.T)


def _frames64(seq):
    with jax.enable_x64(True):
        return api.frames_from_sequence(seq, dtype=jnp.float64), api.scene_from_sequence(
            seq, dtype=jnp.float64
        )


def test_fisher_matches_numpy_finite_differences(paper_sim):
    seq = paper_sim.sequence
    # Knock out a few detections so the masks matter.
    seq = seq._replace(tip_valid=seq.tip_valid.copy(), body_valid=seq.body_valid.copy())
    seq.tip_valid[2, 1] = False
    seq.body_valid[2, 0, 1] = False
    angles = np.where(seq.body_valid, paper_sim.body_angle_rad, np.nan)
    t = 2
    ref = _numpy_fisher(seq.gt_pose[t], seq, t, angles[t], SIGMA)
    info = crlb.fisher_sequence(seq.gt_pose, seq, None, SIGMA, angles)[t]
    scale = np.sqrt(np.outer(np.diag(ref), np.diag(ref)))
    np.testing.assert_allclose(info / scale, ref / scale, atol=1e-6)
    # Symmetric positive definite (stereo, tail and tip seen: fully observable).
    assert np.all(np.linalg.eigvalsh(info) > 0)


def test_static_bound_shrinks_like_one_over_sqrt_frames(paper_sim):
    seq = paper_sim.sequence
    infos = crlb.fisher_sequence(seq.gt_pose, seq, None, SIGMA, paper_sim.body_angle_rad)
    bounds = crlb.posterior_crb(
        seq.gt_pose,
        seq,
        None,
        SIGMA,
        motion_std=(0.0, 0.0),
        body_angle_rad=paper_sim.body_angle_rad,
    )
    t = seq.num_frames
    # Static needle, no motion noise: the information simply adds up.
    np.testing.assert_allclose(bounds[-1], np.linalg.inv(infos.sum(axis=0)), rtol=1e-8)
    pos, rot = crlb.sqrt_trace(bounds)
    # Body angles differ per frame, so the frames are not identical: ~1/sqrt(T) +- 15 %.
    assert 0.85 < pos[-1] / pos[0] * np.sqrt(t) < 1.15
    assert 0.85 < rot[-1] / rot[0] * np.sqrt(t) < 1.15
    assert np.all(np.diff(pos) < 0) and np.all(np.diff(rot) < 0)


def test_motion_noise_loosens_the_bound(paper_sim):
    seq, angles = paper_sim.sequence, paper_sim.body_angle_rad
    tight = crlb.posterior_crb(seq.gt_pose, seq, None, SIGMA, (0.0, 0.0), body_angle_rad=angles)
    loose = crlb.posterior_crb(seq.gt_pose, seq, None, SIGMA, (1e-4, 1e-3), body_angle_rad=angles)
    single = crlb.single_frame_bound(
        seq.gt_pose[-1], *_last_frame(seq), SIGMA, body_angle_rad=angles[-1]
    )
    # Loewner order: tight <= loose <= single frame.
    assert np.min(np.linalg.eigvalsh(loose[-1] - tight[-1])) > -1e-12 * np.abs(loose[-1]).max()
    assert np.min(np.linalg.eigvalsh(single - loose[-1])) > -1e-12 * np.abs(single).max()
    # Frame 0 without a prior is the single-frame bound of frame 0.
    single0 = crlb.single_frame_bound(
        seq.gt_pose[0], *_frame(seq, 0), SIGMA, body_angle_rad=angles[0]
    )
    np.testing.assert_allclose(loose[0], single0, rtol=1e-8)


def _frame(seq, t):
    frames, scene = _frames64(seq)
    return api.frame_at(frames, t), scene


def _last_frame(seq):
    return _frame(seq, seq.num_frames - 1)


def test_stereo_bound_below_mono(paper_sim):
    seq, angles = paper_sim.sequence, paper_sim.body_angle_rad
    mono = seq._replace(
        intrinsics=seq.intrinsics[:1],
        extrinsics=seq.extrinsics[:1],
        image_size=seq.image_size[:1],
        tail=seq.tail[:, :1],
        tail_valid=seq.tail_valid[:, :1],
        tip=seq.tip[:, :1],
        tip_valid=seq.tip_valid[:, :1],
        body=seq.body[:, :1],
        body_valid=seq.body_valid[:, :1],
    )
    b_stereo = crlb.posterior_crb(
        seq.gt_pose, seq, None, SIGMA, (2e-5, 2e-4), body_angle_rad=angles
    )
    b_mono = crlb.posterior_crb(
        seq.gt_pose, mono, None, SIGMA, (2e-5, 2e-4), body_angle_rad=angles[:, :1]
    )
    for t in (0, seq.num_frames - 1):
        diff = b_mono[t] - b_stereo[t]
        assert np.min(np.linalg.eigvalsh(diff)) > -1e-12 * np.abs(b_mono[t]).max()
    pos_s, rot_s = crlb.sqrt_trace(b_stereo)
    pos_m, rot_m = crlb.sqrt_trace(b_mono)
    assert np.all(pos_s < pos_m) and np.all(rot_s < rot_m)


def test_information_scales_with_inverse_pixel_variance(paper_sim):
    seq, angles = paper_sim.sequence, paper_sim.body_angle_rad
    f1 = crlb.fisher_sequence(seq.gt_pose[:2], _trim(seq, 2), None, 1.0, angles[:2])
    f2 = crlb.fisher_sequence(seq.gt_pose[:2], _trim(seq, 2), None, 2.0, angles[:2])
    np.testing.assert_allclose(f2, f1 / 4.0, rtol=1e-10, atol=1e-12 * np.abs(f1).max())


def _trim(seq, t):
    fields = ("tail", "tail_valid", "tip", "tip_valid", "body", "body_valid", "actions", "gt_pose")
    return seq._replace(**{f: getattr(seq, f)[:t] for f in fields})


def test_body_angles_recovered_from_noise_free_pixels():
    sim = simulate("paper", num_frames=1, sigma_px=0.0, seed=5)
    frame, scene = _frame(sim.sequence, 0)
    with jax.enable_x64(True):
        angles = crlb.body_angles_from_detections(
            jnp.asarray(sim.sequence.gt_pose[0]), frame, scene
        )
    step = sim.sequence.needle_arc / 511
    np.testing.assert_allclose(np.asarray(angles), sim.body_angle_rad[0], atol=step)
    # Inferred angles give (almost) the same bound as the true ones.
    b_true = crlb.single_frame_bound(
        sim.sequence.gt_pose[0], frame, scene, 1.0, body_angle_rad=sim.body_angle_rad[0]
    )
    b_inf = crlb.single_frame_bound(sim.sequence.gt_pose[0], frame, scene, 1.0)
    np.testing.assert_allclose(np.trace(b_inf), np.trace(b_true), rtol=0.02)


def test_roll_unobservable_without_tail_and_tip():
    sim = simulate("mono", num_frames=1, sigma_px=1.0, seed=1, num_body=5)
    seq = sim.sequence._replace(
        tail_valid=np.zeros_like(sim.sequence.tail_valid),
        tip_valid=np.zeros_like(sim.sequence.tip_valid),
    )
    frame, scene = _frame(seq, 0)
    with jax.enable_x64(True):
        info = np.asarray(
            crlb.fisher_information(
                jnp.asarray(seq.gt_pose[0]), frame, scene, 1.0, jnp.asarray(sim.body_angle_rad[0])
            )
        )
    # Rotation about the needle normal (left perturbation along R n) changes nothing.
    normal = rotvec_to_matrix(seq.gt_pose[0, 3:])[:, 2]
    direction = np.concatenate([np.zeros(3), normal])
    assert direction @ info @ direction < 1e-9 * np.trace(info[3:, 3:])
    assert np.all(np.isinf(crlb.single_frame_bound(seq.gt_pose[0], frame, scene, 1.0)))


def test_bad_inputs_raise():
    sim = simulate("paper", num_frames=2, seed=0)
    seq = sim.sequence
    with pytest.raises(ValueError, match="sigma_px"):
        crlb.posterior_crb(seq.gt_pose, seq, None, 0.0, (1e-5, 1e-4))
    with pytest.raises(ValueError, match="gt_poses"):
        crlb.posterior_crb(seq.gt_pose[:1], seq, None, 1.0, (1e-5, 1e-4))
    with pytest.raises(ValueError, match="motion_std"):
        crlb.posterior_crb(seq.gt_pose, seq, None, 1.0, (1e-5, 1e-4, 3.0))
    with pytest.raises(ValueError, match="motion_std/motion_cov"):
        crlb.posterior_crb(seq.gt_pose, seq, None, 1.0)
    with pytest.raises(ValueError, match="body_angle_rad"):
        crlb.posterior_crb(seq.gt_pose, seq, None, 1.0, (1e-5, 1e-4), body_angle_rad=np.zeros(3))


def test_fisher_sequence_longer_than_one_chunk_matches_per_frame():
    """300 frames: the Fisher informations are computed 256 frames at a time (a full
    chunk and a remainder); each equals the frame computed on its own."""
    sim = simulate("paper", motion="moving", num_frames=300, sigma_px=0.0, seed=2)
    seq = sim.sequence
    infos = crlb.fisher_sequence(seq.gt_pose, seq, None, SIGMA, sim.body_angle_rad)
    assert infos.shape == (300, 6, 6) and np.all(np.isfinite(infos))
    for t in (0, 255, 256, 299):
        one = crlb.fisher_sequence(
            seq.gt_pose[t : t + 1], _trim_to(seq, t), None, SIGMA, sim.body_angle_rad[t : t + 1]
        )[0]
        np.testing.assert_allclose(infos[t], one, rtol=1e-9, atol=1e-9 * np.abs(one).max())


def _trim_to(seq, t):
    """Frame t of a sequence as a one-frame sequence."""
    fields = ("tail", "tail_valid", "tip", "tip_valid", "body", "body_valid", "actions", "gt_pose")
    return seq._replace(**{f: getattr(seq, f)[t : t + 1] for f in fields})
