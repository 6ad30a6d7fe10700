"""The ellipse-parameter models' track-loss test: off, at 3 and at 8 nats per observation.

``1pt+ep`` and ``2pt+ep`` flag a frame ``STATUS_INCONSISTENT`` (and give it the tempered
update) when its log-evidence lies more than ``api.EP_INCONSISTENCY_NATS`` nats per
observation below the zero-residual reference.  This script runs each threshold on:

- clean sequences (paper scene, sigma 0.5 / 1 / 1.5 px, static and moving, 40 frames):
  frames flagged, and the mean position / rotation error over frames 10-39 per cell;
- a tail/tip swap in frames 15-24 (moving, sigma 1 px, 40 frames): swapped frames
  flagged, the largest position error during the swap and the mean error over frames
  30-39.

"off" is a threshold of 1e9 nats, the filter from before the ellipse term had a
reference: only a weight collapse (an infinite deficit) would be flagged, and the
script counts the flags it reports.  The threshold is set through
``api.EP_INCONSISTENCY_NATS``, which ``api.make_options`` reads on every call (each
value compiles its own step).

Usage: ``python benchmarks/ep_flags.py [--seeds 4] [--particles 1000] [--out FILE]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxneedle import api, bench  # noqa: E402
from jaxneedle import filter as pf  # noqa: E402
from jaxneedle.metrics import pose_errors  # noqa: E402
from jaxneedle.simulator import Faults, simulate  # noqa: E402

MODELS = ("1pt+ep", "2pt+ep")
THRESHOLDS = {"off": 1e9, "3": 3.0, "8": 8.0}
SIGMAS = (0.5, 1.0, 1.5)
MOTIONS = ("static", "moving")
NUM_FRAMES, SKIP, SWAP = 40, 10, (15, 25)


def _track(seq, model, sigma, seed, nats, particles):
    api.EP_INCONSISTENCY_NATS = nats
    return api.track(seq, model=model, num_particles=particles, pixel_sigma=sigma, seed=seed)


def _flagged(status) -> np.ndarray:
    return (np.asarray(status) & pf.STATUS_INCONSISTENT) != 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--out", default="results/ep_flags.json")
    args = parser.parse_args(argv)
    default = api.EP_INCONSISTENCY_NATS
    rows = []
    try:
        for model in MODELS:
            for sigma in SIGMAS:
                for motion in MOTIONS:
                    for seed in range(args.seeds):
                        seq = simulate(
                            "paper",
                            motion=motion,
                            num_frames=NUM_FRAMES,
                            sigma_px=sigma,
                            seed=200 + seed,
                        ).sequence
                        for name, nats in THRESHOLDS.items():
                            r = _track(seq, model, sigma, seed, nats, args.particles)
                            e = pose_errors(r.pose, seq.gt_pose)
                            rows.append(
                                {
                                    "case": "clean",
                                    "model": model,
                                    "sigma_px": sigma,
                                    "motion": motion,
                                    "seed": seed,
                                    "threshold": name,
                                    "flagged": int(np.count_nonzero(_flagged(r.status))),
                                    "mm": float(np.mean(e["position_mm"][SKIP:])),
                                    "deg": float(np.mean(e["rotation_deg"][SKIP:])),
                                }
                            )
            for seed in range(args.seeds):
                seq = simulate(
                    "paper",
                    motion="moving",
                    num_frames=NUM_FRAMES,
                    sigma_px=1.0,
                    seed=300 + seed,
                    faults=Faults(swap_tail_tip=SWAP),
                ).sequence
                for name, nats in THRESHOLDS.items():
                    r = _track(seq, model, 1.0, seed, nats, args.particles)
                    e = pose_errors(r.pose, seq.gt_pose)
                    rows.append(
                        {
                            "case": "swap",
                            "model": model,
                            "seed": seed,
                            "threshold": name,
                            "flagged": int(np.count_nonzero(_flagged(r.status)[SWAP[0] : SWAP[1]])),
                            "max_mm_in_swap": float(np.max(e["position_mm"][SWAP[0] : SWAP[1]])),
                            "mm": float(np.mean(e["position_mm"][30:])),
                            "deg": float(np.mean(e["rotation_deg"][30:])),
                        }
                    )
    finally:
        api.EP_INCONSISTENCY_NATS = default

    print(
        f"EP track-loss test; paper scene, {NUM_FRAMES} frames, N = {args.particles}, "
        f"{args.seeds} seeds per cell"
    )
    print("| model | case | " + " | ".join(THRESHOLDS) + " |")
    print("|---|---|" + "---|" * len(THRESHOLDS))
    summary = {}
    for model in MODELS:

        def sel(case, name, model=model, **kw):
            return [
                r
                for r in rows
                if r["model"] == model
                and r["case"] == case
                and r["threshold"] == name
                and all(r[k] == v for k, v in kw.items())
            ]

        clean_cells = [(s, m) for s in SIGMAS for m in MOTIONS]
        for sigma, motion in clean_cells:
            cells = []
            for name in THRESHOLDS:
                x = sel("clean", name, sigma_px=sigma, motion=motion)
                cells.append(
                    f"{np.mean([r['mm'] for r in x]):.2f} mm / "
                    f"{np.mean([r['deg'] for r in x]):.2f} deg, "
                    f"{sum(r['flagged'] for r in x)} flagged"
                )
            print(f"| {model} | clean {motion} sigma {sigma:g} | " + " | ".join(cells) + " |")
        cells = []
        for name in THRESHOLDS:
            x = sel("swap", name)
            frames = args.seeds * (SWAP[1] - SWAP[0])
            summary[f"{model} swap {name}"] = {
                "flagged": sum(r["flagged"] for r in x),
                "of": frames,
                "max_mm_in_swap": float(np.mean([r["max_mm_in_swap"] for r in x])),
                "mm_after": float(np.mean([r["mm"] for r in x])),
                "deg_after": float(np.mean([r["deg"] for r in x])),
            }
            s = summary[f"{model} swap {name}"]
            cells.append(
                f"{s['flagged']}/{frames} flagged, largest {s['max_mm_in_swap']:.2f} mm in the "
                f"swap, then {s['mm_after']:.2f} mm / {s['deg_after']:.2f} deg"
            )
        print(f"| {model} | tail/tip swap | " + " | ".join(cells) + " |")
        for name in THRESHOLDS:
            x = sel("clean", name)
            summary[f"{model} clean {name}"] = {
                "flagged": sum(r["flagged"] for r in x),
                "of": len(x) * NUM_FRAMES,
            }
    out = Path(args.out)
    bench.write_json(out, {"particles": args.particles, "rows": rows, "summary": summary})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
