"""The ``jaxneedle`` command line (``jaxneedle ...`` or ``python -m jaxneedle ...``).

Each command imports the module it needs lazily, so a missing optional module only
breaks that command, and ``jaxneedle --help`` stays fast.  Bad input (a missing or
corrupt file, a contract violation, an unknown model name) ends in ONE line on
stderr, ``jaxneedle: error: <message>``, and exit status 2; nothing is written then.
Running out of memory is exit status 1 with a plain message.  Any other exception is a
bug: it also ends in one line (``internal error: ...``, exit status 1).  ``--debug``
adds the traceback and keeps the exit status.  Ctrl-C (SIGINT), SIGTERM and SIGHUP end
the command with ``jaxneedle: interrupted`` / ``terminated`` and exit status 130 /
128 + the signal number; a file being written is then removed, never left partial.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import signal
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxneedle import __version__, contract, metrics

PROG = "jaxneedle"
#: The presets of ``jaxneedle.observations.presets.PRESETS``, for ``track --help``
#: without importing JAX (a test keeps the two lists equal).
MODEL_NAMES = (
    "pose",
    "fps",
    "nccs",
    "1pt+ep",
    "2pt+ep",
    "1pt+em",
    "2pt+em",
    "2pt+em-arc",
    "robust",
)
EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the epilog's example lines and shows defaults, except ``None``: an option
    left unset has a real default that its help text states in words."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


# --------------------------------------------------------------------------------------
# Output helpers
# --------------------------------------------------------------------------------------


def _emit(args: argparse.Namespace, line: str, payload: dict[str, Any]) -> None:
    """Prints the command's summary: one JSON object with ``--json``, else ``line``."""
    if args.json:
        print(contract.to_json(payload))
    else:
        print(line)


def _count(n: int, noun: str) -> str:
    """``1 frame``, ``2 frames``."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _one_line(message: str) -> str:
    return " ".join(str(message).split())


def _import(module: str, name: str, command: str) -> Callable[..., Any]:
    """Imports ``module.name`` for ``command``; ImportError gets a clear message."""
    import importlib

    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(
            f"the '{command}' command needs {module}, which cannot be imported ({exc})"
        ) from exc
    try:
        return getattr(mod, name)
    except AttributeError as exc:
        raise ImportError(
            f"the '{command}' command needs {module}.{name}, which is missing"
        ) from exc


# --------------------------------------------------------------------------------------
# Commands
# --------------------------------------------------------------------------------------


def _output_path(output: str, *inputs: str | None) -> Path:
    """The checked output path (`contract.check_output_path`), which must not be one of
    the command's input files: writing it would replace that input."""
    out = contract.check_output_path(output)
    for given in inputs:
        if given is not None and Path(given).resolve() == out.resolve():
            raise ValueError(
                f"-o/--output: {output} is also an input file ({given}); writing the "
                "output would replace it, pick another name"
            )
    return out


def _npz_members(path: str) -> set[str]:
    """The array names stored in an ``.npz`` file (empty when it cannot be listed)."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as archive:
            return {name.removesuffix(".npy") for name in archive.namelist()}
    except (OSError, zipfile.BadZipFile):
        return set()


def _load(kind: str, path: str) -> Any:
    """``contract.load_sequence`` (kind ``"sequence"``) or ``load_result`` (``"result"``),
    with the file's name in front of a contract error (commands such as ``evaluate`` read
    two files), and a hint when the file holds the other kind."""
    load = contract.load_sequence if kind == "sequence" else contract.load_result
    try:
        return load(path)
    except contract.ContractError as err:
        message = str(err)
        if message.startswith("path: "):  # names the file already
            raise
        members = _npz_members(path)
        other, other_keys = (
            ("result", contract.RESULT_KEYS)
            if kind == "sequence"
            else ("sequence", contract.REQUIRED_SEQUENCE_KEYS)
        )
        if members and set(other_keys) <= members:
            message += f" (this file holds a {other}, not a {kind})"
        raise contract.ContractError(f"{path}: {message}") from None


def _call(func: Callable[..., Any], options: dict[str, str], *args: Any, **kwargs: Any) -> Any:
    """``func(*args, **kwargs)``; a ValueError that starts with the name of one of its
    keyword arguments (``pixel_sigma: ...``) names the command-line option instead
    (``--pixel-sigma: ...``).  Contract errors name the file's keys and stay as they are."""
    try:
        return func(*args, **kwargs)
    except ValueError as err:
        name, sep, rest = str(err).partition(": ")
        if sep and name in options and not isinstance(err, contract.ContractError):
            raise ValueError(f"{options[name]}: {rest}") from err
        raise


