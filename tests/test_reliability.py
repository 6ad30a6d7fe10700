"""Reliability: faults inside sequences, weight collapse, track loss and recovery,
long runs, determinism, atomic results and pickle-free loading.

Every filter run here shares a few compiled configurations (N = 200, T = 60, the
paper's stereo rig, ``robust`` and ``2pt+em``) to keep the module fast.
"""

from __future__ import annotations

import ast
import dataclasses
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import batch_inputs, rotvec_to_matrix

from jaxneedle import api, contract
from jaxneedle import filter as pf
from jaxneedle.geometry import so3
from jaxneedle.metrics import pose_errors
from jaxneedle.simulator import Faults, simulate
from jaxneedle.types import Frame

ROOT = Path(__file__).resolve().parents[1]
N = 200
T = 60
JUMP = 20
CHUNK = 64
BIG_JUMP = (4e-3, 0.0, 0.0, 0.0, 0.0, 0.5)

FAULTS = {
    "missing": Faults(missing_frames=((15, 22), (40, 43))),
    "outliers": Faults(outlier_rate=0.3),
    "swap": Faults(swap_tail_tip=(20, 30)),
    # A regrasp: 4 mm and 0.5 rad in the gripper frame (the default jump, 1.5 mm and
    # 0.25 rad, is absorbed by the filter without losing the track).
    "jump": Faults(jump_frame=JUMP, jump_pose=BIG_JUMP),
    "bias": Faults(action_bias=(2e-5, -1e-5, 0.0, 0.0, 2e-4, 0.0)),
}


def _sim(faults=None, seed=1, motion="moving", num_frames=T):
    return simulate(
        "paper",
        motion=motion,
        num_frames=num_frames,
        sigma_px=1.0,
        seed=seed,
        faults=faults,
        include_init_pose=True,
    )


def _track(seq, model="robust", reinit_after=None, seed=0):
    return api.track(
        seq, model=model, num_particles=N, seed=seed, chunk_size=CHUNK, reinit_after=reinit_after
    )


def _recovery_frames(err_mm: np.ndarray, start: int, threshold_mm: float = 2.0) -> int:
    """Frames after ``start`` until the error is under ``threshold_mm`` for good
    (len - start when it never is)."""
    bad = np.flatnonzero(err_mm[start:] >= threshold_mm)
    return 0 if bad.size == 0 else int(bad[-1] + 1)


def _assert_finite_result(r) -> None:
    assert np.all(np.isfinite(r.pose)), "NaN/inf pose"
    assert np.all(np.isfinite(r.pose_cov)), "NaN/inf pose_cov"
    assert np.all(np.isfinite(r.ess)) and np.all(np.isfinite(r.log_evidence))
    assert np.all((r.mode_weight >= 0) & (r.mode_weight <= 1 + 1e-6))
    assert np.all((r.ess >= 1 - 1e-3) & (r.ess <= N * (1 + 1e-5)))
    sym = np.abs(r.pose_cov - np.swapaxes(r.pose_cov, 1, 2)).max()
    assert sym <= 1e-6 * max(1.0, np.abs(r.pose_cov).max())
    # Positive semi-definite (float32 round-off allowed).
    eig = np.linalg.eigvalsh(0.5 * (r.pose_cov + np.swapaxes(r.pose_cov, 1, 2)))
    assert np.all(eig >= -1e-6 * np.maximum(eig.max(axis=1, keepdims=True), 1e-30))


# --------------------------------------------------------------------------- faults


@pytest.fixture(scope="module")
def fault_runs():
    out = {}
    for name, faults in FAULTS.items():
        sim = _sim(faults)
        out[name] = (sim, _track(sim.sequence))
    return out


@pytest.mark.parametrize("name", sorted(FAULTS))
def test_faults_never_produce_nan(fault_runs, name):
    _, r = fault_runs[name]
    _assert_finite_result(r)


def test_missing_frames_are_prediction_only_and_widen_the_covariance(fault_runs):
    sim, r = fault_runs["missing"]
    missing = np.zeros(T, bool)
    missing[15:22] = missing[40:43] = True
    no_det = (r.status & pf.STATUS_NO_DETECTIONS) > 0
    np.testing.assert_array_equal(no_det, missing)
    assert not np.any(r.status[missing] & pf.STATUS_INCONSISTENT)
    # Prediction only: the position variance grows through the burst by the motion noise,
    # 3 axes x (1e-4 m)^2 per frame (a statistical check on N = 200 particles).
    var = np.trace(r.pose_cov[:, :3, :3], axis1=1, axis2=2)
    growth = (var[21] - var[14]) / 7.0
    expected = 3.0 * api.DEFAULT_MOTION_STD[0] ** 2
    assert 0.5 * expected < growth < 2.0 * expected, (growth, expected)
    np.testing.assert_allclose(r.ess[15:22], r.ess[15], rtol=1e-4)  # weights untouched
    # ... and the estimate is back within 2 mm a few frames after the burst.
    err = pose_errors(r.pose, sim.sequence.gt_pose)["position_mm"]
    assert _recovery_frames(err, 22) <= 5


def test_outliers_are_absorbed_by_the_robust_model(fault_runs):
    sim, r = fault_runs["outliers"]
    err = pose_errors(r.pose, sim.sequence.gt_pose)
    assert np.median(err["position_mm"][10:]) < 2.0
    assert np.median(err["rotation_deg"][10:]) < 5.0


def test_swap_and_bias_stay_on_track(fault_runs):
    for name in ("swap", "bias"):
        sim, r = fault_runs[name]
        err = pose_errors(r.pose, sim.sequence.gt_pose)["position_mm"]
        assert np.median(err[-20:]) < 2.0, name


# --------------------------------------------------------------------------- consistency


@pytest.fixture(scope="module")
def clean_runs():
    runs = []
    for seed, motion in ((1, "moving"), (2, "static"), (3, "moving")):
        sim = _sim(None, seed=seed, motion=motion)
        runs.append((sim, _track(sim.sequence)))
    return runs


_ref_batched = jax.jit(
    jax.vmap(pf.reference_log_likelihood, in_axes=(0, None, None, None)), static_argnums=3
)


def _deficits(seq, r, model="robust"):
    opts = api.make_options(seq.num_cameras, model, N)
    frames = api.frames_from_sequence(seq)
    ref = np.asarray(
        _ref_batched(frames, api.scene_from_sequence(seq), opts.params.obs, opts.config.model)
    )
    nobs = seq.tail_valid.sum(1) + seq.tip_valid.sum(1) + seq.body_valid.sum((1, 2))
    return np.asarray(pf.evidence_deficit(r.log_evidence, ref, nobs))


def test_consistency_flag_is_quiet_on_clean_runs(clean_runs):
    flagged = sum(int(np.count_nonzero(r.status & pf.STATUS_INCONSISTENT)) for _, r in clean_runs)
    assert flagged == 0
    reinit = sum(int(np.count_nonzero(r.status & pf.STATUS_REINITIALISED)) for _, r in clean_runs)
    assert reinit == 0
    deficits = np.concatenate([_deficits(sim.sequence, r) for sim, r in clean_runs])
    # Calibration margin: clean frames sit far below the threshold.
    assert np.quantile(deficits, 0.99) < 0.5 * pf.FilterConfig.inconsistency_nats


