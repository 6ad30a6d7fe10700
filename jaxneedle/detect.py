"""A classical needle detector for rendered endoscope frames (host side, NumPy/OpenCV).

`detect` finds the suture needle in one colour frame and reports what the tracker's
point observation models consume: the tail (the end attached to the thread), the
tip, and ``num_body`` points on the body (place on the arc unknown).  The pipeline:

1. *Needle score*: ``2 min(R, G, B) - max(R, G, B)``, high for bright, unsaturated
   (metallic grey) pixels and low for saturated tissue, vessels and the thread.
2. *Segmentation*: pixels well above the image's median score seed connected
   components; the component with the largest integrated score that is long enough
   is the needle.  Its local core and background levels give a normalised coverage
   ``w in [0, 1]`` (0.5 is the needle's half-intensity boundary).
3. *Ordering*: geodesic distances (8-connected Dijkstra inside the mask) from one end
   give every pixel its place along the curve; coverage-weighted centroids of 1 px
   slices of that distance form a sub-pixel centreline, tail or tip first.
4. *Ends*: a quadratic fitted to each end of the centreline is extrapolated; along
   it the steepest fall of the needle level is the half-intensity edge of the round
   cap, and the end point lies half a line width inside it (the width: a low
   percentile of the cross-section widths, steepest rise to steepest fall).
5. *Tail vs tip*: the thread leaves the tail; pixels next to each end that are at
   least halfway from the tissue's colour to neutral grey in ``G - max(R, B)``
   ("greenness") but dark in the needle score are thread pixels.  The end with
   clearly more thread pixels is the tail; if neither end has, both are reported
   not valid (the identity is unknown) while the body points stay valid.
6. *Body points*: ``num_body`` centreline points at arc-length fractions
   ``k / (num_body + 1)`` between the two ends.

Anything not found is returned with ``valid = False``; no input image raises except
one of the wrong shape or dtype.
"""

from __future__ import annotations

import heapq
import math
import time
from typing import Any, NamedTuple

import cv2
import numpy as np

from jaxneedle.contract import Sequence, validate_sequence

__all__ = [
    "Detections",
    "DetectorParams",
    "detect",
    "detect_sequence",
    "detection_errors",
    "measure_detector",
]


class Detections(NamedTuple):
    """Detections in one camera frame (pixels in OpenCV's convention)."""

    tail_px: np.ndarray  # (2,) float64; (0, 0) when not valid
    tail_valid: bool
    tip_px: np.ndarray  # (2,) float64; (0, 0) when not valid
    tip_valid: bool
    body_px: np.ndarray  # (M, 2) float64; (0, 0) rows when not valid
    body_valid: np.ndarray  # (M,) bool


class DetectorParams(NamedTuple):
    """Tuning of `detect`; the defaults suit `jaxneedle.render` frames of any size."""

    #: Seed pixels: needle score at least this far above the image's median score
    #: (intensity levels of ``2 min - max``).
    seed_contrast: float = 80.0
    #: Minimum needle length along the centreline, in line widths.
    min_length_widths: float = 3.0
    #: Thread search disc radius around each end, in line widths.
    thread_radius_widths: float = 3.0
    #: Minimum number of thread pixels at the tail (scaled by (width / 4 px)^2).
    min_thread_px: float = 3.0
    #: The tail needs more than this factor times the other end's thread pixels.
    thread_ratio: float = 2.0
    #: Ends closer than this (px) to the image border are not valid (cut off).
    border_px: float = 1.5


def _empty(num_body: int) -> Detections:
    return Detections(
        np.zeros(2), False, np.zeros(2), False, np.zeros((num_body, 2)), np.zeros(num_body, bool)
    )