_TRACK_OPTIONS = {
    "model": "--model",
    "num_particles": "--particles",
    "seed": "--seed",
    "pixel_sigma": "--pixel-sigma",
    "ess_threshold": "--ess-threshold",
    "motion_std": "--motion-std",
    "init_std": "--init-std",
    "resampling": "--resample",
}
_SIMULATE_OPTIONS = {
    "scene": "--scene",
    "motion": "--motion",
    "num_frames": "--frames",
    "sigma_px": "--sigma",
    "seed": "--seed",
    "radius_m": "--radius-m",
    "arc_rad": "--arc-rad",
    "outlier_rate": "--outliers",
    "drop_rate": "--drop",
    "detection_image": "--detection-image",
}
_DEMO_OPTIONS = {"num_frames": "--frames", "num_particles": "--particles", "seed": "--seed"}
_FROM_DLC_OPTIONS = {
    "camera_files": "--camera",
    "calibration": "--calibration",
    "radius_m": "--radius-m",
    "arc_rad": "--arc-rad",
    "actions": "--actions",
    "likelihood_threshold": "--likelihood-threshold",
    "tail": "--tail",
    "tip": "--tip",
    "body": "--body",
    "individual": "--individual",
    "image_size": "--image-size",
    "unit_m": "--unit-m",
}


def _cmd_track(args: argparse.Namespace) -> int:
    out = _output_path(args.output, args.sequence)
    seq = _load("sequence", args.sequence)
    track = _import("jaxneedle.api", "track", "track")
    kwargs: dict[str, Any] = {
        "model": args.model,
        "num_particles": args.particles,
        "seed": args.seed,
        "pixel_sigma": args.pixel_sigma,
        "ess_threshold": args.ess_threshold,
    }
    if args.motion_std is not None:
        kwargs["motion_std"] = tuple(args.motion_std)
    if args.init_std is not None:
        kwargs["init_std"] = tuple(args.init_std)
    if args.resample is not None:
        kwargs["resampling"] = args.resample
    result = _call(track, _TRACK_OPTIONS, seq, **kwargs)
    if args.init_std is not None and seq.init_pose is None:  # after track checked it
        _warn(
            f"--init-std is ignored: {args.sequence} has no init_pose, so the filter "
            "starts from the detections with their own spread ('jaxneedle simulate "
            "--init-pose' writes an init_pose)"
        )
    contract.save_result(out, result)

    frames = int(np.shape(result.pose)[0])
    ms_per_frame = float(result.seconds_per_frame) * 1e3
    mean_ess = float(np.mean(result.ess))
    payload: dict[str, Any] = {
        "command": "track",
        "output": str(out),
        "model": result.model,
        "num_particles": int(result.num_particles),
        "frames": frames,
        "ms_per_frame": ms_per_frame,
        "mean_ess": mean_ess,
    }
    line = (
        f"track: {_count(frames, 'frame')}, {ms_per_frame:.3f} ms/frame, "
        f"mean ESS {mean_ess:.1f}/{int(result.num_particles)}"
    )
    if seq.gt_pose is not None:
        errors = metrics.pose_errors(np.asarray(result.pose), seq.gt_pose)
        pos_mm = float(np.mean(errors["position_mm"]))
        rot_deg = float(np.mean(errors["rotation_deg"]))
        payload["position_error_mm"] = pos_mm
        payload["rotation_error_deg"] = rot_deg
        line += f", mean error {pos_mm:.3f} mm / {rot_deg:.3f} deg"
    line += f" -> {out}"
    counts = _import("jaxneedle.filter", "status_counts", "track")(result.status)
    payload["status_counts"] = counts
    _emit(args, line, payload)
    for warning in _track_warnings(counts, frames, result.model):
        _warn(warning)
    return EXIT_OK


