"""Hypothesis fuzz of the sequence loader and the command line.

Every corrupted sequence file must either be rejected with ONE line naming the
problem (``ContractError`` from ``load_sequence``; exit status 2 and one stderr line,
no traceback and no output file from ``jaxneedle track``) or be handled (a valid
sequence with no NaN reaching the filter).  Never a crash, never a hang.

The CLI fuzz replaces ``jaxneedle.api.track`` by a fast stand-in (the loader and the
command are under test, not the filter); ``test_reliability.py`` runs the real filter
on the "handled" cases (NaN, inf and huge pixels).
"""

from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import make_sequence
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxneedle import api, cli, contract
from jaxneedle.contract import ContractError, TrackResult

KEYS = contract.REQUIRED_SEQUENCE_KEYS + contract.OPTIONAL_SEQUENCE_KEYS[:3]
BASE = contract.sequence_to_arrays(make_sequence(num_frames=3, num_cameras=2, num_body=2))

# --------------------------------------------------------------------------- mutations


def _mutations():
    """(name, key, draw -> new value or a marker) strategies over one sequence key."""
    key = st.sampled_from(KEYS)
    special = st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 1e30, 0.0, -1.0])

    def inject(draw, arr, value):
        arr = np.array(arr, dtype=np.float64, copy=True)
        if arr.size == 0:
            return arr
        flat = arr.reshape(-1)
        idx = draw(st.lists(st.integers(0, flat.size - 1), min_size=1, max_size=3))
        flat[idx] = value
        return arr

    @st.composite
    def mutated(draw):
        arrays = {k: np.array(v, copy=True) for k, v in BASE.items()}
        kind = draw(
            st.sampled_from(
                [
                    "special",
                    "shape",
                    "dtype",
                    "drop",
                    "empty_t",
                    "empty_m",
                    "three_cameras",
                    "radius",
                    "arc",
                    "intrinsics",
                    "extra",
                    "scalar",
                ]
            )
        )
        k = draw(key)
        if kind == "special":
            arrays[k] = inject(draw, arrays[k], draw(special))
        elif kind == "shape":
            arr = arrays[k]
            axis_shapes = [
                arr.reshape(-1),
                arr[..., None],
                np.zeros((4, 5)),
                np.zeros(arr.shape[:-1] + (arr.shape[-1] + 1,)) if arr.ndim else np.zeros(2),
            ]
            arrays[k] = draw(st.sampled_from(axis_shapes))
        elif kind == "dtype":
            arr = arrays[k]
            arrays[k] = draw(
                st.sampled_from(
                    [
                        arr.astype(np.complex128),
                        arr.astype("U8"),
                        arr.astype(bool),
                        np.array(arr, dtype=np.float16),
                        (arr * 2).astype(np.int64),
                    ]
                )
            )
        elif kind == "drop":
            arrays.pop(k, None)
        elif kind == "empty_t":
            for name in ("tail", "tail_valid", "tip", "tip_valid", "body", "body_valid"):
                arrays[name] = arrays[name][:0]
            for name in ("actions", "gt_pose"):
                arrays[name] = arrays[name][:0]
        elif kind == "empty_m":
            arrays["body"] = arrays["body"][:, :, :0]
            arrays["body_valid"] = arrays["body_valid"][:, :, :0]
        elif kind == "three_cameras":
            full = draw(st.booleans())
            names = (
                ["intrinsics", "extrinsics", "image_size"]
                + ["tail", "tail_valid", "tip", "tip_valid", "body", "body_valid"]
                if full
                else [draw(st.sampled_from(["intrinsics", "tail", "body_valid"]))]
            )
            for name in names:
                a = arrays[name]
                axis = 0 if name in ("intrinsics", "extrinsics", "image_size") else 1
                arrays[name] = np.concatenate([a, np.take(a, [0], axis=axis)], axis=axis)
        elif kind == "radius":
            arrays["needle_radius"] = np.array(draw(st.sampled_from([0.0, -0.01, np.nan, 1e-300])))
        elif kind == "arc":
            arrays["needle_arc"] = np.array(
                draw(st.sampled_from([0.0, -1.0, 2 * np.pi, 7.0, np.inf, np.nan]))
            )
        elif kind == "intrinsics":
            K = arrays["intrinsics"].copy()
            c = draw(st.integers(0, K.shape[0] - 1))
            choice = draw(st.sampled_from(["zero_f", "neg_f", "zero", "skew_row", "last_row"]))
            if choice == "zero_f":
                K[c, 0, 0] = 0.0
            elif choice == "neg_f":
                K[c, 1, 1] = -K[c, 1, 1]
            elif choice == "zero":
                K[c] = 0.0
            elif choice == "skew_row":
                K[c, 1, 0] = 3.0
            else:
                K[c, 2] = [0.0, 0.0, 2.0]
            arrays["intrinsics"] = K
        elif kind == "extra":
            arrays["my_metadata"] = np.arange(3)
        elif kind == "scalar":
            arrays[k] = np.array(draw(st.sampled_from([0.0, 1.0, np.nan])))
        return kind, k, arrays

    return mutated()


