#!/usr/bin/env python3
"""Controller 4, the nominal design and the robust designs over a spread, as a Markdown table.

    python benchmarks/robust_table.py [--spread plant.J1=10% ...] [--samples N] [--fresh N] [--max-step H]

For each compensator: J of the nominal car, the worst-case J over the design's
cars (nominal, corners and N drawn, seed 0), the fraction of a fresh sweep of
unseen cars (--fresh, seed 1) that meets both conditions, and the step limit
(nominal car, parking, Gauss-Seidel).  Also prints the wall and CPU time of
the robust design.  Default spread: J1, J2 and C2 by 10 %.
"""

import argparse
import sys
import time


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spread", action="append", default=None)
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--fresh", type=int, default=1000)
    parser.add_argument("--max-step", type=float, default=1e-3, help="step of the last design (default 1e-3 s)")
    args = parser.parse_args(argv)

    import numpy as np

    from cosim.base.paper import TABLE_IV
    from cosim.control.analysis import analyze
    from cosim.control.sampled import max_step
    from cosim.studies import design as D

    spreads = [D.parse_robust_spread(t) for t in (args.spread or ["plant.J1=10%", "plant.J2=10%", "plant.C2=10%"])]
    nominal, corners, drawn = D.spread_plants(spreads, args.samples, seed=0)
    design_rows = D._with_speeds(nominal + corners + drawn, False, 35.0)
    fresh_rows = D._with_speeds(D.spread_plants(spreads, args.fresh, seed=1)[2], False, 35.0)

    designs = [("Table IV controller 4", TABLE_IV[4]), ("`design` (nominal car)", D.design().sections)]
    timings = []
    for label, step in (("`design --robust`", None), (f"`design --robust --max-step {args.max_step:g}`", args.max_step)):
        wall, cpu = time.perf_counter(), time.process_time()
        result = D.robust_design(spreads, samples=args.samples, seed=0, max_step=step)
        timings.append((label, time.perf_counter() - wall, time.process_time() - cpu, result))
        designs.append((label, result.sections))

    spread_text = ", ".join(f"{n} +-{100 * f:g} %" for n, f in spreads)
    print(f"Spread: {spread_text}; worst case over {len(design_rows)} cars (nominal, corners, {args.samples} drawn, "
          f"seed 0); fraction over {len(fresh_rows)} unseen cars (seed 1).\n")
    print("| compensator | sections p:z (rad/s) | nominal J | worst-case J | cars meeting both conditions | "
          "step limit (s) |")
    print("|---|---|---|---|---|---|")
    for label, sections in designs:
        exact = analyze(sections)
        nominal_j = D.cost(exact.gm_db, exact.pm_deg)
        worst = D.car_margins(sections, design_rows)
        costs = np.where(np.isfinite(worst["cost"]), worst["cost"], np.inf)
        fraction = D.car_margins(sections, fresh_rows)["ok"].mean()
        limit = max_step(sections)
        cascade = " ".join(f"{p:.4g}:{z:.4g}" for p, z in sections)
        print(f"| {label} | {cascade} | {nominal_j:.1f} | {costs.min():.1f} | {100 * fraction:.1f} % | "
              f"{limit:.3g} |")
    print()
    for label, wall, cpu, result in timings:
        w = result.worst
        print(f"{label}: {wall:.1f} s wall, {cpu:.1f} s CPU, {result.rounds} round(s), {result.active} cars carried; "
              f"nominal PM {result.nominal['pm_deg']:.2f} deg, GM {result.nominal['gm_db']:.2f} dB, "
              f"||T_zw|| {result.nominal['hinf_tzw']:.4f}; worst PM {w['pm_deg']:.2f} deg, GM {w['gm_db']:.2f} dB, "
              f"||T_zw|| {w['hinf_tzw']:.4f}; worst car of J "
              + ", ".join(f"{k} = {v:.4g}" for k, v in w["car"].items() if k in dict(spreads))
              + "; of ||T_zw|| "
              + ", ".join(f"{k} = {v:.4g}" for k, v in w["hinf_tzw_car"].items() if k in dict(spreads)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
