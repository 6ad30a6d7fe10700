"""The sequence / result file contract (host side, NumPy).

A *sequence* is what a detector produces (and the simulator writes); a *result* is
what the tracker writes.  Both are ``.npz`` files readable with
``allow_pickle=False``.  See README.md, section "The sequence contract".

Public functions:

- `validate_sequence`: checks every field of a `Sequence` and returns a normalised
  copy (float64 arrays, bool masks, int64 image sizes, Python floats); pixels that
  are NaN or infinite, or impossibly far out, become invalid (mask False, value 0.0).
- `load_sequence` / `save_sequence`: read / write a sequence ``.npz`` file.
- `validate_result`, `load_result` / `save_result`: the same for a `TrackResult`.

All writes are atomic (temporary file in the target directory, ``fsync``,
``os.replace``): a failed or interrupted write never leaves a partial file behind.
Every contract violation raises `ContractError` (a `ValueError`) whose message
starts with the offending key, or with ``path`` for problems with the file itself.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import secrets
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np


class Sequence(NamedTuple):
    """A needle-tracking sequence: cameras, needle, detections (NumPy, host side).

    C cameras, T frames, M body-point slots.  Pixels in OpenCV's convention.
    """

    intrinsics: np.ndarray  # (C, 3, 3) float64, pinhole K per camera
    extrinsics: np.ndarray  # (C, 4, 4) float64, x_cam = T @ x_ref
    image_size: np.ndarray  # (C, 2) int64, (width, height) px
    needle_radius: float  # metres, > 0
    needle_arc: float  # radians from tail to tip, in (0, 2 pi)
    tail: np.ndarray  # (T, C, 2) float64 px
    tail_valid: np.ndarray  # (T, C) bool
    tip: np.ndarray  # (T, C, 2) float64 px
    tip_valid: np.ndarray  # (T, C) bool
    body: np.ndarray  # (T, C, M, 2) float64 px, place on the arc unknown
    body_valid: np.ndarray  # (T, C, M) bool
    actions: np.ndarray | None = None  # (T, 6) [db (m), dq (axis-angle rad)]
    init_pose: np.ndarray | None = None  # (6,) prior mean for frame 0
    gt_pose: np.ndarray | None = None  # (T, 6) ground truth
    detection_image: np.ndarray | None = None  # (T, C, H, W) uint8, for `nccs`

    @property
    def num_frames(self) -> int:
        return int(self.tail.shape[0])

    @property
    def num_cameras(self) -> int:
        return int(self.intrinsics.shape[0])

    @property
    def num_body(self) -> int:
        return int(self.body.shape[2])


class TrackResult(NamedTuple):
    """What `jaxneedle.track` returns and `save_result` writes."""

    pose: np.ndarray  # (T, 6) [b (m), q (axis-angle rad)]
    pose_cov: np.ndarray  # (T, 6, 6) [position (m), left rotation perturbation (rad)]
    ess: np.ndarray  # (T,) effective sample size after the update
    log_evidence: np.ndarray  # (T,) log p(o_t | o_{1:t-1})
    mode_weight: np.ndarray  # (T,) posterior weight of the reported mode
    resampled: np.ndarray  # (T,) bool
    status: np.ndarray  # (T,) int32 bit flags, see jaxneedle.filter.STATUS_*
    seconds_per_frame: float  # measured after compilation
    model: str
    num_particles: int


# --------------------------------------------------------------------------------------
# Contract constants and the error type
# --------------------------------------------------------------------------------------

#: Keys a sequence file must contain.
REQUIRED_SEQUENCE_KEYS: tuple[str, ...] = (
    "intrinsics",
    "extrinsics",
    "image_size",
    "needle_radius",
    "needle_arc",
    "tail",
    "tail_valid",
    "tip",
    "tip_valid",
    "body",
    "body_valid",
)
#: Keys a sequence file may contain; an absent key means ``None``.
OPTIONAL_SEQUENCE_KEYS: tuple[str, ...] = ("actions", "init_pose", "gt_pose", "detection_image")
#: Keys of a result file (all required).
RESULT_KEYS: tuple[str, ...] = TrackResult._fields

_ROTATION_TOL = 1e-6  # orthonormality / determinant tolerance of extrinsic rotations
_ROW_TOL = 1e-9  # tolerance of the constant rows [0, 0, 1] of K and [0, 0, 0, 1] of T


class ContractError(ValueError):
    """A sequence or result violates the file contract.

    The message starts with the name of the offending key (or ``path`` for problems
    with the file itself), e.g. ``"intrinsics: expected shape (C, 3, 3), got (2, 3)"``.
    """


# --------------------------------------------------------------------------------------
# Field-level helpers
# --------------------------------------------------------------------------------------


def _shape_str(shape: tuple[Any, ...]) -> str:
    inner = ", ".join(str(s) for s in shape)
    return f"({inner},)" if len(shape) == 1 else f"({inner})"


def _as_array(name: str, value: Any) -> np.ndarray:
    """Converts ``value`` to an ndarray, refusing missing, object and non-numeric data."""
    if value is None:
        raise ContractError(f"{name}: missing required key")
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged nested lists and the like
        raise ContractError(f"{name}: cannot convert to an array ({exc})") from exc
    if arr.dtype.kind == "O":
        raise ContractError(f"{name}: expected a numeric array, got an object (pickled) array")
    if arr.dtype.kind not in "biuf":
        raise ContractError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    return arr


def _float_array(name: str, value: Any) -> np.ndarray:
    """A float64 C-contiguous copy; integer input is accepted, bool is not."""
    arr = _as_array(name, value)
    if arr.dtype.kind == "b":
        raise ContractError(f"{name}: expected a float array, got dtype bool")
    return np.array(arr, dtype=np.float64, order="C", copy=True)


def _bool_array(name: str, value: Any) -> np.ndarray:
    """A bool copy; integer 0/1 input is accepted, float is not."""
    arr = _as_array(name, value)
    if arr.dtype.kind in "iu":
        if not np.all((arr == 0) | (arr == 1)):
            raise ContractError(f"{name}: expected a bool array, got integers other than 0/1")
    elif arr.dtype.kind != "b":
        raise ContractError(f"{name}: expected a bool array, got dtype {arr.dtype}")
    return np.array(arr, dtype=bool, order="C", copy=True)


def _int_array(name: str, value: Any) -> np.ndarray:
    """An int64 copy; floats are accepted only when they hold exact integers."""
    arr = _as_array(name, value)
    if arr.dtype.kind == "b":
        raise ContractError(f"{name}: expected an integer array, got dtype bool")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise ContractError(f"{name}: expected integers, got non-integral floats")
        if arr.size and np.max(np.abs(arr)) > 2.0**53:
            raise ContractError(f"{name}: integer values out of range")
    elif arr.dtype.kind == "u" and arr.size and int(np.max(arr)) > np.iinfo(np.int64).max:
        raise ContractError(f"{name}: integer values out of range")
    return np.array(arr, dtype=np.int64, order="C", copy=True)


def _scalar(name: str, value: Any) -> float:
    """A finite Python float from a number or a 0-d array."""
    arr = _as_array(name, value)
    if arr.shape != ():
        raise ContractError(f"{name}: expected a scalar (shape ()), got {_shape_str(arr.shape)}")
    if arr.dtype.kind == "b":
        raise ContractError(f"{name}: expected a float, got dtype bool")
    out = float(arr)
    if not np.isfinite(out):
        raise ContractError(f"{name}: expected a finite value, got {out}")
    return out


def _match_shape(
    name: str, arr: np.ndarray, pattern: tuple[str | int, ...], dims: dict[str, int]
) -> None:
    """Checks ``arr.shape`` against a symbolic pattern, binding new symbols into ``dims``."""
    ok = arr.ndim == len(pattern)
    bound: dict[str, int] = {}
    if ok:
        for sym, size in zip(pattern, arr.shape, strict=True):
            if isinstance(sym, int):
                ok = ok and size == sym
            elif sym in dims:
                ok = ok and size == dims[sym]
            elif sym in bound:
                ok = ok and size == bound[sym]
            else:
                bound[sym] = int(size)
    if not ok:
        known = ", ".join(f"{s}={dims[s]}" for s in pattern if isinstance(s, str) and s in dims)
        given = f" with {known}" if known else ""
        raise ContractError(
            f"{name}: expected shape {_shape_str(pattern)}{given}, got {_shape_str(arr.shape)}"
        )
    dims.update(bound)


def _check_finite(name: str, arr: np.ndarray) -> None:
    finite = np.isfinite(arr)
    if not np.all(finite):
        where = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ContractError(f"{name}: expected finite values, got {arr[where]} at index {where}")


#: The largest magnitude the filter's float32 arithmetic can hold.
FLOAT32_MAX = float(np.finfo(np.float32).max)


def _refuse_beyond(name: str, arr: np.ndarray, limit: float, expected: str) -> None:
    """ContractError naming the first entry of ``arr`` with ``|x| > limit``."""
    big = np.abs(arr) > limit
    if np.any(big):
        where = tuple(int(i) for i in np.argwhere(big)[0])
        raise ContractError(f"{name}: expected {expected}, got {arr[where]} at index {where}")


def _check_float32_range(name: str, arr: np.ndarray) -> None:
    """Finite in float64 is not enough for what the filter reads in float32: a larger
    value turns into inf there (an action of 1e39 m gave NaN poses from then on)."""
    _refuse_beyond(
        name,
        arr,
        FLOAT32_MAX,
        f"values within float32 range (|x| <= {FLOAT32_MAX:.3g}; the filter computes in float32)",
    )


#: The largest position, translation, position increment or needle radius accepted, in
#: metres.  The filter computes in float32 (about 7 significant digits): 100 m from the
#: origin still resolves 8 micrometres, and far larger values overflow in its squares
#: (an ``init_pose`` of 1e30 m, or a camera 1e30 m away, gave NaN poses).
MAX_POSITION_M = 100.0
#: The smallest needle radius accepted (m): a micrometre.
MIN_RADIUS_M = 1e-6
#: The longest axis-angle vector accepted (rad).  Every rotation has one of norm <= pi;
#: a much longer one overflows the float32 quaternion exponential (an action's
#: rotation of 1e20 rad gave NaN orientations from that frame on).
MAX_ROTATION_RAD = 2.0 * np.pi
#: Focal lengths accepted (px); the upper end also bounds the skew and the principal
#: point.  Outside, a needle projects to far below a pixel or far beyond any image
#: (fx = 1e-30 or 1e30 made every frame unreadable).
FOCAL_RANGE_PX = (1.0, 1e7)


def _check_position_range(name: str, arr: np.ndarray) -> None:
    _refuse_beyond(
        name,
        arr,
        MAX_POSITION_M,
        f"positions within {MAX_POSITION_M:g} m of the origin (the filter computes in float32)",
    )


def _check_pose_range(name: str, arr: np.ndarray) -> None:
    """Poses and actions, (..., 6) ``[b (m), q (rad)]``: ``|b_k| <= MAX_POSITION_M`` and
    ``|q| <= MAX_ROTATION_RAD``."""
    _check_position_range(name, arr[..., :3])
    norm = np.linalg.norm(arr[..., 3:], axis=-1)
    long = norm > MAX_ROTATION_RAD * (1.0 + 1e-9)
    if np.any(long):
        where = tuple(int(i) for i in np.argwhere(long)[0])
        at = f" at index {where}" if where else ""
        raise ContractError(
            f"{name}: expected an axis-angle rotation of norm <= 2 pi rad (every rotation "
            f"has one of norm <= pi), got norm {norm[where]:.6g}{at}"
        )


def _pixels(
    name: str, value: Any, pattern: tuple[str | int, ...], dims: dict[str, int]
) -> np.ndarray:
    px = _float_array(name, value)
    _match_shape(name, px, pattern, dims)
    return px


def _mask(
    name: str, value: Any, pattern: tuple[str | int, ...], dims: dict[str, int]
) -> np.ndarray:
    mask = _bool_array(name, value)
    _match_shape(name, mask, pattern, dims)
    return mask


#: A detected pixel coordinate larger than this in magnitude (px) counts as not detected,
#: as a NaN does: no image is this large, and in float32 the likelihood terms of a far
#: larger one overflow (a 1e30 px pixel made the frame's update a weight collapse, so
#: the frame's good points were lost with it).
MAX_PIXEL_MAGNITUDE = 1e6
#: A detected pixel further outside its camera's image than this many image widths
#: (heights) counts as not detected: no detector reports such a point, and as an
#: inlier it would pull the Gaussian models off for many frames (a review's run: body
#: points at 2000 px in a 256 px image left ``2pt+em`` 1 mm off 20 frames later).
MAX_PIXEL_OUTSIDE_IMAGES = 1.0


def _invalidate_impossible(px: np.ndarray, mask: np.ndarray, limits=None) -> None:
    """In place: a pixel with a non-finite coordinate, one beyond
    ``MAX_PIXEL_MAGNITUDE``, or (``limits``: (lo, hi) broadcastable to ``px``) one
    outside ``[lo, hi]`` becomes invalid and (0, 0)."""
    with np.errstate(invalid="ignore"):
        ok = np.abs(px) <= MAX_PIXEL_MAGNITUDE  # NaN compares False
        if limits is not None:
            ok &= (px >= limits[0]) & (px <= limits[1])
        bad = ~np.all(ok, axis=-1)
    if np.any(bad):
        mask[bad] = False
        px[bad] = 0.0


def _pixel_limits(image_size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (C, 2): the pixels a detection may have in each camera, the image
    ``[-0.5, size - 0.5]`` widened by ``MAX_PIXEL_OUTSIDE_IMAGES`` image sizes."""
    size = np.asarray(image_size, np.float64)
    margin = MAX_PIXEL_OUTSIDE_IMAGES * size
    return -0.5 - margin, size - 0.5 + margin


