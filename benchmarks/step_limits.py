#!/usr/bin/env python3
"""The predicted step limit against the co-simulated parking run, as a Markdown table.

    python benchmarks/step_limits.py [--random N] [--seed S] [--bisections K] [--fmus]

For the paper's controllers 2-4 and N compensators and plants drawn at random
around them (Condition 1 met, ||T_zw|| <= 4 like the paper's controllers 2 and
3), with both couplings: the step limit of :func:`cosim.control.sampled.max_step`, and
the band of communication steps in which ``eps-cosim run parking`` turns from
clean to vibrating strongly or diverging (:func:`cosim.studies.boundary.measured_boundary`,
bisected K times), and whether the prediction lies within 15 % of that band.
The components run as cores (the same arithmetic as the FMUs, faster) unless
--fmus.  Exit status 1 if a prediction misses its band by more than 15 %.
"""

import argparse
import sys
import time

import numpy as np


def random_loops(count, seed):
    """``count`` (label, sections, plant) drawn around Table IV controllers 2-4."""
    from cosim.base.paper import TABLE_IV
    from cosim.control.analysis import analyze

    rng = np.random.default_rng(seed)
    found = []
    while len(found) < count:
        base = TABLE_IV[int(rng.integers(2, 5))]
        sections = tuple((round(p * float(np.exp(rng.uniform(-0.4, 0.4))), 1),
                          round(z * float(np.exp(rng.uniform(-0.4, 0.4))), 1)) for p, z in base)
        plant = {name: round(value * float(np.exp(rng.uniform(-0.2, 0.2))), 4)
                 for name, value in (("J1", 0.044), ("J2", 0.11), ("C2", 1.35), ("K", 143.24))}
        result = analyze(sections, plant=plant)
        if result.condition_1 and result.closed_loop_stable and result.hinf_tzw <= 4.0:
            found.append((f"random {len(found) + 1}", sections, plant))
    return found


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--random", type=int, default=4, help="random compensators and plants (default 4)")
    parser.add_argument("--seed", type=int, default=3, help="seed of the random draw (default 3)")
    parser.add_argument("--bisections", type=int, default=6, help="bisection steps per band (default 6)")
    parser.add_argument("--fmus", action="store_true", help="run the controller and the plant as FMUs")
    args = parser.parse_args(argv)

    from cosim.base.paper import TABLE_IV
    from cosim.control.sampled import ALGORITHMS, max_step
    from cosim.studies.boundary import measured_boundary

    loops = [(f"controller {n}", TABLE_IV[n], None) for n in (2, 3, 4)] + random_loops(args.random, args.seed)
    fmus = ("plant", "controller") if args.fmus else ()
    print("| compensator | plant | algorithm | predicted limit (s) | measured boundary (s) | within 15 % |")
    print("|---|---|---|---|---|---|")
    ok = True
    start = time.perf_counter()
    for label, sections, plant in loops:
        cascade = " ".join(f"{p:g}:{z:g}" for p, z in sections)
        where = "nominal" if plant is None else ", ".join(f"{k} = {v:g}" for k, v in plant.items())
        for algorithm in ALGORITHMS:
            predicted = max_step(sections, plant=plant, algorithm=algorithm)
            band = measured_boundary(sections, plant=plant, algorithm=algorithm, bisections=args.bisections,
                                     fmus=fmus)
            lo, hi = band["clean_step"], band["bad_step"]
            inside = lo / 1.15 <= predicted <= hi * 1.15
            ok &= inside
            print(f"| {label}: {cascade} | {where} | {algorithm} | {predicted:.3g} | {lo:.3g} to {hi:.3g} | "
                  f"{'yes' if inside else 'NO'} |", flush=True)
    print(f"\n({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
