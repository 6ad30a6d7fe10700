"""The automatic start against one wrong detection in its window.

Sequences without ``init_pose`` (paper scene, moving, sigma 1 px, 40 frames) get ONE
wrong detection in the automatic start's 10-frame window: a body point at 1e9 px or
100 px off, or the tail 100 px off, in frame 5 or in frame 0.  For each case:

- the start: position / rotation error of the prior's heaviest component against the
  frame-0 ground truth, as the start is built now (Cauchy loss, candidates from the
  first ``initialise.START_FRAMES`` frames) and as it was before (least squares,
  candidates from the first frame alone; ``robust_scale=None, start_frames=1``);
- the track (built the new way): mean position / rotation error over frames 10-39 for
  ``2pt+em`` and ``robust``, how many seeds keep it under 1 mm, and the share of those
  frames flagged ``STATUS_INCONSISTENT`` (the lowest over seeds: a lost track with few
  flags is a silent one).

Usage: ``python benchmarks/start_faults.py [--seeds 8] [--particles 500] [--out FILE]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from jaxneedle import api, bench, initialise  # noqa: E402
from jaxneedle import filter as pf  # noqa: E402
from jaxneedle.metrics import pose_errors  # noqa: E402
from jaxneedle.simulator import simulate  # noqa: E402

NUM_FRAMES, WINDOW, SKIP = 40, api.DEFAULT_INIT_WINDOW, 10
MODELS = ("2pt+em", "robust")


def _body(t, off):
    def f(seq):
        seq.body[t, 0, 0] = off if np.ndim(off) else seq.body[t, 0, 0] + off

    return f


def _tail(t, off):
    def f(seq):
        seq.tail[t, 0] = seq.tail[t, 0] + off

    return f


FAULTS = {
    "none": lambda seq: None,
    "body at 1e9 px, frame 5": _body(5, np.array([1e9, 1e9])),
    "body 100 px off, frame 5": _body(5, 100.0),
    "tail 100 px off, frame 5": _tail(5, 100.0),
    "body 100 px off, frame 0": _body(0, 100.0),
    "tail 100 px off, frame 0": _tail(0, 100.0),
}

_prior = jax.jit(initialise.prior_from_frames, static_argnames=("robust_scale", "start_frames"))


def start_error(seq, **kwargs) -> tuple[float, float]:
    """(mm, deg) of the heaviest component of the window's prior from gt_pose[0]."""
    scene = api.scene_from_sequence(seq)
    frames = jax.tree_util.tree_map(lambda a: a[:WINDOW], api.frames_from_sequence(seq))
    prior, _ = _prior(frames, scene, jnp.ones((seq.num_cameras,), jnp.float32), **kwargs)
    best = np.asarray(prior.means, np.float64)[int(np.argmax(np.asarray(prior.weights)))]
    e = pose_errors(best[None], seq.gt_pose[:1])
    return float(e["position_mm"][0]), float(e["rotation_deg"][0])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--particles", type=int, default=500)
    parser.add_argument("--out", default="results/start_faults.json")
    args = parser.parse_args(argv)
    rows = []
    for seed in range(args.seeds):
        clean = simulate("paper", motion="moving", num_frames=NUM_FRAMES, sigma_px=1.0, seed=seed)
        for fault, apply in FAULTS.items():
            seq = clean.sequence._replace(
                body=clean.sequence.body.copy(), tail=clean.sequence.tail.copy()
            )
            apply(seq)
            row = {"seed": seed, "fault": fault}
            row["start_new_mm"], row["start_new_deg"] = start_error(seq)
            row["start_old_mm"], row["start_old_deg"] = start_error(
                seq, robust_scale=None, start_frames=1
            )
            for model in MODELS:
                r = api.track(seq, model=model, num_particles=args.particles, seed=seed)
                e = pose_errors(r.pose, seq.gt_pose)
                row[f"{model}_mm"] = float(np.mean(e["position_mm"][SKIP:]))
                row[f"{model}_deg"] = float(np.mean(e["rotation_deg"][SKIP:]))
                flagged = (np.asarray(r.status)[SKIP:] & pf.STATUS_INCONSISTENT) != 0
                row[f"{model}_flagged"] = float(np.mean(flagged))
            rows.append(row)
    print(
        f"one wrong detection in the start window; paper scene, moving, sigma 1 px, "
        f"{args.seeds} seeds, N = {args.particles}; medians over seeds"
    )
    print(
        "| fault | start now (mm / deg) | start before (mm / deg) | "
        + " | ".join(
            f"{m}: frames {SKIP}+ error mm / deg (seeds < 1 mm; least share flagged)"
            for m in MODELS
        )
        + " |"
    )
    print("|---|---|---|" + "---|" * len(MODELS))
    summary = {}
    for fault in FAULTS:
        sel = [r for r in rows if r["fault"] == fault]

        def med(key, sel=sel):
            return float(np.median([r[key] for r in sel]))

        cells = [
            f"{med('start_new_mm'):.3g} / {med('start_new_deg'):.3g}",
            f"{med('start_old_mm'):.3g} / {med('start_old_deg'):.3g}",
        ]
        summary[fault] = {k: med(k) for k in sel[0] if k not in ("seed", "fault")}
        for m in MODELS:
            good = sum(r[f"{m}_mm"] < 1.0 for r in sel)
            least = min(r[f"{m}_flagged"] for r in sel)
            summary[fault][f"{m}_seeds_under_1mm"] = good
            summary[fault][f"{m}_least_flagged"] = least
            cells.append(
                f"{med(f'{m}_mm'):.3g} / {med(f'{m}_deg'):.3g} ({good}/{len(sel)}; {least:.0%})"
            )
        print(f"| {fault} | " + " | ".join(cells) + " |")
    out = Path(args.out)
    bench.write_json(out, {"particles": args.particles, "rows": rows, "summary": summary})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
