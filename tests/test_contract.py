"""Tests for jaxneedle.contract: validation, atomic save/load of sequences and results."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest
from conftest import make_sequence
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxneedle import contract
from jaxneedle.contract import (
    ContractError,
    Sequence,
    TrackResult,
    load_result,
    load_sequence,
    save_result,
    save_sequence,
    validate_result,
    validate_sequence,
)

ARRAY_KEYS = (
    "intrinsics",
    "extrinsics",
    "image_size",
    "tail",
    "tail_valid",
    "tip",
    "tip_valid",
    "body",
    "body_valid",
    "actions",
    "init_pose",
    "gt_pose",
    "detection_image",
)
FLOAT_KEYS = ("intrinsics", "extrinsics", "tail", "tip", "body", "actions", "init_pose", "gt_pose")
MASK_KEYS = ("tail_valid", "tip_valid", "body_valid")
FINITE_KEYS = ("intrinsics", "extrinsics", "actions", "init_pose", "gt_pose")
SCALAR_KEYS = ("needle_radius", "needle_arc")


def full_sequence() -> Sequence:
    """2 cameras, 4 frames, 3 body slots, every optional key present (small images)."""
    return make_sequence(image_size=(64, 48), with_detection_image=True)


def assert_bitwise_equal(a, b) -> None:
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype
    assert a.shape == b.shape
    assert a.tobytes() == b.tobytes()


def assert_sequences_bitwise_equal(a: Sequence, b: Sequence) -> None:
    for key in Sequence._fields:
        va, vb = getattr(a, key), getattr(b, key)
        if va is None or vb is None:
            assert va is None and vb is None, key
        elif key in SCALAR_KEYS:
            assert type(va) is float and type(vb) is float
            assert np.float64(va).tobytes() == np.float64(vb).tobytes(), key
        else:
            assert_bitwise_equal(va, vb)


# --------------------------------------------------------------------------------------
# validate_sequence: the good path
# --------------------------------------------------------------------------------------


def test_valid_sequence_is_normalised():
    raw = full_sequence()
    seq = raw._replace(
        intrinsics=raw.intrinsics.astype(np.float32).astype(np.float64).tolist(),
        image_size=raw.image_size.astype(np.int32),
        tail_valid=raw.tail_valid.astype(np.uint8),
        needle_radius=np.float32(0.5),
        needle_arc=np.array(2.0),
    )
    out = validate_sequence(seq)
    for key in FLOAT_KEYS:
        assert getattr(out, key).dtype == np.float64, key
        assert getattr(out, key).flags.c_contiguous
    for key in MASK_KEYS:
        assert getattr(out, key).dtype == np.bool_, key
    assert out.image_size.dtype == np.int64
    assert out.detection_image.dtype == np.uint8
    assert type(out.needle_radius) is float and out.needle_radius == 0.5
    assert type(out.needle_arc) is float and out.needle_arc == 2.0
    assert (out.num_frames, out.num_cameras, out.num_body) == (4, 2, 3)
    np.testing.assert_array_equal(out.tail, raw.tail)


def test_optional_keys_may_be_absent_and_m_may_be_zero():
    seq = make_sequence(num_body=0, with_actions=False, with_init_pose=False, with_gt_pose=False)
    out = validate_sequence(seq)
    assert out.actions is None and out.init_pose is None and out.gt_pose is None
    assert out.detection_image is None
    assert out.body.shape == (4, 2, 0, 2) and out.body_valid.shape == (4, 2, 0)


def test_validate_returns_a_copy_and_leaves_input_untouched():
    seq = make_sequence()
    seq.tail[1, 0] = np.nan
    before = seq.tail.copy()
    out = validate_sequence(seq)
    assert out.tail is not seq.tail
    np.testing.assert_array_equal(seq.tail, before)  # NaN == NaN here
    assert seq.tail_valid[1, 0]
    out.intrinsics[0, 0, 0] = -1.0
    assert seq.intrinsics[0, 0, 0] > 0


def test_nan_and_inf_pixels_become_invalid_zeros():
    seq = make_sequence()
    seq.tail[1, 0, 0] = np.nan
    seq.tip[3, 1, 1] = np.inf
    seq.body[2, 1, 0, 1] = -np.inf
    seq.body[0, 0, 2] = np.nan
    out = validate_sequence(seq)
    ref = make_sequence()
    expected_bad = {
        "tail": [(1, 0)],
        "tip": [(3, 1)],
        "body": [(2, 1, 0), (0, 0, 2)],
    }
    for key, bad in expected_bad.items():
        px, valid = getattr(out, key), getattr(out, f"{key}_valid")
        ref_px = getattr(ref, key).copy()
        expected_valid = np.ones(valid.shape, dtype=bool)
        for idx in bad:
            expected_valid[idx] = False
            ref_px[idx] = 0.0
        np.testing.assert_array_equal(valid, expected_valid)
        np.testing.assert_array_equal(px, ref_px)
        assert np.all(np.isfinite(px))


def test_pixels_beyond_the_magnitude_limit_become_invalid_zeros():
    """A finite pixel beyond ``MAX_PIXEL_MAGNITUDE`` counts as not detected (its float32
    likelihood could overflow); one at the limit is kept (no image size given)."""
    limit = contract.MAX_PIXEL_MAGNITUDE
    seq = make_sequence()
    det = contract.frame_detections(seq, 0)
    det = {k: v.copy() for k, v in det.items()}
    det["tail"][0] = [limit, -limit]
    det["tail"][1] = [0.0, 2e6]
    det["tip"][1] = [-np.nextafter(limit, np.inf), 0.0]
    det["body"][1, 2] = [1e300, 0.0]
    got = contract.validate_detections(det, seq.num_cameras, seq.num_body)
    assert got["tail_valid"][0] and not got["tail_valid"][1]
    assert not got["tip_valid"][1] and not got["body_valid"][1, 2]
    for px in (got["tail"][1], got["tip"][1], got["body"][1, 2]):
        np.testing.assert_array_equal(px, [0.0, 0.0])
    np.testing.assert_array_equal(got["tail"][0], [limit, -limit])


def test_pixels_far_outside_the_image_become_invalid_zeros():
    """More than ``MAX_PIXEL_OUTSIDE_IMAGES`` image sizes outside a camera's image, a
    detection counts as not detected; just outside the image it is kept."""
    seq = make_sequence()
    w, h = (float(v) for v in seq.image_size[1])
    far = contract.MAX_PIXEL_OUTSIDE_IMAGES
    seq.tail[1, 0] = [1e30, 0.0]
    seq.tail[2, 1] = [w - 0.5 + far * w + 1e-3, 10.0]  # just beyond the margin
    seq.tail[3, 1] = [w - 0.5 + far * w, -0.5 - far * h]  # on it
    seq.tip[2, 1] = [10.0, -0.5 - far * h - 1.0]
    seq.body[0, 1, 2] = [-2000.0 - far * w, 5.0]
    seq.body[1, 0, 0] = [-5.0, h + 40.0]  # just outside the image: kept
    out = validate_sequence(seq)
    assert not out.tail_valid[1, 0] and not out.tail_valid[2, 1]
    assert not out.tip_valid[2, 1] and not out.body_valid[0, 1, 2]
    for px in (out.tail[1, 0], out.tail[2, 1], out.tip[2, 1], out.body[0, 1, 2]):
        np.testing.assert_array_equal(px, [0.0, 0.0])
    assert out.tail_valid[3, 1] and out.body_valid[1, 0, 0]
    np.testing.assert_array_equal(out.tail[3, 1], seq.tail[3, 1])
    assert out.tail_valid.sum() == seq.tail_valid.sum() - 2
    # The per-frame check does the same with the image size, the Tracker's.
    det = {k: v.copy() for k, v in contract.frame_detections(seq, 2).items()}
    got = contract.validate_detections(det, seq.num_cameras, seq.num_body, seq.image_size)
    assert not got["tail_valid"][1] and not got["tip_valid"][1]
    assert got["tail_valid"][0] == seq.tail_valid[2, 0]
    loose = contract.validate_detections(det, seq.num_cameras, seq.num_body)
    assert loose["tail_valid"][1] == seq.tail_valid[2, 1]


def test_values_beyond_float32_are_refused_where_the_filter_reads_them():
    seq = make_sequence()
    ext = seq.extrinsics.copy()
    ext[1, 0, 3] = 4e38
    with pytest.raises(ContractError, match=r"^extrinsics: expected values within float32"):
        validate_sequence(seq._replace(extrinsics=ext))
    K = seq.intrinsics.copy()
    K[0, 0, 2] = 1e39
    with pytest.raises(ContractError, match=r"^intrinsics: expected values within float32"):
        validate_sequence(seq._replace(intrinsics=K))


def test_values_far_outside_a_needle_scene_are_refused():
    """Finite in float32 is not enough either: the filter squares positions, rotation
    vectors and focal lengths in float32 (an action's rotation of 1e20 rad, an
    init_pose 1e30 m away or a camera 1e30 m away gave NaN poses with exit status 0).
    Each field has a physical range, checked before anything is traced; the limits
    themselves are accepted."""
    seq = make_sequence()
    t = seq.num_frames

    def refused(match, **fields):
        with pytest.raises(ContractError, match=match):
            validate_sequence(seq._replace(**fields))

    actions = np.zeros((t, 6))
    actions[3, 3] = 1e20
    refused(
        r"^actions: expected an axis-angle rotation of norm <= 2 pi rad .* at index \(3,\)",
        actions=actions,
    )
    actions[3] = [1e30, 0, 0, 0, 0, 0]
    refused(r"^actions: expected positions within 100 m of the origin", actions=actions)
    refused(
        r"^init_pose: expected an axis-angle rotation of norm <= 2 pi rad .* got norm 1e\+30$",
        init_pose=np.array([0.0, 0.0, 0.1, 0.0, 0.0, -1e30]),
    )
    gt = np.array(seq.gt_pose, float).copy()
    gt[0, 0] = 1e300  # the error statistics overflowed
    refused(r"^gt_pose: expected positions within 100 m", gt_pose=gt)
    ext = seq.extrinsics.copy()
    ext[1, 2, 3] = 1e30
    refused(r"^extrinsics: camera 1: translation: expected positions within 100 m", extrinsics=ext)
    for radius in (1e39, 1e3, 1e-40, 1e-7):
        refused(r"^needle_radius: expected a radius in \[1e-06, 100\] metres", needle_radius=radius)
    for f in (1e-30, 0.5, 1e8, 1e30):
        K = seq.intrinsics.copy()
        K[0, 1, 1] = f
        refused(r"^intrinsics: camera 0: expected focal lengths in \[1, 1e\+07\] px", intrinsics=K)
    K = seq.intrinsics.copy()
    K[1, 0, 2] = 1e9
    refused(
        r"^intrinsics: camera 1: expected a skew and principal point within 1e\+07 px", intrinsics=K
    )

    # The limits are accepted: 100 m, a rotation of norm 2 pi (the identity), 1e-6 m.
    actions = np.zeros((t, 6))
    actions[2, :3] = [100.0, -100.0, 100.0]
    actions[3, 3:] = [0.0, 2.0 * np.pi, 0.0]
    ok = validate_sequence(seq._replace(actions=actions, needle_radius=1e-6))
    assert ok.actions[3, 4] == 2.0 * np.pi and ok.needle_radius == 1e-6


def test_frame_detections_pixels_and_masks_come_together():
    seq = make_sequence()
    det = contract.frame_detections(seq, 0)
    for key, other in (("tail", "tail_valid"), ("body_valid", "body")):
        partial = {k: v for k, v in det.items() if k != other}
        with pytest.raises(ContractError, match=rf"^{other}: missing, but {key} was given"):
            contract.validate_detections(partial, seq.num_cameras, seq.num_body)
    with pytest.raises(ContractError, match=r"^tip: expected an array, got None"):
        contract.validate_detections({**det, "tip": None}, seq.num_cameras, seq.num_body)
    # A point kind left out entirely is "not detected".
    only_tail = {k: det[k] for k in ("tail", "tail_valid")}
    got = contract.validate_detections(only_tail, seq.num_cameras, seq.num_body)
    assert not got["tip_valid"].any() and not got["body_valid"].any()


def test_integer_masks_must_be_zero_or_one():
    seq = make_sequence()
    assert validate_sequence(seq._replace(tip_valid=seq.tip_valid.astype(np.int64))).tip_valid.all()
    bad = seq.tip_valid.astype(np.int64) * 2
    with pytest.raises(ContractError, match=r"^tip_valid: "):
        validate_sequence(seq._replace(tip_valid=bad))


def test_message_format_of_the_brief():
    seq = make_sequence()
    with pytest.raises(ContractError) as info:
        validate_sequence(seq._replace(intrinsics=np.zeros((2, 3))))
    assert str(info.value) == "intrinsics: expected shape (C, 3, 3), got (2, 3)"
    assert isinstance(info.value, ValueError)


def test_rigid_extrinsics_within_tolerance_are_accepted():
    seq = make_sequence()
    ext = seq.extrinsics.copy()
    ext[0, :3, :3] *= 1.0 + 2e-7  # well inside the 1e-6 tolerance
    validate_sequence(seq._replace(extrinsics=ext))
    ext[0, :3, :3] *= 1.0 + 1e-5
    with pytest.raises(ContractError, match=r"^extrinsics: camera 0: "):
        validate_sequence(seq._replace(extrinsics=ext))


def test_not_a_sequence_is_rejected():
    with pytest.raises(ContractError, match=r"^sequence: "):
        validate_sequence({"intrinsics": np.eye(3)})


# --------------------------------------------------------------------------------------
# validate_sequence: corrupting each key in turn (property tests)
# --------------------------------------------------------------------------------------


class HypothesisChooser:
    """Draws the corruption parameters from hypothesis."""

    def __init__(self, data):
        self._data = data

    def pick(self, options):
        return self._data.draw(st.sampled_from(list(options)))

    def integer(self, lo: int, hi: int) -> int:
        return self._data.draw(st.integers(lo, hi))

    def real(self, lo: float, hi: float) -> float:
        return self._data.draw(st.floats(lo, hi))


class SeededChooser:
    """Draws the corruption parameters from a seeded NumPy generator."""

    def __init__(self, seed: int):
        self._rng = np.random.default_rng(seed)

    def pick(self, options):
        options = list(options)
        return options[int(self._rng.integers(len(options)))]

    def integer(self, lo: int, hi: int) -> int:
        return int(self._rng.integers(lo, hi + 1))

    def real(self, lo: float, hi: float) -> float:
        return float(self._rng.uniform(lo, hi))


def _set(seq: Sequence, key: str, value) -> Sequence:
    return seq._replace(**{key: value})


def _wrong_shape(seq: Sequence, key: str, data) -> Sequence:
    value = np.asarray(getattr(seq, key))
    how = data.pick(["drop", "add", "grow"])
    if how == "drop":
        new = value[..., 0]
    elif how == "add":
        new = value[..., None]
    else:  # one more entry in the last axis
        new = np.concatenate([value, value[..., :1]], axis=-1)
    return _set(seq, key, new)


def _wrong_dtype(seq: Sequence, key: str, data) -> Sequence:
    value = np.asarray(getattr(seq, key))
    if key in MASK_KEYS:
        options = [value.astype(np.float64) * 0.5, value.astype(str), value.astype(np.complex128)]
    elif key == "image_size":
        options = [value + 0.5, value.astype(bool), value.astype(str)]
    elif key == "detection_image":
        options = [value.astype(np.float32), value.astype(np.uint16), value.astype(np.int8)]
    else:
        options = [value.astype(str), value.astype(np.complex128), value != 0]
    return _set(seq, key, data.pick(options))


def _nonfinite(seq: Sequence, key: str, data) -> Sequence:
    bad = data.pick([np.nan, np.inf, -np.inf])
    if key in SCALAR_KEYS:
        return _set(seq, key, bad)
    value = np.array(getattr(seq, key), dtype=np.float64)
    flat = value.reshape(-1)
    flat[data.integer(0, flat.size - 1)] = bad
    return _set(seq, key, value)


def _object_array(seq: Sequence, key: str, data) -> Sequence:
    value = np.asarray(getattr(seq, key))
    obj = np.empty(value.shape, dtype=object)
    obj[...] = value
    return _set(seq, key, obj)


def _nonrigid(seq: Sequence, key: str, data) -> Sequence:
    ext = seq.extrinsics.copy()
    c = data.integer(0, ext.shape[0] - 1)
    how = data.pick(["scale", "shear", "reflect", "last_row", "last_one"])
    eps = data.real(1e-4, 0.5)
    if how == "scale":
        ext[c, :3, :3] *= 1.0 + eps
    elif how == "shear":
        ext[c, 0, 1] += eps
    elif how == "reflect":
        ext[c, 2, :3] *= -1.0
    elif how == "last_row":
        ext[c, 3, data.integer(0, 2)] = eps
    else:
        ext[c, 3, 3] = 1.0 + eps
    return _set(seq, "extrinsics", ext)


def _bad_intrinsics(seq: Sequence, key: str, data) -> Sequence:
    K = seq.intrinsics.copy()
    c = data.integer(0, K.shape[0] - 1)
    how = data.pick(["fx0", "fy_neg", "zero", "last_row", "lower"])
    if how == "fx0":
        K[c, 0, 0] = 0.0
    elif how == "fy_neg":
        K[c, 1, 1] *= -1.0
    elif how == "zero":
        K[c] = 0.0
    elif how == "last_row":
        K[c, 2, data.integer(0, 2)] += data.real(1e-6, 10.0)
    else:
        K[c, 1, 0] = data.real(1e-3, 10.0)
    return _set(seq, "intrinsics", K)


def _bad_radius(seq: Sequence, key: str, data) -> Sequence:
    return _set(seq, "needle_radius", data.pick([0.0, -0.0, -1e-3, -5.0]))


def _bad_arc(seq: Sequence, key: str, data) -> Sequence:
    values = [0.0, 2.0 * np.pi, -0.1, 7.0, -2.0 * np.pi, 1e3]
    return _set(seq, "needle_arc", data.pick(values))


def _bad_image_size(seq: Sequence, key: str, data) -> Sequence:
    size = seq.image_size.copy()
    size[data.integer(0, size.shape[0] - 1), data.integer(0, 1)] = data.integer(-10, 0)
    return _set(seq, "image_size", size)


def _inconsistent(seq: Sequence, key: str, data) -> Sequence:
    """Change one size (T, C or M) of ``key`` alone; the other keys keep theirs."""
    value = np.asarray(getattr(seq, key))
    axes = {
        "extrinsics": [0],
        "image_size": [0],
        "tail": [0, 1],
        "tail_valid": [0, 1],
        "tip": [0, 1],
        "tip_valid": [0, 1],
        "body": [0, 1],  # body defines M
        "body_valid": [0, 1, 2],
        "actions": [0],
        "gt_pose": [0],
        "detection_image": [0, 1, 2, 3],
    }[key]
    axis = data.pick(axes)
    if data.pick([True, False]) and value.shape[axis] > 1:
        new = np.take(value, np.arange(value.shape[axis] - 1), axis=axis)
    else:
        new = np.concatenate([value, np.take(value, [0], axis=axis)], axis=axis)
    return _set(seq, key, new)


def _missing(seq: Sequence, key: str, data) -> Sequence:
    return _set(seq, key, None)


CASES = (
    [("wrong_shape", k) for k in ARRAY_KEYS]
    + [("wrong_shape_scalar", k) for k in SCALAR_KEYS]
    + [("wrong_dtype", k) for k in ARRAY_KEYS]
    + [("wrong_dtype_scalar", k) for k in SCALAR_KEYS]
    + [("nonfinite", k) for k in FINITE_KEYS + SCALAR_KEYS]
    + [("object", k) for k in ARRAY_KEYS]
    + [("nonrigid", "extrinsics"), ("bad_intrinsics", "intrinsics")]
    + [("bad_radius", "needle_radius"), ("bad_arc", "needle_arc")]
    + [("bad_image_size", "image_size")]
    + [
        ("inconsistent", k)
        for k in ARRAY_KEYS
        if k not in ("intrinsics", "tail", "init_pose")  # these define C and T
    ]
    + [("missing", k) for k in contract.REQUIRED_SEQUENCE_KEYS]
)


def _corrupt(kind: str, seq: Sequence, key: str, data) -> Sequence:
    if kind == "wrong_shape_scalar":
        n = data.integer(1, 3)
        return _set(seq, key, np.full((n,), getattr(seq, key)))
    if kind == "wrong_dtype_scalar":
        options = ["0.01", 1j, True, np.array("abc")]
        return _set(seq, key, data.pick(options))
    return {
        "wrong_shape": _wrong_shape,
        "wrong_dtype": _wrong_dtype,
        "nonfinite": _nonfinite,
        "object": _object_array,
        "nonrigid": _nonrigid,
        "bad_intrinsics": _bad_intrinsics,
        "bad_radius": _bad_radius,
        "bad_arc": _bad_arc,
        "bad_image_size": _bad_image_size,
        "inconsistent": _inconsistent,
        "missing": _missing,
    }[kind](seq, key, data)


_BASE = full_sequence()


def test_every_case_is_covered_by_the_property_test():
    kinds = {kind for kind, _ in CASES}
    assert {"wrong_shape", "wrong_dtype", "nonfinite", "nonrigid", "bad_intrinsics"} <= kinds
    assert {"bad_radius", "bad_arc", "inconsistent", "missing", "object"} <= kinds
    assert len(CASES) > 70


@settings(max_examples=len(CASES) * 2, deadline=None)
@given(case=st.sampled_from(CASES), data=st.data())
def test_corrupting_one_key_names_that_key(case, data):
    kind, key = case
    bad = _corrupt(kind, _BASE, key, HypothesisChooser(data))
    with pytest.raises(ContractError) as info:
        validate_sequence(bad)
    assert str(info.value).startswith(f"{key}: "), (kind, str(info.value))
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("kind, key", CASES)
def test_each_corruption_case_once(kind, key):
    """Every case at least once, however hypothesis samples (seeded parameters)."""
    for seed in range(3):
        bad = _corrupt(kind, _BASE, key, SeededChooser(seed))
        with pytest.raises(ContractError, match=rf"^{key}: "):
            validate_sequence(bad)


@pytest.mark.parametrize(
    "key", ["tail", "tail_valid", "tip", "tip_valid", "body", "body_valid", "actions", "gt_pose"]
)
@pytest.mark.parametrize("frames", [3, 12])
def test_a_field_with_another_frame_count_is_the_one_named(key, frames):
    """T comes from what most per-frame fields say: a short (or long) ``tail`` is named,
    not the ``tail_valid`` checked after it."""
    value = np.asarray(getattr(_BASE, key))
    assert value.shape[0] not in (3, 12)
    cut = np.resize(value, (frames, *value.shape[1:]))
    with pytest.raises(ContractError, match=rf"^{key}: expected T={value.shape[0]} frames"):
        validate_sequence(_set(_BASE, key, cut))


# --------------------------------------------------------------------------------------
# Sequence files
# --------------------------------------------------------------------------------------


def test_sequence_round_trip_is_bitwise_exact(tmp_path):
    seq = validate_sequence(make_sequence(noise_px=0.7, with_detection_image=True))
    path = tmp_path / "seq.npz"
    assert save_sequence(path, seq) == path
    assert_sequences_bitwise_equal(load_sequence(path), seq)
    assert_sequences_bitwise_equal(load_sequence(str(path)), seq)
    assert sorted(os.listdir(tmp_path)) == ["seq.npz"]


def test_none_optionals_are_omitted_and_the_file_loads_without_pickle(tmp_path):
    seq = make_sequence(with_actions=False, with_gt_pose=False)
    path = tmp_path / "seq.npz"
    save_sequence(path, seq)
    with np.load(path, allow_pickle=False) as f:
        assert set(f.files) == set(contract.REQUIRED_SEQUENCE_KEYS) | {"init_pose"}
        assert f["needle_radius"].shape == () and f["needle_radius"].dtype == np.float64
    out = load_sequence(path)
    assert out.actions is None and out.gt_pose is None and out.init_pose is not None


def test_nan_pixels_in_a_file_are_invalid_after_loading(tmp_path):
    seq = make_sequence()
    arrays = {k: v for k, v in seq._asdict().items() if v is not None}
    arrays["tip"] = arrays["tip"].copy()
    arrays["tip"][2, 1] = np.nan
    np.savez(tmp_path / "nan.npz", **arrays)
    out = load_sequence(tmp_path / "nan.npz")
    assert not out.tip_valid[2, 1] and out.tip_valid.sum() == out.tip_valid.size - 1
    np.testing.assert_array_equal(out.tip[2, 1], [0.0, 0.0])


def test_unknown_keys_are_ignored(tmp_path):
    seq = make_sequence()
    arrays = contract.sequence_to_arrays(seq)
    np.savez(tmp_path / "extra.npz", **arrays, producer_version=np.array("dlc-2.3"), foo=np.ones(3))
    assert_sequences_bitwise_equal(load_sequence(tmp_path / "extra.npz"), validate_sequence(seq))


def test_missing_file(tmp_path):
    with pytest.raises(ContractError, match=r"^path: no such file"):
        load_sequence(tmp_path / "nope.npz")
    with pytest.raises(ContractError, match=r"^path: .*directory"):
        load_sequence(tmp_path)


@pytest.mark.parametrize(
    "content, message",
    [
        (b"", r"is empty, expected an \.npz archive$"),
        (b"this is not an npz file at all", r"is not an \.npz archive .*starts with b'this is "),
        (b"\x80\x04\x95pickle", r"is not an \.npz archive .*starts with b'\\x80"),
        (b"PK\x03\x04garbage-zip-header" + bytes(64), r"is corrupt \("),
    ],
    ids=["empty", "text", "whole-file-pickle", "bad-zip"],
)
def test_corrupt_file(tmp_path, content, message):
    """The message says what the file is, not NumPy's advice to unpickle it."""
    path = tmp_path / "bad.npz"
    path.write_bytes(content)
    with pytest.raises(ContractError, match=r"^path: '.*bad\.npz' " + message) as info:
        load_sequence(path)
    assert "allow_pickle" not in str(info.value)