def _write(path: Path, arrays: dict) -> Path:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def _assert_clean_rejection(message: str) -> None:
    assert "\n" not in message.strip(), message
    assert "Traceback" not in message
    first = message.split(":", 1)[0]
    names = set(contract.Sequence._fields) | {"path"}
    assert first in names, message


def _assert_handled(seq: contract.Sequence) -> None:
    for px, valid in ((seq.tail, seq.tail_valid), (seq.tip, seq.tip_valid)):
        assert np.all(np.isfinite(px))
        assert valid.dtype == bool
    assert np.all(np.isfinite(seq.body))
    assert seq.num_frames >= 1 and seq.num_cameras >= 1
    assert seq.needle_radius > 0 and 0 < seq.needle_arc < 2 * np.pi
    assert np.all(seq.intrinsics[:, 0, 0] > 0) and np.all(seq.intrinsics[:, 1, 1] > 0)


# --------------------------------------------------------------------------- loader


@settings(max_examples=60, deadline=None)
@given(_mutations())
def test_load_sequence_rejects_in_one_line_or_handles(tmp_path_factory, case):
    kind, key, arrays = case
    path = _write(tmp_path_factory.mktemp("fuzz") / "seq.npz", arrays)
    try:
        seq = contract.load_sequence(path)
    except ContractError as exc:
        _assert_clean_rejection(str(exc))
    else:
        _assert_handled(seq)


@settings(max_examples=30, deadline=None)
@given(st.binary(min_size=0, max_size=400), st.booleans())
def test_corrupt_bytes_are_rejected_naming_the_path(tmp_path_factory, blob, zip_header):
    path = tmp_path_factory.mktemp("corrupt") / "seq.npz"
    path.write_bytes((b"PK\x03\x04" if zip_header else b"") + blob)
    with pytest.raises(ContractError) as info:
        contract.load_sequence(path)
    _assert_clean_rejection(str(info.value))


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 10_000))
def test_truncated_archive_is_rejected(tmp_path_factory, cut):
    buf = io.BytesIO()
    np.savez(buf, **BASE)
    data = buf.getvalue()
    path = tmp_path_factory.mktemp("trunc") / "seq.npz"
    path.write_bytes(data[: min(cut, len(data) - 1)])
    with pytest.raises(ContractError) as info:
        contract.load_sequence(path)
    _assert_clean_rejection(str(info.value))


def test_pickled_object_array_is_rejected(tmp_path):
    arrays = dict(BASE)
    arrays["tail"] = np.array([{"x": 1}, None], dtype=object)
    path = tmp_path / "seq.npz"
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)  # np.savez pickles object arrays
    with pytest.raises(ContractError, match="^tail: object"):
        contract.load_sequence(path)


def test_plain_pickle_file_is_rejected(tmp_path):
    path = tmp_path / "seq.npz"
    path.write_bytes(pickle.dumps(dict(BASE)))
    with pytest.raises(ContractError, match="^path: "):
        contract.load_sequence(path)


def test_zip_with_a_pickled_member_is_rejected(tmp_path):
    path = tmp_path / "seq.npz"
    with zipfile.ZipFile(path, "w") as zf:
        for k, v in BASE.items():
            buf = io.BytesIO()
            np.save(buf, v if k != "body" else np.array([v], dtype=object), allow_pickle=True)
            zf.writestr(k + ".npy", buf.getvalue())
    with pytest.raises(ContractError, match="^body: "):
        contract.load_sequence(path)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(ContractError, match="^path: no such file"):
        contract.load_sequence(tmp_path / "nope.npz")
    with pytest.raises(ContractError, match="^path: .* is a directory"):
        contract.load_sequence(tmp_path)


# --------------------------------------------------------------------------- CLI


