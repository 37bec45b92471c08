"""Design the lead-lag compensator by optimisation (paper eqs. 29-30).

Maximises J = a*GM_dB + b*PM_deg of L = P_eq H G_m subject to T_zw stable and
||T_zw|| <= --hinf-max (Condition 2 with a safety margin), GM > 0 dB and
PM > 0 deg (Condition 1), and p_min <= p_lag < z_lag < z_lead < p_lead <= p_max.
Global search: scipy differential evolution (seeded, deterministic), then an
SLSQP polish; the result is re-analysed independently.  --verify also runs the
parking co-simulation with the design and with Table IV controller 4 and
compares their vibration indices (exit status 1 if the design vibrates more
or diverges).

--robust --spread plant.NAME=PCT% ...: maximise the worst-case J over the cars
of the spread (the corners of the box and --samples drawn cars, refined with
the worst violating car), subject to both conditions on every car; --speeds
also over every speed point of the controller's K_v table; --max-step H also
the co-simulated loop stable at H on every car.  --verify then checks a fresh
sample of unseen cars (seed + 1) and co-simulates parking with the worst car
(exit status 1 if a car misses a condition or the worst car vibrates).
"""

HELP = "optimise the lead-lag cascade (max a*GM + b*PM s.t. ||T_zw|| < 1); --verify co-simulates it"


def add_arguments(parser):
    from cosim.studies.design import A_WEIGHT, B_WEIGHT, DEFAULT_MAXITER, DEFAULT_POPSIZE, HINF_MAX, P_MAX, P_MIN

    parser.add_argument("--kv", metavar="KV", help="torque-map gain to design for (default: K_v at standstill, 35)")
    parser.add_argument("--structure", default="lag,lead,lead", metavar="TYPES",
                        help="section types in cascade order, comma-separated lag/lead (default: lag,lead,lead)")
    parser.add_argument("--a", metavar="A", default=str(A_WEIGHT), help=f"weight of GM in dB (default {A_WEIGHT:g})")
    parser.add_argument("--b", metavar="B", default=str(B_WEIGHT),
                        help=f"weight of PM in degrees (default {B_WEIGHT:g})")
    parser.add_argument("--p-min", metavar="P", default=str(P_MIN),
                        help=f"lowest pole/zero, rad/s (default {P_MIN:g})")
    parser.add_argument("--p-max", metavar="P", default=str(P_MAX),
                        help=f"highest pole/zero, rad/s (default {P_MAX:g})")
    parser.add_argument("--hinf-max", metavar="G", default=str(HINF_MAX),
                        help=f"bound imposed on ||T_zw||, below 1 for a safety margin (default {HINF_MAX:g})")
    parser.add_argument("--seed", metavar="S", default="0", help="seed of the global search (default 0)")
    parser.add_argument("--maxiter", metavar="N", default=str(DEFAULT_MAXITER),
                        help=f"generations of the global search (default {DEFAULT_MAXITER})")
    parser.add_argument("--popsize", metavar="N", default=str(DEFAULT_POPSIZE),
                        help=f"population per search dimension (default {DEFAULT_POPSIZE}, at most {MAX_POPSIZE})")
    parser.add_argument("--max-step", metavar="H",
                        help="also require the co-simulated parking loop to be stable with a margin (stable "
                             "still at 1.2 H) at communication (or ECU) step H, s (see analyze --step-limit)")
    parser.add_argument("--algorithm", choices=("gauss-seidel", "jacobi"), default="gauss-seidel",
                        help="coupling for --max-step and the reported step limit (default gauss-seidel)")
    parser.add_argument("--robust", action="store_true",
                        help="design for every car of the --spread (worst-case J, both conditions on every car)")
    parser.add_argument("--spread", action="append", default=[], metavar="plant.NAME=PCT%",
                        help="with --robust: uniform spread of a plant parameter of the linear model "
                             "(J1, C1, J2, C2, K, omega_m), e.g. plant.J1=10%%; repeatable")
    parser.add_argument("--samples", metavar="N", default=None,
                        help="with --robust: cars drawn from the spread besides its corners (default 200, at most "
                             f"{MAX_ROBUST_SAMPLES})")
    parser.add_argument("--speeds", action="store_true",
                        help="with --robust: also over every speed point of the controller's K_v table")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("--verify", action="store_true",
                        help="also run the parking co-simulation with the design and with controller 4")


