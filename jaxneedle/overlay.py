"""Tracking overlays, overlay videos and tracking plots (host side, NumPy/OpenCV).

The overlay follows the paper's Fig. 1: the tracked needle body is a green curve,
the tracked tail (the end attached to the thread) a red dot, the tracked circle
centre a blue dot.  Detections are drawn in yellow (tail: circle, tip: cross, body
points: small diagonal crosses), the ground truth, when known, as a thin dashed
white curve.

Projection here is a self-contained float64 pinhole model (``cv2.Rodrigues`` for the
rotation); points behind a camera are dropped and segments are clipped before they
are rasterised, so no pose can make the drawing fail.
"""

from __future__ import annotations

import math
import os
import secrets
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from jaxneedle.contract import Sequence, TrackResult, validate_result, validate_sequence

__all__ = ["draw_overlay", "plot_tracking", "project_needle", "write_overlays"]

# Colours as (B, G, R); draw_overlay swaps them for RGB images (color_order="rgb").
GREEN = (0, 255, 0)
RED = (0, 0, 255)
BLUE = (255, 0, 0)
YELLOW = (0, 255, 255)
WHITE = (255, 255, 255)
BLACK = (0, 0, 0)

_Z_MIN_M = 1e-6  # points closer to (or behind) the camera plane are not drawn
_SHIFT = 4  # fractional bits of cv2 drawing coordinates (1/16 px)
_ARC_SAMPLES = 96