def _fake_result(seq: contract.Sequence) -> TrackResult:
    t = seq.num_frames
    return TrackResult(
        pose=np.zeros((t, 6)),
        pose_cov=np.tile(np.eye(6), (t, 1, 1)),
        ess=np.ones(t),
        log_evidence=np.zeros(t),
        mode_weight=np.ones(t),
        resampled=np.zeros(t, bool),
        status=np.zeros(t, np.int32),
        seconds_per_frame=0.0,
        model="2pt+em",
        num_particles=8,
    )


@pytest.fixture
def fake_track(monkeypatch):
    calls = []

    def track(seq, **kwargs):
        calls.append(kwargs)
        return _fake_result(seq)

    monkeypatch.setattr(api, "track", track)
    return calls


def _cli(argv, capsys):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# capsys is read (and so reset) once per example.
@settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(_mutations())
def test_cli_track_rejects_in_one_line_and_writes_nothing(
    tmp_path_factory, capsys, fake_track, case
):
    kind, key, arrays = case
    d = tmp_path_factory.mktemp("cli")
    seq_path = _write(d / "seq.npz", arrays)
    out = d / "out.npz"
    try:
        contract.load_sequence(seq_path)
        loadable = True
    except ContractError:
        loadable = False
    code, stdout, err = _cli(["track", seq_path, "-o", out, "--particles", "8"], capsys)
    if loadable:
        assert code == 0, err
        assert out.exists()
        contract.load_result(out)
    else:
        assert code == 2
        lines = err.splitlines()
        assert len(lines) == 1 and lines[0].startswith("jaxneedle: error: "), err
        # the CLI names the file, then the key (contract messages start with the key)
        message = lines[0][len("jaxneedle: error: ") :]
        if not message.startswith("path: "):
            assert message.startswith(f"{seq_path}: "), message
            message = message[len(f"{seq_path}: ") :]
        _assert_clean_rejection(message)
        assert "Traceback" not in err and stdout == ""
        assert not out.exists()
    assert sorted(p.name for p in d.iterdir()) == sorted(
        ["seq.npz"] + (["out.npz"] if loadable else [])
    )


@pytest.mark.parametrize(
    "argv_tail, fragment",
    [
        (["--model", "nope"], "--model: expected one of"),
        (["--pixel-sigma", "-1"], "--pixel-sigma: expected finite values > 0"),
        (["--pixel-sigma", "nan"], "--pixel-sigma"),
        (["--motion-std", "inf", "1e-3"], "--motion-std: expected two finite values >= 0"),
        (["--motion-std", "nan", "1e-3"], "--motion-std"),
        (["--init-std", "inf", "0.1"], "--init-std"),
        (["--ess-threshold", "1.5"], "--ess-threshold: expected in [0, 1]"),
        (["--seed", "-3"], "--seed: expected an integer >= 0"),
    ],
)
def test_cli_bad_track_options_fail_before_any_work(tmp_path, capsys, argv_tail, fragment):
    seq_path = contract.save_sequence(tmp_path / "seq.npz", make_sequence(num_frames=3))
    out = tmp_path / "out.npz"
    compiled_before = api.compile_count()
    code, stdout, err = _cli(["track", seq_path, "-o", out, *argv_tail], capsys)
    assert code == 2
    lines = err.splitlines()
    assert len(lines) == 1 and fragment in lines[0], err
    assert not out.exists() and stdout == ""
    assert api.compile_count() == compiled_before


@pytest.mark.parametrize("argv_tail", [["--particles", "0"], ["--particles", "-5"]])
def test_cli_nonpositive_particles_is_a_usage_error(tmp_path, capsys, argv_tail):
    seq_path = contract.save_sequence(tmp_path / "seq.npz", make_sequence(num_frames=3))
    with pytest.raises(SystemExit) as info:
        cli.main(["track", str(seq_path), "-o", str(tmp_path / "out.npz"), *argv_tail])
    assert info.value.code == 2
    assert "expected a positive integer" in capsys.readouterr().err
    assert not (tmp_path / "out.npz").exists()