def test_truncated_archive(tmp_path):
    path = tmp_path / "seq.npz"
    save_sequence(path, make_sequence())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ContractError) as info:
        load_sequence(path)
    assert str(info.value).split(":")[0] in ("path",) + contract.REQUIRED_SEQUENCE_KEYS


def test_npy_file_is_not_an_archive(tmp_path):
    path = tmp_path / "single.npy"
    np.save(path, np.zeros(3))
    with pytest.raises(ContractError, match=r"^path: .*single \.npy array"):
        load_sequence(path)


def test_pickled_file_is_refused(tmp_path):
    path = tmp_path / "pickled.npz"
    np.save(path.with_suffix(".npy"), np.array([{"a": 1}], dtype=object), allow_pickle=True)
    path.with_suffix(".npy").rename(path)
    with pytest.raises(ContractError, match=r"^path: .*pickled"):
        load_sequence(path)


@pytest.mark.parametrize("key", ["intrinsics", "tail", "body_valid", "needle_radius", "gt_pose"])
def test_object_array_member_is_refused_and_named(tmp_path, key):
    arrays = contract.sequence_to_arrays(make_sequence())
    obj = np.empty(arrays[key].shape, dtype=object)
    obj[...] = arrays[key]
    arrays[key] = obj
    path = tmp_path / "obj.npz"
    np.savez(path, **arrays, allow_pickle=True)
    with pytest.raises(ContractError, match=rf"^{key}: object \(pickled\) arrays"):
        load_sequence(path)