def _shift_run(deficits, num_obs=None):
    """Feed ``shift_test`` a deficit series; (stats after each frame, alarms)."""
    stats = jnp.zeros((4,), jnp.float32)
    out, alarms = [], []
    for t, d in enumerate(deficits):
        n = 10 if num_obs is None else num_obs[t]
        stats, alarm = pf.shift_test(stats, jnp.float32(d), jnp.int32(n))
        out.append(np.asarray(stats, np.float64))
        alarms.append(bool(alarm))
    return np.asarray(out), np.asarray(alarms)


def test_shift_test_warms_up_then_alarms_on_a_lasting_shift_only():
    """The CUSUM by hand: ten frames at 1.0 set the level 1 and the scale 0 (the floor
    ``SHIFT_MIN_SCALE`` then applies); a shift to 1 + 3 floors adds 3 - 1.5 = 1.5 per
    frame (alarm once above 8: the sixth frame), up to the cap 12; back at the level it
    falls by 1.5 per frame, and flags nothing.  The level does not follow while the
    CUSUM is above 0.  A frame without detections changes nothing; a collapse (inf)
    drives it to the cap without making the level infinite."""
    assert pf.SHIFT_WARMUP_FRAMES == 10 and pf.SHIFT_MIN_SCALE == np.float32(0.2)
    high = 1.0 + 3.0 * 0.2
    series = [1.0] * 10 + [high] * 9 + [1.0] * 3
    stats, alarms = _shift_run(series)
    np.testing.assert_allclose(stats[9], [10.0, 1.0, 0.0, 0.0], atol=1e-6)
    cusum = stats[:, 3]
    np.testing.assert_allclose(
        cusum[10:19], [1.5, 3.0, 4.5, 6.0, 7.5, 9.0, 10.5, 12.0, 12.0], atol=1e-4
    )
    np.testing.assert_allclose(cusum[19:22], [10.5, 9.0, 7.5], atol=1e-4)
    # Alarms on the shifted frames past 8 only; the decaying CUSUM flags no frame back
    # at the level.
    np.testing.assert_array_equal(np.flatnonzero(alarms), np.arange(15, 19))
    np.testing.assert_allclose(stats[10:, 1], 1.0, atol=1e-6)  # the level stayed
    # Small excursions (under the allowance) never alarm, and the level follows them.
    stats, alarms = _shift_run([1.0] * 10 + [1.2, 0.9, 1.25, 0.8] * 10)
    assert not alarms.any() and np.all(stats[:, 3] < pf.SHIFT_ALARM)
    # No detections: the statistics are kept as they were, no alarm.
    stats, alarms = _shift_run([1.0] * 12 + [50.0], num_obs=[10] * 12 + [0])
    np.testing.assert_array_equal(stats[-1], stats[-2])
    assert not alarms.any()
    # A collapse after the warm-up: the cap at once, the level finite and unchanged.
    stats, alarms = _shift_run([1.0] * 10 + [np.inf])
    assert alarms[-1] and stats[-1, 3] == pf.SHIFT_CAP and stats[-1, 1] == 1.0
    # A collapse during the warm-up: a bounded step of the level, no alarm.
    stats, alarms = _shift_run([1.0] * 3 + [np.inf])
    assert np.all(np.isfinite(stats)) and not alarms.any()


def test_reference_is_the_zero_residual_peak_of_2pt_em():
    """ref - log p(o | true pose) = chi^2 / 2 for 2pt+em (Gaussian terms): check the
    mean of the chi-square per residual coordinate against its sampling bounds."""
    sim = _sim(None, seed=4, num_frames=40)
    seq = sim.sequence
    scene = api.scene_from_sequence(seq)
    frames = api.frames_from_sequence(seq)
    obs = api.make_options(seq.num_cameras, "2pt+em", N).params.obs
    model = pf.presets.get_model("2pt+em")
    ref = np.asarray(_ref_batched(frames, scene, obs, model), np.float64)
    ll = np.asarray(
        jax.vmap(lambda p, f: api.frame_log_likelihood(p, f, scene, "2pt+em", obs))(
            jnp.asarray(seq.gt_pose, jnp.float32), frames
        ),
        np.float64,
    )
    dof = 2 * (seq.tail_valid.sum() + seq.tip_valid.sum()) + seq.body_valid.sum()
    chi2 = 2.0 * np.sum(ref - ll)
    # chi^2 with `dof` degrees of freedom: mean dof, std sqrt(2 dof); 5 sigma bounds.
    assert abs(chi2 - dof) < 5.0 * np.sqrt(2.0 * dof), (chi2, dof)


@pytest.mark.parametrize("model", ["1pt+ep", "2pt+ep"])
def test_reference_of_the_ep_models_is_their_zero_residual_peak(model):
    """Noise-free detections: the fit is exact, so at the true pose every residual is 0
    and the log-likelihood reaches the reference; perturbed poses stay below it."""
    seq = simulate("paper", motion="moving", num_frames=6, sigma_px=0.0, seed=3).sequence
    scene = api.scene_from_sequence(seq)
    frames = api.frames_from_sequence(seq)
    obs = api.make_options(seq.num_cameras, model, N).params.obs
    m = pf.presets.get_model(model)
    assert pf.has_reference(m)
    ref = np.asarray(_ref_batched(frames, scene, obs, m), np.float64)
    feats = jax.jit(jax.vmap(lambda f: pf.ep.prepare_ep(f, obs)))(frames)  # one program
    assert np.all(np.asarray(feats.ok))  # both cameras' fits weighed in every frame

    def ll(poses):
        return np.asarray(
            jax.vmap(lambda p, f: api.frame_log_likelihood(p, f, scene, model, obs))(
                jnp.asarray(poses, jnp.float32), frames
            ),
            np.float64,
        )

    at_truth = ll(seq.gt_pose)
    np.testing.assert_allclose(at_truth, ref, atol=0.05)
    # The peak is what the density's terms add up to (float64): -log(2 pi sigma^2) per
    # valid point, the Student t's log normaliser (with -0.5 log det S) per weighed fit.
    sigma = np.asarray(obs.sigma_px, np.float64)
    points = seq.tail_valid * 1.0 + (seq.tip_valid if m.tip else 0.0)
    expected = -np.sum(points * np.log(2 * np.pi * sigma**2), axis=1) + np.sum(
        np.asarray(feats.log_norm, np.float64), axis=1
    )
    np.testing.assert_allclose(ref, expected, rtol=1e-5, atol=1e-3)
    off = seq.gt_pose + np.array([3e-4, 0.0, 0.0, 0.0, 0.02, 0.0])
    assert np.all(ll(off) < ref - 1.0)


@pytest.mark.parametrize("model", ["1pt+ep", "2pt+ep"])
def test_ep_models_flag_a_tail_tip_swap_and_not_clean_frames(model):
    """Before the ellipse term had a reference the EP models never flagged a frame: a
    swap of tail and tip took 2pt+ep several mm off with every frame reported clean."""
    clean = _track(_sim(None).sequence, model)
    assert not np.any(clean.status & pf.STATUS_INCONSISTENT), np.flatnonzero(clean.status)
    sim = _sim(FAULTS["swap"])
    r = _track(sim.sequence, model)
    _assert_finite_result(r)
    flagged = (r.status & pf.STATUS_INCONSISTENT) > 0
    assert np.count_nonzero(flagged[20:30]) >= 8 and not np.any(flagged[:20]), np.flatnonzero(
        flagged
    )


