"""Recovery after a regrasp: frames until the track is back, with and without
re-initialisation from the detections.

A simulated regrasp moves the needle in the gripper by 4 mm and 0.5 rad at frame 20 of
60 (the actions do not contain it; paper scene, moving, sigma 1 px), tracked by
``robust`` with ``reinit_after=3`` (the default) and ``0``.  Recovery time: frames
after the jump until the error stays under 2 mm (position) / 5 deg (rotation) for good;
40 (the rest of the sequence) when it never does.

Usage: ``python benchmarks/recovery.py [--seeds 8] [--particles 200] [--out FILE]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxneedle import api, bench  # noqa: E402
from jaxneedle.metrics import pose_errors  # noqa: E402
from jaxneedle.simulator import Faults, simulate  # noqa: E402

JUMP_FRAME, NUM_FRAMES = 20, 60
JUMP_POSE = (4e-3, 0.0, 0.0, 0.0, 0.0, 0.5)


def frames_to_recover(err: np.ndarray, start: int, threshold: float) -> int:
    bad = np.flatnonzero(err[start:] >= threshold)
    return 0 if bad.size == 0 else int(bad[-1] + 1)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--particles", type=int, default=200)
    parser.add_argument("--out", default="results/recovery.json")
    args = parser.parse_args(argv)
    rows = []
    for seed in range(args.seeds):
        sim = simulate(
            "paper",
            motion="moving",
            num_frames=NUM_FRAMES,
            sigma_px=1.0,
            seed=seed,
            faults=Faults(jump_frame=JUMP_FRAME, jump_pose=JUMP_POSE),
            include_init_pose=True,
        )
        for reinit_after in (3, 0):
            r = api.track(
                sim.sequence,
                model="robust",
                num_particles=args.particles,
                chunk_size=64,
                reinit_after=reinit_after,
            )
            e = pose_errors(r.pose, sim.sequence.gt_pose)
            rows.append(
                {
                    "seed": seed,
                    "reinit_after": reinit_after,
                    "position_frames": frames_to_recover(e["position_mm"], JUMP_FRAME, 2.0),
                    "rotation_frames": frames_to_recover(e["rotation_deg"], JUMP_FRAME, 5.0),
                    "final_position_mm": float(e["position_mm"][-1]),
                    "final_rotation_deg": float(e["rotation_deg"][-1]),
                }
            )
    rest = NUM_FRAMES - JUMP_FRAME
    print(f"regrasp at frame {JUMP_FRAME} of {NUM_FRAMES}, robust, N={args.particles}")
    print(
        "| reinit_after | frames to < 2 mm (median / max) | frames to < 5 deg "
        "(median / max) | never recovered | final error (median) |"
    )
    print("|---|---|---|---|---|")
    summary = {}
    for ra in (3, 0):
        sel = [r for r in rows if r["reinit_after"] == ra]
        pos = np.array([r["position_frames"] for r in sel])
        rot = np.array([r["rotation_frames"] for r in sel])
        never = int(np.sum(np.maximum(pos, rot) >= rest))
        fp = np.median([r["final_position_mm"] for r in sel])
        fr = np.median([r["final_rotation_deg"] for r in sel])
        print(
            f"| {ra} | {np.median(pos):.0f} / {pos.max()} | {np.median(rot):.0f} / {rot.max()} "
            f"| {never}/{len(sel)} | {fp:.2f} mm / {fr:.2f} deg |"
        )
        summary[str(ra)] = {
            "never_recovered": never,
            "position_frames_median": float(np.median(pos)),
            "rotation_frames_median": float(np.median(rot)),
        }
    out = Path(args.out)
    bench.write_json(out, {"rows": rows, "summary": summary})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