@pytest.mark.parametrize("key", contract.REQUIRED_SEQUENCE_KEYS)
def test_missing_required_key_in_file(tmp_path, key):
    arrays = contract.sequence_to_arrays(make_sequence())
    del arrays[key]
    np.savez(tmp_path / "missing.npz", **arrays)
    with pytest.raises(ContractError, match=rf"^{key}: missing required key"):
        load_sequence(tmp_path / "missing.npz")


def test_save_refuses_bad_paths_and_invalid_sequences(tmp_path):
    seq = make_sequence()
    with pytest.raises(ContractError, match=r"^path: expected a file name ending in \.npz"):
        save_sequence(tmp_path / "seq", seq)
    with pytest.raises(ContractError, match=r"^path: directory .* does not exist"):
        save_sequence(tmp_path / "no" / "seq.npz", seq)
    with pytest.raises(ContractError, match=r"^needle_arc: "):
        save_sequence(tmp_path / "seq.npz", seq._replace(needle_arc=7.0))
    assert os.listdir(tmp_path) == []


def _unwritable(monkeypatch, directory):
    """Makes creating files in ``directory`` fail as in a read-only one (permission
    bits do not stop root, so the test does not rely on them)."""
    real_open = os.open

    def refusing_open(path, flags, *args, **kwargs):
        if os.path.dirname(os.fspath(path)) == str(directory) and flags & os.O_CREAT:
            raise PermissionError(13, "Permission denied", os.fspath(path))
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(contract.os, "open", refusing_open)