def test_evidence_deficit_edge_cases():
    ref = jnp.asarray(-10.0)
    assert float(pf.evidence_deficit(jnp.asarray(-20.0), ref, jnp.asarray(5))) == 2.0
    assert float(pf.evidence_deficit(-jnp.inf, ref, jnp.asarray(5))) == np.inf
    assert float(pf.evidence_deficit(jnp.nan, ref, jnp.asarray(5))) == np.inf
    assert float(pf.evidence_deficit(-jnp.inf, ref, jnp.asarray(0))) == 0.0


# --------------------------------------------------------------------------- keypoints


def _keypoint_reference(positions, rotations, weights, frame, seq, sigma_px, outlier_prob):
    """Float64 NumPy / OpenCV: the keypoint test of ``filter.keypoints_unexplained``,
    and its margin (the smallest |log odds| of inlier against outlier over the
    keypoints, to skip cases on the boundary)."""
    r, arc = float(seq.needle_radius), float(seq.needle_arc)
    local = {
        "tail": np.array([r, 0.0, 0.0]),
        "tip": np.array([r * np.cos(arc), r * np.sin(arc), 0.0]),
    }
    w = np.asarray(weights, np.float64) / np.sum(weights)
    counts, margin = {}, np.inf
    for c in range(seq.num_cameras):
        ext = np.asarray(seq.extrinsics[c], np.float64)[:3]
        rvec, _ = cv2.Rodrigues(ext[:, :3])
        area = float(np.prod(seq.image_size[c]))
        for name in ("tail", "tip"):
            valid = bool(np.asarray(getattr(frame, f"{name}_valid"))[c])
            if not valid:
                continue
            world = positions + np.einsum("nij,j->ni", rotations, local[name])
            k = np.asarray(seq.intrinsics[c], np.float64)
            proj, _ = cv2.projectPoints(world, rvec, ext[:, 3], k, None)
            detected = np.asarray(getattr(frame, f"{name}_px"), np.float64)[c]
            d2 = np.sum((proj[:, 0] - detected) ** 2, axis=1)
            s2 = float(sigma_px[c]) ** 2
            q_in = np.sum(w * np.exp(-0.5 * d2 / s2) / (2 * np.pi * s2))
            log_odds = np.log((1 - outlier_prob) * q_in + 1e-300) - np.log(outlier_prob / area)
            margin = min(margin, abs(log_odds))
            nv, no = counts.get(name, (0, 0))
            counts[name] = (nv + 1, no + int(log_odds < 0))
    nv_all = sum(v for v, _ in counts.values())
    no_all = sum(o for _, o in counts.values())
    flag = nv_all >= 2 and no_all == nv_all
    flag |= any(v >= 2 and o == v for v, o in counts.values())
    return flag, margin


def test_keypoint_test_matches_a_float64_reference(step_setup):
    seq, opts, scene, frames = step_setup
    from jaxneedle.geometry import so3

    frame0 = api.frame_at(frames, 3)
    test = jax.jit(pf.keypoints_unexplained, static_argnums=6)
    rng = np.random.default_rng(7)
    sigma = np.asarray(opts.params.obs.sigma_px, np.float64)
    p_out = float(opts.params.obs.outlier_prob)
    seen, checked = {True: 0, False: 0}, 0
    for _ in range(150):
        pose = seq.gt_pose[3] + np.r_[rng.normal(0, 2e-4, 3), rng.normal(0, 5e-3, 3)]
        m = 6
        pos = pose[:3] + rng.normal(0, 1e-4, (m, 3))
        rotvecs = pose[3:] + rng.normal(0, 2e-3, (m, 3))
        quats = np.stack([np.asarray(so3.quat_from_axis_angle(jnp.asarray(v))) for v in rotvecs])
        rots = np.stack([rotvec_to_matrix(v) for v in rotvecs])
        logw = rng.normal(0, 1, m)
        # Offsets of 0-9 sigma, in random directions, per keypoint and camera.
        direction = rng.normal(0, 1, (2, seq.num_cameras, 2))
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
        off = direction * rng.uniform(0, 9, (2, seq.num_cameras, 1))
        valid = rng.uniform(size=(2, seq.num_cameras)) < 0.8
        frame = frame0._replace(
            tail_px=frame0.tail_px + jnp.asarray(off[0] * sigma[:, None], jnp.float32),
            tip_px=frame0.tip_px + jnp.asarray(off[1] * sigma[:, None], jnp.float32),
            tail_valid=jnp.asarray(valid[0]),
            tip_valid=jnp.asarray(valid[1]),
        )
        want, margin = _keypoint_reference(pos, rots, np.exp(logw), frame, seq, sigma, p_out)
        if margin < 1e-2:
            continue  # on the boundary: float32 may go either way
        got = bool(
            test(
                jnp.asarray(pos, jnp.float32),
                jnp.asarray(quats, jnp.float32),
                jnp.asarray(logw, jnp.float32),
                frame,
                scene,
                opts.params.obs,
                opts.config.model,
            )
        )
        assert got == want, (off, valid)
        seen[want] += 1
        checked += 1
    assert checked >= 140 and min(seen.values()) >= 20, seen


def test_small_regrasp_is_recovered_and_a_tail_tip_swap_is_flagged(fault_runs):
    """The simulator's default jump (1.5 mm, 0.25 rad): the robust mixture explained the
    moved tip as an outlier and stayed about 2-3 mm and 13-20 deg off, unflagged, before
    the keypoint test.  In sequence 4 the keypoint test flags only the jump frame and the
    next: the annealed update then turns the cloud to a wrong pose (3.3 mm and 13.8 deg
    off) that explains the keypoints, and only the evidence-shift test (a CUSUM of the
    deficit) keeps the frames flagged until the re-seed.  A swap is flagged on its frames
    and not re-seeded (the needle turned over explains it as well, but lies pi away)."""
    for seed in (1, 4):
        sim = _sim(Faults(jump_frame=JUMP), seed=seed)
        r = _track(sim.sequence)
        _assert_finite_result(r)
        kp = np.flatnonzero(r.status & pf.STATUS_KEYPOINTS_UNEXPLAINED)
        reinit = np.flatnonzero(r.status & pf.STATUS_REINITIALISED)
        assert kp.size and JUMP <= kp[0] <= JUMP + 2, (seed, kp)
        assert reinit.size and reinit[0] <= JUMP + 12, (seed, reinit)
        err = pose_errors(r.pose, sim.sequence.gt_pose)
        assert np.max(err["position_mm"][-20:]) < 1.5, seed
        assert np.max(err["rotation_deg"][-20:]) < 5.0, seed
        if seed == 4:
            shifted = np.flatnonzero(r.status & pf.STATUS_EVIDENCE_SHIFT)
            assert shifted.size and JUMP <= shifted[0] <= reinit[0], (shifted, reinit)
            assert not np.any(r.status[:JUMP] & pf.STATUS_EVIDENCE_SHIFT)
    _, swap = fault_runs["swap"]
    swapped = np.zeros(T, bool)
    swapped[20:30] = True
    kp = (swap.status & pf.STATUS_KEYPOINTS_UNEXPLAINED) > 0
    assert np.count_nonzero(kp[swapped]) >= 7 and not np.any(kp[:20]), np.flatnonzero(kp)
    assert not np.any(swap.status & pf.STATUS_REINITIALISED)


