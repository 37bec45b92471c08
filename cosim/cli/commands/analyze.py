"""Linear stability analysis of the EPS torque loop.

For each controller: the critical gain and phase margins of the open loop
L = P_eq H G_m (Condition 1: GM > 0 dB and PM > 0 deg) and the peak gain
||T_zw|| of T_zw = (L/2)/(1 + L/2) (Condition 2: ||T_zw|| < 1).  With neither
--controller nor --section, controllers 1-4 of the paper's Table IV.

--step H adds the loop as co-simulated at communication step H
(cosim.control.sampled): the spectral radius of one step of the linearised
sampled loop and whether it is below 1; --step-limit adds the step limit, the
largest stable communication step, for the coupling --algorithm (--max-step,
its old name, still works).

--speeds reports every speed point of the controller's K_v table (each with
its own K_v and, for the co-simulated loop, its own tire law) instead of one
K_v.
"""

HELP = "gain/phase margins and ||T_zw|| (Conditions 1 and 2) of Table IV or a custom cascade"


def add_arguments(parser):
    import argparse

    from cosim.cli.args import add_cascade_arguments

    add_cascade_arguments(parser, many_controllers=True)
    parser.add_argument("--kv", metavar="KV",
                        help="torque-map gain K_v (default: the controller's K_v at standstill, 35)")
    parser.add_argument("--param", action="append", default=[], metavar="plant.NAME=VALUE",
                        help="override a plant parameter of the linear model "
                             "(J1, C1, J2, C2, K, omega_m); with --step/--step-limit also controller.Ts, "
                             "driver.Kp, driver.Kd, tire.mode, tire.K_tire_park, tire.K_tire_drive; repeatable")
    parser.add_argument("--step", metavar="H",
                        help="also analyse the loop as co-simulated at communication step H (s): "
                             "spectral radius of one step and stability (< 1)")
    parser.add_argument("--algorithm", choices=("gauss-seidel", "jacobi"), default="gauss-seidel",
                        help="coupling of the co-simulated loop for --step/--step-limit (default gauss-seidel)")
    parser.add_argument("--speeds", action="store_true",
                        help="one row per speed point of the controller's K_v table, each with its K_v")
    parser.add_argument("--step-limit", action="store_true", dest="max_step",
                        help="also report max_step_s, the largest stable communication step (the step limit)")
    # the old name of --step-limit, kept working (with a note) and out of --help
    parser.add_argument("--max-step", nargs="?", const=True, default=None, dest="old_max_step", help=argparse.SUPPRESS)
    parser.add_argument("--json", action="store_true", help="print a JSON list, one object per controller")
    parser.add_argument("--plot", metavar="DIR",
                        help="write Bode plots of L and T_zw (PNG) into DIR, like the paper's Figs. 15-16")


def parse_kv(text):
    """``--kv`` text -> positive float, or :class:`~cosim.base.errors.UsageError`."""
    from cosim.cli.args import positive_number

    return None if text is None else positive_number(text, "--kv")


#: Parameters besides the plant's that enter the analysis of the co-simulated loop.
SAMPLED_PARAMETERS = {"controller": ("Ts",), "driver": ("Kp", "Kd"),
                      "tire": ("mode", "K_tire_park", "K_tire_drive")}


def plant_overrides(texts, sampled=False):
    """``--param plant.NAME=VALUE`` texts -> ``{name: value}`` of linear-model parameters.

    With ``sampled``, returns ``(plant, others)``, ``others`` the
    ``{instance: {name: value}}`` of :data:`SAMPLED_PARAMETERS` given.
    """
    from cosim.base.errors import UsageError
    from cosim.cli.args import parse_params
    from cosim.control.analysis import plant_parameters

    params = parse_params(texts)
    others = {}
    for instance, values in params.items():
        if instance == "plant":
            continue
        allowed = SAMPLED_PARAMETERS.get(instance, ()) if sampled else ()
        bad = sorted(set(values) - set(allowed))
        if bad:
            where = ("only plant parameters enter the linear analysis" if not sampled else
                     "the analysis uses plant parameters and " + ", ".join(
                         f"{i}.{n}" for i, names in SAMPLED_PARAMETERS.items() for n in names))
            raise UsageError(f"--param: {where}, not {instance}.{bad[0]}"
                             + ("" if sampled else " (that needs --step or --step-limit)"
                                if bad[0] in SAMPLED_PARAMETERS.get(instance, ()) else ""))
        others[instance] = dict(values)
    overrides = params.get("plant", {})
    try:
        plant_parameters(overrides)
    except ValueError as error:
        raise UsageError(f"--param: {error}") from None
    return (overrides, others) if sampled else overrides


def _fmt(value, spec):
    import math

    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "inf"
    return format(value, spec)


def _frequency(value):
    # One decimal where the crossings of a steering loop lie, significant digits below.
    if value is not None and isinstance(value, float) and 0.0 < abs(value) < 1.0:
        return format(value, ".3g")
    return _fmt(value, ".1f")


