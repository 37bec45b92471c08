#!/usr/bin/env python3
"""Benchmark of the compensator design with the paper's settings (``eps-cosim design``).

    python benchmarks/bench_design.py [--seeds N] [--json]

Runs :func:`cosim.studies.design.design` with its defaults (one lag and two leads,
a = 0.1, b = 1, poles and zeros in [6, 1000] rad/s, K_v = 35, the default
budget) for seeds 0 .. N-1 and prints, per seed, the cascade, J, the margins,
||T_zw|| and the wall time, then the time including the imports.  Exit
status 1 if a run misses J >= 70, a condition, or 30 s.
"""

import argparse
import json
import sys
import time

START = time.perf_counter()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="number of seeds to run (default 3)")
    parser.add_argument("--json", action="store_true", help="print one JSON object per seed")
    args = parser.parse_args(argv)

    from cosim.studies.design import design

    imported = time.perf_counter() - START
    ok = True
    rows = []
    for seed in range(args.seeds):
        result = design(seed=seed)
        row = result.to_dict()
        rows.append(row)
        good = result.feasible and result.cost >= 70.0 and result.wall_time_s < 30.0
        ok = ok and good
        if args.json:
            print(json.dumps(row))
        else:
            cascade = "  ".join(f"{p:.4g}:{z:.4g}" for p, z in result.sections)
            print(f"seed {seed}: {cascade}   J = {result.cost:.3f}  PM = {result.pm_deg:.2f} deg  "
                  f"GM = {result.gm_db:.2f} dB  ||T_zw|| = {result.hinf_tzw:.6f} "
                  f"({result.hinf_tzw_with_hold:.6f} with hold)  "
                  f"{result.evaluations} evaluations  {result.wall_time_s:.2f} s  {'ok' if good else 'FAILED'}")
    if not args.json:
        times = [row["wall_time_s"] for row in rows]
        print(f"design wall time: min {min(times):.2f} s, max {max(times):.2f} s "
              f"(imports {imported:.2f} s; total {time.perf_counter() - START:.2f} s for {args.seeds} seeds)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
