"""Tests for jaxneedle.detect on frames rendered by jaxneedle.render.

The references are the simulator's own float64 projections of the true pose
(`jaxneedle.render.project_arc_px`), never the detector's code.
"""

from __future__ import annotations

import numpy as np
import pytest

from jaxneedle.detect import Detections, detect, detect_sequence, measure_detector
from jaxneedle.render import project_arc_px, render_background, render_frame
from jaxneedle.simulator import scene_config, simulate

NUM_SEQUENCES, NUM_FRAMES = 4, 25  # x 2 cameras = 200 detections


def _dist_to_polyline(points, poly):
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.einsum("nkd,kd->nk", points[:, None] - a[None], ab) / np.einsum("kd,kd->k", ab, ab)
    closest = a[None] + np.clip(t, 0, 1)[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None] - closest, axis=-1), axis=1)


@pytest.fixture(scope="module")
def detected():
    """Detections and true projections on 4 rendered sequences (static and moving)."""
    rows = []
    for i in range(NUM_SEQUENCES):
        sim = simulate(
            scene="paper",
            motion="static" if i % 2 == 0 else "moving",
            num_frames=NUM_FRAMES,
            sigma_px=1.0,
            seed=10 + i,
            render=True,
        )
        seq = sim.sequence
        det = detect_sequence(sim.images, seq)
        for t in range(NUM_FRAMES):
            for c in range(seq.num_cameras):
                arc = project_arc_px(
                    seq.intrinsics[c],
                    seq.extrinsics[c],
                    seq.needle_radius,
                    seq.needle_arc,
                    seq.gt_pose[t],
                    num=1024,
                )
                rows.append((det, t, c, arc))
    return rows


def test_detection_rate_and_no_swaps(detected):
    n = len(detected)
    assert n >= 200
    tail_ok = np.array([d.tail_valid[t, c] for d, t, c, _ in detected])
    tip_ok = np.array([d.tip_valid[t, c] for d, t, c, _ in detected])
    body_ok = np.array([d.body_valid[t, c] for d, t, c, _ in detected])
    assert tail_ok.mean() >= 0.95 and tip_ok.mean() >= 0.95
    assert body_ok.mean() >= 0.95
    swapped = []
    for d, t, c, arc in detected:
        if d.tail_valid[t, c]:
            px = d.tail[t, c]
            swapped.append(np.linalg.norm(px - arc[-1]) < np.linalg.norm(px - arc[0]))
    assert np.mean(swapped) <= 0.02


def test_endpoint_and_body_accuracy(detected):
    tail_err, tip_err, body_err = [], [], []
    for d, t, c, arc in detected:
        if d.tail_valid[t, c]:
            tail_err.append(np.linalg.norm(d.tail[t, c] - arc[0]))
        if d.tip_valid[t, c]:
            tip_err.append(np.linalg.norm(d.tip[t, c] - arc[-1]))
        v = d.body_valid[t, c]
        if np.any(v):
            body_err.extend(_dist_to_polyline(d.body[t, c, v], arc))
    tail_err, tip_err, body_err = map(np.asarray, (tail_err, tip_err, body_err))
    # Measured (seeds 10-13): tail median ~0.35 px, tip ~0.6 px, body ~0.1 px.
    assert np.median(tail_err) < 1.0 and np.percentile(tail_err, 90) < 1.5
    assert np.median(tip_err) < 1.0 and np.percentile(tip_err, 90) < 1.5
    assert np.median(body_err) < 0.3 and np.percentile(body_err, 95) < 1.0
    # Much better than the simulator's own sigma = 1 px detections would be.
    assert np.median(np.concatenate([tail_err, tip_err])) < 0.8


def test_body_points_are_spread_along_the_arc(detected):
    # Body points sit strictly between the ends, ordered from the tail to the tip.
    fractions = []
    for d, t, c, arc in detected[:60]:
        if not (d.tail_valid[t, c] and np.all(d.body_valid[t, c])):
            continue
        # Fractions of the projected arc's image length (the detector spreads its body
        # points evenly along the curve it sees, not evenly in needle angle).
        seg = np.linalg.norm(np.diff(arc, axis=0), axis=1)
        length = np.concatenate([[0.0], np.cumsum(seg)])
        idx = [np.argmin(np.linalg.norm(arc - p, axis=1)) for p in d.body[t, c]]
        fractions.append(length[np.asarray(idx)] / length[-1])
    fractions = np.asarray(fractions)
    assert fractions.shape[0] >= 50
    assert np.all(np.diff(fractions, axis=1) > 0.1)
    np.testing.assert_allclose(np.median(fractions, axis=0), [0.25, 0.5, 0.75], atol=0.05)