def _pose_rt(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    pose = np.asarray(pose, dtype=np.float64).reshape(-1)
    if pose.shape != (6,):
        raise ValueError(f"pose: expected shape (6,), got {pose.shape}")
    if not np.all(np.isfinite(pose)):
        return None
    rot = cv2.Rodrigues(pose[3:].reshape(3, 1))[0]
    return rot, pose[:3]


def _project(points_ref: np.ndarray, intrinsics: np.ndarray, extrinsics_c: np.ndarray):
    """Pinhole projection of (N, 3) reference-frame points; NaN rows behind the camera."""
    cam = points_ref @ extrinsics_c[:3, :3].T + extrinsics_c[:3, 3]
    z = cam[:, 2]
    ok = np.isfinite(z) & (z > _Z_MIN_M)
    uvw = cam @ intrinsics.T
    with np.errstate(divide="ignore", invalid="ignore"):
        px = uvw[:, :2] / np.where(ok, uvw[:, 2], 1.0)[:, None]
    px[~ok] = np.nan
    return px


def project_needle(
    pose: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics_c: np.ndarray,
    radius_m: float,
    arc_rad: float,
    num: int = _ARC_SAMPLES,
) -> dict[str, np.ndarray]:
    """Project a needle pose into one camera (float64 NumPy reference).

    Args:
      pose: ``(6,)`` ``[b (m), q (axis-angle rad)]``, ``q`` the rotation ``R_ref_needle``.
      intrinsics: ``(3, 3)`` pinhole K.
      extrinsics_c: ``(4, 4)``, ``x_cam = T x_ref``.
      radius_m: needle radius.
      arc_rad: tail-to-tip arc.
      num: number of arc samples (tail first, tip last).

    Returns:
      ``{"arc": (num, 2), "tail": (2,), "tip": (2,), "centre": (2,)}`` pixels; NaN for
      points behind the camera or a non-finite pose.
    """
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    extrinsics_c = np.asarray(extrinsics_c, dtype=np.float64)
    if intrinsics.shape != (3, 3):
        raise ValueError(f"intrinsics: expected shape (3, 3), got {intrinsics.shape}")
    if extrinsics_c.shape != (4, 4):
        raise ValueError(f"extrinsics_c: expected shape (4, 4), got {extrinsics_c.shape}")
    rt = _pose_rt(pose)
    if rt is None:
        nan2 = np.full(2, np.nan)
        return {"arc": np.full((num, 2), np.nan), "tail": nan2, "tip": nan2, "centre": nan2}
    rot, b = rt
    angles = np.linspace(0.0, float(arc_rad), num)
    local = np.stack(
        [radius_m * np.cos(angles), radius_m * np.sin(angles), np.zeros_like(angles)], axis=-1
    )
    pts = np.concatenate([local @ rot.T + b, b[None]], axis=0)
    px = _project(pts, intrinsics, extrinsics_c)
    return {"arc": px[:num], "tail": px[0], "tip": px[num - 1], "centre": px[num]}


def _clip_segment(p0, p1, lo, hi):
    """Liang-Barsky clip of segment p0-p1 to the box [lo, hi]; None if outside."""
    t0, t1 = 0.0, 1.0
    d = p1 - p0
    for k in range(2):
        for p, q in ((-d[k], p0[k] - lo[k]), (d[k], hi[k] - p0[k])):
            if p == 0.0:
                if q < 0.0:
                    return None
                continue
            r = q / p
            if p < 0.0:
                if r > t1:
                    return None
                t0 = max(t0, r)
            else:
                if r < t0:
                    return None
                t1 = min(t1, r)
    return p0 + t0 * d, p0 + t1 * d


def _fixed(p: np.ndarray) -> tuple[int, int]:
    return int(round(p[0] * (1 << _SHIFT))), int(round(p[1] * (1 << _SHIFT)))


def _draw_polyline(img, pts, color, thickness, dash_px: float | None = None) -> None:
    h, w = img.shape[:2]
    margin = 4.0 * thickness + 2.0
    lo = np.array([-margin, -margin])
    hi = np.array([w - 1 + margin, h - 1 + margin])
    travelled = 0.0
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            continue
        seg_len = float(np.hypot(*(b - a)))
        if dash_px is not None:
            on = int(travelled // dash_px) % 2 == 0
            travelled += seg_len
            if not on:
                continue
        clipped = _clip_segment(a, b, lo, hi)
        if clipped is None:
            continue
        cv2.line(
            img,
            _fixed(clipped[0]),
            _fixed(clipped[1]),
            color,
            thickness,
            cv2.LINE_AA,
            _SHIFT,
        )


def _inside(p, img, margin: float) -> bool:
    h, w = img.shape[:2]
    return bool(
        np.all(np.isfinite(p))
        and -margin <= p[0] <= w - 1 + margin
        and -margin <= p[1] <= h - 1 + margin
    )


def _draw_dot(img, p, color, radius_px: int) -> None:
    if _inside(p, img, radius_px):
        cv2.circle(img, _fixed(p), radius_px << _SHIFT, color, -1, cv2.LINE_AA, _SHIFT)


def _draw_marker(img, p, color, kind: str, size_px: int) -> None:
    if not _inside(p, img, size_px):
        return
    if kind == "circle":
        cv2.circle(img, _fixed(p), size_px << _SHIFT, color, 1, cv2.LINE_AA, _SHIFT)
        return
    half = size_px / 2.0
    if kind == "cross":
        offsets = ((half, 0.0), (0.0, half))
    else:  # "x"
        offsets = ((half, half), (half, -half))
    for dx, dy in offsets:
        d = np.array([dx, dy])
        cv2.line(img, _fixed(p - d), _fixed(p + d), color, 1, cv2.LINE_AA, _SHIFT)


def _get(mapping: Any, *names: str):
    for name in names:
        if isinstance(mapping, Mapping):
            if name in mapping:
                return mapping[name]
        elif hasattr(mapping, name):
            return getattr(mapping, name)
    return None


def _detections_of(detections: Any) -> list[tuple[str, np.ndarray]]:
    """(kind, pixel) for every valid detection; kinds "circle" (tail), "cross", "x"."""
    out: list[tuple[str, np.ndarray]] = []
    for names, kind in ((("tail", "tail_px"), "circle"), (("tip", "tip_px"), "cross")):
        px = _get(detections, *names)
        valid = _get(detections, names[0] + "_valid")
        if px is None:
            continue
        px = np.asarray(px, dtype=np.float64).reshape(2)
        if valid is None or bool(np.asarray(valid)):
            out.append((kind, px))
    body = _get(detections, "body", "body_px")
    if body is not None:
        body = np.asarray(body, dtype=np.float64).reshape(-1, 2)
        valid = _get(detections, "body_valid")
        valid = (
            np.ones(len(body), dtype=bool)
            if valid is None
            else np.asarray(valid, dtype=bool).reshape(-1)
        )
        if valid.shape[0] != body.shape[0]:
            raise ValueError(
                f"detections: body_valid: expected shape ({body.shape[0]},), got {valid.shape}"
            )
        out.extend(("x", p) for p, v in zip(body, valid, strict=True) if v)
    return out


def draw_overlay(
    image: np.ndarray,
    pose: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics_c: np.ndarray,
    radius_m: float,
    arc_rad: float,
    *,
    detections: Mapping[str, Any] | Any | None = None,
    gt_pose: np.ndarray | None = None,
    label: str | None = None,
    color_order: str = "rgb",
    thickness_px: int | None = None,
) -> np.ndarray:
    """Draw the tracked needle (and optionally detections, ground truth, a label).

    Args:
      image: ``(H, W, 3)`` (or ``(H, W)`` grey) uint8 frame of camera c; not modified.
      pose: ``(6,)`` tracked pose ``[b (m), q (axis-angle rad)]``; a non-finite pose
        draws nothing.
      intrinsics: ``(3, 3)`` K of camera c, in the pixels of ``image``.
      extrinsics_c: ``(4, 4)`` reference -> camera c.
      radius_m: needle radius.
      arc_rad: tail-to-tip arc.
      detections: this camera's detections: a mapping (or object) with ``tail``,
        ``tip`` ``(2,)``, ``body`` ``(M, 2)`` pixels and ``tail_valid``, ``tip_valid``,
        ``body_valid`` masks (``tail_px`` / ``tip_px`` / ``body_px`` also accepted,
        as in `jaxneedle.detect.Detections`); missing masks mean valid.
      gt_pose: optional ``(6,)`` true pose, drawn as a thin dashed white curve.
      label: optional text, top left.
      color_order: the channel order of ``image``: ``"rgb"`` (jaxneedle's convention,
        as rendered by `jaxneedle.render`) or ``"bgr"`` (OpenCV's, e.g. ``cv2.imread``).
      thickness_px: curve thickness; default ``max(1, round(min(H, W) / 200))``.

    Returns:
      A new ``(H, W, 3)`` uint8 image.

    Example:
      >>> img = draw_overlay(
      ...     frame,
      ...     result.pose[t],
      ...     seq.intrinsics[0],
      ...     seq.extrinsics[0],
      ...     seq.needle_radius,
      ...     seq.needle_arc,
      ... )  # doctest: +SKIP
    """
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(
            f"image: expected an (H, W, 3) or (H, W) uint8 array, got {img.shape} {img.dtype}"
        )
    if color_order not in ("bgr", "rgb"):
        raise ValueError(f"color_order: expected 'bgr' or 'rgb', got {color_order!r}")
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    out = np.ascontiguousarray(out)
    h, w = out.shape[:2]

    def col(c):
        return c[::-1] if color_order == "rgb" else c

    thick = max(1, int(round(min(h, w) / 200.0))) if thickness_px is None else int(thickness_px)
    if thick < 1:
        raise ValueError(f"thickness_px: expected >= 1, got {thickness_px}")
    dot = thick + 1

    if gt_pose is not None:
        gt = project_needle(gt_pose, intrinsics, extrinsics_c, radius_m, arc_rad, 2 * _ARC_SAMPLES)
        _draw_polyline(out, gt["arc"], col(WHITE), 1, dash_px=3.0 * thick)
    proj = project_needle(pose, intrinsics, extrinsics_c, radius_m, arc_rad)
    _draw_polyline(out, proj["arc"], col(GREEN), thick)
    _draw_dot(out, proj["centre"], col(BLUE), dot)
    _draw_dot(out, proj["tail"], col(RED), dot)
    if detections is not None:
        size = 2 * dot + 2
        for kind, px in _detections_of(detections):
            _draw_marker(out, px, col(YELLOW), kind, size if kind != "x" else size - 2)
    if label:
        scale = max(0.3, min(h, w) / 700.0)
        org = (4, 4 + int(round(22 * scale)))
        for colour, width in ((col(BLACK), 3), (col(WHITE), 1)):
            cv2.putText(
                out, str(label), org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, width, cv2.LINE_AA
            )
    return out


# ----------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------


def _tmp_name(target: Path) -> Path:
    return target.parent / f".{target.stem}.{secrets.token_hex(6)}.tmp{target.suffix}"


def _write_png(path: Path, image: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"{path}: cv2.imencode failed")
    tmp = _tmp_name(path)
    try:
        with open(tmp, "wb") as handle:
            handle.write(buf.tobytes())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _upscale_intrinsics(k: np.ndarray, scale: int) -> np.ndarray:
    # Pixel centres: u' = s u + (s - 1) / 2 for an s-fold nearest-neighbour upscale.
    s = np.array([[scale, 0.0, (scale - 1) / 2.0], [0.0, scale, (scale - 1) / 2.0], [0, 0, 1]])
    return s @ k


def write_overlays(
    images: np.ndarray,
    sequence: Sequence,
    result: TrackResult,
    out_dir: str | os.PathLike,
    *,
    camera: int = 0,
    png_every: int = 1,
    mp4: bool = True,
    fps: float = 30.0,
    scale: int = 2,
    color_order: str = "rgb",
) -> dict[str, Any]:
    """Write overlay frames (PNG) and an overlay video (MP4) of one camera.

    Each frame shows the tracked pose (green arc, red tail, blue centre), that frame's
    detections (yellow), the ground truth if ``sequence.gt_pose`` is set (dashed white),
    and a label with the frame index, ESS and mode weight.  Frames are upscaled
    ``scale`` times (nearest neighbour, intrinsics and pixels mapped accordingly)
    before drawing so that small frames stay watchable.

    Args:
      images: ``(T, C, H, W, 3)`` uint8 frames (``(T, C, H, W)`` grey accepted).
      sequence: the tracked sequence (cameras, needle, detections, optional gt).
      result: the tracker's result for ``sequence``.
      out_dir: output folder (created if missing).
      camera: which camera to draw.
      png_every: write a PNG every this many frames (0: no PNGs).  PNGs are written
        atomically (temporary name, then ``os.replace``) as
        ``cam{camera}_frame_{t:05d}.png``.
      mp4: also write ``overlay_cam{camera}.mp4`` (every frame, fourcc ``mp4v``).
      fps: video frame rate.
      scale: integer upscale factor (>= 1).
      color_order: channel order of ``images``: ``"rgb"`` (the simulator's frames) or
        ``"bgr"``; the PNG / MP4 files get the true colours either way.

    Returns:
      ``{"png": [paths], "mp4": path or None, "frame_size": (w, h), "warnings": [str]}``;
      a video writer that cannot be opened gives ``"mp4": None`` and a warning.

    Raises:
      ValueError: inconsistent shapes, a bad camera index or option.
    """
    seq = validate_sequence(sequence)
    res = validate_result(result)
    imgs = np.asarray(images)
    if (
        imgs.dtype != np.uint8
        or imgs.ndim not in (4, 5)
        or (imgs.ndim == 5 and imgs.shape[-1] != 3)
    ):
        raise ValueError(
            f"images: expected a (T, C, H, W, 3) uint8 array, got {imgs.shape} {imgs.dtype}"
        )
    num_frames, num_cameras = imgs.shape[:2]
    if num_frames != seq.num_frames or num_cameras != seq.num_cameras:
        raise ValueError(
            f"images: expected (T, C) = ({seq.num_frames}, {seq.num_cameras}) from the "
            f"sequence, got ({num_frames}, {num_cameras})"
        )
    if res.pose.shape[0] != num_frames:
        raise ValueError(
            f"result: expected {num_frames} frames from the sequence, got {res.pose.shape[0]}"
        )
    if not 0 <= camera < num_cameras:
        raise ValueError(f"camera: expected an index in [0, {num_cameras}), got {camera}")
    if int(png_every) != png_every or png_every < 0:
        raise ValueError(f"png_every: expected an integer >= 0, got {png_every}")
    if int(scale) != scale or scale < 1:
        raise ValueError(f"scale: expected an integer >= 1, got {scale}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: expected a positive frame rate, got {fps}")
    if color_order not in ("bgr", "rgb"):
        raise ValueError(f"color_order: expected 'bgr' or 'rgb', got {color_order!r}")
    scale = int(scale)
    out = Path(os.fspath(out_dir))
    out.mkdir(parents=True, exist_ok=True)

    k = _upscale_intrinsics(seq.intrinsics[camera], scale)
    ext = seq.extrinsics[camera]
    off = (scale - 1) / 2.0
    height, width = imgs.shape[2] * scale, imgs.shape[3] * scale
    warnings: list[str] = []
    png_paths: list[str] = []

    writer = None
    tmp_video = None
    video_path = out / f"overlay_cam{camera}.mp4"
    if mp4:
        tmp_video = _tmp_name(video_path)
        writer = cv2.VideoWriter(
            str(tmp_video), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (width, height)
        )
        if not writer.isOpened():
            warnings.append(
                f"{video_path}: cv2.VideoWriter (mp4v) could not be opened; no video written"
            )
            writer.release()
            writer = None
            tmp_video.unlink(missing_ok=True)
    try:
        for t in range(num_frames):
            frame = imgs[t, camera]
            if frame.ndim == 2:
                frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
            elif color_order == "rgb":
                frame = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
            if scale > 1:
                frame = cv2.resize(frame, (width, height), interpolation=cv2.INTER_NEAREST)
            det = {
                "tail": seq.tail[t, camera] * scale + off,
                "tail_valid": seq.tail_valid[t, camera],
                "tip": seq.tip[t, camera] * scale + off,
                "tip_valid": seq.tip_valid[t, camera],
                "body": seq.body[t, camera] * scale + off,
                "body_valid": seq.body_valid[t, camera],
            }
            label = f"t={t}  ESS={res.ess[t]:.0f}  w={res.mode_weight[t]:.2f}"
            drawn = draw_overlay(
                frame,
                res.pose[t],
                k,
                ext,
                seq.needle_radius,
                seq.needle_arc,
                detections=det,
                gt_pose=None if seq.gt_pose is None else seq.gt_pose[t],
                label=label,
                color_order="bgr",
            )
            if png_every and t % png_every == 0:
                path = out / f"cam{camera}_frame_{t:05d}.png"
                _write_png(path, drawn)
                png_paths.append(str(path))
            if writer is not None:
                writer.write(drawn)
    except BaseException:
        if writer is not None:
            writer.release()
            tmp_video.unlink(missing_ok=True)
        raise
    mp4_path = None
    if writer is not None:
        writer.release()
        if tmp_video.is_file() and tmp_video.stat().st_size > 0:
            os.replace(tmp_video, video_path)
            mp4_path = str(video_path)
        else:
            tmp_video.unlink(missing_ok=True)
            warnings.append(f"{video_path}: the video writer produced no data; no video")
    return {"png": png_paths, "mp4": mp4_path, "frame_size": (width, height), "warnings": warnings}


def plot_tracking(result: TrackResult, sequence: Sequence, path: str | os.PathLike) -> Path:
    """Plot tracking diagnostics over time and save them as a PNG (atomically).

    Panels: position error (mm) and rotation error (deg) against ``sequence.gt_pose``
    when it is present, then the effective sample size (with the particle count) and
    the weight of the reported mode.  Needs matplotlib (imported here, Agg backend).

    Args:
      result: the tracker's result.
      sequence: the tracked sequence (for ``gt_pose``).
      path: output file name (``.png``); its folder must exist.

    Returns:
      The path written.

    Raises:
      ImportError: matplotlib is not installed.
      ValueError: frame counts differ.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError('plot_tracking needs matplotlib: pip install "jaxneedle[plot]"') from err
    from jaxneedle.metrics import position_error_m, rotation_error_rad

    res = validate_result(result)
    seq = validate_sequence(sequence)
    num_frames = res.pose.shape[0]
    if seq.num_frames != num_frames:
        raise ValueError(
            f"result: expected {seq.num_frames} frames from the sequence, got {num_frames}"
        )
    target = Path(os.fspath(path))
    if not target.parent.is_dir():
        raise ValueError(f"path: directory {str(target.parent)!r} does not exist")
    t = np.arange(num_frames)
    panels = []
    if seq.gt_pose is not None:
        panels.append(("position error (mm)", 1e3 * position_error_m(res.pose, seq.gt_pose)))
        panels.append(
            ("rotation error (deg)", np.degrees(rotation_error_rad(res.pose, seq.gt_pose)))
        )
    panels.append(("ESS", res.ess))
    panels.append(("mode weight", res.mode_weight))

    fig = Figure(figsize=(7.0, 1.8 * len(panels) + 0.6), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (name, values) in zip(axes, panels, strict=True):
        ax.plot(t, values, lw=1.2, color="tab:blue")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        if name == "ESS":
            ax.axhline(res.num_particles, color="0.5", lw=0.8, ls="--", label="N")
            ax.set_ylim(0, res.num_particles * 1.05)
            ax.legend(loc="lower right", fontsize=8)
        elif name == "mode weight":
            ax.set_ylim(-0.02, 1.02)
        bad = res.status != 0
        if np.any(bad):
            ax.plot(t[bad], values[bad], "x", color="tab:red", ms=4)
    axes[-1].set_xlabel("frame")
    fig.suptitle(f"{res.model}, N = {res.num_particles}")
    fig.tight_layout()
    tmp = _tmp_name(target)
    try:
        with open(tmp, "wb") as handle:
            fig.savefig(handle, format="png")
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return target
