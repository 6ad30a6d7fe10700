"""Soak test: a long run online (``Tracker.update``) and offline (``track``'s chunks).

Checks, per block of frames, that the filter's internal unit quaternions do not drift
(max | ||q|| - 1 |), that the estimate stays finite and on the needle (position and
rotation error against the simulator's ground truth), that the track-loss machinery
stays quiet on clean data (frames flagged inconsistent / re-initialised), and that the
process's resident memory (``VmRSS`` of ``/proc/self/status``) does not grow.

Usage::

    python benchmarks/soak.py                      # 100 000 frames each, N = 200
    python benchmarks/soak.py --frames 5000 --out results/soak_quick.json

Prints one table per mode and writes a JSON file with every block.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from jaxneedle import api, bench, contract  # noqa: E402
from jaxneedle import filter as pf  # noqa: E402
from jaxneedle.metrics import pose_errors  # noqa: E402
from jaxneedle.simulator import simulate  # noqa: E402


def rss_mib() -> float:
    """Resident set size of this process (MiB), from /proc/self/status."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def quat_norm_error(state: pf.FilterState) -> float:
    q = np.asarray(state.quat, np.float64)
    return float(np.max(np.abs(np.linalg.norm(q, axis=-1) - 1.0)))


def _block_row(mode, start, stop, state, poses, gt, status, seconds) -> dict:
    err = pose_errors(np.asarray(poses, np.float64), gt)
    counts = pf.status_counts(status)
    return {
        "mode": mode,
        "frames": [int(start), int(stop)],
        "quat_norm_error_max": quat_norm_error(state),
        "finite": bool(np.all(np.isfinite(poses))),
        "position_error_mm_mean": float(np.mean(err["position_mm"])),
        "position_error_mm_max": float(np.max(err["position_mm"])),
        "rotation_error_deg_mean": float(np.mean(err["rotation_deg"])),
        "inconsistent_frames": counts["inconsistent"],
        "reinitialised_frames": counts["reinitialised"],
        "ms_per_frame": 1e3 * seconds / max(stop - start, 1),
        "rss_mib": rss_mib(),
    }