#: Per-frame shape of each detection key (``validate_sequence`` prefixes the T axis).
_DETECTION_PATTERNS: dict[str, tuple[str | int, ...]] = {
    "tail": ("C", 2),
    "tail_valid": ("C",),
    "tip": ("C", 2),
    "tip_valid": ("C",),
    "body": ("C", "M", 2),
    "body_valid": ("C", "M"),
}
#: The keys of one frame's detections (``frame_detections``, ``Tracker.update``).
DETECTION_KEYS = tuple(_DETECTION_PATTERNS)


def _detection_fields(
    values: Mapping[str, Any],
    lead: tuple[str, ...],
    dims: dict[str, int],
    image_size: np.ndarray | None,
    after_tail: Any = None,
) -> dict[str, np.ndarray]:
    """The six detection keys checked in order (shape, dtype; ``after_tail`` runs once the
    tail has bound the leading dimensions); non-finite pixels, and (with ``image_size``)
    pixels far outside the image, made invalid."""
    out: dict[str, np.ndarray] = {}
    for key, pattern in _DETECTION_PATTERNS.items():
        check = _mask if key.endswith("_valid") else _pixels
        out[key] = check(key, values[key], lead + pattern, dims)
        if key == "tail" and after_tail is not None:
            after_tail()
    limits = None if image_size is None else _pixel_limits(image_size)
    for px in ("tail", "tip", "body"):
        per_point = limits
        if limits is not None and px == "body":  # (C, M, 2): one limit per camera
            per_point = (limits[0][:, None], limits[1][:, None])
        _invalidate_impossible(out[px], out[f"{px}_valid"], per_point)
    return out