def _warn(message: str) -> None:
    """One ``jaxneedle: warning: ...`` line on stderr (also under ``--quiet``)."""
    print(f"{PROG}: warning: {_one_line(message)}", file=sys.stderr)


#: Share of a run's frames flagged inconsistent, or with collapsed weights, from which
#: ``jaxneedle track`` warns that the track may be lost.
LOST_TRACK_SHARE = 0.2


def _track_warnings(counts: dict[str, int], frames: int, model: str) -> list[str]:
    """Warnings for a run whose status flags say the track may be lost (stderr, also
    under ``--quiet``; the counts are in the ``--json`` summary as ``status_counts``)."""
    out = []
    for key, what in (
        (
            "inconsistent",
            "inconsistent (the detections disagree with the tracked needle, or are noisier "
            "than --pixel-sigma says)",
        ),
        ("weight_collapse", "with collapsed weights (no particle explains the detections)"),
    ):
        n = counts.get(key, 0)
        if n > LOST_TRACK_SHARE * frames:
            out.append(f"{n} of {frames} frames are flagged {what}: the track may be lost")
    if out and model != "robust":
        out.append(
            "the 'robust' model (--model robust) tolerates wrong detections and re-seeds a "
            "lost track"
        )
    n = counts.get("no_detections", 0)
    if n > LOST_TRACK_SHARE * frames:
        out.append(
            f"{n} of {frames} frames have no usable detection (flagged no_detections): "
            "their poses are the motion model's prediction only; a pixel outside its "
            "camera's image counts as missing, so check the sequence's image_size"
        )
    return out


def _cmd_evaluate(args: argparse.Namespace) -> int:
    seq = _load("sequence", args.sequence)
    result = _load("result", args.result)
    if seq.gt_pose is None:
        raise ValueError(f"gt_pose: {args.sequence} has no ground truth, cannot evaluate")
    if result.pose.shape[0] != seq.gt_pose.shape[0]:
        raise ValueError(
            f"pose: the result has {result.pose.shape[0]} frames, "
            f"the sequence {seq.gt_pose.shape[0]}"
        )
    stats = metrics.summary(metrics.pose_errors(result.pose, seq.gt_pose), skip=args.skip)
    pos, rot = stats["position_mm"], stats["rotation_deg"]
    failed = int(np.sum(~np.all(np.isfinite(result.pose[args.skip :]), axis=1)))
    if failed:  # the result contract allows a failed frame's NaN pose
        _warn(
            f"{failed} of {pos['frames']} evaluated frames have a non-finite pose in "
            f"{args.result}: the statistics that include them are NaN"
        )
    lines = [
        f"evaluate: {pos['frames']} frames (skipped {args.skip}), model {result.model}",
        "position error (mm):  "
        f"mean {pos['mean']:.4f}  median {pos['median']:.4f}  rmse {pos['rmse']:.4f}  "
        f"final {pos['final']:.4f}",
        "rotation error (deg): "
        f"mean {rot['mean']:.4f}  median {rot['median']:.4f}  rmse {rot['rmse']:.4f}  "
        f"final {rot['final']:.4f}",
    ]
    payload = {
        "command": "evaluate",
        "frames": pos["frames"],
        "skip": args.skip,
        "model": result.model,
        "position_mm": pos,
        "rotation_deg": rot,
    }
    _emit(args, "\n".join(lines), payload)
    return EXIT_OK


def _sequence_payload(command: str, out: Path, seq: contract.Sequence) -> tuple[str, dict]:
    payload = {
        "command": command,
        "output": str(out),
        "frames": seq.num_frames,
        "cameras": seq.num_cameras,
        "body_slots": seq.num_body,
        "has_gt_pose": seq.gt_pose is not None,
    }
    line = (
        f"{command}: wrote {out} ({_count(seq.num_frames, 'frame')}, "
        f"{_count(seq.num_cameras, 'camera')}, "
        f"{seq.num_body} body slots)"
    )
    return line, payload