# --------------------------------------------------------------------------- recovery


@pytest.fixture(scope="module")
def jump_runs():
    sim = _sim(FAULTS["jump"])
    return sim, {
        ("robust", 3): _track(sim.sequence, "robust", 3),
        ("robust", 0): _track(sim.sequence, "robust", 0),
        ("2pt+em", 0): _track(sim.sequence, "2pt+em", None),  # the default: off for 2pt+em
    }


def test_jump_is_flagged_and_recovered_by_reinitialisation(jump_runs):
    sim, runs = jump_runs
    r = runs[("robust", 3)]
    _assert_finite_result(r)
    inconsistent = np.flatnonzero(r.status & pf.STATUS_INCONSISTENT)
    reinit = np.flatnonzero(r.status & pf.STATUS_REINITIALISED)
    assert inconsistent.size and JUMP <= inconsistent[0] <= JUMP + 2, inconsistent
    k = api.DEFAULT_REINIT_AFTER
    assert reinit.size and inconsistent[0] + k - 1 <= reinit[0] <= JUMP + 12, reinit
    # Flagged while unsure: the re-seed follows k inconsistent frames in a row.
    flagged = (r.status[reinit[0] - k + 1 : reinit[0] + 1] & pf.STATUS_INCONSISTENT) > 0
    assert flagged.all(), r.status[JUMP : reinit[0] + 1]
    err = pose_errors(r.pose, sim.sequence.gt_pose)
    frames = _recovery_frames(err["position_mm"], JUMP)
    assert frames <= 25, frames
    assert np.median(err["rotation_deg"][-10:]) < 6.0


def test_without_reinitialisation_the_jump_is_not_recovered(jump_runs):
    sim, runs = jump_runs
    gt = sim.sequence.gt_pose
    err_on = pose_errors(runs[("robust", 3)].pose, gt)["position_mm"]
    for key in (("robust", 0), ("2pt+em", 0)):
        r = runs[key]
        _assert_finite_result(r)
        assert not np.any(r.status & pf.STATUS_REINITIALISED), key
        assert np.any(r.status[JUMP : JUMP + 3] & pf.STATUS_INCONSISTENT), key
        err_off = pose_errors(r.pose, gt)["position_mm"]
        assert _recovery_frames(err_off, JUMP) > _recovery_frames(err_on, JUMP), key
        assert np.mean(err_off[-10:]) > np.mean(err_on[-10:]), key


# --------------------------------------------------------------------------- step-level


@pytest.fixture(scope="module")
def step_setup():
    """One frame of a clean sequence, the robust options and the jitted step that the
    online Tracker uses (so the compile is shared)."""
    sim = _sim(None, seed=5, num_frames=12)
    seq = api._load(sim.sequence)
    opts = api.make_options(seq.num_cameras, "robust", N)
    scene = api.scene_from_sequence(seq)
    frames = api.frames_from_sequence(seq)
    return seq, opts, scene, frames


def _state_around(pose, opts, std=1e-4, lost=0, seed=0):
    std6 = jnp.asarray([std] * 3 + [10 * std] * 3, jnp.float32)
    prior = pf.prior_from_pose(jnp.asarray(pose, jnp.float32), std6)
    state = pf.init(jax.random.key(seed), prior, opts.config)
    return state._replace(lost_frames=jnp.asarray(lost, jnp.int32))


def _step(state, frame, scene, opts):
    """One step through the online Tracker's compiled program (``api._online_step``), so
    the tests below and the online tracker test share one robust step (about 50 s to
    compile; they sit together because xdist's ``load`` scheduler sends runs of
    consecutive tests to a worker).  The step donates its input state, so a copy goes
    in.  Returns (state, Estimate)."""
    state = jax.tree_util.tree_map(lambda a: a.copy(), state)
    new, packed = api._online_step(state, frame, scene, opts.params, opts.config)
    return new, api._unpack_info(packed)


def _check_state(state):
    assert np.all(np.isfinite(np.asarray(state.position)))
    assert np.all(np.isfinite(np.asarray(state.quat)))
    lw = np.asarray(state.log_weight, np.float64)
    assert np.all(np.isfinite(lw))
    np.testing.assert_allclose(np.log(np.sum(np.exp(lw))), 0.0, atol=1e-4)


def test_weight_collapse_from_a_nan_likelihood_is_rejected(step_setup):
    seq, opts, scene, frames = step_setup
    frame = api.frame_at(frames, 1)
    # Detections that make every particle's likelihood NaN (bypassing the contract).
    bad = frame._replace(
        tail_px=jnp.full_like(frame.tail_px, jnp.nan), body_px=jnp.full_like(frame.body_px, jnp.nan)
    )
    state = _state_around(seq.gt_pose[0], opts)
    new, info = _step(state, bad, scene, opts)
    assert int(info.status) & pf.STATUS_WEIGHT_COLLAPSE
    assert int(info.status) & pf.STATUS_INCONSISTENT
    _check_state(new)
    assert np.all(np.isfinite(np.asarray(info.pose))) and np.isfinite(float(info.log_evidence))
    # The update was rejected: the weights are the previous (uniform) ones.
    np.testing.assert_allclose(np.asarray(new.log_weight), -np.log(N), atol=1e-5)
    # The next good frame is used normally.
    new2, info2 = _step(new, api.frame_at(frames, 2), scene, opts)
    assert not int(info2.status) & pf.STATUS_WEIGHT_COLLAPSE
    _check_state(new2)
    err = pose_errors(np.asarray(info2.pose, np.float64)[None], seq.gt_pose[2:3])
    assert err["position_mm"][0] < 2.0


def test_weight_collapse_of_an_impossible_cloud(step_setup):
    seq, opts, scene, frames = step_setup
    # Every particle behind the cameras that saw the needle: likelihood zero for all.
    behind = seq.gt_pose[0].copy()
    behind[2] = -0.5
    state = _state_around(behind, opts)
    new, info = _step(state, api.frame_at(frames, 1), scene, opts)
    assert int(info.status) & pf.STATUS_WEIGHT_COLLAPSE
    _check_state(new)
    assert np.all(np.isfinite(np.asarray(info.pose_cov)))


def test_nan_log_weights_in_the_state_are_treated_as_uniform(step_setup):
    seq, opts, scene, frames = step_setup
    state = _state_around(seq.gt_pose[0], opts)
    # float32 as the state's own log-weights: a weakly typed array (``jnp.full`` of a
    # Python float) would trace and compile the robust step a second time (about 50 s).
    state = state._replace(log_weight=jnp.full((N,), jnp.nan, jnp.float32))
    new, info = _step(state, api.frame_at(frames, 1), scene, opts)
    _check_state(new)
    assert np.all(np.isfinite(np.asarray(info.pose)))