def _check_intrinsics(K: np.ndarray) -> None:
    for c in range(K.shape[0]):
        if not np.allclose(K[c, 2], [0.0, 0.0, 1.0], rtol=0.0, atol=_ROW_TOL):
            raise ContractError(
                f"intrinsics: camera {c}: expected last row [0, 0, 1], got {K[c, 2].tolist()}"
            )
        if abs(K[c, 1, 0]) > _ROW_TOL:
            raise ContractError(
                f"intrinsics: camera {c}: expected K[1, 0] == 0 (upper triangular), "
                f"got {K[c, 1, 0]}"
            )
        fx, fy = K[c, 0, 0], K[c, 1, 1]
        if not (fx > 0.0 and fy > 0.0):
            raise ContractError(
                f"intrinsics: camera {c}: expected positive focal lengths, got fx={fx}, fy={fy}"
            )
        lo, hi = FOCAL_RANGE_PX
        if not (lo <= fx <= hi and lo <= fy <= hi):
            raise ContractError(
                f"intrinsics: camera {c}: expected focal lengths in [{lo:g}, {hi:g}] px, "
                f"got fx={fx:.6g}, fy={fy:.6g}"
            )
        _refuse_beyond(
            f"intrinsics: camera {c}",
            K[c, :2, 1:],
            FOCAL_RANGE_PX[1],
            f"a skew and principal point within {FOCAL_RANGE_PX[1]:g} px",
        )