def _cmd_simulate(args: argparse.Namespace) -> int:
    if args.detection_image is not None and not args.render:
        raise ValueError(
            "--detection-image: only used with --render (the detection image is rendered)"
        )
    out = contract.check_output_path(args.output)
    simulate = _import("jaxneedle.simulator", "simulate", "simulate")
    kwargs: dict[str, Any] = {
        "scene": args.scene,
        "motion": args.motion,
        "num_frames": args.frames,
        "sigma_px": args.sigma,
        "seed": args.seed,
        "render": args.render,
        "detection_image": args.detection_image or "segmentation",
        "include_init_pose": args.init_pose,
        "outlier_rate": args.outliers,
        "drop_rate": args.drop,
    }
    optional = {"radius_m": args.radius_m, "arc_rad": args.arc_rad}
    kwargs.update({k: v for k, v in optional.items() if v is not None})
    sim = _call(simulate, _SIMULATE_OPTIONS, **kwargs)
    seq = sim.sequence
    contract.save_sequence(out, seq)
    line, payload = _sequence_payload("simulate", out, contract.validate_sequence(seq))
    _emit(args, line, payload)
    return EXIT_OK


def _cmd_from_dlc(args: argparse.Namespace) -> int:
    out = _output_path(args.output, *args.camera, args.calibration, args.actions)
    sequence_from_dlc = _import("jaxneedle.dlc", "sequence_from_dlc", "from-dlc")
    seq = _call(
        sequence_from_dlc,
        _FROM_DLC_OPTIONS,
        camera_files=list(args.camera),
        calibration=args.calibration,
        radius_m=args.radius_m,
        arc_rad=args.arc_rad,
        actions=args.actions,
        likelihood_threshold=args.likelihood_threshold,
        tail=args.tail,
        tip=args.tip,
        body=args.body,
        individual=args.individual,
        image_size=None if args.image_size is None else tuple(args.image_size),
        unit_m=args.unit_m,
        undistort=not args.no_undistort,
    )
    contract.save_sequence(out, seq)
    line, payload = _sequence_payload("from-dlc", out, contract.validate_sequence(seq))
    _emit(args, line, payload)
    return EXIT_OK


def _summary_output(args: argparse.Namespace, command: str, out: Path, summary: Any) -> None:
    if isinstance(summary, dict):
        payload = {"command": command, "out_dir": str(out), **summary}
        line = str(summary.get("summary_line", f"{command}: results in {out}"))
    else:
        payload = {"command": command, "out_dir": str(out)}
        line = f"{command}: results in {out}"
    _emit(args, line, payload)