def test_keypoint_flag_in_one_robust_step(step_setup):
    """Tail and tip moved in both cameras: flagged (and inconsistent); the tail moved in
    one camera only (an ordinary outlier): not flagged."""
    seq, opts, scene, frames = step_setup
    frame = api.frame_at(frames, 1)
    state = _state_around(seq.gt_pose[0], opts)
    shift = jnp.asarray([12.0, -9.0], jnp.float32)  # 15 px, 15 sigma
    _, info = _step(state, frame, scene, opts)
    assert not int(info.status) & (pf.STATUS_KEYPOINTS_UNEXPLAINED | pf.STATUS_INCONSISTENT)
    moved = frame._replace(tail_px=frame.tail_px + shift, tip_px=frame.tip_px - shift)
    _, info = _step(state, moved, scene, opts)
    assert int(info.status) & pf.STATUS_KEYPOINTS_UNEXPLAINED
    assert int(info.status) & pf.STATUS_INCONSISTENT
    tip_only = frame._replace(tip_px=frame.tip_px + shift)  # the tip in every camera
    _, info = _step(state, tip_only, scene, opts)
    assert int(info.status) & pf.STATUS_KEYPOINTS_UNEXPLAINED
    one = frame._replace(tail_px=frame.tail_px.at[0].add(shift))
    _, info = _step(state, one, scene, opts)
    assert not int(info.status) & pf.STATUS_KEYPOINTS_UNEXPLAINED
    # 2pt+em has no keypoint test (its deficit is not capped): the flag never appears.
    assert not pf._checks_keypoints(api.make_options(2, "2pt+em", N).config)
    cfg = api.make_options(2, "robust", N).config
    assert pf._checks_keypoints(cfg) and pf._checks_shift(cfg)
    assert not pf._checks_keypoints(dataclasses.replace(cfg, keypoint_check=False))
    assert not pf._checks_shift(dataclasses.replace(cfg, shift_check=False))
    assert not pf._checks_shift(api.make_options(2, "2pt+em", N).config)
    off = api.make_options(2, "robust", N, keypoint_check=False).config
    assert off == dataclasses.replace(cfg, keypoint_check=False, shift_check=False)
    tracker = api.Tracker(seq, model="robust", num_particles=N, keypoint_check=False)
    assert tracker._opts.config == off
    # shift_check=False: the evidence-shift test alone is off; it needs the keypoint test.
    shift_off = api.make_options(2, "robust", N, shift_check=False).config
    assert shift_off == dataclasses.replace(cfg, shift_check=False)
    assert pf._checks_keypoints(shift_off) and not pf._checks_shift(shift_off)
    assert api.make_options(2, "robust", N, keypoint_check=False, shift_check=True).config == off
    tracker = api.Tracker(seq, model="robust", num_particles=N, shift_check=False)
    assert tracker._opts.config == shift_off


def test_reinitialisation_reseeds_a_lost_cloud(step_setup):
    seq, opts, scene, frames = step_setup
    far = seq.gt_pose[0].copy()
    # 13 mm to the side (~40 px in this rig): every detection is an outlier to the cloud.
    far[:3] += np.array([10e-3, -8e-3, 0.0])
    k = opts.config.reinit_after
    state = _state_around(far, opts, lost=k - 1)
    new, info = _step(state, api.frame_at(frames, 1), scene, opts)
    status = int(info.status)
    assert status & pf.STATUS_INCONSISTENT and status & pf.STATUS_REINITIALISED
    assert int(new.lost_frames) == 0
    _check_state(new)
    # One frame of this rig pins the depth only to a few mm (5 mm stereo baseline at
    # 70 mm): the re-seeded cloud is near the truth, and the next frames refine it.
    err = pose_errors(np.asarray(info.pose, np.float64)[None], seq.gt_pose[1:2])
    assert err["position_mm"][0] < 15.0
    for t in range(2, 12):
        new, info = _step(new, api.frame_at(frames, t), scene, opts)
        assert not int(info.status) & pf.STATUS_INCONSISTENT, t
    err = pose_errors(np.asarray(info.pose, np.float64)[None], seq.gt_pose[11:12])
    assert err["position_mm"][0] < 2.0 and err["rotation_deg"][0] < 5.0
    # The same cloud one frame earlier in its loss: flagged, counted, not re-seeded.
    state = _state_around(far, opts, lost=k - 2)
    new, info = _step(state, api.frame_at(frames, 1), scene, opts)
    assert int(info.status) & pf.STATUS_INCONSISTENT
    assert not int(info.status) & pf.STATUS_REINITIALISED
    assert int(new.lost_frames) == k - 1


def test_reinitialisation_refuses_inexplicable_detections(step_setup):
    seq, opts, scene, frames = step_setup
    frame = api.frame_at(frames, 1)
    rng = np.random.default_rng(0)
    size = np.asarray(seq.image_size, np.float32)[:, None, :]
    junk = frame._replace(
        tail_px=jnp.asarray(rng.uniform(0, 1, (2, 2)) * size[:, 0], jnp.float32),
        tip_px=jnp.asarray(rng.uniform(0, 1, (2, 2)) * size[:, 0], jnp.float32),
        body_px=jnp.asarray(rng.uniform(0, 1, (2, 3, 2)) * size, jnp.float32),
    )
    k = opts.config.reinit_after
    state = _state_around(seq.gt_pose[0], opts, lost=k - 1)
    new, info = _step(state, junk, scene, opts)
    assert int(info.status) & pf.STATUS_INCONSISTENT
    assert not int(info.status) & pf.STATUS_REINITIALISED
    assert int(new.lost_frames) == k
    _check_state(new)


def test_online_tracker_matches_offline_and_keeps_unit_quaternions():
    sim = _sim(None, seed=8)
    seq = sim.sequence
    tracker = api.Tracker(seq, model="robust", num_particles=N, init_pose=seq.init_pose)
    poses = []
    for t in range(T):
        det = contract.frame_detections(seq, t)
        est = tracker.update(det, seq.actions[t])
        assert np.all(np.isfinite(est.pose)) and np.all(np.isfinite(est.pose_cov))
        poses.append(est.pose)
    q = np.asarray(tracker.state.quat, np.float64)
    assert np.max(np.abs(np.linalg.norm(q, axis=1) - 1.0)) < 1e-5
    offline = _track(seq)
    # Same seed, same steps: online equals offline to float32 tolerance.
    np.testing.assert_allclose(np.stack(poses), offline.pose, atol=1e-5)