def soak_offline(seq, opts, block: int, chunk_size: int) -> list[dict]:
    """``track``'s own compiled chunk runner over the whole sequence, block by block."""
    scene = api.scene_from_sequence(seq)
    frames = api.frames_from_sequence(seq)
    state = pf.init(
        jax.random.key(opts.seed), api.initial_prior(seq, scene, frames, opts), opts.config
    )
    t = seq.num_frames
    total = -(-t // chunk_size) * chunk_size
    frames_p, mask = api._pad_frames(frames, total)
    first = jax.tree_util.tree_map(lambda a: a[:chunk_size], frames_p)
    run = api._compiled(state, first, mask[:chunk_size], scene, opts)
    rows, poses, status = [], [], []
    start, t_block = 0, time.perf_counter()
    for c0 in range(0, total, chunk_size):
        fr = jax.tree_util.tree_map(lambda a, c0=c0: a[c0 : c0 + chunk_size], frames_p)
        state, info = run(state, fr, mask[c0 : c0 + chunk_size], scene, opts.params)
        poses.append(np.asarray(info.pose))
        status.append(np.asarray(info.status))
        stop = min(c0 + chunk_size, t)
        if stop - start >= block or stop == t:
            p = np.concatenate(poses)[: stop - start]
            s = np.concatenate(status)[: stop - start]
            row = _block_row(
                "offline", start, stop, state, p, seq.gt_pose[start:stop], s,
                time.perf_counter() - t_block,
            )  # fmt: skip
            rows.append(row)
            _print_row(row)
            poses, status, start, t_block = [], [], stop, time.perf_counter()
        if stop == t:
            break
    return rows


def soak_online(seq, opts_kwargs: dict, block: int) -> list[dict]:
    """One ``Tracker.update`` per frame (host round trip, validation and all)."""
    tracker = api.Tracker(seq, num_body=seq.num_body, init_pose=seq.init_pose, **opts_kwargs)
    rows, poses, status = [], [], []
    start, t_block = 0, time.perf_counter()
    actions = seq.actions if seq.actions is not None else np.zeros((seq.num_frames, 6))
    for t in range(seq.num_frames):
        det = contract.frame_detections(seq, t)
        est = tracker.update(det, actions[t])
        poses.append(est.pose)
        status.append(est.status)
        stop = t + 1
        if stop - start >= block or stop == seq.num_frames:
            row = _block_row(
                "online", start, stop, tracker.state, np.stack(poses), seq.gt_pose[start:stop],
                np.asarray(status), time.perf_counter() - t_block,
            )  # fmt: skip
            rows.append(row)
            _print_row(row)
            poses, status, start, t_block = [], [], stop, time.perf_counter()
    return rows


_HEADER = (
    f"{'mode':8s} {'frames':>15s} {'|q|-1 max':>10s} {'pos mm':>7s} {'pos max':>7s} "
    f"{'rot deg':>7s} {'incons':>6s} {'reinit':>6s} {'ms/frame':>8s} {'RSS MiB':>8s}"
)


def _print_row(row: dict) -> None:
    a, b = row["frames"]
    print(
        f"{row['mode']:8s} {f'{a}-{b}':>15s} {row['quat_norm_error_max']:10.2e} "
        f"{row['position_error_mm_mean']:7.3f} {row['position_error_mm_max']:7.3f} "
        f"{row['rotation_error_deg_mean']:7.2f} {row['inconsistent_frames']:6d} "
        f"{row['reinitialised_frames']:6d} {row['ms_per_frame']:8.3f} {row['rss_mib']:8.1f}",
        flush=True,
    )


def summarise(rows: list[dict]) -> dict:
    """Drift and growth between the first and the last block (the first block includes
    compilation and warm-up, so memory growth is measured from the end of block 1)."""
    return {
        "quat_norm_error_max": max(r["quat_norm_error_max"] for r in rows),
        "all_finite": all(r["finite"] for r in rows),
        "position_error_mm_first_block": rows[0]["position_error_mm_mean"],
        "position_error_mm_last_block": rows[-1]["position_error_mm_mean"],
        "rss_mib_after_first_block": rows[0]["rss_mib"],
        "rss_mib_end": rows[-1]["rss_mib"],
        "rss_growth_mib": rows[-1]["rss_mib"] - rows[0]["rss_mib"],
        "inconsistent_frames": sum(r["inconsistent_frames"] for r in rows),
        "reinitialised_frames": sum(r["reinitialised_frames"] for r in rows),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--particles", type=int, default=200)
    parser.add_argument("--model", default="robust")
    parser.add_argument("--block", type=int, default=10_000, help="frames per table row")
    parser.add_argument("--chunk-size", type=int, default=api.DEFAULT_CHUNK)
    parser.add_argument("--modes", nargs="+", default=["offline", "online"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/soak.json")
    args = parser.parse_args(argv)

    block = min(args.block, args.frames)
    sim = simulate(
        "paper", motion="moving", num_frames=args.frames, seed=args.seed, include_init_pose=True
    )
    seq = api._load(sim.sequence)
    kwargs = {"model": args.model, "num_particles": args.particles, "seed": args.seed}
    opts = api.make_options(seq.num_cameras, **kwargs)
    print(
        f"soak: {args.frames} frames, N={args.particles}, model {args.model}, "
        f"{jax.devices()[0].platform} ({len(jax.devices())} device(s)), RSS {rss_mib():.1f} MiB"
    )
    print(_HEADER)
    report = {
        "frames": args.frames,
        "num_particles": args.particles,
        "model": args.model,
        "block": block,
        "platform": jax.devices()[0].platform,
        "device": str(jax.devices()[0].device_kind),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "dtype": str(jnp.dtype(api.DTYPE)),
        "modes": {},
    }
    for mode in args.modes:
        if mode == "offline":
            rows = soak_offline(seq, opts, block, args.chunk_size)
        elif mode == "online":
            rows = soak_online(seq, kwargs, block)
        else:
            parser.error(f"--modes: unknown mode {mode!r}")
        report["modes"][mode] = {"blocks": rows, "summary": summarise(rows)}
        s = report["modes"][mode]["summary"]
        print(
            f"{mode}: max | ||q|| - 1 | = {s['quat_norm_error_max']:.2e}, RSS growth after "
            f"block 1 = {s['rss_growth_mib']:+.1f} MiB, position error first/last block "
            f"{s['position_error_mm_first_block']:.3f}/{s['position_error_mm_last_block']:.3f} mm"
        )
    out = Path(args.out)
    bench.write_json(out, report)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
