"""Run the whole benchmark suite (``jaxneedle.bench.run_suite``): every table is
printed and written as JSON to ``benchmarks/results/`` (or ``--out``), with a
``summary.md``.  ``--quick`` is a reduced smoke configuration.

Usage: ``python benchmarks/run_all.py [--quick] [--out DIR] [--sections presets,scaling]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from _common import RESULTS


def main(argv=None) -> int:
    from jaxneedle import bench

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the reduced configuration")
    parser.add_argument("--out", default=str(RESULTS), help="results folder")
    parser.add_argument(
        "--sections", default=",".join(bench.SECTIONS), help="comma-separated section names"
    )
    args = parser.parse_args(argv)
    start = time.perf_counter()
    summary = bench.run_suite(
        Path(args.out), quick=args.quick, sections=args.sections.split(","), stream=sys.stdout
    )
    print(summary["summary_line"])
    print(f"total wall time: {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