def _keypoint_reseed(opts):
    """A jitted ``(state, frame, scene, params, gate)`` -> ``(u, v, proposal, ok)``:
    ``_update`` then ``_apply_reseed`` with ``gate`` (rad) in place of
    ``KEYPOINT_RESEED_MAX_RAD``, and the re-seed's proposal (its quaternions, drawn as
    ``_reseed`` draws them) and whether the frame could be reconstructed.  The step reads
    the gate constant while it is traced; here the constant is swapped for the traced
    argument during tracing (and restored after), so every gate runs through one
    compiled program."""
    from jaxneedle import initialise

    n_new = int(round(opts.config.reinit_fraction * opts.config.num_particles))

    def run(state, frame, scene, params, gate):
        constant = pf.KEYPOINT_RESEED_MAX_RAD
        pf.KEYPOINT_RESEED_MAX_RAD = gate
        try:
            u = pf._update(state, frame, scene, params, opts.config)
            prior, ok = initialise.prior_from_frame(frame, scene, params.obs.sigma_px)
            _, proposal = pf.sample_prior(jax.random.fold_in(u.k_resample, 1), prior, n_new)
            v = pf._apply_reseed(u, frame, scene, params, opts.config)
        finally:
            pf.KEYPOINT_RESEED_MAX_RAD = constant
        return u, v, proposal, ok

    return jax.jit(run)


def test_keypoint_reseed_keeps_only_particles_near_the_old_cloud(step_setup):
    """A re-seed asked for by the keypoint test alone (the needle slid 0.5 rad along its
    circle in the gripper: body points explained, tail and tip not) keeps only the
    re-seeded particles within KEYPOINT_RESEED_MAX_RAD of the old cloud's best one, and
    fills the dropped ones' slots with copies of those kept (and with none near enough,
    does not re-seed).  The proposal also holds particles near the frame's other circle
    pose, about 95 deg away: gating on the best re-seeded particle alone kept them, and
    that frame's estimate was 67-78 deg off under mis-specified pixel noise."""
    seq, opts, scene, frames = step_setup
    frame = api.frame_at(frames, 1)
    slid = seq.gt_pose[1].copy()
    r = rotvec_to_matrix(slid[3:]) @ rotvec_to_matrix(np.array([0.0, 0.0, 0.5]))
    slid[3:] = cv2.Rodrigues(r)[0].ravel()
    state = _state_around(slid, opts, lost=opts.config.reinit_after - 1)
    n_new = int(round(opts.config.reinit_fraction * N))
    reseed = _keypoint_reseed(opts)

    def angles(u, quats):
        best = u.quats[int(np.argmax(np.asarray(u.joint_log_weight)))]
        return np.asarray(jax.vmap(so3.angle_between, (0, None))(quats, best))

    def check(gate):
        """Re-seed under ``gate``; returns the proposal's angles to the old best."""
        u, v, proposal, ok = reseed(state, frame, scene, opts.params, jnp.float32(gate))
        assert bool(u.keypoints_off) and bool(v.reinit)
        reference = pf.reference_log_likelihood(frame, scene, opts.params.obs, opts.config.model)
        deficit = pf.evidence_deficit(u.log_evidence, reference, u.num_obs)
        assert float(deficit) <= opts.config.inconsistency_nats  # the keypoints alone
        proposal_angle = angles(u, proposal)
        assert bool(ok) and np.any(proposal_angle > gate)
        changed = np.any(np.asarray(v.quats) != np.asarray(u.quats), axis=1)
        assert np.count_nonzero(changed) == n_new  # every slot refilled
        assert np.all(angles(u, v.quats)[changed] <= gate + 1e-5)  # jit vs eager round-off
        assert len(np.unique(np.asarray(v.quats)[changed], axis=0)) < n_new  # copies
        # The near ones are all there (the far ones' slots hold copies of near ones).
        new_q = np.asarray(v.quats)[changed]
        near_q = np.asarray(proposal)[proposal_angle <= gate - 1e-5]
        gap = np.abs(near_q[:, None, :] - new_q[None, :, :]).max(axis=2).min(axis=1)
        assert np.all(gap < 1e-6), gap.max()
        lw = np.asarray(v.log_weight, np.float64)
        assert np.all(np.isfinite(lw))
        np.testing.assert_allclose(np.log(np.sum(np.exp(lw))), 0.0, atol=1e-4)
        return proposal_angle

    proposal_angle = check(pf.KEYPOINT_RESEED_MAX_RAD)
    assert np.any(proposal_angle > np.pi / 3)  # the other circle pose
    # A tighter gate, the median of the proposal's near particles: half of those go too.
    near = proposal_angle[proposal_angle <= pf.KEYPOINT_RESEED_MAX_RAD]
    check(float(np.median(near)))
    # No re-seeded particle near enough: no re-seed, the cloud as it was.
    u, v, _, _ = reseed(state, frame, scene, opts.params, jnp.float32(-1.0))
    assert bool(u.keypoints_off) and not bool(v.reinit)
    np.testing.assert_array_equal(np.asarray(v.quats), np.asarray(u.quats))
    np.testing.assert_array_equal(np.asarray(v.log_weight), np.asarray(u.log_weight))


def test_handled_inputs_run_through_the_filter():
    """NaN / inf pixels and huge finite ones (beyond ``contract.MAX_PIXEL_MAGNITUDE``:
    all invalid after validation) go through the real filter without NaN out."""
    sim = _sim(None, seed=6)
    seq = sim.sequence
    tail, body = seq.tail.copy(), seq.body.copy()
    tail[5, 0] = np.nan
    tail[6, 1] = np.inf
    body[7, 0, 1] = -np.inf
    tail[8, 0] = 1e300  # finite float64, inf in float32
    body[9, 1, 0] = 1e30
    tail[10:13] = 1e12  # finite in float32, both cameras
    r = _track(seq._replace(tail=tail, body=body))
    _assert_finite_result(r)
    err = pose_errors(r.pose, seq.gt_pose)["position_mm"]
    assert np.median(err[20:]) < 2.0


def test_the_largest_accepted_inputs_run_through_the_filter():
    """The contract's and the options' limits (``contract.MAX_POSITION_M``,
    ``MAX_ROTATION_RAD``, the noise ranges) keep the float32 step finite: an action of
    100 m per axis and one of a 2 pi rotation, then the widest motion noise and prior
    and the smallest and largest pixel sigma, each give a finite result (past the
    limits, NaN poses came out before)."""
    seq = _sim(None, seed=6, num_frames=24).sequence
    actions = np.array(seq.actions).copy()
    actions[5, :3] = [100.0, -100.0, 100.0]
    actions[9, 3:] = [0.0, 2.0 * np.pi, 0.0]
    _assert_finite_result(_track(seq._replace(actions=actions)))
    for kwargs in (
        {"motion_std": (100.0, np.pi)},
        {"init_std": (100.0, np.pi)},
        {"pixel_sigma": 1e-3},
        {"pixel_sigma": 1e5},
    ):
        r = api.track(seq, model="robust", num_particles=N, chunk_size=CHUNK, **kwargs)
        _assert_finite_result(r)


# --------------------------------------------------------------------------- long runs