def _out_folder(path: str) -> Path:
    """``--out`` of the commands that write into a folder: an existing file is refused
    before any work (mkdir would only say "File exists")."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: {path} is a file, expected a folder (created if missing)")
    return out


def _cmd_demo(args: argparse.Namespace) -> int:
    run_demo = _import("jaxneedle.demo", "run_demo", "demo")
    out = _out_folder(args.out)
    summary = _call(
        run_demo,
        _DEMO_OPTIONS,
        out,
        quick=args.quick,
        progress=not args.quiet,
        num_frames=args.frames,
        num_particles=args.particles,
        seed=args.seed,
    )
    _summary_output(args, "demo", out, summary)
    return EXIT_OK


def _cmd_reproduce(args: argparse.Namespace) -> int:
    reproduce = _import("jaxneedle.experiments", "reproduce", "reproduce")
    out = _out_folder(args.out)
    overrides = {
        name: value
        for name, value in (
            ("num_particles", args.particles),
            ("num_trials", args.trials),
            ("num_frames", args.frames),
        )
        if value is not None
    }
    kwargs = {"overrides": overrides} if overrides else {}
    # The cache is the command line's (main, --cache-dir / --no-cache), not reproduce's.
    summary = reproduce(out, quick=args.quick, progress=not args.quiet, cache_dir=False, **kwargs)
    _summary_output(args, "reproduce", out, summary)
    return EXIT_OK


def _cmd_bench(args: argparse.Namespace) -> int:
    run_suite = _import("jaxneedle.bench", "run_suite", "bench")
    out = _out_folder(args.out)
    # --quiet: the tables go only to the results folder (summary.md and the JSON)
    summary = run_suite(out, quick=args.quick, stream=io.StringIO() if args.quiet else None)
    _summary_output(args, "bench", out, summary)
    return EXIT_OK


# --------------------------------------------------------------------------------------
# Parser
# --------------------------------------------------------------------------------------


def _add_common(parser: argparse.ArgumentParser, *, top: bool) -> None:
    """``--quiet``, ``--json``, ``--debug``: accepted before and after the command."""
    default = (lambda value: value) if top else (lambda value: argparse.SUPPRESS)
    parser.add_argument(
        "--quiet",
        action="store_true",
        default=default(False),
        help="no progress bars or informational messages (the summary is still printed)",
    )
    parser.add_argument(
        "--json",
        action="store_true",
        default=default(False),
        help="print the summary as one JSON object instead of a human-readable line",
    )
    parser.add_argument(
        "--debug",
        action="store_true",
        default=default(False),
        help="show the full traceback instead of a one-line error message",
    )
    parser.add_argument(
        "--cache-dir",
        metavar="DIR",
        type=_folder,
        default=default(None),
        help="folder of the compiled-filter cache of 'track', 'demo' and 'reproduce' "
        "(default: $JAXNEEDLE_CACHE_DIR, else ~/.cache/jaxneedle/xla)",
    )
    parser.add_argument(
        "--no-cache",
        action="store_true",
        default=default(False),
        help="compile every filter afresh instead of loading it from the cache",
    )


def _number(text: str, kind: type, ok: Callable[[Any], bool], expected: str) -> Any:
    """``kind(text)`` if ``ok`` of it, else argparse's usage error "expected ..., got ..."."""
    try:
        value = kind(text)
    except ValueError:
        value = None
    if value is None or not ok(value):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return value


def _folder(text: str) -> str:
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a folder path, got an empty string")
    return text


def _nonneg_int(text: str) -> int:
    return _number(text, int, lambda v: v >= 0, "a non-negative integer")


def _pos_int(text: str) -> int:
    return _number(text, int, lambda v: v >= 1, "a positive integer")


def _trials(text: str) -> int:
    return _number(text, int, lambda v: v >= 2, "an integer >= 2 (a spread needs two trials)")


def _pos_float(text: str) -> float:
    return _number(text, float, lambda v: math.isfinite(v) and v > 0, "a positive number")


