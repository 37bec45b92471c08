#!/usr/bin/env python3
"""What a sweep worker saves per car by resetting its FMUs instead of instantiating new ones.

    python benchmarks/bench_sweep_reuse.py [--cars N] [--stop-time T] [--repeat R]

Evaluates the same cars (analysis and parking co-simulation of T seconds)
in this process, as a worker does with one batch, once with the worker's
reused FMU instances (fmi2Reset between cars) and once with fresh instances
per car, the two taking turns R times; prints the medians per car and their
difference.
"""

import argparse
import statistics
import time

from cosim.base.paper import TABLE_IV
from cosim.building.pythonfmu import ensure_fmus
from cosim.studies import sweep


def per_car(spec, values, paths, reuse):
    start = time.perf_counter()
    rows = sweep.evaluate_samples(spec, range(len(values)), values, paths, reuse=reuse)
    elapsed = time.perf_counter() - start
    assert all(row["error"] is None for row in rows), rows
    return elapsed / len(values), rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cars", type=int, default=8)
    parser.add_argument("--stop-time", type=float, default=0.01, help="co-simulated seconds per car")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    spec = sweep.SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.C2": 0.2}, samples=args.cars, seed=1,
                                  cosim=True, stop_time=args.stop_time)
    values = sweep.generate_samples(spec)
    paths = ensure_fmus()
    per_car(spec, values[:1], paths, True)  # warm: extraction, imports, the worker's instances
    per_car(spec, values[:1], paths, False)
    times = {True: [], False: []}
    rows = {}
    for _ in range(args.repeat):
        for reuse in (True, False):
            seconds, rows[reuse] = per_car(spec, values, paths, reuse)
            times[reuse].append(seconds)
    reused, fresh = statistics.median(times[True]), statistics.median(times[False])
    print(f"{args.cars} cars, {args.stop_time:g} s co-simulated each, medians of {args.repeat} turns:")
    print(f"  FMUs reset between cars (the sweep's way)  {1e3 * reused:7.2f} ms per car")
    print(f"  fresh FMU instances per car                 {1e3 * fresh:7.2f} ms per car")
    print(f"  saved by the reset                          {1e3 * (fresh - reused):7.2f} ms per car")
    print(f"  results identical: {rows[True] == rows[False]}")


if __name__ == "__main__":
    main()