def test_cli_missing_sequence_file(tmp_path, capsys):
    code, _, err = _cli(["track", tmp_path / "none.npz", "-o", tmp_path / "out.npz"], capsys)
    assert code == 2 and err.count("\n") == 1 and "path: no such file" in err
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- track options


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"model": "nope"}, "model"),
        ({"num_particles": 0}, "num_particles"),
        ({"num_particles": -1}, "num_particles"),
        ({"num_particles": 2.5}, "num_particles"),
        ({"num_particles": True}, "num_particles"),
        ({"pixel_sigma": -1.0}, "pixel_sigma"),
        ({"pixel_sigma": 0.0}, "pixel_sigma"),
        ({"pixel_sigma": [1.0, 2.0, 3.0]}, "pixel_sigma"),
        ({"motion_std": (-1e-4, 1e-3)}, "motion_std"),
        ({"motion_std": (np.nan, 1e-3)}, "motion_std"),
        ({"motion_std": 1e-4}, "motion_std"),
        ({"motion_std": (1e-4, 1e-3, 1.0)}, "motion_std"),
        ({"init_std": (1e-3, -0.1)}, "init_std"),
        ({"resampling": "multinomialish"}, "resampling"),
        ({"ess_threshold": np.nan}, "ess_threshold"),
        ({"seed": -1}, "seed"),
        ({"chunk_size": 0}, "chunk_size"),
        ({"reinit_after": -1}, "reinit_after"),
    ],
)
def test_bad_track_options_raise_before_tracing(kwargs, name):
    seq = make_sequence(num_frames=3)
    compiled_before = api.compile_count()
    with pytest.raises(ValueError, match=f"^{name}: "):
        api.track(seq, **{"num_particles": 8, **kwargs})
    assert api.compile_count() == compiled_before


@pytest.mark.parametrize(
    "name, value, fragment",
    [  # value: a function of the number of cameras C
        ("sigma_px", lambda c: [1.0] * (c + 1), r"expected shape \(\d,\) \(one per camera\)"),
        ("sigma_px", lambda c: "C", "expected a number, got 'C'"),
        ("sigma_px", lambda c: [0.0] * c, r"expected finite values in \[0.001, 100000\]"),
        ("ep_std", lambda c: [2.0] * 4, r"expected shape \(5,\)"),
        ("pose_std", lambda c: [np.nan] * 6, "expected finite values"),
        ("outlier_prob", lambda c: 1.0, r"expected finite values in \[0, 1\)"),
        ("outlier_prob", lambda c: None, "expected finite values"),
        ("nccs_gain", lambda c: -1.0, r"expected finite values in \[0, inf\)"),
        ("nccs_width_px", lambda c: 3.0, r"expected finite values in \(0, 1\.67\]"),
        ("nccs_width_px", lambda c: [1.5, 1.5], r"expected shape \(\)"),
        ("ep_dof", lambda c: 0.0, r"expected values in \(0, inf\]"),
        ("ep_dof", lambda c: np.nan, r"expected values in \(0, inf\]"),
        ("ep_dof", lambda c: -np.inf, r"expected values in \(0, inf\]"),
        ("ep_cov_scale", lambda c: np.inf, r"expected finite values in \(0, inf\)"),
        ("ep_cov_scale", lambda c: [2.0], r"expected shape \(\)"),
    ],
)
def test_bad_obs_params_raise_before_tracing(name, value, fragment):
    from jaxneedle.observations import default_obs_params

    seq = make_sequence(num_frames=3)
    base = default_obs_params(seq.num_cameras)
    compiled_before = api.compile_count()
    bad = base._replace(**{name: value(seq.num_cameras)})
    with pytest.raises(ValueError, match=f"^obs_params\\.{name}: {fragment}"):
        api.track(seq, num_particles=8, obs_params=bad)
    with pytest.raises(ValueError, match="^obs_params: expected an ObsParams"):
        api.track(seq, num_particles=8, obs_params=base._asdict())
    assert api.compile_count() == compiled_before


def test_obs_params_in_float64_track_like_the_defaults():
    """Valid user parameters, here float64 NumPy arrays, are converted to the filter's
    dtype: the same estimates as the defaults they equal."""
    from jaxneedle.observations import default_obs_params

    seq = make_sequence(num_frames=3)
    given = default_obs_params(seq.num_cameras, 1.0)
    given = given._replace(**{k: np.asarray(v, np.float64) for k, v in given._asdict().items()})
    a = api.track(seq, num_particles=16, obs_params=given)
    b = api.track(seq, num_particles=16)
    np.testing.assert_array_equal(a.pose, b.pose)


def test_an_infinite_ep_dof_is_accepted():
    """``ep_dof = inf`` (the Gaussian EP residual) is a valid value, checked as such."""
    from jaxneedle.observations import default_obs_params

    params = default_obs_params(2)._replace(ep_dof=np.inf)
    checked = api.check_obs_params(params, 2)
    assert float(checked.ep_dof) == np.inf and checked.ep_dof.dtype == api.DTYPE


def test_bad_sequence_argument_to_track():
    with pytest.raises(ValueError, match="^sequence: "):
        api.track(42, num_particles=8)
    with pytest.raises(ValueError, match="^path: no such file"):
        api.track("/nonexistent/seq.npz", num_particles=8)