def _probability(text: str) -> float:
    return _number(text, float, lambda v: 0.0 <= v <= 1.0, "a probability in [0, 1]")


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of the ``jaxneedle`` command (one subparser per command)."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description=(
            "Track the 6D pose of a circular suture needle from keypoint detections "
            "with a JAX particle filter."
        ),
        epilog=(
            "examples:\n"
            "  jaxneedle demo\n"
            "  jaxneedle simulate -o seq.npz --scene paper --motion moving\n"
            "  jaxneedle track seq.npz -o out.npz --model 2pt+em --particles 5000\n"
            "  jaxneedle evaluate seq.npz out.npz\n"
            "run 'jaxneedle COMMAND --help' for a command's options"
        ),
        formatter_class=_Formatter,
    )
    _add_common(parser, top=True)
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    def add(name: str, func: Callable[[argparse.Namespace], int], help_: str, example: str):
        p = sub.add_parser(
            name,
            help=help_,
            description=help_,
            epilog=f"example:\n  {example}",
            formatter_class=_Formatter,
        )
        _add_common(p, top=False)
        p.set_defaults(func=func)
        return p

    p = add(
        "track",
        _cmd_track,
        "run the particle filter on a sequence file and write a result file",
        "jaxneedle track seq.npz -o out.npz --model 2pt+em --particles 5000 --seed 0",
    )
    p.add_argument("sequence", metavar="SEQ.npz", help="sequence file (see README)")
    p.add_argument("-o", "--output", metavar="OUT.npz", required=True, help="result file")
    p.add_argument(
        "--model",
        default="2pt+em",
        help=f"observation model preset: {', '.join(MODEL_NAMES)} (README: Python API)",
    )
    p.add_argument("--particles", type=_pos_int, default=5000, help="number of particles")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument(
        "--pixel-sigma", type=float, default=1.0, help="keypoint noise standard deviation (px)"
    )
    p.add_argument(
        "--motion-std",
        type=float,
        nargs=2,
        metavar=("POS_M", "ROT_RAD"),
        default=None,
        help="motion noise std per step: position (m), rotation (rad) (default: the "
        "library's, 1e-4 1e-3)",
    )
    p.add_argument(
        "--init-std",
        type=float,
        nargs=2,
        metavar=("POS_M", "ROT_RAD"),
        default=None,
        help="prior std around the sequence's init_pose: position (m), rotation (rad) "
        "(default: the library's, 0.002 0.05). A sequence without init_pose (the usual "
        "case) starts from the detections with their own spread: the option is then "
        "ignored, with a warning",
    )
    p.add_argument(
        "--resample",
        choices=("stratified", "systematic"),
        default=None,
        help="resampling scheme (default: stratified, the paper's)",
    )
    p.add_argument(
        "--ess-threshold",
        type=float,
        default=0.5,
        help="resample when ESS < threshold * particles",
    )

    p = add(
        "evaluate",
        _cmd_evaluate,
        "compare a result file with the sequence's ground truth (gt_pose)",
        "jaxneedle evaluate seq.npz out.npz --skip 5",
    )
    p.add_argument("sequence", metavar="SEQ.npz", help="sequence file with gt_pose")
    p.add_argument("result", metavar="OUT.npz", help="result file written by 'track'")
    p.add_argument(
        "--skip", type=_nonneg_int, default=0, help="leading frames left out of the statistics"
    )

    p = add(
        "simulate",
        _cmd_simulate,
        "write a simulated sequence file (with ground truth)",
        "jaxneedle simulate -o seq.npz --scene paper --motion moving --frames 60 --sigma 1.0",
    )
    p.add_argument("-o", "--output", metavar="SEQ.npz", required=True, help="sequence file")
    p.add_argument("--scene", choices=("paper", "mono", "hd"), default="paper", help="camera rig")
    p.add_argument("--motion", choices=("static", "moving"), default="static", help="trajectory")
    p.add_argument("--frames", type=_pos_int, default=60, help="number of frames")
    p.add_argument("--sigma", type=float, default=1.0, help="keypoint noise std (px)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument(
        "--radius-m", type=float, default=None, help="needle radius (m) (default: the scene's)"
    )
    p.add_argument(
        "--arc-rad",
        type=float,
        default=None,
        help="needle arc, tail to tip (rad) (default: the scene's)",
    )
    p.add_argument(
        "--outliers", type=_probability, default=0.0, help="probability of an outlier keypoint"
    )
    p.add_argument(
        "--drop", type=_probability, default=0.0, help="probability of a missed keypoint"
    )
    p.add_argument(
        "--init-pose",
        action="store_true",
        help="also write init_pose (the true pose of frame 0), the prior mean that "
        "'track --init-std' spreads around",
    )
    p.add_argument("--render", action="store_true", help="also render detection_image (for 'nccs')")
    p.add_argument(
        "--detection-image",
        choices=("segmentation", "keypoints"),
        default=None,
        help="with --render: a segmentation mask of the arc (default), or a keypoint score "
        "map of the detections (Table I's setting)",
    )

    p = add(
        "from-dlc",
        _cmd_from_dlc,
        "convert DeepLabCut keypoints (CSV or HDF5, one file per camera) to a sequence file",
        "jaxneedle from-dlc --camera left.h5 --camera right.h5 --calibration calib.npz "
        "--radius-m 0.012 --arc-rad 2.356 -o seq.npz",
    )
    p.add_argument(
        "--camera",
        metavar="CSV_OR_H5",
        action="append",
        required=True,
        help="DeepLabCut output of one camera (repeat, in calibration order)",
    )
    p.add_argument("--calibration", metavar="CALIB", required=True, help="camera calibration")
    p.add_argument("--radius-m", type=float, required=True, help="needle radius (m)")
    p.add_argument("--arc-rad", type=float, required=True, help="needle arc, tail to tip (rad)")
    p.add_argument(
        "--actions",
        metavar="CSV",
        default=None,
        help="robot actions per frame (default: none, zero actions)",
    )
    p.add_argument(
        "--likelihood-threshold",
        type=_probability,
        default=0.6,
        help="keypoints with a lower DeepLabCut likelihood are marked invalid",
    )
    p.add_argument("--tail", metavar="NAME", default="tail", help="tail body-part name")
    p.add_argument("--tip", metavar="NAME", default="tip", help="tip body-part name")
    p.add_argument(
        "--body",
        metavar="NAME",
        nargs="+",
        action="extend",
        default=None,
        help="body-part names of points on the arc (default: every other body part of the "
        "first file)",
    )
    p.add_argument(
        "--individual",
        metavar="NAME",
        default=None,
        help="for multi-animal DeepLabCut files: the individual to use (default: the "
        "file's only one)",
    )
    p.add_argument(
        "--image-size",
        type=_pos_int,
        nargs=2,
        metavar=("W", "H"),
        default=None,
        help="image width and height (px) for a calibration that does not store them "
        "(default: the calibration's)",
    )
    p.add_argument(
        "--unit-m",
        type=_pos_float,
        default=1.0,
        help="metres per length unit of the calibration's translations (0.001 for mm)",
    )
    p.add_argument(
        "--no-undistort",
        action="store_true",
        help="keep the keypoints as detected even if the calibration has distortion",
    )
    p.add_argument("-o", "--output", metavar="SEQ.npz", required=True, help="sequence file")

    p = add(
        "demo",
        _cmd_demo,
        "simulate, track and evaluate a short sequence; write plots and a summary",
        "jaxneedle demo --out demo_out --quick",
    )
    p.add_argument("--out", metavar="DIR", default="demo_out", help="output directory")
    p.add_argument("--quick", action="store_true", help="smaller, faster run (20 frames, N=500)")
    p.add_argument("--frames", type=_pos_int, help="number of frames (default: 60, --quick: 20)")
    p.add_argument(
        "--particles", type=_pos_int, help="number of particles (default: 5000, --quick: 500)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the simulation and the filter")

    p = add(
        "reproduce",
        _cmd_reproduce,
        "run the paper's experiments and write tables and figures",
        "jaxneedle reproduce --out results --quick",
    )
    p.add_argument("--out", metavar="DIR", default="results", help="output directory")
    p.add_argument(
        "--quick",
        action="store_true",
        help="the CI configuration: 2 models, one noise level, the moving needle only, 2000 "
        "particles, fewer regrasp trials (the same trials and frames per cell)",
    )
    p.add_argument(
        "--particles",
        type=_pos_int,
        default=None,
        metavar="N",
        help="particles per filter (default: 5000; 2000 with --quick)",
    )
    p.add_argument(
        "--trials",
        type=_trials,
        default=None,
        metavar="K",
        help="seeded trials per cell, at least 2 (default: 10)",
    )
    p.add_argument(
        "--frames",
        type=_pos_int,
        default=None,
        metavar="T",
        help="frames per sequence, more than the 10 burn-in frames (default: 40)",
    )

    p = add(
        "bench",
        _cmd_bench,
        "time the filter (ms/frame) for several models and particle counts",
        "jaxneedle bench --quick --out results/bench",
    )
    p.add_argument("--out", metavar="DIR", default="results/bench", help="output directory")
    p.add_argument("--quick", action="store_true", help="fewer configurations")
    return parser