def _geodesic(mask_idx: np.ndarray, shape: tuple[int, int], source: int) -> np.ndarray:
    """Dijkstra distances (8-connected, 1 / sqrt 2 steps) from pixel ``source``.

    ``mask_idx`` (N, 2) are (row, col) of the graph's pixels; returns (N,) distances
    (inf where unreachable).
    """
    h, w = shape
    index = -np.ones(shape, np.int64)
    index[mask_idx[:, 0], mask_idx[:, 1]] = np.arange(mask_idx.shape[0])
    dist = np.full(mask_idx.shape[0], np.inf)
    dist[source] = 0.0
    heap = [(0.0, source)]
    steps = [
        (dr, dc, math.sqrt(2.0) if dr and dc else 1.0)
        for dr in (-1, 0, 1)
        for dc in (-1, 0, 1)
        if dr or dc
    ]
    while heap:
        d, i = heapq.heappop(heap)
        if d > dist[i]:
            continue
        r, c = mask_idx[i]
        for dr, dc, step in steps:
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w:
                j = index[rr, cc]
                if j >= 0 and d + step < dist[j]:
                    dist[j] = d + step
                    heapq.heappush(heap, (d + step, j))
    return dist


def _bilinear(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float image at (N, 2) (x, y) points; 0 outside."""
    h, w = img.shape
    x, y = pts[:, 0], pts[:, 1]
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    out = np.zeros(pts.shape[0])
    for dx, dy, wt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy)):
        xi, yi = x0 + dx, y0 + dy
        ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        out[ok] += wt[ok] * img[yi[ok], xi[ok]]
    xi, yi = x0 + 1, y0 + 1
    ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out[ok] += (fx * fy)[ok] * img[yi[ok], xi[ok]]
    return out


def _arclength(pts: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])


def _interp_curve(pts: np.ndarray, s: np.ndarray, at: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(at, s, pts[:, 0]), np.interp(at, s, pts[:, 1])], axis=-1)


def _curve_frame(centre: np.ndarray, s: np.ndarray, at: np.ndarray):
    """Points, unit tangents and unit normals of a polyline at arc lengths ``at``."""
    pts = _interp_curve(centre, s, at)
    delta = 1.0
    tan = _interp_curve(centre, s, at + delta) - _interp_curve(centre, s, at - delta)
    tan /= np.maximum(np.linalg.norm(tan, axis=-1, keepdims=True), 1e-9)
    return pts, tan, np.stack([-tan[:, 1], tan[:, 0]], axis=-1)


def _steepest(prof: np.ndarray, step: float, falling: bool) -> float | None:
    """Sub-pixel position (in samples) of the steepest rise or fall of a profile.

    The derivative is a central difference over ~0.5 px; its extremum is refined
    with a parabola through the three samples around it.
    """
    lag = max(1, int(round(0.25 / step)))
    if prof.size < 2 * lag + 3:
        return None
    deriv = (prof[2 * lag :] - prof[: -2 * lag]) / (2 * lag * step)
    if falling:
        deriv = -deriv
    k = int(np.argmax(deriv))
    if deriv[k] <= 0:
        return None
    frac = 0.0
    if 0 < k < deriv.size - 1:
        a, b, c = deriv[k - 1], deriv[k], deriv[k + 1]
        denom = a - 2 * b + c
        if denom < 0:
            frac = float(np.clip(0.5 * (a - c) / denom, -0.5, 0.5))
    return k + lag + frac


def _edge_width(level: np.ndarray, centre: np.ndarray, s: np.ndarray, width_px: float):
    """Median distance between the two steepest edges of mid-curve cross-sections.

    For an anti-aliased, slightly blurred line this is its full width at half
    maximum, and half of it is how far the round cap reaches past the end point.
    """
    total = float(s[-1])
    at = np.linspace(0.15 * total, 0.85 * total, 15)
    pts, _, normal = _curve_frame(centre, s, at)
    widths = _widths(level, pts, normal, width_px)
    return float(np.percentile(widths, _WIDTH_PCT)) if widths else width_px


def _widths(level: np.ndarray, pts: np.ndarray, normal: np.ndarray, width_px: float):
    """Distances between the steepest rise and fall of cross-sections at ``pts``."""
    step = 0.1
    offs = np.arange(-2.0 * width_px - 2.0, 2.0 * width_px + 2.0 + 1e-9, step)
    widths = []
    for p, n in zip(pts, normal, strict=True):
        prof = _bilinear(level, p + offs[:, None] * n)
        k = int(np.argmax(prof))
        rise = _steepest(prof[: k + 1], step, falling=False)
        fall = _steepest(prof[k:], step, falling=True)
        if rise is not None and fall is not None:
            widths.append((k + fall - rise) * step)
    return widths


#: The end quadratics are fitted to the centreline between these arc lengths (in line
#: widths) from the end: the first half width sits in the round cap, biased inwards.
_FIT_LO, _FIT_HI = 0.5, 3.0
#: Percentile of the cross-section widths taken as the cap diameter: rasterised lines
#: are wider along diagonals and in the highlight, the cap is not.
_WIDTH_PCT = 10


def _refine_end(
    centre: np.ndarray, s: np.ndarray, level: np.ndarray, width_px: float, fwhm_px: float
) -> np.ndarray:
    """Sub-pixel end of the centreline's ``s = 0`` end.

    Quadratics x(s), y(s) fitted to the centreline within ~3 widths of the end are
    extrapolated past it; along them the needle level (max over a narrow normal
    window) falls to the background; its steepest fall is the half-intensity edge of
    the round cap, and the end is that edge less half the line width.
    """
    near = (s >= _FIT_LO * width_px) & (s <= max(_FIT_HI * width_px, 4.0))
    if np.count_nonzero(near) < 3:
        near = np.arange(s.size) < min(s.size, 3)
    deg = 2 if np.count_nonzero(near) >= 5 else 1
    cx = np.polyfit(s[near], centre[near, 0], deg)
    cy = np.polyfit(s[near], centre[near, 1], deg)
    step = 0.1
    ts = np.arange(min(2.0 * width_px, s[near][-1]), -(2.5 * width_px + 3.0), -step)
    px = np.stack([np.polyval(cx, ts), np.polyval(cy, ts)], axis=-1)
    tangent = np.stack([np.polyval(np.polyder(cx), ts), np.polyval(np.polyder(cy), ts)], -1)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=-1, keepdims=True), 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1)
    offsets = np.linspace(-0.3 * fwhm_px, 0.3 * fwhm_px, 5)
    prof = np.max(np.stack([_bilinear(level, px + o * normal) for o in offsets], axis=0), axis=0)
    edge = _steepest(prof, step, falling=True)
    cross = ts[-1] if edge is None else ts[0] - edge * step
    t_end = cross + 0.5 * fwhm_px
    return np.array([np.polyval(cx, t_end), np.polyval(cy, t_end)])


def detect(
    image: np.ndarray,
    num_body: int = 3,
    *,
    color_order: str = "rgb",
    params: DetectorParams | None = None,
) -> Detections:
    """Detect the needle's tail, tip and body points in one colour frame.

    Args:
      image: ``(H, W, 3)`` uint8 frame (the simulator renders RGB; pass
        ``color_order="bgr"`` for frames read with ``cv2.imread``).
      num_body: M >= 0 body points to report.
      color_order: ``"rgb"`` or ``"bgr"``.
      params: a `DetectorParams`; default ``DetectorParams()``.

    Returns:
      `Detections`; everything not found is ``valid = False`` with (0, 0) pixels.

    Raises:
      ValueError: ``image`` not an (H, W, 3) uint8 array, or a bad option.

    Example:
      >>> sim = simulate(scene="paper", num_frames=1, render=True)  # doctest: +SKIP
      >>> det = detect(sim.images[0, 0])  # doctest: +SKIP
      >>> det.tail_valid, det.tail_px  # doctest: +SKIP
      (True, array([143.2, 115.5]))
    """
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image: expected an (H, W, 3) uint8 array, got {img.shape} {img.dtype}")
    if isinstance(num_body, bool) or int(num_body) != num_body or num_body < 0:
        raise ValueError(f"num_body: expected an int >= 0, got {num_body!r}")
    if color_order not in ("rgb", "bgr"):
        raise ValueError(f"color_order: expected 'rgb' or 'bgr', got {color_order!r}")
    p = DetectorParams() if params is None else params
    num_body = int(num_body)
    h, w = img.shape[:2]
    rgb = img.astype(np.float32)
    if color_order == "bgr":
        rgb = rgb[..., ::-1]
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    red_blue_max = np.maximum(r, b)
    lo = np.minimum(np.minimum(r, b), g)
    hi = np.maximum(red_blue_max, g)
    score = 2.0 * lo - hi
    green = g - red_blue_max

    base = float(np.median(score))
    seeds = (score > base + p.seed_contrast).astype(np.uint8)
    if not np.any(seeds):
        return _empty(num_body)
    num, labels, stats, _ = cv2.connectedComponentsWithStats(seeds, connectivity=8)
    sums = np.bincount(labels.ravel(), weights=(score - base).ravel(), minlength=num)
    sums[0] = -np.inf
    order = np.argsort(-sums)

    for lab in order[: min(5, num - 1)]:
        # Work in a window around the candidate (ring, halo and thread search fit).
        x, y, bw, bh = (int(v) for v in stats[lab, :4])
        pad = 24 + max(bw, bh) // 2
        x0, y0 = max(0, x - pad), max(0, y - pad)
        x1, y1 = min(w, x + bw + pad), min(h, y + bh + pad)
        win = (slice(y0, y1), slice(x0, x1))
        found = _needle_from_seed(
            labels[win] == lab, score[win], green[win], num_body, p, (h, w), (x0, y0)
        )
        if found is not None:
            return found
    return _empty(num_body)


def _needle_from_seed(
    seed: np.ndarray,
    score: np.ndarray,
    green: np.ndarray,
    num_body: int,
    p: DetectorParams,
    image_shape: tuple[int, int],
    origin: tuple[int, int],
) -> Detections | None:
    """The needle grown from one seed component, in a window at ``origin`` (x, y)."""
    shape = seed.shape
    h, w = shape
    img_h, img_w = image_shape
    ox, oy = origin
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    seed_u8 = seed.astype(np.uint8)
    # Local levels: core = upper quartile of the seed, background = ring median.
    core = float(np.percentile(score[seed], 75))
    grown = cv2.dilate(seed_u8, kernel, iterations=3)
    ring = cv2.dilate(seed_u8, kernel, iterations=8).astype(bool) & ~grown.astype(bool)
    if not np.any(ring):
        return None
    bg = float(np.median(score[ring]))
    if core - bg <= 1.0:
        return None
    weight = np.clip((score - bg) / (core - bg), 0.0, 1.0).astype(np.float64)
    # The needle: half-coverage pixels connected to the seed (within a small halo).
    mask = (weight >= 0.5) & grown.astype(bool)
    num, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if num < 2:
        return None
    touched = np.bincount(labels[seed & mask], minlength=num)
    touched[0] = 0
    mask = labels == int(np.argmax(touched))
    idx = np.argwhere(mask)  # (N, 2) row, col
    if idx.shape[0] < 4:
        return None

    # Order along the curve: farthest pixel from an arbitrary one is an end.
    d0 = _geodesic(idx, shape, 0)
    a = int(np.argmax(np.where(np.isfinite(d0), d0, -1.0)))
    da = _geodesic(idx, shape, a)
    length_geo = float(np.max(da[np.isfinite(da)]))
    wts = weight[idx[:, 0], idx[:, 1]]
    # Line width ~ coverage per unit length in the middle of the curve.
    mid = (da > 0.25 * length_geo) & (da < 0.75 * length_geo)
    width_px = float(np.sum(wts[mid]) / max(0.5 * length_geo, 1.0)) if np.any(mid) else 1.0
    width_px = float(np.clip(width_px, 1.0, max(1.0, 0.25 * length_geo)))
    if length_geo < p.min_length_widths * width_px:
        return None

    bins = np.floor(da).astype(np.int64)
    nb = int(bins.max()) + 1
    wsum = np.bincount(bins, weights=wts, minlength=nb)
    xs = np.bincount(bins, weights=wts * idx[:, 1], minlength=nb)
    ys = np.bincount(bins, weights=wts * idx[:, 0], minlength=nb)
    keep = wsum > 0
    centre = np.stack([xs[keep] / wsum[keep], ys[keep] / wsum[keep]], axis=-1)
    if centre.shape[0] < 3:
        return None
    # Light smoothing of the centroid chain (the ends are refined separately).
    if centre.shape[0] >= 5:
        sm = centre.copy()
        sm[1:-1] = 0.25 * centre[:-2] + 0.5 * centre[1:-1] + 0.25 * centre[2:]
        centre = sm
    s = _arclength(centre)

    level = (score - bg) / (core - bg)
    fwhm_px = _edge_width(level, centre, s, width_px)
    end_a = _refine_end(centre, s, level, width_px, fwhm_px)
    rev = centre[::-1]
    end_b = _refine_end(rev, _arclength(rev), level, width_px, fwhm_px)
    # Full centreline from end A to end B.
    curve = np.vstack([end_a, centre, end_b])
    cs = _arclength(curve)
    total = float(cs[-1])

    def at_border(pt):
        return not (
            p.border_px <= pt[0] + ox <= img_w - 1 - p.border_px
            and p.border_px <= pt[1] + oy <= img_h - 1 - p.border_px
        )

    ends = [end_a, end_b]
    cut = [at_border(end_a), at_border(end_b)]

    # Thread evidence next to each end: greener than halfway from tissue to grey.
    needle_zone = cv2.dilate(mask.astype(np.uint8), kernel, iterations=1).astype(bool)
    green_bg = float(np.median(green[ring]))
    thread_like = (green > 0.5 * green_bg) & (weight < 0.5) & ~needle_zone
    radius = p.thread_radius_widths * width_px
    yy, xx = np.mgrid[0:h, 0:w]
    counts = []
    for end, other in ((end_a, curve[min(3, len(curve) - 1)]), (end_b, curve[-min(4, len(curve))])):
        out_dir = end - other
        out_dir = out_dir / max(np.linalg.norm(out_dir), 1e-9)
        c = end + out_dir * width_px
        disc = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= radius**2
        counts.append(int(np.count_nonzero(thread_like & disc)))
    need = p.min_thread_px * max(1.0, (width_px / 4.0) ** 2)
    tail_end = None
    if counts[0] >= need and counts[0] > p.thread_ratio * counts[1]:
        tail_end = 0
    elif counts[1] >= need and counts[1] > p.thread_ratio * counts[0]:
        tail_end = 1

    out = _empty(num_body)
    tail_px, tail_valid, tip_px, tip_valid = out.tail_px, False, out.tip_px, False
    if tail_end is not None:
        tip_end = 1 - tail_end
        if not cut[tail_end]:
            tail_px, tail_valid = ends[tail_end], True
        if not cut[tip_end]:
            tip_px, tip_valid = ends[tip_end], True
    # Body points at even arc-length fractions (tail side first when known).
    fracs = np.arange(1, num_body + 1) / (num_body + 1)
    if tail_end == 1:
        fracs = 1.0 - fracs
    body = _interp_curve(curve, cs, fracs * total) if num_body else np.zeros((0, 2))
    body_valid = np.ones(num_body, bool)
    if any(cut):
        # A cut-off needle: keep only body points away from the image border.
        body_valid = np.array([not at_border(b) for b in body], bool).reshape(num_body)
    body = np.where(body_valid[:, None], body, 0.0)
    shift = np.array([ox, oy], np.float64)
    return Detections(
        np.asarray(tail_px, np.float64) + shift if tail_valid else np.zeros(2),
        bool(tail_valid),
        np.asarray(tip_px, np.float64) + shift if tip_valid else np.zeros(2),
        bool(tip_valid),
        np.where(body_valid[:, None], body + shift, 0.0),
        body_valid,
    )


def detect_sequence(
    images: np.ndarray,
    template: Sequence,
    *,
    color_order: str = "rgb",
    params: DetectorParams | None = None,
) -> Sequence:
    """Run `detect` on every frame and camera; return ``template`` with new detections.

    Args:
      images: ``(T, C, H, W, 3)`` uint8 frames matching ``template``.
      template: a `Sequence` giving cameras, needle, actions, ground truth, and M
        (``template.num_body``); its detections are replaced.
      color_order: ``"rgb"`` (the simulator's frames) or ``"bgr"``.
      params: a `DetectorParams`.

    Returns:
      A validated copy of ``template`` with tail / tip / body from the images.

    Raises:
      ValueError: shapes of ``images`` and ``template`` disagree.
    """
    seq = validate_sequence(template)
    imgs = np.asarray(images)
    if imgs.dtype != np.uint8 or imgs.ndim != 5 or imgs.shape[-1] != 3:
        raise ValueError(
            f"images: expected a (T, C, H, W, 3) uint8 array, got {imgs.shape} {imgs.dtype}"
        )
    num_frames, num_cameras = imgs.shape[:2]
    if (num_frames, num_cameras) != (seq.num_frames, seq.num_cameras):
        raise ValueError(
            f"images: expected (T, C) = ({seq.num_frames}, {seq.num_cameras}) from the "
            f"template, got ({num_frames}, {num_cameras})"
        )
    for c in range(num_cameras):
        if tuple(seq.image_size[c]) != (imgs.shape[3], imgs.shape[2]):
            raise ValueError(
                f"images: camera {c}: frames are {imgs.shape[3]}x{imgs.shape[2]} (W x H) but "
                f"the template's image_size is {seq.image_size[c, 0]}x{seq.image_size[c, 1]}"
            )
    m = seq.num_body
    tail = np.zeros((num_frames, num_cameras, 2))
    tip = np.zeros((num_frames, num_cameras, 2))
    body = np.zeros((num_frames, num_cameras, m, 2))
    tail_valid = np.zeros((num_frames, num_cameras), bool)
    tip_valid = np.zeros((num_frames, num_cameras), bool)
    body_valid = np.zeros((num_frames, num_cameras, m), bool)
    for t in range(num_frames):
        for c in range(num_cameras):
            det = detect(imgs[t, c], m, color_order=color_order, params=params)
            tail[t, c], tail_valid[t, c] = det.tail_px, det.tail_valid
            tip[t, c], tip_valid[t, c] = det.tip_px, det.tip_valid
            body[t, c], body_valid[t, c] = det.body_px, det.body_valid
    return validate_sequence(
        seq._replace(
            tail=tail,
            tail_valid=tail_valid,
            tip=tip,
            tip_valid=tip_valid,
            body=body,
            body_valid=body_valid,
        )
    )


# ----------------------------------------------------------------------------------------
# Accuracy on simulated sequences
# ----------------------------------------------------------------------------------------


def _arc_px(k, ext, radius_m, arc_rad, pose, num):
    rot = cv2.Rodrigues(np.asarray(pose[3:], np.float64).reshape(3, 1))[0]
    ang = np.linspace(0.0, arc_rad, num)
    local = np.stack([radius_m * np.cos(ang), radius_m * np.sin(ang), 0 * ang], -1)
    cam = (local @ rot.T + pose[:3]) @ ext[:3, :3].T + ext[:3, 3]
    uvw = cam @ k.T
    return uvw[:, :2] / uvw[:, 2:3]


def _point_to_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N,) distances from (N, 2) points to a (K, 2) polyline."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.einsum("nkd,kd->nk", points[:, None] - a[None], ab) / np.maximum(
        np.einsum("kd,kd->k", ab, ab), 1e-12
    )
    t = np.clip(t, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None] - closest, axis=-1), axis=1)


def detection_errors(detected: Sequence, gt_pose: np.ndarray) -> dict[str, np.ndarray]:
    """Per-detection errors of ``detected`` against the noise-free projections of ``gt_pose``.

    Returns ``tail_err_px`` / ``tip_err_px`` (T, C) distances to the true tail / tip (NaN
    where not detected), ``swapped`` (T, C) bool (the detected tail is nearer the true
    tip than the true tail), ``body_err_px`` (T, C, M) distances to the true projected
    arc (NaN where not detected).
    """
    seq = validate_sequence(detected)
    num_frames, num_cameras, m = seq.num_frames, seq.num_cameras, seq.num_body
    tail_err = np.full((num_frames, num_cameras), np.nan)
    tip_err = np.full((num_frames, num_cameras), np.nan)
    swapped = np.zeros((num_frames, num_cameras), bool)
    body_err = np.full((num_frames, num_cameras, m), np.nan)
    for t in range(num_frames):
        for c in range(num_cameras):
            arc = _arc_px(
                seq.intrinsics[c],
                seq.extrinsics[c],
                seq.needle_radius,
                seq.needle_arc,
                gt_pose[t],
                512,
            )
            true_tail, true_tip = arc[0], arc[-1]
            if seq.tail_valid[t, c]:
                tail_err[t, c] = np.linalg.norm(seq.tail[t, c] - true_tail)
                swapped[t, c] = np.linalg.norm(seq.tail[t, c] - true_tip) < tail_err[t, c]
            if seq.tip_valid[t, c]:
                tip_err[t, c] = np.linalg.norm(seq.tip[t, c] - true_tip)
                swapped[t, c] |= np.linalg.norm(seq.tip[t, c] - true_tail) < tip_err[t, c]
            v = seq.body_valid[t, c]
            if np.any(v):
                body_err[t, c, v] = _point_to_polyline(seq.body[t, c, v], arc)
    return {
        "tail_err_px": tail_err,
        "tip_err_px": tip_err,
        "swapped": swapped,
        "body_err_px": body_err,
    }


def measure_detector(
    num_sequences: int = 4,
    frames: int = 25,
    seed: int = 0,
    *,
    scene: str = "paper",
    num_body: int = 3,
) -> dict[str, Any]:
    """Accuracy and detection rate of `detect` on rendered simulator sequences.

    Sequences alternate ``static`` / ``moving`` motion with seeds ``seed, seed + 1, ...``;
    errors are measured against the noise-free projections of the true pose (tail /
    tip: point distance; body points: distance to the true projected arc).

    Args:
      num_sequences: number of simulated sequences.
      frames: frames per sequence.
      seed: first seed.
      scene: simulator scene.
      num_body: body points per frame.

    Returns:
      A dict of floats: ``num_detections`` (frames x cameras), ``tail_rate``,
      ``tip_rate``, ``body_rate`` (fraction valid), ``swap_rate`` (among frames with a
      valid tail or tip), ``tail_median_px``, ``tail_p90_px``, ``tip_median_px``,
      ``tip_p90_px``, ``endpoint_median_px`` (tail and tip together), ``body_median_px``,
      ``body_p90_px``, ``seconds_per_image``.
    """
    from jaxneedle.simulator import simulate

    if int(num_sequences) < 1 or int(frames) < 1:
        raise ValueError(
            f"num_sequences, frames: expected ints >= 1, got {num_sequences}, {frames}"
        )
    tails, tips, swaps, bodies, has_end = [], [], [], [], []
    tail_ok, tip_ok, body_ok = [], [], []
    seconds, count = 0.0, 0
    for i in range(int(num_sequences)):
        motion = "static" if i % 2 == 0 else "moving"
        sim = simulate(
            scene=scene,
            motion=motion,
            num_frames=int(frames),
            sigma_px=1.0,
            seed=int(seed) + i,
            num_body=num_body,
            render=True,
        )
        start = time.perf_counter()
        det = detect_sequence(sim.images, sim.sequence)
        seconds += time.perf_counter() - start
        count += sim.images.shape[0] * sim.images.shape[1]
        err = detection_errors(det, sim.sequence.gt_pose)
        tails.append(err["tail_err_px"].ravel())
        tips.append(err["tip_err_px"].ravel())
        swaps.append(err["swapped"].ravel())
        bodies.append(err["body_err_px"].ravel())
        has_end.append((det.tail_valid | det.tip_valid).ravel())
        tail_ok.append(det.tail_valid.ravel())
        tip_ok.append(det.tip_valid.ravel())
        body_ok.append(det.body_valid.ravel())
    tails_a, tips_a, bodies_a = (np.concatenate(x) for x in (tails, tips, bodies))
    swaps_a, has_end_a = np.concatenate(swaps), np.concatenate(has_end)
    ends = np.concatenate([tails_a, tips_a])

    def pct(x, q):
        x = x[np.isfinite(x)]
        return float(np.percentile(x, q)) if x.size else float("nan")

    return {
        "num_detections": int(count),
        "tail_rate": float(np.mean(np.concatenate(tail_ok))),
        "tip_rate": float(np.mean(np.concatenate(tip_ok))),
        "body_rate": float(np.mean(np.concatenate(body_ok))),
        "swap_rate": float(np.mean(swaps_a[has_end_a])) if np.any(has_end_a) else float("nan"),
        "tail_median_px": pct(tails_a, 50),
        "tail_p90_px": pct(tails_a, 90),
        "tip_median_px": pct(tips_a, 50),
        "tip_p90_px": pct(tips_a, 90),
        "endpoint_median_px": pct(ends, 50),
        "body_median_px": pct(bodies_a, 50),
        "body_p90_px": pct(bodies_a, 90),
        "seconds_per_image": seconds / max(count, 1),
    }
