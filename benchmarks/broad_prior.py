"""A start from a given ``init_pose`` with a broad prior, with and without annealing.

Sequences (paper scene, moving, sigma 1 px, 40 frames) get ``init_pose`` = the true
first pose and a prior of ``init_std`` around it: the library default (2 mm, 0.05 rad)
and a broad one (3 mm, 0.15 rad: the spread of a grasp known from the gripper's
kinematics to a few millimetres and degrees).  Each is tracked with the annealed update
of sharp frames (``FilterConfig.anneal_below`` = ``api.ANNEAL_BELOW``) and without it
(0), beside the automatic start from the detections (no ``init_pose``).  Reported per
model: the median over seeds of the mean position / rotation error over frames 10-39,
the worst seed's rotation error, and the frame-0 errors.

Usage: ``python benchmarks/broad_prior.py [--seeds 8] [--particles 5000] [--out FILE]``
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

NUM_FRAMES, SKIP = 40, 10
MODELS = ("2pt+em", "robust")
#: (name, init_std or None for the automatic start, anneal_below)
STARTS = (
    ("automatic start", None, api.ANNEAL_BELOW),
    ("default prior (2 mm, 0.05 rad), annealed", api.DEFAULT_INIT_STD, api.ANNEAL_BELOW),
    ("default prior, not annealed", api.DEFAULT_INIT_STD, 0.0),
    ("broad prior (3 mm, 0.15 rad), annealed", (3e-3, 0.15), api.ANNEAL_BELOW),
    ("broad prior, not annealed", (3e-3, 0.15), 0.0),
)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--particles", type=int, default=5000)
    parser.add_argument("--out", default="results/broad_prior.json")
    args = parser.parse_args(argv)
    default_below = api.ANNEAL_BELOW
    rows = []
    try:
        for seed in range(args.seeds):
            sim = simulate("paper", motion="moving", num_frames=NUM_FRAMES, seed=seed)
            seq = sim.sequence
            for name, std, below in STARTS:
                start = seq if std is None else seq._replace(init_pose=seq.gt_pose[0])
                api.ANNEAL_BELOW = below  # read when the options are built
                for model in MODELS:
                    r = api.track(
                        start, model=model, num_particles=args.particles, seed=seed, init_std=std
                    )
                    e = pose_errors(r.pose, seq.gt_pose)
                    status = np.asarray(r.status)
                    rows.append(
                        {
                            "seed": seed,
                            "start": name,
                            "model": model,
                            "mm": float(np.mean(e["position_mm"][SKIP:])),
                            "deg": float(np.mean(e["rotation_deg"][SKIP:])),
                            "frame0_mm": float(e["position_mm"][0]),
                            "frame0_deg": float(e["rotation_deg"][0]),
                            "annealed_frames": int(np.count_nonzero(status & pf.STATUS_ANNEALED)),
                        }
                    )
    finally:
        api.ANNEAL_BELOW = default_below
    print(
        f"start from init_pose = the true first pose; paper scene, moving, sigma 1 px, "
        f"{args.seeds} seeds, N = {args.particles}; medians over seeds"
    )
    print(
        "| start | "
        + " | ".join(
            f"{m}: frames {SKIP}+ mm / deg (worst seed deg); frame 0 mm / deg; frames annealed"
            for m in MODELS
        )
        + " |"
    )
    print("|---|" + "---|" * len(MODELS))
    summary = {}
    for name, _, _ in STARTS:
        cells = []
        for m in MODELS:
            sel = [r for r in rows if r["start"] == name and r["model"] == m]

            def med(key, sel=sel):
                return float(np.median([r[key] for r in sel]))

            worst = max(r["deg"] for r in sel)
            annealed = sum(r["annealed_frames"] for r in sel)
            summary[f"{name} | {m}"] = {
                **{k: med(k) for k in ("mm", "deg", "frame0_mm", "frame0_deg")},
                "worst_deg": worst,
                "annealed_frames": annealed,
            }
            cells.append(
                f"{med('mm'):.2f} / {med('deg'):.2f} ({worst:.2f}); "
                f"{med('frame0_mm'):.2f} / {med('frame0_deg'):.2f}; {annealed}"
            )
        print(f"| {name} | " + " | ".join(cells) + " |")
    out = Path(args.out)
    bench.write_json(out, {"particles": args.particles, "rows": rows, "summary": summary})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
