"""Throughput of ``track_batch`` against the number of devices.

Each device count runs in its own subprocess, because the number of simulated CPU
devices (``XLA_FLAGS=--xla_force_host_platform_device_count=D``) must be set before
JAX initialises.  On a machine with accelerators (``--platform gpu``) the device count
is the number of real devices used (``devices=jax.devices()[:D]``).

Throughput is in particle-updates per second: batch size x frames x particles divided
by the wall time of the compiled chunks (``track_batch``'s ``seconds_per_frame``
excludes the first, compiling chunk).  Simulated CPU devices share the host's cores,
so on a small CPU the curve shows the overhead of sharding rather than a speed-up.

Usage::

    python benchmarks/scaleout.py                         # 1, 2, 4 CPU devices
    python benchmarks/scaleout.py --devices 1 --platform gpu --particles 5000 --batch 64

Prints a table and writes JSON (default ``results/scaleout.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_WORKER = textwrap.dedent(
    """
    import json, sys, time
    import jax, numpy as np
    from jaxneedle import api
    from jaxneedle.bench import BENCH_INIT_STD
    from jaxneedle.simulator import simulate

    cfg = json.loads(sys.argv[1])
    devices = jax.devices()[: cfg["devices"]]
    assert len(devices) == cfg["devices"], jax.devices()
    seqs = [
        simulate("paper", motion="moving", num_frames=cfg["frames"], seed=b,
                 include_init_pose=True).sequence
        for b in range(cfg["batch"])
    ]
    kwargs = dict(model=cfg["model"], num_particles=cfg["particles"], seed=0,
                  chunk_size=cfg["chunk_size"], reinit_after=cfg["reinit_after"],
                  init_std=BENCH_INIT_STD, devices=devices)
    t0 = time.perf_counter()
    api.track_batch(seqs, **kwargs)           # compile + first run
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(cfg["repeats"]):
        res = api.track_batch(seqs, **kwargs)
        best = min(best, res[0].seconds_per_frame)
    ok = all(bool(np.all(np.isfinite(r.pose))) for r in res)
    print("RESULT " + json.dumps({
        "devices": len(devices), "platform": devices[0].platform,
        "device_kind": str(devices[0].device_kind),
        "seconds_per_frame": best, "first_call_s": first, "finite": ok,
        "particle_updates_per_s": cfg["particles"] / best,
        "frames_per_s": 1.0 / best,
    }))
    """
)


def run_one(num_devices: int, args) -> dict:
    env = dict(os.environ)
    if args.platform == "cpu":
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={num_devices}"
        ).strip()
        env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    cfg = {
        "devices": num_devices,
        "batch": args.batch,
        "frames": args.frames,
        "particles": args.particles,
        "model": args.model,
        "chunk_size": args.chunk_size,
        "reinit_after": args.reinit_after,
        "repeats": args.repeats,
    }
    proc = subprocess.run(
        [sys.executable, "-c", _WORKER, json.dumps(cfg)],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=args.timeout,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{num_devices} device(s): worker failed:\n{proc.stderr[-3000:]}")
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return {**cfg, **json.loads(line[len("RESULT ") :])}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--platform", choices=("cpu", "gpu"), default="cpu")
    parser.add_argument("--batch", type=int, default=8, help="sequences per call")
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--particles", type=int, default=500)
    parser.add_argument("--model", default="2pt+em")
    parser.add_argument("--chunk-size", type=int, default=32)
    parser.add_argument("--reinit-after", type=int, default=None, help="default: per model")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--timeout", type=float, default=1800.0)
    parser.add_argument("--out", default="results/scaleout.json")
    args = parser.parse_args(argv)

    rows = []
    print(
        f"scaleout: batch {args.batch} x {args.frames} frames x N={args.particles}, "
        f"model {args.model}, platform {args.platform}, cpu cores {os.cpu_count()}"
    )
    print(
        f"{'devices':>7s} {'ms/frame':>9s} {'frames/s':>9s} {'particle-upd/s':>15s} "
        f"{'speed-up':>8s}"
    )
    for d in args.devices:
        row = run_one(d, args)
        rows.append(row)
        base = rows[0]["particle_updates_per_s"]
        row["speedup"] = row["particle_updates_per_s"] / base
        print(
            f"{d:7d} {1e3 * row['seconds_per_frame']:9.3f} {row['frames_per_s']:9.1f} "
            f"{row['particle_updates_per_s']:15.3e} {row['speedup']:8.2f}",
            flush=True,
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    report = {"config": vars(args), "cpu_count": os.cpu_count(), "rows": rows}
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(report, indent=2))
    os.replace(tmp, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
