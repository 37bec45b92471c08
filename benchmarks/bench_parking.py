#!/usr/bin/env python3
"""Benchmark of the parking co-simulation (same as ``eps-cosim bench``).

    python benchmarks/bench_parking.py [--repeat N] [--no-libcosim] [--json]
"""

import sys

from cosim.cli.main import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
