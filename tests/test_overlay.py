"""Tests for jaxneedle.overlay: drawing, overlay files and tracking plots."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from jaxneedle.contract import Sequence, TrackResult
from jaxneedle.overlay import draw_overlay, plot_tracking, project_needle, write_overlays

RADIUS_M = 0.01
ARC_RAD = 3 * math.pi / 4


def _k(size):
    f = 1.2 * size
    return np.array([[f, 0.0, (size - 1) / 2], [0.0, f, (size - 1) / 2], [0.0, 0.0, 1.0]])


def _pose(b=(0.002, -0.001, 0.1), q=(0.3, -0.2, 0.4)):
    return np.array([*b, *q], dtype=np.float64)


def _cv_points(pose, k, ext, angles):
    """Independent oracle: needle points through cv2.projectPoints."""
    rot = cv2.Rodrigues(pose[3:])[0]
    local = np.stack([RADIUS_M * np.cos(angles), RADIUS_M * np.sin(angles), 0 * angles], -1)
    ref = np.vstack([local @ rot.T + pose[:3], pose[:3]])
    rvec = cv2.Rodrigues(ext[:3, :3])[0]
    px = cv2.projectPoints(ref, rvec, ext[:3, 3], k, None)[0].reshape(-1, 2)
    return px[:-1], px[-1]


def _is(pixel, channel, margin=70, low=150):
    """The given channel dominates (BGR index)."""
    others = [pixel[i] for i in range(3) if i != channel]
    return pixel[channel] >= low and all(pixel[channel] - o >= margin for o in others)


@pytest.mark.parametrize("size", [256, 512])
def test_colours_at_projected_points(size):
    k = _k(size)
    ext = np.eye(4)
    ext[:3, 3] = [0.001, 0.0, 0.002]
    pose = _pose()
    image = np.full((size, size, 3), 60, dtype=np.uint8)
    out = draw_overlay(image, pose, k, ext, RADIUS_M, ARC_RAD, color_order="bgr")
    assert out.shape == image.shape and out.dtype == np.uint8
    assert np.all(image == 60), "input must not be modified"

    angles = np.linspace(0.25 * ARC_RAD, 0.9 * ARC_RAD, 15)
    arc_px, centre_px = _cv_points(pose, k, ext, angles)
    for p in arc_px:
        u, v = np.round(p).astype(int)
        assert _is(out[v, u], 1), f"no green at arc pixel {p}: {out[v, u]}"
    tail_px, _ = _cv_points(pose, k, ext, np.array([0.0]))
    u, v = np.round(tail_px[0]).astype(int)
    assert _is(out[v, u], 2), f"no red at the tail {tail_px[0]}: {out[v, u]}"
    u, v = np.round(centre_px).astype(int)
    assert _is(out[v, u], 0), f"no blue at the centre {centre_px}: {out[v, u]}"
    # Far from the needle nothing changed.
    changed = np.any(out != image, axis=-1)
    vv, uu = np.nonzero(changed)
    all_px = np.vstack([_cv_points(pose, k, ext, np.linspace(0, ARC_RAD, 200))[0], centre_px])
    dist = np.min(np.linalg.norm(np.stack([uu, vv], -1)[:, None] - all_px[None], axis=-1), axis=1)
    assert dist.max() < 6.0


def test_project_needle_matches_opencv():
    k = _k(300)
    ext = np.eye(4)
    ext[:3, :3] = cv2.Rodrigues(np.array([0.05, -0.1, 0.02]))[0]
    ext[:3, 3] = [-0.005, 0.001, 0.0]
    pose = _pose()
    proj = project_needle(pose, k, ext, RADIUS_M, ARC_RAD, num=20)
    ref, centre = _cv_points(pose, k, ext, np.linspace(0, ARC_RAD, 20))
    np.testing.assert_allclose(proj["arc"], ref, atol=1e-9)
    np.testing.assert_allclose(proj["tail"], ref[0], atol=1e-9)
    np.testing.assert_allclose(proj["tip"], ref[-1], atol=1e-9)
    np.testing.assert_allclose(proj["centre"], centre, atol=1e-9)


def test_rgb_order_and_detections_and_label():
    size = 256
    k = _k(size)
    pose = _pose(q=(0.0, 0.0, 0.0))
    image = np.full((size, size, 3), 40, dtype=np.uint8)
    out = draw_overlay(image, pose, k, np.eye(4), RADIUS_M, ARC_RAD)  # RGB by default
    tail, _ = _cv_points(pose, k, np.eye(4), np.array([0.0]))
    u, v = np.round(tail[0]).astype(int)
    assert _is(out[v, u], 0), out[v, u]  # red is channel 0 in RGB
    bgr = draw_overlay(image, pose, k, np.eye(4), RADIUS_M, ARC_RAD, color_order="bgr")
    assert _is(bgr[v, u], 2), bgr[v, u]

    det = {
        "tail": np.array([30.0, 30.0]),
        "tail_valid": True,
        "tip": np.array([200.0, 40.0]),
        "tip_valid": True,
        "body": np.array([[60.0, 200.0], [100.0, 220.0]]),
        "body_valid": np.array([True, False]),
    }
    out = draw_overlay(
        image, pose, k, np.eye(4), RADIUS_M, ARC_RAD, detections=det, label="t=3", color_order="bgr"
    )

    def yellowish(p):
        return p[1] > 120 and p[2] > 120 and p[0] < 90

    # Tail: hollow circle (ring yellow, centre untouched); tip: cross (centre yellow).
    assert not yellowish(out[30, 30]) and any(
        yellowish(out[30 + dy, 30 + dx]) for dy in range(-6, 7) for dx in range(-6, 7)
    )
    assert yellowish(out[40, 200])
    assert yellowish(out[200, 60])
    assert not np.any(out[205:236, 85:116] != 40), "invalid body point must not be drawn"
    assert np.any(out[2:20, 2:60] != 40), "label not drawn"


@pytest.mark.parametrize(
    "pose",
    [
        _pose(b=(0.0, 0.0, -0.05)),  # behind the camera
        _pose(b=(0.0, 0.0, 0.0)),  # straddling the camera plane
        _pose(b=(0.0, 0.0, 1e-7)),  # centre on the camera centre
        _pose(b=(50.0, -20.0, 0.1)),  # far outside the image
        _pose(b=(0.0, 0.0, 1e12)),  # absurdly far
        np.array([np.nan, 0, 0.1, 0, 0, 0]),
        np.array([0, 0, 0.1, np.inf, 0, 0]),
    ],
)
def test_degenerate_poses_do_not_crash(pose):
    image = np.zeros((64, 80, 3), dtype=np.uint8)
    det = {"tail": [np.nan, 5.0], "tip": [1e30, -1e30], "body": np.full((2, 2), np.inf)}
    out = draw_overlay(
        image, pose, _k(64), np.eye(4), RADIUS_M, ARC_RAD, detections=det, gt_pose=pose
    )
    assert out.shape == image.shape
    if not np.all(np.isfinite(pose)) or pose[2] < 0:
        assert not np.any(out), "nothing visible must be drawn"


def test_draw_overlay_errors():
    with pytest.raises(ValueError, match="image"):
        draw_overlay(np.zeros((4, 4, 3)), _pose(), _k(4), np.eye(4), RADIUS_M, ARC_RAD)
    with pytest.raises(ValueError, match="pose"):
        draw_overlay(np.zeros((4, 4, 3), np.uint8), np.zeros(5), _k(4), np.eye(4), 0.01, 2.0)
    with pytest.raises(ValueError, match="color_order"):
        draw_overlay(
            np.zeros((4, 4), np.uint8), _pose(), _k(4), np.eye(4), 0.01, 2.0, color_order="x"
        )


def _sequence_and_result(num_frames=6, size=64, seed=0):
    rng = np.random.default_rng(seed)
    k = _k(size)
    ext = np.stack([np.eye(4), np.eye(4)])
    ext[1, :3, 3] = [-0.005, 0.0, 0.0]
    gt = np.tile(_pose(b=(0.0, 0.0, 0.12)), (num_frames, 1))
    gt[:, 0] += np.linspace(0, 0.004, num_frames)
    est = gt + rng.normal(scale=[5e-4] * 3 + [0.02] * 3, size=gt.shape)
    tails = np.stack(
        [np.stack([project_needle(p, k, e, RADIUS_M, ARC_RAD)["tail"] for e in ext]) for p in gt]
    )
    seq = Sequence(
        intrinsics=np.stack([k, k]),
        extrinsics=ext,
        image_size=np.array([[size, size]] * 2),
        needle_radius=RADIUS_M,
        needle_arc=ARC_RAD,
        tail=tails,
        tail_valid=np.ones((num_frames, 2), bool),
        tip=tails + 5.0,
        tip_valid=np.ones((num_frames, 2), bool),
        body=np.repeat(tails[:, :, None] + 2.0, 3, axis=2),
        body_valid=np.ones((num_frames, 2, 3), bool),
        gt_pose=gt,
    )
    result = TrackResult(
        pose=est,
        pose_cov=np.tile(np.eye(6) * 1e-6, (num_frames, 1, 1)),
        ess=rng.uniform(100, 500, num_frames),
        log_evidence=rng.normal(size=num_frames),
        mode_weight=rng.uniform(0.5, 1.0, num_frames),
        resampled=np.ones(num_frames, bool),
        status=np.zeros(num_frames, np.int32),
        seconds_per_frame=1e-3,
        model="pt+em",
        num_particles=500,
    )
    images = rng.integers(30, 90, size=(num_frames, 2, size, size, 3), dtype=np.uint8)
    return images, seq, result


def test_write_overlays_png_and_mp4(tmp_path):
    images, seq, result = _sequence_and_result()
    out = write_overlays(images, seq, result, tmp_path / "ov", camera=1, png_every=2, scale=4)
    assert out["warnings"] == []
    assert len(out["png"]) == 3
    assert out["frame_size"] == (256, 256)
    assert not [p for p in (tmp_path / "ov").iterdir() if p.name.startswith(".")], "temp files"
    # PNG content: green along the (upscaled) projection of the estimate in camera 1.
    png = cv2.imread(out["png"][1])
    assert png.shape == (256, 256, 3)
    k4 = np.diag([4.0, 4.0, 1.0]) @ seq.intrinsics[1]
    k4[:2, 2] += 1.5
    arc, _ = _cv_points(result.pose[2], k4, seq.extrinsics[1], np.linspace(0.3, 2.0, 8))
    greens = [_is(png[v, u], 1, margin=50, low=120) for u, v in np.round(arc).astype(int)]
    assert np.mean(greens) >= 0.75, greens
    # The video reads back with the right frame count and size.
    cap = cv2.VideoCapture(out["mp4"])
    assert cap.isOpened()
    frames = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        assert frame.shape == (256, 256, 3)
        frames += 1
    cap.release()
    assert frames == images.shape[0]


def test_write_overlays_options_and_errors(tmp_path):
    images, seq, result = _sequence_and_result(num_frames=3)
    out = write_overlays(images, seq, result, tmp_path, png_every=0, mp4=False, scale=1)
    assert out == {"png": [], "mp4": None, "frame_size": (64, 64), "warnings": []}
    with pytest.raises(ValueError, match="camera"):
        write_overlays(images, seq, result, tmp_path, camera=2)
    with pytest.raises(ValueError, match="images"):
        write_overlays(images[:2], seq, result, tmp_path)
    with pytest.raises(ValueError, match="scale"):
        write_overlays(images, seq, result, tmp_path, scale=0)


def test_plot_tracking(tmp_path):
    pytest.importorskip("matplotlib")
    images, seq, result = _sequence_and_result(num_frames=8)
    path = plot_tracking(result, seq, tmp_path / "track.png")
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 300
    # Without ground truth: two panels only, so a shorter figure.
    img2 = cv2.imread(str(plot_tracking(result, seq._replace(gt_pose=None), tmp_path / "b.png")))
    assert img2.shape[0] < img.shape[0]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