def _check_extrinsics(T: np.ndarray) -> None:
    eye = np.eye(3)
    for c in range(T.shape[0]):
        if not np.allclose(T[c, 3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=_ROW_TOL):
            raise ContractError(
                f"extrinsics: camera {c}: expected last row [0, 0, 0, 1], got {T[c, 3].tolist()}"
            )
        _check_position_range(f"extrinsics: camera {c}: translation", T[c, :3, 3])
        R = T[c, :3, :3]
        ortho_err = float(np.max(np.abs(R.T @ R - eye)))
        if ortho_err > _ROTATION_TOL:
            raise ContractError(
                f"extrinsics: camera {c}: rotation part is not orthonormal "
                f"(max |R^T R - I| = {ortho_err:.3g} > {_ROTATION_TOL:g})"
            )
        det = float(np.linalg.det(R))
        if abs(det - 1.0) > _ROTATION_TOL:
            raise ContractError(
                f"extrinsics: camera {c}: rotation part must have det +1 (a rigid transform), "
                f"got det = {det:.6g}"
            )


# --------------------------------------------------------------------------------------
# Sequences
# --------------------------------------------------------------------------------------


#: The per-frame fields (leading axis T).
_PER_FRAME_KEYS = (*DETECTION_KEYS, "actions", "gt_pose", "detection_image")


def _check_frame_counts(seq: Sequence) -> None:
    """All per-frame fields must have the same T.  When they do not, the message names
    the field(s) that disagree with the rest (the count most fields have), not whichever
    field happens to be checked after the first."""
    counts: dict[str, int] = {}
    for key in _PER_FRAME_KEYS:
        value = getattr(seq, key)
        if value is None:
            continue
        try:
            shape = np.shape(value)
        except ValueError:  # ragged nested lists: the field's own check names it
            continue
        if len(shape) >= 1:
            counts[key] = int(shape[0])
    values = list(counts.values())
    if len(set(values)) <= 1:
        return
    # the most common count; a tie goes to the count of the earliest field
    common = max(values, key=lambda n: (values.count(n), -values.index(n)))
    odd = [key for key, n in counts.items() if n != common]
    agree = [key for key, n in counts.items() if n == common]
    raise ContractError(
        f"{odd[0]}: expected T={common} frames (as {', '.join(agree)}), got "
        f"{counts[odd[0]]}" + (f"; also {', '.join(odd[1:])}" if len(odd) > 1 else "")
    )


def validate_sequence(seq: Sequence) -> Sequence:
    """Validates every field of a sequence and returns a normalised copy.

    The copy holds float64 arrays, bool masks, an int64 ``image_size`` and Python
    floats for ``needle_radius`` / ``needle_arc``; optional fields stay ``None`` when
    absent (missing ``actions`` mean zero motion, see README.md).  A pixel with a NaN
    or infinite coordinate, one beyond ``MAX_PIXEL_MAGNITUDE`` (1e6 px), or one more
    than ``MAX_PIXEL_OUTSIDE_IMAGES`` image sizes outside its camera's image counts as
    not detected: its mask entry becomes False and its value ``(0.0, 0.0)``, so no NaN
    reaches the filter.  The input is not modified.

    Args:
      seq: the sequence to check (a `Sequence`; array-likes are accepted per field).

    Returns:
      The normalised, validated copy.

    Raises:
      ContractError: (a `ValueError`) naming the first offending key, e.g.
        ``"extrinsics: camera 1: rotation part must have det +1 ..."``.

    Example:
      >>> seq = validate_sequence(seq)  # doctest: +SKIP
      >>> seq.tail.dtype, seq.tail_valid.dtype
      (dtype('float64'), dtype('bool'))
    """
    if not isinstance(seq, Sequence):
        raise ContractError(f"sequence: expected a jaxneedle.contract.Sequence, got {type(seq)}")
    dims: dict[str, int] = {}

    intrinsics = _float_array("intrinsics", seq.intrinsics)
    _match_shape("intrinsics", intrinsics, ("C", 3, 3), dims)
    if dims["C"] < 1:
        raise ContractError("intrinsics: expected at least one camera (C >= 1), got C=0")
    _check_finite("intrinsics", intrinsics)
    _check_float32_range("intrinsics", intrinsics)
    _check_intrinsics(intrinsics)

    extrinsics = _float_array("extrinsics", seq.extrinsics)
    _match_shape("extrinsics", extrinsics, ("C", 4, 4), dims)
    _check_finite("extrinsics", extrinsics)
    _check_float32_range("extrinsics", extrinsics)
    _check_extrinsics(extrinsics)

    image_size = _int_array("image_size", seq.image_size)
    _match_shape("image_size", image_size, ("C", 2), dims)
    if not np.all(image_size > 0):
        raise ContractError(
            f"image_size: expected positive (width, height), got {image_size.tolist()}"
        )

    needle_radius = _scalar("needle_radius", seq.needle_radius)
    if not MIN_RADIUS_M <= needle_radius <= MAX_POSITION_M:
        raise ContractError(
            f"needle_radius: expected a radius in [{MIN_RADIUS_M:g}, {MAX_POSITION_M:g}] "
            f"metres, got {needle_radius}"
        )
    needle_arc = _scalar("needle_arc", seq.needle_arc)
    if not 0.0 < needle_arc < 2.0 * np.pi:
        raise ContractError(f"needle_arc: expected a value in (0, 2 pi) radians, got {needle_arc}")

    _check_frame_counts(seq)

    def at_least_one_frame() -> None:
        if dims["T"] < 1:
            raise ContractError("tail: expected at least one frame (T >= 1), got T=0")

    det = _detection_fields(
        {key: getattr(seq, key) for key in DETECTION_KEYS},
        ("T",),
        dims,
        image_size,
        at_least_one_frame,
    )

    optional: dict[str, np.ndarray | None] = {}
    for name, pattern in (("actions", ("T", 6)), ("init_pose", (6,)), ("gt_pose", ("T", 6))):
        value = getattr(seq, name)
        if value is None:
            optional[name] = None
            continue
        arr = _float_array(name, value)
        _match_shape(name, arr, pattern, dims)
        _check_finite(name, arr)
        _check_pose_range(name, arr)
        optional[name] = arr

    detection_image = None
    if seq.detection_image is not None:
        detection_image = _detection_image(
            seq.detection_image, ("T", "C", "H", "W"), dims, image_size
        )

    return Sequence(
        intrinsics=intrinsics,
        extrinsics=extrinsics,
        image_size=image_size,
        needle_radius=needle_radius,
        needle_arc=needle_arc,
        **det,
        actions=optional["actions"],
        init_pose=optional["init_pose"],
        gt_pose=optional["gt_pose"],
        detection_image=detection_image,
    )


def frame_detections(seq: Sequence, t: int) -> dict[str, np.ndarray]:
    """Frame ``t``'s detections as the per-frame dict ``Tracker.update`` takes: ``tail``
    (C, 2), ``tail_valid`` (C,), ``tip``, ``tip_valid``, ``body`` (C, M, 2),
    ``body_valid`` (C, M).  Views into the sequence's arrays, not copies."""
    return {key: getattr(seq, key)[t] for key in DETECTION_KEYS}


def validate_detections(
    detections: Mapping[str, Any],
    num_cameras: int,
    num_body: int,
    image_size: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Validates one frame's detections (no T axis) for a rig of C cameras with M body
    slots, the per-frame form of ``validate_sequence``'s detection checks: shapes,
    dtypes, and a pixel with a NaN or infinite coordinate (or one beyond
    ``MAX_PIXEL_MAGNITUDE``; with ``image_size`` (C, 2), one more than
    ``MAX_PIXEL_OUTSIDE_IMAGES`` image sizes outside the image) counts as not detected.
    A point kind left out (``tail`` and ``tail_valid`` both missing) means "not
    detected" (zeros, all invalid); pixels without their mask, or a mask without its
    pixels, are an error.

    Returns:
      float64 pixel arrays and bool masks (fresh copies), keyed as ``DETECTION_KEYS``.

    Raises:
      ContractError: naming the key, e.g. ``"body: expected shape (C, M, 2) with C=2,
        M=3, got (2, 2)"``.
    """
    if not isinstance(detections, Mapping):
        raise ContractError(
            "detections: expected a dict with keys "
            + ", ".join(DETECTION_KEYS)
            + f", got {type(detections).__name__}"
        )
    unknown = sorted(set(detections) - set(DETECTION_KEYS))
    if unknown:
        raise ContractError(
            f"detections: unknown key {unknown[0]!r} (expected {', '.join(DETECTION_KEYS)})"
        )
    for key, value in detections.items():
        if value is None:
            raise ContractError(
                f"{key}: expected an array, got None (leave out a point kind that was not "
                "detected, pixels and mask together)"
            )
    for px in ("tail", "tip", "body"):
        given = [key for key in (px, f"{px}_valid") if key in detections]
        if len(given) == 1:
            other = f"{px}_valid" if given[0] == px else px
            raise ContractError(
                f"{other}: missing, but {given[0]} was given (pass pixels and mask "
                "together, or leave both out when the point was not detected)"
            )
    dims = {"C": int(num_cameras), "M": int(num_body)}
    missing = {  # not detected: zeros, all invalid
        key: np.zeros(
            tuple(dims.get(d, d) for d in pattern), bool if key.endswith("_valid") else float
        )
        for key, pattern in _DETECTION_PATTERNS.items()
    }
    return _detection_fields({**missing, **detections}, (), dims, image_size)


def _detection_image(
    value: Any, pattern: tuple[str, ...], dims: dict, image_size: np.ndarray
) -> np.ndarray:
    """A uint8 detection image of shape ``pattern`` (ending in C, H, W) whose (W, H) is
    every camera's ``image_size``: a fresh C-contiguous copy."""
    img = _as_array("detection_image", value)
    if img.dtype != np.uint8:
        raise ContractError(f"detection_image: expected dtype uint8, got {img.dtype}")
    _match_shape("detection_image", img, pattern, dims)
    h, w = img.shape[-2:]
    for c in range(img.shape[-3]):
        if not np.array_equal(image_size[c], (w, h)):
            raise ContractError(
                f"detection_image: camera {c}: image is {w}x{h} (W x H) but "
                f"image_size is {image_size[c, 0]}x{image_size[c, 1]}"
            )
    return np.array(img, dtype=np.uint8, order="C", copy=True)


def validate_detection_image(image: Any, image_size: Any) -> np.ndarray:
    """Validates one frame's detection image (no T axis) for the ``nccs`` model: uint8
    of shape (C, H, W), with (W, H) equal to ``image_size[c]`` (``(C, 2)``) for every
    camera.

    Returns:
      A fresh uint8 copy.

    Raises:
      ContractError: naming ``detection_image``, e.g. ``"detection_image: expected dtype
        uint8, got float32"``.
    """
    size = np.asarray(image_size)
    return _detection_image(image, ("C", "H", "W"), {"C": size.shape[0]}, size)


def sequence_from_arrays(arrays: Mapping[str, Any]) -> Sequence:
    """Builds and validates a `Sequence` from a key -> array mapping (e.g. an npz file).

    Unknown keys are ignored; missing optional keys become ``None``.

    Raises:
      ContractError: a required key is missing or any field is invalid.
    """
    for key in REQUIRED_SEQUENCE_KEYS:
        if key not in arrays:
            raise ContractError(f"{key}: missing required key")
    fields = {key: arrays.get(key) for key in Sequence._fields}
    return validate_sequence(Sequence(**fields))


def load_sequence(path: str | os.PathLike[str]) -> Sequence:
    """Reads and validates a sequence ``.npz`` file (never unpickles anything).

    Keys not in the contract are ignored without error, so producers may store extra
    arrays (e.g. their own metadata) next to the contract keys.

    Args:
      path: the ``.npz`` file.

    Returns:
      The validated, normalised sequence (see `validate_sequence`).

    Raises:
      ContractError: ``"path: ..."`` when the file is missing, not an ``.npz`` archive
        or corrupt; ``"<key>: ..."`` when a member is an object (pickled) array,
        unreadable, missing or invalid.
    """
    return sequence_from_arrays(_read_npz(path, Sequence._fields))


def sequence_to_arrays(seq: Sequence) -> dict[str, np.ndarray]:
    """The arrays `save_sequence` writes: validated, ``None`` optionals omitted."""
    seq = validate_sequence(seq)
    arrays: dict[str, np.ndarray] = {}
    for key, value in zip(Sequence._fields, seq, strict=True):
        if value is None:
            continue
        if key in ("needle_radius", "needle_arc"):
            value = np.array(value, dtype=np.float64)
        arrays[key] = value
    return arrays


def save_sequence(path: str | os.PathLike[str], seq: Sequence) -> Path:
    """Validates a sequence and writes it atomically to an ``.npz`` file.

    Optional fields that are ``None`` are omitted.  The file is written exactly at
    ``path`` (which must end in ``.npz``), with ``np.savez_compressed``.

    Args:
      path: target file name ending in ``.npz``; its directory must exist.
      seq: the sequence.

    Returns:
      The path written.

    Raises:
      ContractError: the sequence is invalid or ``path`` is unusable (nothing is
        written then).
    """
    arrays = sequence_to_arrays(seq)
    return _atomic_savez(path, arrays, compressed=True)


# --------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------


def validate_result(result: TrackResult) -> TrackResult:
    """Checks the shapes and types of a `TrackResult` and returns a normalised copy.

    The copy holds float64 ``pose``, ``pose_cov``, ``ess``, ``log_evidence`` and
    ``mode_weight`` (the conversion from float32 is exact), a bool ``resampled``, an
    int32 ``status``, and Python ``float`` / ``str`` / ``int`` scalars.  Values are not
    required to be finite (a failed frame may carry NaN).

    Raises:
      ContractError: naming the offending field.
    """
    if not isinstance(result, TrackResult):
        raise ContractError(
            f"result: expected a jaxneedle.contract.TrackResult, got {type(result)}"
        )
    dims: dict[str, int] = {}
    pose = _float_array("pose", result.pose)
    _match_shape("pose", pose, ("T", 6), dims)
    if dims["T"] < 1:
        raise ContractError("pose: expected at least one frame (T >= 1), got T=0")
    pose_cov = _float_array("pose_cov", result.pose_cov)
    _match_shape("pose_cov", pose_cov, ("T", 6, 6), dims)
    per_frame: dict[str, np.ndarray] = {}
    for name in ("ess", "log_evidence", "mode_weight"):
        arr = _float_array(name, getattr(result, name))
        _match_shape(name, arr, ("T",), dims)
        per_frame[name] = arr
    resampled = _mask("resampled", result.resampled, ("T",), dims)
    status = _int_array("status", result.status)
    _match_shape("status", status, ("T",), dims)
    info32 = np.iinfo(np.int32)
    if status.size and (status.min() < info32.min or status.max() > info32.max):
        raise ContractError("status: values do not fit in int32")
    seconds = _as_array("seconds_per_frame", result.seconds_per_frame)
    if seconds.shape != () or seconds.dtype.kind not in "iuf":
        raise ContractError(
            f"seconds_per_frame: expected a float scalar, got dtype {seconds.dtype} "
            f"shape {_shape_str(seconds.shape)}"
        )
    seconds_per_frame = float(seconds)
    if np.isinf(seconds_per_frame) or seconds_per_frame < 0.0:
        raise ContractError(
            f"seconds_per_frame: expected a non-negative number (or NaN), got {seconds_per_frame}"
        )
    model = result.model
    if isinstance(model, np.ndarray) and model.shape == () and model.dtype.kind == "U":
        model = str(model)
    if not isinstance(model, str) or not model:
        raise ContractError(f"model: expected a non-empty string, got {model!r}")
    num_particles = result.num_particles
    if isinstance(num_particles, np.ndarray) and num_particles.shape == ():
        num_particles = num_particles.item()
    if isinstance(num_particles, bool | np.bool_) or not isinstance(
        num_particles, int | np.integer
    ):
        raise ContractError(f"num_particles: expected an integer, got {num_particles!r}")
    if num_particles < 1:
        raise ContractError(f"num_particles: expected >= 1, got {num_particles}")
    return TrackResult(
        pose=pose,
        pose_cov=pose_cov,
        ess=per_frame["ess"],
        log_evidence=per_frame["log_evidence"],
        mode_weight=per_frame["mode_weight"],
        resampled=resampled,
        status=status.astype(np.int32),
        seconds_per_frame=seconds_per_frame,
        model=model,
        num_particles=int(num_particles),
    )


def save_result(path: str | os.PathLike[str], result: TrackResult) -> Path:
    """Validates a `TrackResult` and writes it atomically to an ``.npz`` file.

    ``model`` is stored as a 0-d unicode array (not an object array), the scalars as
    0-d float64 / int64 arrays, so the file loads with ``allow_pickle=False``.
    `load_result` returns exactly (bitwise) the arrays of ``validate_result(result)``.

    Args:
      path: target file name ending in ``.npz``; its directory must exist.
      result: the tracker's output.

    Returns:
      The path written.

    Raises:
      ContractError: the result is invalid or ``path`` is unusable.
    """
    r = validate_result(result)
    arrays = {
        "pose": r.pose,
        "pose_cov": r.pose_cov,
        "ess": r.ess,
        "log_evidence": r.log_evidence,
        "mode_weight": r.mode_weight,
        "resampled": r.resampled,
        "status": r.status,
        "seconds_per_frame": np.array(r.seconds_per_frame, dtype=np.float64),
        "model": np.array(r.model, dtype=np.str_),
        "num_particles": np.array(r.num_particles, dtype=np.int64),
    }
    return _atomic_savez(path, arrays)


def load_result(path: str | os.PathLike[str]) -> TrackResult:
    """Reads and validates a result ``.npz`` file written by `save_result`.

    Raises:
      ContractError: the file is missing, corrupt, lacks a key, or has a bad shape.
    """
    arrays = _read_npz(path, RESULT_KEYS)
    for key in RESULT_KEYS:
        if key not in arrays:
            raise ContractError(f"{key}: missing required key")
    model = arrays["model"]
    if model.shape != () or model.dtype.kind != "U":
        raise ContractError(
            f"model: expected a 0-d unicode array, got dtype {model.dtype} "
            f"shape {_shape_str(model.shape)}"
        )
    num_particles = arrays["num_particles"]
    if num_particles.shape != () or num_particles.dtype.kind not in "iu":
        raise ContractError(
            f"num_particles: expected a 0-d integer array, got dtype {num_particles.dtype} "
            f"shape {_shape_str(num_particles.shape)}"
        )
    fields = {key: arrays[key] for key in RESULT_KEYS}
    fields["model"] = str(model)
    fields["num_particles"] = int(num_particles)
    return validate_result(TrackResult(**fields))


# --------------------------------------------------------------------------------------
# File I/O
# --------------------------------------------------------------------------------------


def check_output_path(path: str | os.PathLike[str]) -> Path:
    """Checks that ``path`` can be a target of `save_sequence` / `save_result`.

    Lets a command fail before any expensive work rather than after it.

    Returns:
      ``path`` as a `Path`.

    Raises:
      ContractError: ``"path: ..."`` if the name does not end in ``.npz``, is a
        directory, or its directory does not exist or cannot be written to (tried by
        creating and removing an empty hidden file there: permissions alone do not
        tell, e.g. for root or on a read-only file system).
    """
    target = Path(os.fspath(path))
    if target.suffix != ".npz":
        raise ContractError(f"path: expected a file name ending in .npz, got {str(target)!r}")
    if target.is_dir():
        raise ContractError(f"path: {str(target)!r} is a directory")
    parent = target.parent
    if not parent.is_dir():
        raise ContractError(f"path: directory {str(parent)!r} does not exist")
    probe = parent / f".{target.name}.{secrets.token_hex(8)}.probe"
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except OSError as exc:
        raise ContractError(
            f"path: cannot write to directory {str(parent)!r} ({exc.strerror or exc})"
        ) from exc
    os.unlink(probe)
    return target


def _atomic_write(target: Path, write, mode: str = "wb") -> Path:
    """Writes ``target`` atomically: ``write(fh)`` fills a fresh temporary file in the
    target directory (created with mode 0o666 minus the umask, like an ordinary file),
    which is flushed and ``fsync``-ed, then ``os.replace``-d onto ``target``; on any
    failure the temporary file is removed and an existing ``target`` is left untouched.
    A temporary file that cannot be created, or an ``OSError`` without a file name while
    writing (a full disk, a file size limit), raises ``ContractError`` naming ``target``."""
    tmp = target.parent / f".{target.name}.{secrets.token_hex(8)}.tmp"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as exc:  # the directory is not writable: name the target, not tmp
        raise ContractError(f"path: cannot write {str(target)!r} ({exc.strerror or exc})") from exc
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError) and exc.filename is None:  # a full disk, a quota
            raise ContractError(
                f"path: cannot write {str(target)!r} ({exc.strerror or exc})"
            ) from exc
        raise
    _fsync_directory(target.parent)
    return target


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Writes a UTF-8 text file (JSON, markdown) atomically, creating its directory;
    a failed or interrupted write never leaves a partial file behind."""
    target = Path(os.fspath(path))
    target.parent.mkdir(parents=True, exist_ok=True)
    return _atomic_write(target, lambda fh: fh.write(text), mode="w")


def write_atomic(path: str | os.PathLike[str], write: Callable[[Any], Any]) -> Path:
    """Writes a binary file atomically, creating its directory: ``write(fh)`` fills the
    open file, e.g. ``lambda fh: fig.savefig(fh, format="png")``."""
    target = Path(os.fspath(path))
    target.parent.mkdir(parents=True, exist_ok=True)
    return _atomic_write(target, write)


def json_safe(obj: Any, default: Callable[[Any], Any] | None = None) -> Any:
    """``obj`` in JSON's types: NumPy arrays and scalars, tuples, sets and dataclasses
    become lists, numbers and dicts, paths strings, and every NaN or infinity ``None``
    (JSON has no such numbers).  Other objects go through ``default`` (as in
    `json.dumps`), or raise ``TypeError``."""
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if obj is None or isinstance(obj, str | int | bool):
        return obj
    if isinstance(obj, np.generic | np.ndarray):
        return json_safe(obj.tolist(), default)
    if isinstance(obj, Mapping):
        return {
            (k.item() if isinstance(k, np.generic) else k): json_safe(v, default)
            for k, v in obj.items()
        }
    if isinstance(obj, list | tuple | set):
        return [json_safe(v, default) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return json_safe(dataclasses.asdict(obj), default)
    if default is None:
        raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
    return json_safe(default(obj), default)


def to_json(
    obj: Any, *, indent: int | None = None, default: Callable[[Any], Any] | None = None
) -> str:
    """``obj`` as strict JSON text (`json_safe`: NaN and infinities are ``null``), which
    every JSON parser reads; the encoder of every JSON the package prints or writes."""
    return json.dumps(json_safe(obj, default), indent=indent, allow_nan=False)


def _atomic_savez(
    path: str | os.PathLike[str], arrays: dict[str, np.ndarray], *, compressed: bool = False
) -> Path:
    """Writes ``arrays`` to ``path`` atomically (``_atomic_write``); the one writer behind
    every save.  Writing through a file object keeps NumPy from appending a second
    ``.npz`` suffix.
    """
    target = check_output_path(path)
    for key, value in arrays.items():
        if not isinstance(value, np.ndarray) or value.dtype.kind == "O":
            raise ContractError(f"{key}: refusing to write a non-array or object array")
    savez = np.savez_compressed if compressed else np.savez
    return _atomic_write(target, lambda fh: savez(fh, **arrays))


def _fsync_directory(directory: Path) -> None:
    """Makes the rename durable where the platform allows it (best effort)."""
    try:
        dir_fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


_ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")  # a zip's first local header; an empty zip
_NPY_MAGIC = b"\x93NUMPY"


def _read_npz(path: str | os.PathLike[str], keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Reads the members named in ``keys`` from an ``.npz`` file, without pickle.

    Members not in ``keys`` are not read (they are ignored).
    """
    source = Path(os.fspath(path))
    if not source.exists():
        raise ContractError(f"path: no such file {str(source)!r}")
    if source.is_dir():
        raise ContractError(f"path: {str(source)!r} is a directory, expected an .npz file")
    try:
        with source.open("rb") as handle:
            magic = handle.read(16)
    except OSError as exc:
        raise ContractError(f"path: cannot read {str(source)!r}: {exc}") from exc
    if not magic:
        raise ContractError(f"path: {str(source)!r} is empty, expected an .npz archive")
    if not magic.startswith(_ZIP_MAGICS) and not magic.startswith(_NPY_MAGIC):
        raise ContractError(
            f"path: {str(source)!r} is not an .npz archive (a zip of .npy arrays); "
            f"it starts with {magic!r}"
        )
    try:
        archive = np.load(source, allow_pickle=False)
    except ValueError as exc:
        raise ContractError(
            f"path: {str(source)!r} is not an .npz archive (or contains pickled data): {exc}"
        ) from exc
    except (OSError, EOFError) as exc:
        raise ContractError(f"path: cannot read {str(source)!r}: {exc}") from exc
    except Exception as exc:  # zipfile.BadZipFile and friends from a damaged archive
        raise ContractError(
            f"path: {str(source)!r} is corrupt ({type(exc).__name__}: {exc})"
        ) from exc
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ContractError(
            f"path: {str(source)!r} holds a single .npy array, expected an .npz archive"
        )
    out: dict[str, np.ndarray] = {}
    with archive:
        present = set(archive.files)
        for key in keys:
            if key not in present:
                continue
            try:
                out[key] = archive[key]
            except ValueError as exc:
                if "pickle" in str(exc).lower() or "object" in str(exc).lower():
                    raise ContractError(
                        f"{key}: object (pickled) arrays are not allowed in the contract"
                    ) from exc
                raise ContractError(f"{key}: cannot read array: {exc}") from exc
            except Exception as exc:  # CRC errors, truncated members
                raise ContractError(
                    f"{key}: cannot read array ({type(exc).__name__}: {exc})"
                ) from exc
    return out