def format_table(rows):
    """Readable table of :meth:`cosim.control.analysis.Analysis.to_dict` rows (with ``controller``)."""
    header = ["ctrl", "sections p:z (rad/s)", "PM (deg)", "at (rad/s)", "GM (dB)", "at (rad/s)",
              "||T_zw||", "at (rad/s)", "Cond. 1", "Cond. 2"]
    lines = []
    for row in rows:
        sections = " ".join(f"{p:g}:{z:g}" for p, z in row["sections"]) or "(none: H = K_v)"
        lines.append([
            str(row["controller"]) + (f" @ {row['v_car']:g} m/s" if "v_car" in row else ""), sections,
            _fmt(row["pm_deg"], ".2f"), _frequency(row["w_gc"]),
            _fmt(row["gm_db"], ".2f"), _frequency(row["w_pc"]),
            _fmt(row["hinf_tzw"], ".4f"), _frequency(row["w_peak_tzw"]),
            "yes" if row["condition_1"] else "no", "yes" if row["condition_2"] else "no",
        ])
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)]
    left = {0, 1}

    def join(cells):
        return "  ".join(c.ljust(w) if i in left else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    if any("spectral_radius" in row or "max_step_s" in row for row in rows):
        header.append("sampled loop")
        for line, row in zip(lines, rows):
            line.append(sampled_text(row))
        widths.append(max(len(header[-1]), *(len(line[-1]) for line in lines)))
        left.add(len(header) - 1)
    out = [join(header), join(["-" * w for w in widths])]
    out.extend(join(line) for line in lines)
    return "\n".join(out)


def sampled_text(row):
    """``"h = 5e-4 s: radius 0.9979, stable; limit 5.82e-4 s"`` for a row with the sampled-loop keys."""
    parts = []
    if row.get("spectral_radius") is not None:
        parts.append(f"h = {row['step']:g} s: radius {row['spectral_radius']:.4f}, "
                     + ("stable" if row["stable"] else "UNSTABLE"))
    if "max_step_s" in row:
        limit = row["max_step_s"]
        parts.append("limit " + ("none (unstable at every step)" if limit is None else f"{limit:.3g} s"))
    return "; ".join(parts)


def sampled_rows(sections, kv, plant, others, step, algorithm, want_max_step, v_car=0.0):
    """The keys the co-simulated loop adds to a row: step, algorithm, spectral_radius, stable, max_step_s."""
    from cosim.control.sampled import analyze_step, loop_settings

    settings = loop_settings(others.get("controller"), others.get("driver"), others.get("tire"), v_car=v_car)
    found = analyze_step(step, sections, kv=kv, plant=plant, settings=settings, algorithm=algorithm,
                         want_max_step=want_max_step).to_dict()
    if step is None:
        for key in ("step", "spectral_radius", "stable"):
            found.pop(key)
    if not want_max_step:
        found.pop("max_step_s")
    return found


def run(args):
    import json
    import sys

    from cosim.base.errors import UsageError
    from cosim.cli.args import cascades_from_args, output_folder, positive_number
    from cosim.control.analysis import analyze, hinf_tzw_with_delay, plot_bode
    from cosim.models import CONTROLLER

    if args.old_max_step is not None:
        if args.old_max_step is not True:
            raise UsageError(f"analyze --max-step {args.old_max_step}: analyze's --max-step takes no value (it "
                             "reports the step limit, now --step-limit); to analyse the loop at a step H give "
                             "--step H (design --max-step H designs for a step)")
        from cosim.cli.args import deprecated

        deprecated("analyze --max-step", "analyze --step-limit")
        args.max_step = True
    if args.plot:
        output_folder(args.plot, "--plot")
    cascades = cascades_from_args(args, default=[1, 2, 3, 4])
    kv = parse_kv(args.kv)
    sampled = args.step is not None or args.max_step
    step = None if args.step is None else positive_number(args.step, "--step", "s")
    if step is not None and step > 1.0:  # the longest sample time a controller may have; 1e308 overflowed
        raise UsageError(f"--step {args.step} is over 1 s: the co-simulated loop is analysed for communication "
                         "steps up to 1 s")
    plant, others = plant_overrides(args.param, sampled=True)
    if not sampled and others:
        instance = next(iter(others))
        name = f"{instance}.{next(iter(others[instance]))}"
        raise UsageError(f"--param {name}: only plant parameters enter the continuous analysis; {name} enters "
                         "the analysis of the co-simulated loop, with --step H or --step-limit")
    ts = float(others.get("controller", {}).get("Ts", CONTROLLER["Ts"].start))
    if step is not None and step < ts / 40:
        raise UsageError(f"--step {args.step}: below Ts/40 = {ts / 40:g} s, too many steps per controller "
                         "sample for the analysis")
    if args.speeds and kv is not None:
        raise UsageError("give --kv or --speeds, not both: --speeds takes each speed point's K_v from the table")
    if args.speeds:
        from cosim.studies.design import speed_points

        points = speed_points()
    else:
        points = [(None, kv)]
    rows = []
    for (label, sections), (v_car, kv) in ((c, p) for c in cascades for p in points):
        try:
            result = analyze(sections, kv=kv, plant=plant)
        except ValueError as error:
            raise UsageError(str(error)) from None
        row = {"controller": label, **({} if v_car is None else {"v_car": v_car}), **result.to_dict()}
        # the ECU samples at Ts and holds: about a delay of Ts/2 in the loop
        row["hinf_tzw_with_hold"] = hinf_tzw_with_delay(0.5 * ts, sections, kv=kv, plant=plant)[0]
        if sampled:
            try:
                row.update(sampled_rows(sections, kv, plant, others, step, args.algorithm, args.max_step,
                                        v_car=v_car or 0.0))
            except ValueError as error:
                raise UsageError(str(error)) from None
        rows.append(row)
        if args.plot:
            for path in plot_bode(args.plot, sections, kv=kv, plant=plant, label=label):
                print(f"wrote {path}", file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        kv_used = "each speed point's (" + ", ".join(f"{k:g}" for _, k in points) + ")" if args.speeds \
            else f"{rows[0]['kv']:g}"
        print(f"K_v = {kv_used}; Condition 1: GM > 0 dB and PM > 0 deg; Condition 2: ||T_zw|| < 1")
        if sampled:
            print(f"sampled loop: linearised co-simulated loop ({args.algorithm}, controller Ts = {ts:g} s), "
                  "stable when the spectral radius of one communication step is < 1")
        print(format_table(rows))
    return 0
