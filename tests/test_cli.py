"""Tests for the jaxneedle command line (jaxneedle.cli)."""

from __future__ import annotations

import io
import json
import os
import re
import subprocess
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import make_sequence

from jaxneedle import cli, contract
from jaxneedle.contract import TrackResult

ROOT = Path(__file__).resolve().parents[1]


def run(argv, capsys):
    """``main(argv)`` -> (exit code, stdout, stderr)."""
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def stub_folder_command(monkeypatch, module: str, func: str, summary: dict) -> list:
    """Replace ``module.func``, the function a folder-writing command (``demo``,
    ``reproduce``, ``bench``) calls, by a stub that returns ``summary``; the returned
    list collects each call as ``(out_dir, kwargs)``."""
    calls = []

    def fake(out_dir, **kwargs):
        calls.append((out_dir, kwargs))
        return summary

    monkeypatch.setitem(sys.modules, module, types.SimpleNamespace(**{func: fake}))
    return calls


def assert_one_line_error(code: int, err: str, *fragments: str) -> None:
    assert code == 2
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("jaxneedle: error: ")
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def result_for(pose: np.ndarray, *, seconds_per_frame: float = 2e-3) -> TrackResult:
    T = pose.shape[0]
    return TrackResult(
        pose=pose,
        pose_cov=np.tile(np.eye(6) * 1e-6, (T, 1, 1)),
        ess=np.linspace(100.0, 200.0, T),
        log_evidence=np.zeros(T),
        mode_weight=np.ones(T),
        resampled=np.zeros(T, dtype=bool),
        status=np.zeros(T, dtype=np.int32),
        seconds_per_frame=seconds_per_frame,
        model="2pt+em",
        num_particles=256,
    )