def test_unwritable_directory_is_refused_naming_it(tmp_path, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir()
    _unwritable(monkeypatch, locked)
    message = rf"^path: cannot write to directory '{re.escape(str(locked))}' \(Permission denied\)$"
    with pytest.raises(ContractError, match=message):
        contract.check_output_path(locked / "out.npz")
    with pytest.raises(ContractError, match=message):
        save_sequence(locked / "seq.npz", make_sequence())
    with pytest.raises(ContractError, match=message):
        save_result(locked / "out.npz", make_result())
    # A text write (no check_output_path first) names its target, not the temporary file.
    with pytest.raises(
        ContractError, match=rf"^path: cannot write '{re.escape(str(locked))}/r\.json' \("
    ):
        contract.write_text_atomic(locked / "r.json", "{}")
    assert os.listdir(locked) == []
    contract.check_output_path(tmp_path / "fine.npz")  # the probe leaves nothing behind
    assert os.listdir(tmp_path) == ["locked"]


def test_file_mode_follows_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        path = save_sequence(tmp_path / "seq.npz", make_sequence())
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o640


# --------------------------------------------------------------------------------------
# Atomic writes
# --------------------------------------------------------------------------------------


def test_failed_replace_leaves_no_file_and_no_temp(tmp_path, monkeypatch):
    def boom(src, dst):
        raise OSError("disk on fire")

    monkeypatch.setattr(contract.os, "replace", boom)
    target = str(tmp_path / "seq.npz")
    with pytest.raises(ContractError, match=rf"^path: cannot write {re.escape(repr(target))} "):
        save_sequence(target, make_sequence())
    assert os.listdir(tmp_path) == []


def test_a_write_that_fails_without_a_file_name_names_the_target(tmp_path, monkeypatch):
    """A full disk or a file size limit is an OSError without a file name: the error
    names the file being written, and no temporary file is left."""
    import errno

    def full(fh, **arrays):
        fh.write(b"PK partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(contract.np, "savez_compressed", full)
    monkeypatch.setattr(contract.np, "savez", full)
    target = str(tmp_path / "seq.npz")
    with pytest.raises(
        ContractError, match=rf"^path: cannot write {re.escape(repr(target))} \(No space left"
    ):
        save_sequence(target, make_sequence())
    assert os.listdir(tmp_path) == []


def test_failed_write_keeps_the_existing_file(tmp_path, monkeypatch):
    path = tmp_path / "seq.npz"
    save_sequence(path, make_sequence(seed=1))
    before = path.read_bytes()

    def half_write(fh, **arrays):
        fh.write(b"PK partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(contract.np, "savez_compressed", half_write)
    with pytest.raises(KeyboardInterrupt):
        save_sequence(path, make_sequence(seed=2))
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["seq.npz"]


def test_atomic_savez_writes_exactly_the_given_name(tmp_path):
    arrays = {"a": np.arange(3), "b": np.array("text")}
    path = contract._atomic_savez(tmp_path / "x.npz", arrays)
    assert os.listdir(tmp_path) == ["x.npz"]
    with np.load(path, allow_pickle=False) as f:
        assert_bitwise_equal(f["a"], arrays["a"])
        assert f["b"].dtype.kind == "U" and str(f["b"]) == "text"
    with pytest.raises(ContractError, match=r"^c: "):
        contract._atomic_savez(tmp_path / "y.npz", {"c": np.array([None], dtype=object)})


def test_text_writes_are_atomic_and_create_the_directory(tmp_path, monkeypatch):
    path = tmp_path / "sub" / "results.json"
    contract.write_text_atomic(path, '{"a": 1}\n')
    assert path.read_text(encoding="utf-8") == '{"a": 1}\n'
    assert os.listdir(path.parent) == ["results.json"]

    def boom(src, dst):
        raise OSError("disk on fire")

    monkeypatch.setattr(contract.os, "replace", boom)
    with pytest.raises(
        ContractError, match=r"^path: cannot write .*results.json.* \(disk on fire\)"
    ):
        contract.write_text_atomic(path, "σ partial")
    assert path.read_text(encoding="utf-8") == '{"a": 1}\n'
    assert os.listdir(path.parent) == ["results.json"]


def _strict_json(text: str):
    """json.loads that refuses NaN / Infinity, as JavaScript's JSON.parse does."""

    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_to_json_is_strict_json(tmp_path):
    """Non-finite floats (Python or NumPy, nested anywhere) become null; NumPy arrays,
    scalars, tuples and paths become JSON types; an unknown object is a TypeError unless
    a default converts it."""
    payload = {
        "a": float("nan"),
        "b": [1.5, np.float32(np.inf), (np.float64(-np.inf), 2)],
        "c": {"d": np.array([[1.0, np.nan], [3.0, 4.0]]), np.int64(7): np.bool_(True)},
        "e": tmp_path,
        "f": np.int64(3),
    }
    text = contract.to_json(payload, indent=1)
    assert _strict_json(text) == {
        "a": None,
        "b": [1.5, None, [None, 2]],
        "c": {"d": [[1.0, None], [3.0, 4.0]], "7": True},
        "e": str(tmp_path),
        "f": 3,
    }
    with pytest.raises(TypeError, match="not JSON serialisable: object"):
        contract.to_json({"x": object()})
    assert _strict_json(contract.to_json({"x": object()}, default=lambda o: "obj")) == {"x": "obj"}


# --------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------


def make_result(num_frames: int = 5, *, seed: int = 0, dtype=np.float64) -> TrackResult:
    rng = np.random.default_rng(seed)
    T = num_frames
    A = rng.normal(size=(T, 6, 6))
    pose = rng.normal(size=(T, 6)).astype(dtype)
    pose[0, 0] = -0.0  # signed zero must survive bit for bit
    log_evidence = rng.normal(size=T).astype(dtype)
    log_evidence[1] = -np.inf  # a frame whose evidence underflowed
    return TrackResult(
        pose=pose,
        pose_cov=(A @ np.swapaxes(A, 1, 2)).astype(dtype),
        ess=rng.uniform(1, 100, size=T).astype(dtype),
        log_evidence=log_evidence,
        mode_weight=rng.uniform(size=T).astype(dtype),
        resampled=rng.uniform(size=T) < 0.5,
        status=rng.integers(0, 2**10, size=T).astype(np.int32),
        seconds_per_frame=1.234e-3,
        model="2pt+em",
        num_particles=5000,
    )


def assert_results_bitwise_equal(a: TrackResult, b: TrackResult) -> None:
    for key in ("pose", "pose_cov", "ess", "log_evidence", "mode_weight", "resampled", "status"):
        assert_bitwise_equal(getattr(a, key), getattr(b, key))
    assert type(b.seconds_per_frame) is float and a.seconds_per_frame == b.seconds_per_frame
    assert type(b.model) is str and a.model == b.model
    assert type(b.num_particles) is int and a.num_particles == b.num_particles


def test_result_round_trip_is_bitwise_exact(tmp_path):
    result = make_result()
    path = save_result(tmp_path / "out.npz", result)
    loaded = load_result(path)
    assert_results_bitwise_equal(result, loaded)
    with np.load(path, allow_pickle=False) as f:
        assert set(f.files) == set(contract.RESULT_KEYS)
        assert f["model"].shape == () and f["model"].dtype.kind == "U"
        assert f["status"].dtype == np.int32 and f["resampled"].dtype == np.bool_
    assert os.listdir(tmp_path) == ["out.npz"]


def test_float32_result_is_stored_losslessly_as_float64(tmp_path):
    result = make_result(dtype=np.float32)
    loaded = load_result(save_result(tmp_path / "out.npz", result))
    assert loaded.pose.dtype == np.float64
    np.testing.assert_array_equal(loaded.pose.astype(np.float32), result.pose)
    np.testing.assert_array_equal(loaded.log_evidence, result.log_evidence.astype(np.float64))


def test_nan_seconds_per_frame_is_allowed(tmp_path):
    result = make_result()._replace(seconds_per_frame=float("nan"))
    assert np.isnan(load_result(save_result(tmp_path / "out.npz", result)).seconds_per_frame)


@pytest.mark.parametrize(
    "key, value",
    [
        ("pose", np.zeros((5, 7))),
        ("pose", np.zeros((0, 6))),
        ("pose_cov", np.zeros((5, 6, 5))),
        ("ess", np.zeros(4)),
        ("log_evidence", np.zeros((5, 1))),
        ("mode_weight", np.array(["a"] * 5)),
        ("resampled", np.full(5, 0.5)),
        ("status", np.full(5, 2**40)),
        ("status", np.zeros(6, dtype=np.int32)),
        ("seconds_per_frame", -1.0),
        ("seconds_per_frame", float("inf")),
        ("model", ""),
        ("model", 3),
        ("num_particles", 0),
        ("num_particles", 2.5),
        ("num_particles", True),
    ],
)
def test_invalid_result_names_the_field(tmp_path, key, value):
    bad = make_result()._replace(**{key: value})
    with pytest.raises(ContractError, match=rf"^{key}: "):
        validate_result(bad)
    with pytest.raises(ContractError, match=rf"^{key}: "):
        save_result(tmp_path / "out.npz", bad)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("key", contract.RESULT_KEYS)
def test_result_file_missing_key(tmp_path, key):
    path = save_result(tmp_path / "out.npz", make_result())
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files if k != key}
    np.savez(path, **arrays)
    with pytest.raises(ContractError, match=rf"^{key}: missing required key"):
        load_result(path)


def test_result_file_with_wrong_shapes_or_types(tmp_path):
    path = save_result(tmp_path / "out.npz", make_result())
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    np.savez(tmp_path / "a.npz", **{**arrays, "pose_cov": arrays["pose_cov"][:, :3]})
    with pytest.raises(ContractError, match=r"^pose_cov: expected shape \(T, 6, 6\) with T=5"):
        load_result(tmp_path / "a.npz")
    np.savez(tmp_path / "b.npz", **{**arrays, "model": np.array(7)})
    with pytest.raises(ContractError, match=r"^model: expected a 0-d unicode array"):
        load_result(tmp_path / "b.npz")
    np.savez(tmp_path / "c.npz", **{**arrays, "num_particles": np.array([5000])})
    with pytest.raises(ContractError, match=r"^num_particles: "):
        load_result(tmp_path / "c.npz")
    with pytest.raises(ContractError, match=r"^path: no such file"):
        load_result(tmp_path / "missing.npz")


def test_a_ragged_field_is_named_by_its_own_check():
    """``np.shape`` of ragged nested lists raises; the frame-count check skips such a
    field, and the field's conversion names it."""
    value = np.asarray(_BASE.tail)
    ragged = [value[0], value[1][:1]] + list(value[2:])
    with pytest.raises(ContractError, match=r"^tail: cannot convert to an array"):
        validate_sequence(_set(_BASE, "tail", ragged))