#: The command names, in the order of ``jaxneedle --help``.
COMMANDS: tuple[str, ...] = (
    "track",
    "evaluate",
    "simulate",
    "from-dlc",
    "demo",
    "reproduce",
    "bench",
)


#: The commands that compile a filter and keep it in the compiled-filter cache (not
#: ``bench``: it measures compile times; the others compile nothing).
CACHED_COMMANDS = frozenset({"track", "demo", "reproduce"})


def _enable_cache(args: argparse.Namespace) -> None:
    """The persistent cache of compiled filters (``jaxneedle.xla_cache``) for the
    commands in ``CACHED_COMMANDS``, unless ``--no-cache``.  A folder that cannot be
    used is a warning, not an error: the command then compiles as without the cache."""
    if args.no_cache or args.command not in CACHED_COMMANDS:
        return
    from jaxneedle import xla_cache

    try:
        xla_cache.enable(args.cache_dir)
    except OSError as exc:
        where = exc.filename if exc.filename is not None else args.cache_dir
        _warn(f"cache: cannot use {where} ({exc.strerror or exc}); compiling without a cache")


def _fail(message: str, code: int = EXIT_USAGE, debug: bool = False) -> int:
    if debug:
        traceback.print_exc()
    print(f"{PROG}: error: {_one_line(message)}", file=sys.stderr)
    return code