def rotvec(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(R)[0].reshape(3)


def perturbed_pose(gt: np.ndarray, pos_mm, rot_deg, seed: int = 0) -> np.ndarray:
    """``gt`` moved by exactly ``pos_mm`` / rotated (on the left) by ``rot_deg`` per frame."""
    rng = np.random.default_rng(seed)
    est = gt.copy()
    for t in range(gt.shape[0]):
        d = rng.normal(size=3)
        a = rng.normal(size=3)
        est[t, :3] += 1e-3 * pos_mm[t] * d / np.linalg.norm(d)
        dR = cv2.Rodrigues(np.radians(rot_deg[t]) * a / np.linalg.norm(a))[0]
        est[t, 3:] = rotvec(dR @ cv2.Rodrigues(gt[t, 3:])[0])
    return est


@pytest.fixture
def files(tmp_path):
    """A saved sequence (with gt_pose) and a result with known errors 1..4 mm / deg."""
    seq = make_sequence(num_frames=4)
    seq_path = contract.save_sequence(tmp_path / "seq.npz", seq)
    est = perturbed_pose(seq.gt_pose, [1.0, 2.0, 3.0, 4.0], [4.0, 3.0, 2.0, 1.0])
    out_path = contract.save_result(tmp_path / "out.npz", result_for(est))
    return types.SimpleNamespace(dir=tmp_path, seq=seq_path, out=out_path, sequence=seq)


# --------------------------------------------------------------------------------------
# evaluate
# --------------------------------------------------------------------------------------


def _numbers(line: str) -> dict[str, float]:
    return {k: float(v) for k, v in re.findall(r"(mean|median|rmse|final) (-?[\d.]+)", line)}


def test_evaluate_prints_the_known_errors(files, capsys):
    code, out, err = run(["evaluate", files.seq, files.out], capsys)
    assert code == 0 and err == ""
    lines = out.strip().splitlines()
    assert lines[0].startswith("evaluate: 4 frames")
    pos = _numbers(next(line for line in lines if line.startswith("position error (mm)")))
    rot = _numbers(next(line for line in lines if line.startswith("rotation error (deg)")))
    rmse = np.sqrt(np.mean(np.array([1.0, 2.0, 3.0, 4.0]) ** 2))
    assert pos == pytest.approx({"mean": 2.5, "median": 2.5, "rmse": rmse, "final": 4.0}, abs=1e-4)
    assert rot == pytest.approx({"mean": 2.5, "median": 2.5, "rmse": rmse, "final": 1.0}, abs=1e-4)


def test_evaluate_json_and_skip(files, capsys):
    code, out, _ = run(["evaluate", files.seq, files.out, "--skip", "2", "--json"], capsys)
    assert code == 0
    payload = json.loads(out)
    assert payload["frames"] == 2 and payload["skip"] == 2
    assert payload["position_mm"]["mean"] == pytest.approx(3.5, abs=1e-9)
    assert payload["rotation_deg"]["mean"] == pytest.approx(1.5, abs=1e-9)
    assert payload["position_mm"]["rmse"] == pytest.approx(np.sqrt(12.5), abs=1e-9)
    # --json is also accepted before the command
    code, out2, _ = run(["--json", "evaluate", files.seq, files.out, "--skip", "2"], capsys)
    assert code == 0 and json.loads(out2) == payload


def test_json_summary_is_strict_json_with_nan(files, capsys):
    """A NaN in the summary (here: a result with a NaN pose, which the contract allows)
    is printed as null, so that any JSON parser reads --json output."""
    result = contract.load_result(files.out)
    pose = result.pose.copy()
    pose[3, 0] = np.nan
    nan_out = contract.save_result(files.dir / "nan.npz", result._replace(pose=pose))
    code, out, err = run(["--json", "evaluate", files.seq, nan_out], capsys)
    assert code == 0
    assert err.splitlines() == [
        f"jaxneedle: warning: 1 of 4 evaluated frames have a non-finite pose in {nan_out}: "
        "the statistics that include them are NaN"
    ]
    assert "NaN" not in out
    payload = json.loads(out, parse_constant=lambda name: pytest.fail(f"not JSON: {name}"))
    assert payload["position_mm"]["final"] is None and payload["position_mm"]["mean"] is None
    assert payload["rotation_deg"]["final"] == pytest.approx(1.0)


def test_evaluate_without_ground_truth(files, capsys):
    no_gt = contract.save_sequence(files.dir / "nogt.npz", make_sequence(with_gt_pose=False))
    code, _, err = run(["evaluate", no_gt, files.out], capsys)
    assert_one_line_error(code, err, "gt_pose:")


def test_evaluate_frame_mismatch(files, capsys):
    longer = contract.save_sequence(files.dir / "long.npz", make_sequence(num_frames=5))
    code, _, err = run(["evaluate", longer, files.out], capsys)
    assert_one_line_error(code, err, "pose:", "4 frames", "5")


def test_evaluate_skip_too_large(files, capsys):
    code, _, err = run(["evaluate", files.seq, files.out, "--skip", "4"], capsys)
    assert_one_line_error(code, err, "skip:")


# --------------------------------------------------------------------------------------
# Bad input: one line on stderr, exit 2, nothing written
# --------------------------------------------------------------------------------------


def test_missing_file(tmp_path, capsys):
    code, out, err = run(["evaluate", tmp_path / "nope.npz", tmp_path / "nope2.npz"], capsys)
    assert_one_line_error(code, err, "path: no such file", "nope.npz")
    assert out == ""


@pytest.mark.parametrize("command", ["track", "evaluate"])
def test_corrupt_npz(tmp_path, capsys, command, files):
    bad = tmp_path / "corrupt.npz"
    bad.write_bytes(b"PK\x03\x04 definitely not a zip archive")
    out_path = tmp_path / "result.npz"
    argv = (
        ["track", bad, "-o", out_path, "--particles", "16"]
        if command == "track"
        else ["evaluate", bad, files.out]
    )
    code, _, err = run(argv, capsys)
    assert_one_line_error(code, err, "path:", "corrupt.npz")
    assert not out_path.exists()


def test_sequence_with_a_bad_key(tmp_path, capsys):
    arrays = contract.sequence_to_arrays(make_sequence())
    arrays["extrinsics"] = arrays["extrinsics"].copy()
    arrays["extrinsics"][1, :3, :3] *= 2.0  # not a rigid transform
    np.savez(tmp_path / "bad.npz", **arrays)
    out_path = tmp_path / "out.npz"
    code, _, err = run(["track", tmp_path / "bad.npz", "-o", out_path], capsys)
    assert_one_line_error(code, err, "extrinsics: camera 1:")
    assert not out_path.exists()
    assert sorted(os.listdir(tmp_path)) == ["bad.npz"]


def test_bad_output_name_fails_before_any_work(files, capsys, monkeypatch):
    def never(*args, **kwargs):
        raise AssertionError("track must not run")

    monkeypatch.setitem(sys.modules, "jaxneedle.api", types.SimpleNamespace(track=never))
    code, _, err = run(["track", files.seq, "-o", files.dir / "result.txt"], capsys)
    assert_one_line_error(code, err, "path: expected a file name ending in .npz")
    code, _, err = run(["track", files.seq, "-o", files.dir / "no/dir/r.npz"], capsys)
    assert_one_line_error(code, err, "path: directory")
    locked = files.dir / "locked"
    locked.mkdir()
    real_open = os.open

    def refusing_open(path, flags, *args, **kwargs):  # as a read-only directory does
        if os.path.dirname(os.fspath(path)) == str(locked) and flags & os.O_CREAT:
            raise PermissionError(13, "Permission denied", os.fspath(path))
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(contract.os, "open", refusing_open)
    code, _, err = run(["track", files.seq, "-o", locked / "r.npz"], capsys)
    assert_one_line_error(code, err, f"path: cannot write to directory '{locked}'")


def test_output_that_is_an_input_is_refused(files, capsys, monkeypatch):
    def never(*args, **kwargs):
        raise AssertionError("must not run")

    monkeypatch.setitem(sys.modules, "jaxneedle.api", types.SimpleNamespace(track=never))
    monkeypatch.setitem(
        sys.modules, "jaxneedle.dlc", types.SimpleNamespace(sequence_from_dlc=never)
    )
    before = files.seq.read_bytes()
    monkeypatch.chdir(files.dir)
    code, _, err = run(["track", files.seq, "-o", "./seq.npz"], capsys)
    assert_one_line_error(code, err, f"-o/--output: ./seq.npz is also an input file ({files.seq})")
    assert files.seq.read_bytes() == before
    argv = ["from-dlc", "--camera", "a.csv", "--calibration", "calib.npz", "--radius-m", "0.01"]
    code, _, err = run([*argv, "--arc-rad", "2", "-o", "calib.npz"], capsys)
    assert_one_line_error(code, err, "-o/--output: calib.npz is also an input file (calib.npz)")


def test_unknown_model_name(files, capsys):
    pytest.importorskip("jaxneedle.api")
    out_path = files.dir / "unknown.npz"
    argv = ["track", files.seq, "-o", out_path, "--model", "no-such-model", "--particles", "16"]
    code, _, err = run(argv, capsys)
    assert_one_line_error(code, err)
    assert not out_path.exists()


def test_missing_command_module(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "jaxneedle.bench", None)  # import raises ImportError
    code, _, err = run(["bench", "--quick", "--out", tmp_path / "b"], capsys)
    assert_one_line_error(code, err, "'bench' command needs jaxneedle.bench")


def test_keyboard_interrupt(tmp_path, capsys, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setitem(sys.modules, "jaxneedle.demo", types.SimpleNamespace(run_demo=interrupted))
    code, out, err = run(["demo", "--out", tmp_path], capsys)
    assert code == 130 and out == ""
    assert err.splitlines() == ["jaxneedle: interrupted"]


def test_debug_adds_the_traceback_and_keeps_the_exit_status(tmp_path, capsys):
    code, out, err = run(["--debug", "evaluate", tmp_path / "a.npz", tmp_path / "b.npz"], capsys)
    assert code == 2 and out == ""
    assert "Traceback (most recent call last)" in err
    assert "ContractError: path: no such file" in err
    assert err.splitlines()[-1].startswith("jaxneedle: error: path: no such file")


def test_an_unexpected_exception_is_one_line_unless_debug(tmp_path, capsys, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("something\nbroke")

    monkeypatch.setitem(sys.modules, "jaxneedle.demo", types.SimpleNamespace(run_demo=broken))
    code, out, err = run(["demo", "--out", tmp_path], capsys)
    assert code == 1 and out == ""
    assert err.splitlines() == [
        "jaxneedle: error: internal error: RuntimeError: something broke "
        "(rerun with --debug for the traceback)"
    ]
    code, out, err = run(["demo", "--out", tmp_path, "--debug"], capsys)
    assert code == 1
    assert "Traceback" in err and 'raise RuntimeError("something' in err
    assert err.splitlines()[-1] == "jaxneedle: error: internal error: RuntimeError: something broke"


def test_out_of_memory_is_a_plain_message(tmp_path, capsys, monkeypatch):
    def too_big(*args, **kwargs):
        raise MemoryError("Unable to allocate 1.13 TiB")

    monkeypatch.setitem(sys.modules, "jaxneedle.demo", types.SimpleNamespace(run_demo=too_big))
    code, out, err = run(["demo", "--out", tmp_path], capsys)
    assert code == 1 and out == ""
    assert err.splitlines() == [
        "jaxneedle: error: out of memory (Unable to allocate 1.13 TiB): ask for less "
        "(fewer frames, particles or sequences, or no --render)"
    ]


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_termination_signal_during_a_write_leaves_no_partial_file(
    tmp_path, capsys, monkeypatch, signame
):
    """``kill`` / ``timeout`` / ``docker stop`` send SIGTERM: the command unwinds as on
    Ctrl-C, the atomic write removes its temporary file, the old file stays intact."""
    import os
    import signal

    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    sig = getattr(signal, signame)

    def write(handle):
        handle.write(b"x" * 100_000)
        handle.flush()
        os.kill(os.getpid(), sig)

    def demo(*args, **kwargs):
        contract.write_atomic(target, write)

    before = signal.getsignal(sig)
    monkeypatch.setitem(sys.modules, "jaxneedle.demo", types.SimpleNamespace(run_demo=demo))
    code, out, err = run(["demo", "--out", tmp_path], capsys)
    assert code == 128 + sig and out == ""
    assert err.splitlines() == [f"jaxneedle: terminated ({signame})"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]
    assert target.read_bytes() == b"old"
    assert signal.getsignal(sig) is before  # the previous handler is back


def test_a_termination_signal_whose_exception_is_swallowed_still_ends_the_command(
    tmp_path, capsys, monkeypatch
):
    """Python only prints an exception raised in a finaliser: a SIGTERM that lands there
    must still end the command as terminated, not as a success."""
    import os
    import signal

    def demo(*args, **kwargs):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
        except BaseException:  # noqa: BLE001 -- what a finaliser's caller does
            pass
        return {"summary_line": "demo: ok"}

    monkeypatch.setitem(sys.modules, "jaxneedle.demo", types.SimpleNamespace(run_demo=demo))
    code, out, err = run(["demo", "--out", tmp_path], capsys)
    assert code == 128 + signal.SIGTERM
    assert err.splitlines()[-1] == "jaxneedle: terminated (SIGTERM)"


@pytest.mark.parametrize("code", [0, 2, 130, 143])
def test_the_program_skips_the_interpreter_shutdown_only_when_interrupted(monkeypatch, code):
    """``jaxneedle`` (``cli.run``): a signal during XLA compilation left threads that
    crashed Python's shutdown (exit 139), so an interrupted command ends with
    ``os._exit``; any other status goes through ``sys.exit``."""

    class Exited(BaseException):
        pass

    calls = []

    def fake_exit(status):
        calls.append(("os._exit", status))
        raise Exited

    monkeypatch.setattr(cli, "main", lambda: code)
    monkeypatch.setattr(cli.os, "_exit", fake_exit)
    try:
        cli.run()
    except SystemExit as exc:
        calls.append(("sys.exit", exc.code))
    except Exited:
        pass
    assert calls == [("os._exit" if code >= 130 else "sys.exit", code)]


def test_demo_takes_frames_particles_and_seed(tmp_path, monkeypatch, capsys):
    calls = stub_folder_command(
        monkeypatch, "jaxneedle.demo", "run_demo", {"summary_line": "demo: ok"}
    )
    argv = ["demo", "--out", tmp_path, "--frames", 12, "--particles", 300, "--seed", 7]
    code, out, err = run(argv, capsys)
    assert code == 0 and out == "demo: ok\n"
    assert {k: calls[0][1][k] for k in ("num_frames", "num_particles", "seed")} == {
        "num_frames": 12,
        "num_particles": 300,
        "seed": 7,
    }
    code, out, err = run(["demo", "--out", tmp_path], capsys)
    assert code == 0 and calls[1][1]["num_frames"] is None and calls[1][1]["seed"] == 0


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--seed", "4294967296"], "--seed: expected an integer in [0, 4294967295], got"),
        (["--seed", "-1"], "--seed: expected an integer >= 0, got -1"),
        (["--frames", "0"], "--frames"),
        (["--particles", "0"], "--particles"),
    ],
)
def test_demo_refuses_bad_options_before_any_work(tmp_path, capsys, argv, fragment):
    out_dir = tmp_path / "demo"
    try:
        code, out, err = run(["demo", "--out", out_dir, *argv], capsys)
    except SystemExit as stop:  # argparse's usage errors
        code, err = stop.code, capsys.readouterr().err
    assert code == 2 and fragment in err and "Traceback" not in err
    assert not out_dir.exists()  # refused before the folder was made or anything simulated


def test_empty_cache_dir_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["--cache-dir", "", "evaluate", "a.npz", "b.npz"])
    assert info.value.code == 2
    assert "--cache-dir: expected a folder path, got an empty string" in capsys.readouterr().err


