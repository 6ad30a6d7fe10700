"""Shared command line of the benchmark scripts (one section of ``jaxneedle.bench`` each).

Every script prints its table (device, JAX version, N and the command in the header)
and writes ``benchmarks/results/<section>.json`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a source checkout without installing
    sys.path.insert(0, str(ROOT))

RESULTS = Path(__file__).resolve().parent / "results"


def main(section: str, description: str, argv=None) -> int:
    from jaxneedle import bench

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--quick", action="store_true", help="the reduced configuration")
    parser.add_argument("--out", default=str(RESULTS), help="results folder")
    args = parser.parse_args(argv)
    kwargs = bench.suite_config(args.quick)[section]
    result = bench.run_section(section, **kwargs)
    command = " ".join(["python", *sys.argv])
    bench.print_section(section, result, command)
    bench.write_json(Path(args.out) / f"{section}.json", result)
    return 0