class _Terminated(BaseException):
    """SIGTERM or SIGHUP, raised in the main thread so that the command unwinds as on
    Ctrl-C (an atomic write removes its temporary file)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


#: The termination signals received while the command ran (empty: none), kept beside the
#: exception: an exception raised where Python only prints it (a finaliser) is lost, and
#: the command must still end as terminated.
_received: list[int] = []


def _raise_terminated(signum: int, _frame: Any) -> None:
    _received.append(signum)
    raise _Terminated(signum)


@contextlib.contextmanager
def _termination_signals():
    """SIGTERM and SIGHUP raise ``_Terminated`` while the command runs (what ``kill``,
    ``timeout``, systemd and ``docker stop`` send; their default kills the process
    before any cleanup).  Only in the main thread; the previous handlers come back."""
    previous = {}
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is None:
            continue
        try:
            previous[sig] = signal.signal(sig, _raise_terminated)
        except ValueError:  # not the main thread
            break
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the ``jaxneedle`` command line.

    Args:
      argv: arguments without the program name; ``None`` means ``sys.argv[1:]``.

    Returns:
      The exit status: 0 on success, 2 on bad input (one line on stderr), 1 when out
      of memory or on an unexpected exception (one line; ``--debug`` adds the
      traceback), 130 when interrupted, 128 + the signal number on SIGTERM / SIGHUP.
      argparse usage errors and ``--help`` raise ``SystemExit`` (2 / 0).

    Example:
      >>> main(["evaluate", "seq.npz", "out.npz"])  # doctest: +SKIP
      0
    """
    args = build_parser().parse_args(argv)
    _received.clear()
    try:
        with _termination_signals():
            _enable_cache(args)
            code = int(args.func(args))
        if _received:  # the _Terminated raised was swallowed on the way
            raise _Terminated(_received[0])
        return code
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except _Terminated as exc:
        print(f"{PROG}: terminated ({signal.Signals(exc.signum).name})", file=sys.stderr)
        return 128 + exc.signum
    except MemoryError as exc:
        return _fail(
            f"out of memory{f' ({exc})' if str(exc) else ''}: ask for less (fewer frames, "
            "particles or sequences, or no --render)",
            EXIT_INTERNAL,
            args.debug,
        )
    except (ValueError, FileNotFoundError, OSError, KeyError, ImportError) as exc:
        if isinstance(exc, KeyError) and exc.args:
            message = f"missing key {exc.args[0]!r}"
        elif isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
            message = f"{exc.filename}: {exc.strerror}"
        else:
            message = str(exc) or type(exc).__name__
        return _fail(message, EXIT_USAGE, args.debug)
    except Exception as exc:  # a bug: still one line; --debug adds the traceback
        return _fail(
            f"internal error: {type(exc).__name__}: {exc}"
            + ("" if args.debug else " (rerun with --debug for the traceback)"),
            EXIT_INTERNAL,
            args.debug,
        )


def run() -> None:
    """The ``jaxneedle`` program: ``main()``, then exit with its status.  An interrupted
    or terminated command ends at once after its cleanup (``os._exit``): a signal that
    arrived while XLA compiled left compiler threads that crashed the interpreter's
    shutdown (exit status 139 instead of 143)."""
    code = main()
    if code == EXIT_INTERRUPTED or code > 128:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