def _number(text, option, positive=False, nonnegative=False):
    import math

    from cosim.base.errors import UsageError

    try:
        value = float(text)
    except (TypeError, ValueError):
        raise UsageError(f"{option} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise UsageError(f"{option} {text!r} must be finite")
    if positive and value <= 0.0:
        raise UsageError(f"{option} {text!r} must be > 0")
    if nonnegative and value < 0.0:
        raise UsageError(f"{option} {text!r} must be >= 0")
    return value


def _integer(text, option, minimum, maximum=None, why=""):
    from cosim.base.errors import UsageError

    try:
        value = int(text)
    except (TypeError, ValueError):
        raise UsageError(f"{option} {text!r} is not an integer") from None
    if value < minimum:
        raise UsageError(f"{option} {text!r} must be >= {minimum}")
    if maximum is not None and value > maximum:
        raise UsageError(f"{option} {text!r} must be <= {maximum}{why}")
    return value


#: The largest --popsize: differential evolution keeps popsize x (the search's dimensions)
#: candidates, each a controller analysed every generation.
MAX_POPSIZE = 1000

#: The most cars --robust draws (beside the nominal car and the corners): each is kept and
#: checked for every candidate; a sweep (``eps-cosim sweep``) checks a design on more.
MAX_ROBUST_SAMPLES = 100_000


def settings_from_args(args):
    """The keyword arguments of :func:`cosim.studies.design.design` from the options, checked."""
    from cosim.base.errors import UsageError
    from cosim.studies.design import parse_structure

    try:
        structure = parse_structure(args.structure)
    except ValueError as error:
        raise UsageError(f"--structure {args.structure!r}: {error}") from None
    kv = None if args.kv is None else _number(args.kv, "--kv", positive=True)
    import dataclasses

    from cosim.models import CONTROLLER

    # The range of the gain a controller can have (1e308 gave numpy overflow warnings), named K_v.
    problem = None if kv is None else dataclasses.replace(CONTROLLER["kv_gain_1"], name="K_v").range_problem(kv)
    if problem is not None:
        raise UsageError(f"--kv {args.kv}: {problem}")
    settings = {
        "kv": kv,
        "structure": structure,
        "a": _number(args.a, "--a", nonnegative=True),
        "b": _number(args.b, "--b", nonnegative=True),
        "p_min": _number(args.p_min, "--p-min", positive=True),
        "p_max": _number(args.p_max, "--p-max", positive=True),
        "hinf_max": _number(args.hinf_max, "--hinf-max", positive=True),
        "seed": _integer(args.seed, "--seed", 0),
        "maxiter": _integer(args.maxiter, "--maxiter", 1),
        "popsize": _integer(args.popsize, "--popsize", 1, MAX_POPSIZE,
                            ": differential evolution analyses popsize controllers per value searched in "
                            "each generation"),
        "max_step": None if args.max_step is None else _number(args.max_step, "--max-step", positive=True),
        "algorithm": args.algorithm,
    }
    if settings["max_step"] is not None:  # as analyze --step: checked before the optimiser runs
        ts = CONTROLLER["Ts"].start
        if settings["max_step"] > 1.0:
            raise UsageError(f"--max-step {args.max_step} is over 1 s: the co-simulated loop is analysed for "
                             "communication steps up to 1 s")
        if settings["max_step"] < ts / 40:
            raise UsageError(f"--max-step {args.max_step}: below Ts/40 = {ts / 40:g} s, too many steps per "
                             "controller sample for the analysis")
    if settings["a"] == 0.0 and settings["b"] == 0.0:
        raise UsageError("--a and --b are both 0: nothing to maximise")
    if not (1e-3 <= settings["p_min"] and settings["p_max"] <= 1e6):  # the frequency grid spans p_min/100..p_max*1e3
        raise UsageError(f"--p-min {args.p_min} and --p-max {args.p_max} must lie in [0.001, 1e6] rad/s")
    if not settings["p_max"] > settings["p_min"]:
        raise UsageError(f"--p-max {args.p_max} must be above --p-min {args.p_min}")
    if settings["hinf_max"] > 1.0:
        raise UsageError(f"--hinf-max {args.hinf_max} must be <= 1 (Condition 2 is ||T_zw|| < 1)")
    return settings


def verify(sections, kv=None):
    """Parking co-simulation with ``sections`` and with Table IV controller 4.

    Returns
    -------
    dict
        ``designed`` and ``controller_4``: ``vibration_index``, ``diverged``,
        ``max_abs_tau_s``; ``passed``: the design completed and its vibration
        index is not above controller 4's.
    """
    from cosim.base.paper import TABLE_IV
    from cosim.scenarios.runner import run_scenario

    params = None if kv is None else {"controller": {"kv_gain_1": kv}}
    found = {}
    for name, cascade in (("designed", sections), ("controller_4", TABLE_IV[4])):
        result = run_scenario("parking", sections=[tuple(s) for s in cascade], params=params, quiet=True)
        found[name] = {"sections": [list(s) for s in cascade], "vibration_index": result.vibration_index,
                       "diverged": bool(result.diverged), "max_abs_tau_s": result.max_abs_tau_s}
    mine, theirs = found["designed"], found["controller_4"]
    found["passed"] = bool(
        not mine["diverged"] and mine["vibration_index"] is not None
        and (theirs["vibration_index"] is None or mine["vibration_index"] <= theirs["vibration_index"]))
    return found


def run_robust(args, settings):
    """``design --robust``: the worst-case design over a spread; returns the exit status."""
    import json

    from cosim.base.errors import UsageError
    from cosim.studies.design import ROBUST_SAMPLES, parse_robust_spread, robust_design, verify_robust

    if not args.spread:
        raise UsageError("--robust needs at least one --spread plant.NAME=PCT%, e.g. --spread plant.J1=10%")
    try:
        spreads = [parse_robust_spread(text) for text in args.spread]
    except ValueError as error:
        raise UsageError(str(error)) from None
    samples = ROBUST_SAMPLES if args.samples is None else _integer(
        args.samples, "--samples", 0, MAX_ROBUST_SAMPLES, ": every candidate controller is checked on every car")
    try:
        with _progress(args, None) as bar:  # as many rounds of the search as the cars need
            result = robust_design(spreads, samples=samples, speeds=args.speeds, progress=bar, **settings)
    except ValueError as error:
        raise UsageError(str(error)) from None
    out = result.to_dict()
    if args.verify:
        out["verify"] = verify_robust(result)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print_robust(result, out)
    if args.verify and not out["verify"]["passed"]:
        return 1
    return 0


def _car_text(car):
    return ", ".join(f"{k} = {v:.5g}" for k, v in car.items())


def print_robust(result, out):
    """The readable report of a robust design."""
    spreads = ", ".join(f"{k} +-{100 * f:g}%" for k, f in out["spreads"].items())
    print(f"Robust cascade ({', '.join(result.structure)}) for {spreads}"
          + (", every K_v speed point" if out["speeds"] else f", K_v = {out['kv']:g}")
          + ("" if out["max_step"] is None else f", stable at a {out['max_step']:g} s step ({out['algorithm']})")
          + f": {result.cars} cars (nominal, corners, {out['samples']} drawn, seed {out['seed']})")
    for (p, z), kind in zip(result.sections, result.structure):
        print(f"  {kind:4s}  p = {p:10.4f}  z = {z:10.4f} rad/s")
    print("  --section " + " --section ".join(f"{p!r}:{z!r}" for p, z in result.sections))
    n, w = result.nominal, result.worst
    print(f"nominal car:  J = {n['cost']:.3f}   PM = {n['pm_deg']:.2f} deg   GM = {n['gm_db']:.2f} dB   "
          f"||T_zw|| = {n['hinf_tzw']:.6f}")
    print(f"worst case:   J = {w['cost']:.3f}   PM = {w['pm_deg']:.2f} deg   GM = {w['gm_db']:.2f} dB   "
          f"||T_zw|| = {w['hinf_tzw']:.6f}")
    print(f"worst car (of J): {_car_text(w['car'])}")
    if w["hinf_tzw_car"] != w["car"]:
        print(f"largest ||T_zw|| at: {_car_text(w['hinf_tzw_car'])}")
    limit = result.max_step_s
    print(f"every car meets both conditions: {'yes' if result.all_feasible else 'NO'}   "
          f"step limit (nominal car, parking, {out['algorithm']}): "
          + ("none" if limit is None else f"{limit:.4g} s")
          + f"   ({result.rounds} round(s), {result.active} cars carried, {result.wall_time_s:.1f} s)")
    v = out.get("verify")
    if v:
        print(f"verify: {v['cars']} unseen cars (seed {v['seed']}): {100 * v['fraction_ok']:.1f}% meet both conditions"
              + ("" if out["max_step"] is None else " and the step"))
        for car in v["failures"]:
            print(f"  misses: {_car_text(car)}")
        for park in v.get("worst_car_parking") or ():
            text = "diverged" if park["diverged"] else f"vibration index {park['vibration_index']:.4f} N.m"
            print(f"  parking with the worst car of {park['worst_of']}: {text}"
                  + (" (vibrates)" if park["vibrates"] else ""))
        print("verify: " + ("passed" if v["passed"] else "FAILED"))


def _progress(args, generations):
    """The search's generations (at most ``generations``, None: unknown; it may converge sooner) on stderr."""
    from cosim.base.progress import bar

    return bar(generations, "design", unit="generations", quiet=args.quiet, delay=1.0)


def run(args):
    import json

    from cosim.base.errors import UsageError
    from cosim.studies.design import design

    settings = settings_from_args(args)
    if args.robust:
        return run_robust(args, settings)
    for given, option in ((args.spread, "--spread"), (args.samples is not None, "--samples"),
                          (args.speeds, "--speeds")):
        if given:
            raise UsageError(f"{option} needs --robust")
    try:
        with _progress(args, settings["maxiter"]) as bar:
            result = design(progress=bar, **settings)
    except ValueError as error:
        raise UsageError(str(error)) from None
    out = result.to_dict()
    if args.verify:
        out["verify"] = verify(result.sections, settings["kv"])
        if settings["max_step"] is not None:
            from cosim.studies.boundary import run_is_clean

            clean, record = run_is_clean(settings["max_step"], result.sections, algorithm=settings["algorithm"])
            out["verify"]["at_max_step"] = {**record, "clean": clean}
            out["verify"]["passed"] = bool(out["verify"]["passed"] and clean)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        kinds = ", ".join(result.structure)
        print(f"Designed cascade ({kinds}), K_v = {out['kv']:g}, a = {out['a']:g}, b = {out['b']:g}, "
              f"poles/zeros in [{out['p_min']:g}, {out['p_max']:g}] rad/s, ||T_zw|| <= {out['hinf_max']:g}:")
        for (p, z), kind in zip(result.sections, result.structure):
            print(f"  {kind:4s}  p = {p:10.4f}  z = {z:10.4f} rad/s")
        # repr: the shortest text that reads back as the same float, so the line runs the design itself
        print("  --section " + " --section ".join(f"{p!r}:{z!r}" for p, z in result.sections))
        print(f"J = {result.cost:.3f}   PM = {result.pm_deg:.2f} deg   GM = {result.gm_db:.2f} dB   "
              f"||T_zw|| = {result.hinf_tzw:.6f} ({result.hinf_tzw_with_hold:.6f} with the ECU's "
              "sample-and-hold as a Ts/2 delay)")
        limit = result.max_step_s
        print(f"step limit ({out['algorithm']}): "
              + ("none, unstable at every step" if limit is None else f"{limit:.4g} s")
              + ("" if result.step_radius is None else
                 f"; at the required {out['max_step']:g} s the spectral radius is {result.step_radius:.7f}"))
        print(f"Condition 1: {'yes' if result.condition_1 else 'no'}   "
              f"Condition 2: {'yes' if result.condition_2 else 'no'}   "
              f"({result.evaluations} evaluations, {result.wall_time_s:.2f} s, seed {out['seed']})")
        if args.verify:
            v = out["verify"]
            for name in ("designed", "controller_4"):
                row = v[name]
                index = row["vibration_index"]
                text = "diverged" if row["diverged"] else f"vibration index {index:.4f} N.m"
                print(f"parking, {name.replace('_', ' ')}: {text} (max |tau_s| {row['max_abs_tau_s']:.2f} N.m)")
            at = v.get("at_max_step")
            if at:
                text = "diverged" if at["diverged"] else f"vibration index {at['vibration_index']:.4f} N.m"
                print(f"parking at the required {at['step']:g} s step: {text} "
                      + ("(clean)" if at["clean"] else f"(vibrates strongly: >= {at['limit']:g} N.m)"))
            print("verify: " + ("passed, the design does not vibrate more than controller 4"
                                + (" and runs clean at the required step" if at else "") if v["passed"]
                                else "FAILED, the design vibrates more than controller 4, diverged"
                                + (" or is not clean at the required step" if at else "")))
    if not result.feasible:
        raise RuntimeError("the re-analysed optimum violates a constraint: " + json.dumps(out))
    if args.verify and not out["verify"]["passed"]:
        return 1
    return 0