def test_contract_errors_name_the_file_and_spot_swapped_arguments(files, capsys):
    code, _, err = run(["evaluate", files.out, files.seq], capsys)
    assert_one_line_error(
        code,
        err,
        f"{files.out}: intrinsics: missing required key",
        "(this file holds a result, not a sequence)",
    )
    code, _, err = run(["evaluate", files.seq, files.seq], capsys)
    assert_one_line_error(
        code,
        err,
        f"{files.seq}: pose: missing required key",
        "(this file holds a sequence, not a result)",
    )


def test_usage_errors_exit_2(capsys):
    for argv in ([], ["track"], ["no-such-command"], ["track", "s.npz", "-o", "o.npz", "--x"]):
        with pytest.raises(SystemExit) as info:
            cli.main(argv)
        assert info.value.code == 2
    assert "usage:" in capsys.readouterr().err


# --------------------------------------------------------------------------------------
# --help
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("command", [None, *cli.COMMANDS])
def test_help(command, capsys):
    argv = ["--help"] if command is None else [command, "--help"]
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: jaxneedle")
    assert "example" in out
    if command is not None:
        assert f"jaxneedle {command}" in out.split("example")[-1]


def test_help_states_the_real_defaults(capsys):
    """No option shows '(default: None)'; the defaults stated in words are the library's."""
    api = pytest.importorskip("jaxneedle.api")
    from jaxneedle import experiments

    texts = {}
    for command in cli.COMMANDS:
        with pytest.raises(SystemExit):
            cli.main([command, "--help"])
        texts[command] = " ".join(capsys.readouterr().out.split())
        assert "(default: None)" not in texts[command], command
    full, quick = experiments.FULL, experiments.QUICK
    assert (
        f"(default: {full.num_particles}; {quick.num_particles} with --quick)" in texts["reproduce"]
    )
    assert f"(default: {full.num_trials})" in texts["reproduce"]
    assert quick.num_trials == full.num_trials and quick.num_frames == full.num_frames
    assert f"the {full.burn_in} burn-in frames (default: {full.num_frames})" in texts["reproduce"]
    stated = re.findall(r"\(default: the library's, (\S+) (\S+)\)", texts["track"])
    assert [tuple(map(float, pair)) for pair in stated] == [
        api.DEFAULT_MOTION_STD,
        api.DEFAULT_INIT_STD,
    ]
    for option in ("--outliers", "--drop"):
        assert re.search(
            rf"{option} \S+ probability of an? \w+ keypoint \(default: 0.0\)", texts["simulate"]
        )