def test_empty_and_needle_free_images():
    cfg = scene_config("paper")
    rng = np.random.default_rng(0)
    tissue = np.clip(np.rint(render_background(cfg.image_size[0], rng)), 0, 255).astype(np.uint8)
    for image in (
        np.zeros((64, 64, 3), np.uint8),
        np.full((64, 80, 3), 200, np.uint8),
        np.full((1, 1, 3), 255, np.uint8),
        tissue,
    ):
        det = detect(image, num_body=4)
        assert isinstance(det, Detections)
        assert not det.tail_valid and not det.tip_valid and not np.any(det.body_valid)
        assert det.body_px.shape == (4, 2) and np.all(np.isfinite(det.body_px))


def _frame(**kwargs):
    cfg = scene_config("paper")
    k = cfg.intrinsics[0].copy()
    k[:2, 2] += kwargs.pop("shift_px", 0.0)
    img = render_frame(
        k,
        cfg.extrinsics[0],
        cfg.image_size[0],
        cfg.radius_m,
        cfg.arc_rad,
        cfg.nominal_pose,
        np.random.default_rng(kwargs.pop("seed", 1)),
        **kwargs,
    )
    arc = project_arc_px(k, cfg.extrinsics[0], cfg.radius_m, cfg.arc_rad, cfg.nominal_pose, 1024)
    return img, arc


def test_no_thread_means_unknown_identity():
    img, arc = _frame(thread=False)
    det = detect(img)
    assert not det.tail_valid and not det.tip_valid
    assert np.all(det.body_valid)
    assert np.max(_dist_to_polyline(det.body_px, arc)) < 0.5


def test_channel_order():
    img, arc = _frame()
    rgb = detect(img)
    bgr = detect(np.ascontiguousarray(img[..., ::-1]), color_order="bgr")
    assert rgb.tail_valid and bgr.tail_valid
    np.testing.assert_allclose(rgb.tail_px, bgr.tail_px)
    np.testing.assert_allclose(rgb.body_px, bgr.body_px)
    assert np.linalg.norm(rgb.tail_px - arc[0]) < 1.0
    assert np.linalg.norm(rgb.tip_px - arc[-1]) < 1.0
    # Interpreting RGB as BGR swaps red and blue: the tissue turns blue, and the grey
    # needle is still found (the score is symmetric in R and B).
    swapped = detect(img, color_order="bgr")
    np.testing.assert_allclose(swapped.body_px, rgb.body_px)


def test_needle_cut_by_the_border():
    # Move the principal point so that the tail and thread leave the image.
    img, arc = _frame(shift_px=np.array([118.0, 0.0]))
    assert arc[0, 0] > 255.5 and arc[-1, 0] < 250
    det = detect(img)
    assert not det.tail_valid  # the tail is outside the image
    for px, ok in ((det.tip_px, det.tip_valid),):
        if ok:
            assert np.linalg.norm(px - arc[-1]) < 1.5
    v = det.body_valid
    if np.any(v):
        assert np.max(_dist_to_polyline(det.body_px[v], arc)) < 1.0


def test_detect_sequence_template_and_errors():
    sim = simulate(scene="paper", num_frames=3, seed=2, num_body=5, render=True)
    det = detect_sequence(sim.images, sim.sequence)
    assert det.body.shape == (3, 2, 5, 2)
    np.testing.assert_array_equal(det.gt_pose, sim.sequence.gt_pose)
    np.testing.assert_array_equal(det.actions, sim.sequence.actions)
    assert not np.array_equal(det.tail, sim.sequence.tail)
    with pytest.raises(ValueError, match=r"\(T, C\)"):
        detect_sequence(sim.images[:2], sim.sequence)
    with pytest.raises(ValueError, match="images"):
        detect_sequence(sim.images[..., 0], sim.sequence)
    with pytest.raises(ValueError, match="image"):
        detect(np.zeros((8, 8), np.uint8))
    with pytest.raises(ValueError, match="num_body"):
        detect(np.zeros((8, 8, 3), np.uint8), num_body=-1)


def test_measure_detector_small():
    stats = measure_detector(num_sequences=1, frames=3, seed=5)
    assert stats["num_detections"] == 6
    for key in ("tail_rate", "tip_rate", "body_rate"):
        assert 0.0 <= stats[key] <= 1.0
    assert stats["tail_median_px"] < 1.5 and stats["body_median_px"] < 0.5
    assert stats["swap_rate"] == 0.0
