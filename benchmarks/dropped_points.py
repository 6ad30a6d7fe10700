"""Tracking from the automatic start when the detector drops points.

Sequences without ``init_pose`` (paper scene, sigma 1 px, static and moving) in which
every detection (tail, tip, each body point, in each camera) is dropped with
probability p (``simulate(..., drop_rate=p)``).  With p = 0.3 a camera sees the five
points an ellipse fit needs in only a sixth of its frames.  Per model, motion and p:

- no start: sequences with no frame the automatic start can use (``track`` raises
  ``init_pose: ...``);
- off: tracked sequences whose last pose is more than 2 mm or 10 deg from the truth,
  with the share of their frames flagged ``STATUS_INCONSISTENT`` (lowest over them:
  a lost track with few flags is a silent one);
- the median last-frame error of the tracked sequences.

Usage: ``python benchmarks/dropped_points.py [--seeds 20] [--particles 1000]
[--frames 20] [--drops 0.2,0.3,0.4,0.5] [--out FILE]``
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
from jaxneedle.simulator import simulate  # noqa: E402

MODELS = ("2pt+em", "robust")
MOTIONS = ("static", "moving")
OFF_MM, OFF_DEG = 2.0, 10.0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--drops", default="0.2,0.3,0.4,0.5")
    parser.add_argument("--out", default="results/dropped_points.json")
    args = parser.parse_args(argv)
    drops = [float(d) for d in args.drops.split(",")]
    rows = []
    for model in MODELS:
        for motion in MOTIONS:
            for drop in drops:
                for seed in range(args.seeds):
                    seq = simulate(
                        "paper",
                        motion=motion,
                        num_frames=args.frames,
                        sigma_px=1.0,
                        seed=seed,
                        drop_rate=drop,
                    ).sequence
                    row = {"model": model, "motion": motion, "drop": drop, "seed": seed}
                    try:
                        r = api.track(seq, model=model, num_particles=args.particles, seed=0)
                    except ValueError as err:
                        row["no_start"] = str(err)
                        rows.append(row)
                        continue
                    e = pose_errors(r.pose, seq.gt_pose)
                    row["last_mm"] = float(e["position_mm"][-1])
                    row["last_deg"] = float(e["rotation_deg"][-1])
                    flagged = (np.asarray(r.status) & pf.STATUS_INCONSISTENT) != 0
                    row["flagged"] = float(np.mean(flagged))
                    rows.append(row)
    print(
        f"dropped detections, automatic start; paper scene, sigma 1 px, {args.frames} "
        f"frames, {args.seeds} seeds, N = {args.particles}; off: last pose > {OFF_MM:g} mm "
        f"or > {OFF_DEG:g} deg"
    )
    print(
        "| model | motion | drop | no start | off (least share flagged) "
        "| median last error mm / deg |"
    )
    print("|---|---|---|---|---|---|")
    summary = []
    for model in MODELS:
        for motion in MOTIONS:
            for drop in drops:
                sel = [
                    r for r in rows if (r["model"], r["motion"], r["drop"]) == (model, motion, drop)
                ]
                tracked = [r for r in sel if "no_start" not in r]
                off = [r for r in tracked if r["last_mm"] > OFF_MM or r["last_deg"] > OFF_DEG]
                cell = {
                    "model": model,
                    "motion": motion,
                    "drop": drop,
                    "no_start": len(sel) - len(tracked),
                    "off": len(off),
                    "least_flagged_off": min((r["flagged"] for r in off), default=None),
                    "median_last_mm": float(np.median([r["last_mm"] for r in tracked]))
                    if tracked
                    else None,
                    "median_last_deg": float(np.median([r["last_deg"] for r in tracked]))
                    if tracked
                    else None,
                }
                summary.append(cell)
                flag = "" if not off else f" ({cell['least_flagged_off']:.0%})"
                err = (
                    f"{cell['median_last_mm']:.2f} / {cell['median_last_deg']:.2f}"
                    if tracked
                    else "-"
                )
                print(
                    f"| {model} | {motion} | {drop:g} | {cell['no_start']}/{len(sel)} "
                    f"| {len(off)}/{len(tracked)}{flag} | {err} |"
                )
    out = Path(args.out)
    bench.write_json(out, {"particles": args.particles, "rows": rows, "summary": summary})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