def test_commands_list_matches_the_parser():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, type(parser._subparsers._actions[-1])))
    assert tuple(sub.choices) == cli.COMMANDS


def test_python_dash_m(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-m", "jaxneedle", "evaluate", "--help"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "usage: jaxneedle evaluate" in proc.stdout
    proc = subprocess.run(
        [sys.executable, "-m", "jaxneedle", "evaluate", "a.npz", "b.npz"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr


# --------------------------------------------------------------------------------------
# Wiring of the commands to the library (stand-in modules record the calls)
# --------------------------------------------------------------------------------------


def test_track_wiring_summary_and_result(files, capsys, monkeypatch):
    calls = []
    est = perturbed_pose(files.sequence.gt_pose, [2.0] * 4, [3.0] * 4, seed=5)

    def fake_track(seq, **kwargs):
        calls.append((seq, kwargs))
        return result_for(est, seconds_per_frame=1.5e-3)

    monkeypatch.setitem(sys.modules, "jaxneedle.api", types.SimpleNamespace(track=fake_track))
    out_path = files.dir / "tracked.npz"
    argv = ["track", files.seq, "-o", out_path, "--particles", "256", "--seed", "3"]
    code, out, err = run(argv, capsys)
    assert code == 0 and err == ""
    seq, kwargs = calls[-1]
    assert isinstance(seq, contract.Sequence) and seq.num_frames == 4
    assert kwargs == {
        "model": "2pt+em",
        "num_particles": 256,
        "seed": 3,
        "pixel_sigma": 1.0,
        "ess_threshold": 0.5,
    }
    line = out.strip()
    assert "\n" not in line
    assert "4 frames" in line and "1.500 ms/frame" in line and "mean ESS 150.0/256" in line
    assert "mean error 2.000 mm / 3.000 deg" in line
    loaded = contract.load_result(out_path)
    np.testing.assert_array_equal(loaded.pose, est)

    argv += ["--motion-std", "0.001", "0.01", "--init-std", "0.002", "0.2"]
    argv += ["--resample", "systematic", "--ess-threshold", "0.3", "--model", "nccs", "--json"]
    code, out, _ = run(argv, capsys)
    assert code == 0
    _, kwargs = calls[-1]
    assert kwargs["motion_std"] == (0.001, 0.01) and kwargs["init_std"] == (0.002, 0.2)
    assert kwargs["resampling"] == "systematic" and kwargs["ess_threshold"] == 0.3
    assert kwargs["model"] == "nccs"
    payload = json.loads(out)
    assert payload["frames"] == 4 and payload["ms_per_frame"] == pytest.approx(1.5)
    assert payload["position_error_mm"] == pytest.approx(2.0, abs=1e-9)
    assert payload["rotation_error_deg"] == pytest.approx(3.0, abs=1e-9)


def test_track_warns_that_init_std_needs_an_init_pose(files, capsys, monkeypatch):
    """--init-std only spreads the prior around the sequence's init_pose: without one
    (the automatic start) it is ignored, and track says so on stderr, even --quiet."""
    est = perturbed_pose(files.sequence.gt_pose, [1.0] * 4, [1.0] * 4)
    fake = types.SimpleNamespace(track=lambda seq, **kwargs: result_for(est))
    monkeypatch.setitem(sys.modules, "jaxneedle.api", fake)
    argv = ["--quiet", "track", files.seq, "-o", files.dir / "r.npz", "--init-std", "0.5", "3"]
    code, _, err = run(argv, capsys)
    assert code == 0 and err == ""  # the sequence has an init_pose
    bare = contract.save_sequence(files.dir / "bare.npz", files.sequence._replace(init_pose=None))
    code, _, err = run([*argv[:2], bare, *argv[3:]], capsys)
    assert code == 0
    assert err.splitlines() == [
        f"jaxneedle: warning: --init-std is ignored: {bare} has no init_pose, so the filter "
        "starts from the detections with their own spread ('jaxneedle simulate --init-pose' "
        "writes an init_pose)"
    ]
    code, _, err = run([*argv[:2], bare, *argv[3:5]], capsys)
    assert code == 0 and err == ""  # no --init-std, nothing to warn about


def test_track_library_error_writes_nothing(files, capsys, monkeypatch):
    def bad_model(seq, **kwargs):
        raise ValueError(f"model: unknown model {kwargs['model']!r}")

    monkeypatch.setitem(sys.modules, "jaxneedle.api", types.SimpleNamespace(track=bad_model))
    out_path = files.dir / "never.npz"
    code, _, err = run(["track", files.seq, "-o", out_path, "--model", "bogus"], capsys)
    assert_one_line_error(code, err, "model: unknown model 'bogus'")
    assert not out_path.exists()


def test_simulate_wiring(tmp_path, capsys, monkeypatch):
    calls = []
    seq = make_sequence(num_frames=3)

    def fake_simulate(**kwargs):
        calls.append(kwargs)
        return types.SimpleNamespace(sequence=seq)

    monkeypatch.setitem(
        sys.modules, "jaxneedle.simulator", types.SimpleNamespace(simulate=fake_simulate)
    )
    out_path = tmp_path / "sim.npz"
    code, out, _ = run(["simulate", "-o", out_path, "--motion", "moving", "--seed", "4"], capsys)
    assert code == 0
    assert calls[-1] == {
        "scene": "paper",
        "motion": "moving",
        "num_frames": 60,
        "sigma_px": 1.0,
        "seed": 4,
        "render": False,
        "detection_image": "segmentation",
        "include_init_pose": False,
        "outlier_rate": 0.0,
        "drop_rate": 0.0,
    }
    assert f"wrote {out_path} (3 frames, 2 cameras, 3 body slots)" in out
    np.testing.assert_array_equal(contract.load_sequence(out_path).tail, seq.tail)
    argv = ["simulate", "-o", out_path, "--scene", "hd", "--frames", "3", "--sigma", "0.5"]
    argv += ["--radius-m", "0.01", "--arc-rad", "3.1", "--outliers", "0.1", "--drop", "0.2"]
    code, _, _ = run([*argv, "--render", "--detection-image", "keypoints", "--init-pose"], capsys)
    assert code == 0
    assert calls[-1] == {
        "scene": "hd",
        "motion": "static",
        "num_frames": 3,
        "sigma_px": 0.5,
        "seed": 0,
        "render": True,
        "detection_image": "keypoints",
        "include_init_pose": True,
        "radius_m": 0.01,
        "arc_rad": 3.1,
        "outlier_rate": 0.1,
        "drop_rate": 0.2,
    }
    with pytest.raises(SystemExit):
        cli.main(["simulate", "-o", str(out_path), "--drop", "1.5"])
    assert "--drop: expected a probability in [0, 1], got '1.5'" in capsys.readouterr().err
    calls.clear()
    code, _, err = run(
        ["simulate", "-o", tmp_path / "kp.npz", "--detection-image", "keypoints"], capsys
    )
    assert_one_line_error(code, err, "--detection-image: only used with --render")
    assert calls == [] and not (tmp_path / "kp.npz").exists()


def test_from_dlc_wiring(tmp_path, capsys, monkeypatch):
    calls = []

    def fake_from_dlc(**kwargs):
        calls.append(kwargs)
        return make_sequence(num_cameras=1, num_body=2)

    monkeypatch.setitem(
        sys.modules, "jaxneedle.dlc", types.SimpleNamespace(sequence_from_dlc=fake_from_dlc)
    )
    out_path = tmp_path / "dlc.npz"
    argv = ["from-dlc", "--camera", "l.h5", "--camera", "r.csv", "--calibration", "c.yaml"]
    argv += ["--radius-m", "0.012", "--arc-rad", "2.36", "--body", "b1", "b2", "-o", out_path]
    code, out, _ = run([*argv, "--json"], capsys)
    assert code == 0
    assert calls[-1] == {
        "camera_files": ["l.h5", "r.csv"],
        "calibration": "c.yaml",
        "radius_m": 0.012,
        "arc_rad": 2.36,
        "actions": None,
        "likelihood_threshold": 0.6,
        "tail": "tail",
        "tip": "tip",
        "body": ["b1", "b2"],
        "individual": None,
        "image_size": None,
        "unit_m": 1.0,
        "undistort": True,
    }
    payload = json.loads(out)
    assert payload["cameras"] == 1 and payload["body_slots"] == 2
    assert contract.load_sequence(out_path).num_cameras == 1
    argv += ["--individual", "n2", "--image-size", "640", "480", "--unit-m", "0.001"]
    code, _, _ = run([*argv, "--no-undistort"], capsys)
    assert code == 0
    assert calls[-1]["individual"] == "n2" and calls[-1]["image_size"] == (640, 480)
    assert calls[-1]["unit_m"] == 0.001 and calls[-1]["undistort"] is False
    for bad in (["--unit-m", "0"], ["--image-size", "640", "x"]):
        with pytest.raises(SystemExit) as info:
            cli.main([str(a) for a in argv] + bad)
        assert info.value.code == 2
        assert f"{bad[0]}: expected a positive " in capsys.readouterr().err


def test_from_dlc_errors_name_the_cli_options(tmp_path, capsys):
    """The library's advice to pass image_size / individual names the CLI options too,
    and following it works."""
    pytest.importorskip("jaxneedle.dlc")
    from test_dlc import K0, write_dlc_csv

    rng = np.random.default_rng(0)
    xy = rng.uniform(10, 200, size=(3, 2, 5, 2))
    lik = np.ones((3, 2, 5))
    write_dlc_csv(tmp_path / "multi.csv", xy, lik, individuals=["n1", "n2"])
    mono = tmp_path / "mono.yaml"
    fs = cv2.FileStorage(str(mono), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", K0)
    fs.release()
    out_path = tmp_path / "seq.npz"
    argv = ["from-dlc", "--camera", tmp_path / "multi.csv", "--calibration", mono]
    argv += ["--radius-m", "0.005", "--arc-rad", "2.5", "-o", out_path]
    code, _, err = run(argv, capsys)
    assert_one_line_error(code, err, "pass image_size=(width, height) (CLI: --image-size W H)")
    code, _, err = run([*argv, "--image-size", "256", "240"], capsys)
    assert_one_line_error(code, err, "pass individual=<name> (CLI: --individual NAME)")
    code, _, err = run([*argv, "--image-size", "256", "240", "--individual", "n2"], capsys)
    assert code == 0, err
    seq = contract.load_sequence(out_path)
    np.testing.assert_array_equal(seq.image_size, [[256, 240]])
    np.testing.assert_allclose(seq.tail[:, 0], xy[:, 1, 0])


#: The commands that write into a folder: (command, module, the function it calls).
DIRECTORY_COMMANDS = [
    ("demo", "jaxneedle.demo", "run_demo"),
    ("reproduce", "jaxneedle.experiments", "reproduce"),
    ("bench", "jaxneedle.bench", "run_suite"),
]


@pytest.mark.parametrize("command, module, func", DIRECTORY_COMMANDS)
def test_directory_commands_wiring(tmp_path, capsys, monkeypatch, command, module, func):
    summary = {"summary_line": f"{command}: 1.25 mm", "position_mm": np.float64(1.25)}
    calls = stub_folder_command(monkeypatch, module, func, summary)
    code, out, _ = run([command, "--out", tmp_path / "o", "--quick"], capsys)
    assert code == 0 and out == f"{command}: 1.25 mm\n"
    expected = (
        {"quick": True, "stream": None} if command == "bench" else {"quick": True, "progress": True}
    )
    if command == "reproduce":  # the command line's cache, not reproduce's own
        expected["cache_dir"] = False
    demo_defaults = {"num_frames": None, "num_particles": None, "seed": 0}
    if command == "demo":
        expected.update(demo_defaults)
    assert calls[-1] == (tmp_path / "o", expected)
    code, out, _ = run(["--quiet", "--json", command, "--out", tmp_path / "o"], capsys)
    assert code == 0
    payload = json.loads(out)
    assert payload["position_mm"] == 1.25 and payload["out_dir"] == str(tmp_path / "o")
    if command != "bench":
        assert {
            k: v for k, v in calls[-1][1].items() if k != "cache_dir" and k not in demo_defaults
        } == {"quick": False, "progress": False}
    else:  # --quiet: the tables are kept from stderr (they still go to the folder)
        assert calls[-1][1]["quick"] is False
        assert isinstance(calls[-1][1]["stream"], io.StringIO)


@pytest.mark.slow
def test_track_then_evaluate_end_to_end(tmp_path, capsys):
    """The real filter through the CLI: the summary line agrees with `evaluate`."""
    pytest.importorskip("jaxneedle.api")
    seq_path = contract.save_sequence(tmp_path / "seq.npz", make_sequence(num_frames=3))
    out_path = tmp_path / "out.npz"
    argv = ["--json", "track", seq_path, "-o", out_path, "--particles", "64", "--seed", "1"]
    code, out, err = run(argv, capsys)
    assert code == 0, err
    tracked = json.loads(out)
    result = contract.load_result(out_path)
    assert result.pose.shape == (3, 6) and result.num_particles == 64
    assert tracked["mean_ess"] == pytest.approx(float(np.mean(result.ess)))
    assert 1.0 <= tracked["mean_ess"] <= 64.0
    code, out, _ = run(["--json", "evaluate", seq_path, out_path], capsys)
    assert code == 0
    evaluated = json.loads(out)
    assert evaluated["position_mm"]["mean"] == pytest.approx(tracked["position_error_mm"])
    assert evaluated["rotation_deg"]["mean"] == pytest.approx(tracked["rotation_error_deg"])


# --------------------------------------------------------------------------------------
# The README Quickstart and .ci/run agree
# --------------------------------------------------------------------------------------


def quickstart_commands() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```(?:bash|sh|console)?\n(.*?)```", section, re.S)
    assert block is not None, "no code block in the Quickstart"
    return [line.strip() for line in block.group(1).splitlines() if line.strip()]


def test_readme_quickstart_has_two_commands_that_ci_runs():
    commands = quickstart_commands()
    assert len(commands) == 2
    install, test = commands
    assert 'pip install ".[test]"' in install and install.endswith("jaxneedle demo")
    assert test.startswith("python -m pytest")
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert 'pip install ".[test]"' in ci
    assert "jaxneedle demo" in ci
    assert test in ci


def test_reproduce_size_options_reach_the_configuration(tmp_path, capsys, monkeypatch):
    summary = {"summary_line": "reproduce: ok"}
    calls = stub_folder_command(monkeypatch, "jaxneedle.experiments", "reproduce", summary)
    argv = ["reproduce", "--out", tmp_path / "o", "--particles", "300", "--trials", "3"]
    code, out, _ = run(argv, capsys)
    assert code == 0 and out == "reproduce: ok\n"
    assert calls[-1][1]["overrides"] == {"num_particles": 300, "num_trials": 3}
    with pytest.raises(SystemExit) as info:  # a usage error, as argparse reports them
        cli.main(["reproduce", "--out", str(tmp_path / "o"), "--particles", "0"])
    assert info.value.code == 2 and "--particles" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        cli.main(["reproduce", "--out", str(tmp_path / "o"), "--trials", "1"])
    assert info.value.code == 2
    assert "--trials: expected an integer >= 2" in capsys.readouterr().err


def test_track_warns_when_the_flags_say_the_track_is_lost(files, capsys, monkeypatch):
    """A run whose frames are mostly flagged inconsistent or collapsed ends with warnings
    on stderr (also under --quiet); the counts are in the JSON summary."""
    from jaxneedle import filter as pf

    est = perturbed_pose(files.sequence.gt_pose, [2.0] * 4, [3.0] * 4, seed=5)
    status = np.zeros(4, np.int32)

    def fake_track(seq, **kwargs):
        return result_for(est)._replace(status=status.copy(), model=kwargs["model"])

    monkeypatch.setitem(sys.modules, "jaxneedle.api", types.SimpleNamespace(track=fake_track))
    out_path = files.dir / "tracked.npz"
    argv = ["--quiet", "track", files.seq, "-o", out_path]
    code, _, err = run(argv, capsys)
    assert code == 0 and err == ""  # clean flags: no warning

    status[:] = [pf.STATUS_RESAMPLED, pf.STATUS_INCONSISTENT | pf.STATUS_LOW_ESS] * 2
    status[3] |= pf.STATUS_WEIGHT_COLLAPSE
    code, out, err = run(argv + ["--json"], capsys)
    assert code == 0
    assert json.loads(out)["status_counts"] == {
        "no_detections": 0,
        "weight_collapse": 1,
        "resampled": 2,
        "bimodal": 0,
        "low_ess": 2,
        "reinitialised": 0,
        "inconsistent": 2,
        "annealed": 0,
        "keypoints_unexplained": 0,
        "evidence_shift": 0,
    }
    lines = err.splitlines()
    assert len(lines) == 3, err
    assert lines[0].startswith("jaxneedle: warning: 2 of 4 frames are flagged inconsistent")
    assert "track may be lost" in lines[0]
    assert lines[1].startswith("jaxneedle: warning: 1 of 4 frames are flagged with collapsed")
    assert "--model robust" in lines[2]
    code, _, err = run(argv + ["--model", "robust"], capsys)
    assert code == 0 and len(err.splitlines()) == 2 and "--model robust" not in err

    # The share: warned above a fifth of the frames (2 of 10: no; 3 of 10: yes).
    seq10 = make_sequence(num_frames=10)
    seq10_path = contract.save_sequence(files.dir / "seq10.npz", seq10)
    est = perturbed_pose(seq10.gt_pose, [1.0] * 10, [1.0] * 10)
    status = np.zeros(10, np.int32)
    argv = ["--quiet", "track", seq10_path, "-o", out_path]
    status[:2] = pf.STATUS_INCONSISTENT
    code, _, err = run(argv, capsys)
    assert code == 0 and err == ""
    status[:3] = pf.STATUS_INCONSISTENT
    code, _, err = run(argv, capsys)
    assert code == 0 and err.startswith("jaxneedle: warning: 3 of 10 frames are flagged")

    # Frames without a usable detection (an image_size that drops every pixel): the
    # poses are predictions, so the run says so; no robust hint, it would not help.
    status[:] = 0
    status[:3] = pf.STATUS_NO_DETECTIONS
    code, _, err = run(argv, capsys)
    assert code == 0 and err.splitlines() == [
        "jaxneedle: warning: 3 of 10 frames have no usable detection (flagged "
        "no_detections): their poses are the motion model's prediction only; a pixel "
        "outside its camera's image counts as missing, so check the sequence's image_size"
    ]


@pytest.mark.parametrize("command, module, func", DIRECTORY_COMMANDS)
def test_compiled_filter_cache_options(tmp_path, capsys, monkeypatch, command, module, func):
    """The commands that compile a filter turn the cache on (``--cache-dir``, default
    None: ``xla_cache.default_dir()``) unless ``--no-cache``; ``bench`` never does (it
    times compilation), nor do the commands that compile nothing."""
    from jaxneedle import xla_cache

    enabled = []
    monkeypatch.setattr(xla_cache, "enable", lambda d=None: enabled.append(d))

    stub_folder_command(monkeypatch, module, func, {"summary_line": f"{command}: ok"})
    cache = str(tmp_path / "cache")
    for argv, want in (
        ([command, "--out", tmp_path / "o"], [None]),
        (["--cache-dir", cache, command, "--out", tmp_path / "o"], [cache]),
        ([command, "--out", tmp_path / "o", "--cache-dir", cache, "--no-cache"], []),
    ):
        enabled.clear()
        code, _, err = run(argv, capsys)
        assert code == 0, err
        assert enabled == ([] if command == "bench" else want)
    enabled.clear()
    code, _, err = run(["--cache-dir", cache, "simulate", "-o", tmp_path / "s.npz"], capsys)
    assert code == 0, err
    assert enabled == []


def test_an_unusable_cache_folder_is_a_warning(tmp_path, capsys, monkeypatch):
    """A cache folder that cannot be created is one warning line; the command runs."""
    from jaxneedle import xla_cache

    def refuse(d=None):
        raise PermissionError(13, "Permission denied", str(d))

    monkeypatch.setattr(xla_cache, "enable", refuse)
    calls = stub_folder_command(
        monkeypatch, "jaxneedle.demo", "run_demo", {"summary_line": "demo: ok"}
    )
    code, out, err = run(["--quiet", "--cache-dir", "/nope", "demo", "--out", tmp_path], capsys)
    assert code == 0 and out == "demo: ok\n" and [c[0] for c in calls] == [tmp_path]
    assert err == (
        "jaxneedle: warning: cache: cannot use /nope (Permission denied); "
        "compiling without a cache\n"
    )


def test_library_errors_name_the_command_line_option(files, capsys):
    """A bad value that argparse lets through is refused by the library, and the message
    names the option the user typed (``--sigma``), not the Python argument
    (``sigma_px``)."""
    out = files.dir / "sim.npz"
    code, _, err = run(["simulate", "-o", out, "--sigma", "-1"], capsys)
    assert_one_line_error(code, err, "jaxneedle: error: --sigma: ")
    assert "sigma_px" not in err and not out.exists()
    code, _, err = run(["track", files.seq, "-o", out, "--pixel-sigma", "-1"], capsys)
    assert_one_line_error(code, err, "jaxneedle: error: --pixel-sigma: ")
    assert not out.exists()


def test_track_help_lists_every_model_and_version_prints(capsys):
    import jaxneedle
    from jaxneedle.observations import presets

    assert cli.MODEL_NAMES == tuple(presets.PRESETS)
    with pytest.raises(SystemExit) as info:
        cli.main(["track", "--help"])
    assert info.value.code == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert ", ".join(cli.MODEL_NAMES) in help_text
    with pytest.raises(SystemExit) as info:
        cli.main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"jaxneedle {jaxneedle.__version__}"


@pytest.mark.parametrize("command, module, func", DIRECTORY_COMMANDS)
def test_directory_commands_refuse_a_file_as_out(
    tmp_path, capsys, monkeypatch, command, module, func
):
    def fake(out_dir, **kwargs):
        raise AssertionError("must not run")

    monkeypatch.setitem(sys.modules, module, types.SimpleNamespace(**{func: fake}))
    afile = tmp_path / "afile"
    afile.write_text("x")
    code, _, err = run([command, "--out", afile, "--quick"], capsys)
    assert_one_line_error(code, err, f"--out: {afile} is a file, expected a folder")