def test_long_offline_run_keeps_unit_quaternions_and_flat_memory():
    """5 000 frames through track's compiled chunks (the soak benchmark runs 100 000)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import soak
    finally:
        sys.path.pop(0)
    sim = _sim(None, seed=7, num_frames=5000)
    seq = api._load(sim.sequence)
    opts = api.make_options(seq.num_cameras, "robust", N)
    rows = soak.soak_offline(seq, opts, block=1000, chunk_size=CHUNK)
    assert len(rows) == 5
    for row in rows:
        assert row["finite"]
        assert row["quat_norm_error_max"] < 1e-5
        assert row["position_error_mm_mean"] < 2.0
    assert rows[-1]["rss_mib"] - rows[0]["rss_mib"] < 64.0


# --------------------------------------------------------------------------- determinism


def test_track_is_bitwise_deterministic(fault_runs):
    sim, first = fault_runs["jump"]
    again = _track(sim.sequence)
    for name in ("pose", "pose_cov", "ess", "log_evidence", "mode_weight", "status", "resampled"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name), err_msg=name)


def test_track_batch_is_bitwise_deterministic_and_matches_track_to_float32():
    seqs = [_sim(None, seed=s, num_frames=16).sequence for s in (9, 10)]
    kwargs = dict(model="2pt+em", num_particles=64, seed=3, chunk_size=16, reinit_after=0)
    a = api.track_batch(seqs, **kwargs)
    b = api.track_batch(seqs, **kwargs)
    for ra, rb in zip(a, b, strict=True):
        for name in ("pose", "pose_cov", "ess", "log_evidence", "status"):
            np.testing.assert_array_equal(getattr(ra, name), getattr(rb, name), err_msg=name)
    # Sequence b uses seed + b; vmap may reorder float reductions: float32 tolerance.
    single = api.track(seqs[1], **{**kwargs, "seed": 4})
    np.testing.assert_allclose(a[1].pose, single.pose, atol=1e-4)


def test_different_seeds_differ(fault_runs):
    sim, first = fault_runs["jump"]
    other = _track(sim.sequence, seed=1)
    assert not np.array_equal(first.pose, other.pose)


# --------------------------------------------------------------------------- files


_KILL_SCRIPT = textwrap.dedent(
    """
    import signal, sys, time
    import numpy as np
    from jaxneedle import contract

    # A process started in the background by a non-interactive shell inherits SIGINT
    # ignored; a user's Ctrl-C reaches a foreground process with the default handler.
    signal.signal(signal.SIGINT, signal.default_int_handler)

    real = np.savez

    def slow_savez(fh, **arrays):
        fh.write(b"PK\\x03\\x04 partial")   # some bytes reach the temporary file
        fh.flush()
        print("WRITING", flush=True)
        time.sleep(60)
        real(fh, **arrays)

    np.savez = slow_savez
    t = 5
    result = contract.TrackResult(
        pose=np.zeros((t, 6)), pose_cov=np.zeros((t, 6, 6)), ess=np.ones(t),
        log_evidence=np.zeros(t), mode_weight=np.ones(t), resampled=np.zeros(t, bool),
        status=np.zeros(t, np.int32), seconds_per_frame=0.0, model="robust",
        num_particles=10,
    )
    contract.save_result(sys.argv[1], result)
    """
)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
@pytest.mark.parametrize("existing", [False, True])
def test_a_killed_write_leaves_no_partial_result(tmp_path, sig, existing):
    target = tmp_path / "out.npz"
    if existing:
        target.write_bytes(b"previous")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILL_SCRIPT, str(target)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "WRITING"
        proc.send_signal(sig)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode != 0
    # The target is either absent or the untouched previous file, never partial.
    if existing:
        assert target.read_bytes() == b"previous"
    else:
        assert not target.exists()
    leftovers = sorted(p.name for p in tmp_path.iterdir() if p.name != "out.npz")
    if sig == signal.SIGINT:
        assert leftovers == []  # KeyboardInterrupt: the temporary file is removed
    else:
        # SIGKILL cannot be caught: at most the hidden temporary file remains, which
        # no loader ever picks up as a result.
        assert all(n.startswith(".out.npz.") and n.endswith(".tmp") for n in leftovers)


def test_cli_killed_mid_run_writes_no_result(tmp_path):
    seq_path = contract.save_sequence(tmp_path / "seq.npz", _sim(None, num_frames=T).sequence)
    out = tmp_path / "out.npz"
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxneedle", "track", str(seq_path), "-o", str(out)],
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    time.sleep(3.0)  # importing JAX / compiling: well before the result is written
    proc.send_signal(signal.SIGKILL)
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL  # it was still running
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq.npz"]


def test_every_np_load_in_the_package_refuses_pickles():
    """Static check: each ``np.load`` / ``numpy.load`` call in jaxneedle/ passes
    ``allow_pickle=False`` literally."""
    calls = []
    for path in sorted((ROOT / "jaxneedle").rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            func = node.func
            if (
                isinstance(func, ast.Attribute)
                and func.attr == "load"
                and isinstance(func.value, ast.Name)
                and func.value.id in ("np", "numpy")
            ):
                kw = {k.arg: k.value for k in node.keywords}
                ok = isinstance(kw.get("allow_pickle"), ast.Constant) and (
                    kw["allow_pickle"].value is False
                )
                calls.append((f"{path.relative_to(ROOT)}:{node.lineno}", ok))
    assert calls, "expected at least the contract's np.load"
    assert all(ok for _, ok in calls), [c for c, ok in calls if not ok]


def test_a_pickled_result_member_is_rejected(tmp_path):
    path = tmp_path / "out.npz"
    arrays = {k: np.zeros(3) for k in contract.RESULT_KEYS}
    arrays["pose"] = np.array([object()], dtype=object)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(contract.ContractError, match="^pose: object"):
        contract.load_result(path)


def test_frame_type_is_unchanged():
    # The reliability code relies on these fields (a guard against silent renames).
    assert Frame._fields[:6] == (
        "tail_px",
        "tail_valid",
        "tip_px",
        "tip_valid",
        "body_px",
        "body_valid",
    )
    assert pf.FilterState._fields[:5] == ("position", "quat", "log_weight", "key", "lost_frames")


def test_run_batch_equals_vmap_of_run_through_a_reinitialisation(monkeypatch):
    """``filter.run_batch`` (re-seeding only the sequences that need it, gathered into
    chunks of ``RESEED_CHUNK``: ``filter._apply_where_needed``) gives the values of
    ``vmap(filter.run)`` (re-seeding computed and selected per sequence), for a batch in
    which one sequence loses its track (a regrasp) and is re-initialised and one does
    not, with a padded tail on the second.  Chunks of 1 here, so that the batch of 2
    takes the chunked path of batches over 64 (the padded-sequence test below takes the
    whole-batch one)."""
    monkeypatch.setattr(pf, "RESEED_CHUNK", 1)
    seqs = [
        _sim(FAULTS["jump"], seed=3, num_frames=32).sequence,
        _sim(seed=4, num_frames=32).sequence,
    ]
    # 2pt+em with re-seeding on: the re-seed path every model shares (robust's step
    # compiles far longer, and this test compiles it twice).
    opts = api.make_options(2, "2pt+em", 64, reinit_after=3)
    states, frames, scenes = batch_inputs(seqs, opts)
    masks = jnp.ones((2, 32), bool).at[1, 28:].set(False)
    cfg, params = opts.config, opts.params
    got_state, got = jax.jit(lambda s, f, sc, m: pf.run_batch(s, f, sc, params, cfg, m))(
        states, frames, scenes, masks
    )
    want_state, want = jax.jit(jax.vmap(lambda s, f, sc, m: pf.run(s, f, sc, params, cfg, m)))(
        states, frames, scenes, masks
    )
    reinit = np.asarray(got.status) & pf.STATUS_REINITIALISED
    assert reinit[0].any() and not reinit[1].any()
    got_status, want_status = np.asarray(got.status), np.asarray(want.status)
    # Compared up to and including the re-seed frame of sequence 0, and over the whole of
    # sequence 1.  After the re-seed, the new half-cloud is annealed on the next frame
    # (N = 64 anneals, ANNEAL_MIN_ESS) and its resampling indices flip with the two
    # programs' round-off, so the re-seeded track goes on as another draw (1.3 mm apart
    # at the end; both finite).
    t0 = int(np.flatnonzero(reinit[0])[0]) + 1
    upto = np.zeros(got_status.shape, bool)
    upto[0, :t0] = True
    upto[1, :] = True
    np.testing.assert_array_equal(got_status[upto], want_status[upto])
    # The reported estimate to 1e-5, or to 1 % of its own std where the cloud is broad: on
    # the re-seed frame half the cloud is new, the rotation std is 0.14-0.5 rad, and the
    # Markley mean of such a cloud moves by 1e-3 rad with the two programs' round-off
    # (seen under the test suite's XLA flags; the particles themselves agree exactly).
    cov_want = np.asarray(want.pose_cov)
    std = np.sqrt(np.maximum(np.diagonal(cov_want, axis1=-2, axis2=-1), 0.0))
    pose_diff = np.abs(np.asarray(got.pose) - np.asarray(want.pose))
    assert np.all((pose_diff <= 1e-5 + 1e-2 * std)[upto]), pose_diff.max(axis=-1)
    cov_diff = np.abs(np.asarray(got.pose_cov) - cov_want).max(axis=(-2, -1))
    cov_ok = cov_diff <= 1e-7 + 0.1 * np.abs(cov_want).max(axis=(-2, -1))
    assert np.all(cov_ok[upto]), cov_diff
    assert np.all(np.isfinite(np.asarray(got.pose))) and np.all(np.isfinite(np.asarray(want.pose)))
    np.testing.assert_allclose(
        np.asarray(got_state.position)[1], np.asarray(want_state.position)[1], atol=1e-6
    )
    assert np.all(np.asarray(got.pose)[1, 28:] == 0.0)  # padding: zero info


def test_run_batch_skips_frames_where_every_sequence_is_padding():
    """Frames masked out for the whole batch take ``run_batch``'s skip branch: the final
    states (PRNG keys included) equal those of the run without those frames, bit for
    bit, and their info is zero."""
    seqs = [_sim(seed=s, num_frames=16).sequence for s in (5, 6)]
    opts = api.make_options(2, "2pt+em", 64)
    states, frames, scenes = batch_inputs(seqs, opts)
    cfg, params = opts.config, opts.params
    run = jax.jit(lambda s, f, sc, m: pf.run_batch(s, f, sc, params, cfg, m))
    masks = jnp.ones((2, 16), bool).at[:, 12:].set(False).at[0, 5].set(False)
    got_state, got = run(states, frames, scenes, masks)
    head = jax.tree_util.tree_map(lambda a: a[:, :12], frames)
    want_state, want = run(states, head, scenes, masks[:, :12])
    for field in ("position", "quat", "log_weight", "lost_frames", "jitter_cov"):
        np.testing.assert_array_equal(
            np.asarray(getattr(got_state, field)), np.asarray(getattr(want_state, field))
        )
    np.testing.assert_array_equal(
        np.asarray(jax.random.key_data(got_state.key)),
        np.asarray(jax.random.key_data(want_state.key)),
    )
    np.testing.assert_array_equal(np.asarray(got.pose)[:, :12], np.asarray(want.pose))
    assert np.all(np.asarray(got.pose)[:, 12:] == 0.0) and np.all(np.asarray(got.ess)[:, 12:] == 0)
    assert np.all(np.asarray(got.pose)[0, 5] == 0.0) and np.any(np.asarray(got.pose)[1, 5] != 0.0)


def test_step_batch_does_not_reseed_for_a_padded_sequence(monkeypatch):
    """A sequence that ended lost (``lost_frames >= reinit_after``) and now sees padding
    does not make ``step_batch`` run the re-seed branch when the mask marks it padded;
    marked real (as every sequence is without a mask) it does.  The other sequence's
    step is the same either way."""
    calls = []
    original = pf._apply_reseed

    def counted(u, *args):
        jax.debug.callback(lambda: calls.append(1))
        return original(u, *args)

    monkeypatch.setattr(pf, "_apply_reseed", counted)
    seqs = [_sim(seed=s, num_frames=4).sequence for s in (5, 6)]
    opts = api.make_options(2, "2pt+em", 64, reinit_after=3)
    states, frames, scenes = batch_inputs(seqs, opts)
    states = states._replace(lost_frames=jnp.asarray([3, 0], jnp.int32))
    frame = jax.tree_util.tree_map(lambda a: a[:, 1], frames)
    pad = jax.tree_util.tree_map(jnp.zeros_like, frame)  # what run_batch pads with
    frame = jax.tree_util.tree_map(lambda p, f: jnp.stack([p[0], f[1]]), pad, frame)
    cfg, params = opts.config, opts.params
    step = jax.jit(lambda s, f, sc, m: pf.step_batch(s, f, sc, params, cfg, m))

    masked_state, masked_info = jax.block_until_ready(
        step(states, frame, scenes, jnp.asarray([False, True]))
    )
    assert calls == []
    full_state, full_info = jax.block_until_ready(
        step(states, frame, scenes, jnp.asarray([True, True]))
    )
    assert len(calls) > 0
    for got, want in ((masked_state, full_state), (masked_info, full_info)):
        leaves = jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)
        for a, b in zip(*leaves, strict=True):
            if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
                a, b = jax.random.key_data(a), jax.random.key_data(b)
            np.testing.assert_array_equal(np.asarray(a)[1], np.asarray(b)[1])


def test_run_batch_of_one_sequence_equals_run():
    """A batch of one takes ``run`` itself: the same poses and final state as ``run``
    on the unbatched sequence (padding included), with the batch axis kept."""
    seq = _sim(seed=7, num_frames=12).sequence
    opts = api.make_options(2, "2pt+em", 64)
    scene = api.scene_from_sequence(seq)
    fr = api.frames_from_sequence(seq)
    state = pf.init(jax.random.key(3), api.initial_prior(seq, scene, fr, opts), opts.config)
    mask = jnp.ones(12, bool).at[9:].set(False)
    cfg, params = opts.config, opts.params
    want_state, want = jax.jit(lambda s, f, sc, m: pf.run(s, f, sc, params, cfg, m))(
        state, fr, scene, mask
    )
    batch = jax.tree_util.tree_map(lambda a: a[None], (state, fr, scene, mask))
    got_state, got = jax.jit(lambda s, f, sc, m: pf.run_batch(s, f, sc, params, cfg, m))(*batch)
    assert got.pose.shape == (1, 12, 6) and got_state.position.shape == (1, 64, 3)
    np.testing.assert_array_equal(np.asarray(got.pose[0]), np.asarray(want.pose))
    np.testing.assert_array_equal(np.asarray(got_state.quat[0]), np.asarray(want_state.quat))
    assert np.all(np.asarray(got.pose)[0, 9:] == 0.0)
