"""Linear stability analysis of the EPS torque loop (spec section 3).

For each controller: the critical gain and phase margins of the open loop
L = P_eq H G_m (Condition 1: GM > 0 dB and PM > 0 deg) and the peak gain
||T_zw|| of T_zw = (L/2)/(1 + L/2) (Condition 2: ||T_zw|| < 1).  With neither
--controller nor --section, controllers 1-4 of the paper's Table IV.
"""

HELP = "gain/phase margins and ||T_zw|| (Conditions 1 and 2) of Table IV or a custom cascade"


def add_arguments(parser):
    from ..cliargs import add_cascade_arguments

    add_cascade_arguments(parser, many_controllers=True)
    parser.add_argument("--kv", metavar="KV",
                        help="torque-map gain K_v (default: the controller's K_v at standstill, 35)")
    parser.add_argument("--param", action="append", default=[], metavar="plant.NAME=VALUE",
                        help="override a plant parameter of the linear model "
                             "(J1, C1, J2, C2, K, omega_m); repeatable")
    parser.add_argument("--json", action="store_true", help="print a JSON list, one object per controller")
    parser.add_argument("--plot", metavar="DIR",
                        help="write Bode plots of L and T_zw (PNG) into DIR, like the paper's Figs. 15-16")


def parse_kv(text):
    """``--kv`` text -> positive float, or :class:`~cosim.cliargs.UsageError`."""
    from ..cliargs import positive_number

    return None if text is None else positive_number(text, "--kv")


def plant_overrides(texts):
    """``--param plant.NAME=VALUE`` texts -> ``{name: value}`` of linear-model parameters."""
    from ..analysis import plant_parameters
    from ..cliargs import UsageError, parse_params

    params = parse_params(texts)
    others = sorted(set(params) - {"plant"})
    if others:
        raise UsageError(f"--param: only plant parameters enter the linear analysis, not {', '.join(others)}")
    overrides = params.get("plant", {})
    try:
        plant_parameters(overrides)
    except ValueError as error:
        raise UsageError(f"--param: {error}") from None
    return overrides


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
    """Readable table of :meth:`cosim.analysis.Analysis.to_dict` rows (with ``controller``)."""
    header = ["ctrl", "sections p:z (rad/s)", "PM (deg)", "at (rad/s)", "GM (dB)", "at (rad/s)",
              "||T_zw||", "at (rad/s)", "Cond. 1", "Cond. 2"]
    lines = []
    for row in rows:
        sections = " ".join(f"{p:g}:{z:g}" for p, z in row["sections"]) or "(none: H = K_v)"
        lines.append([
            str(row["controller"]), sections,
            _fmt(row["pm_deg"], ".2f"), _frequency(row["w_gc"]),
            _fmt(row["gm_db"], ".2f"), _frequency(row["w_pc"]),
            _fmt(row["hinf_tzw"], ".4f"), _frequency(row["w_peak_tzw"]),
            "yes" if row["condition_1"] else "no", "yes" if row["condition_2"] else "no",
        ])
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)]
    left = {0, 1}

    def join(cells):
        return "  ".join(c.ljust(w) if i in left else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    out = [join(header), join(["-" * w for w in widths])]
    out.extend(join(line) for line in lines)
    return "\n".join(out)


def run(args):
    import json
    import sys

    from ..analysis import analyze, hinf_tzw_with_delay, plot_bode
    from ..cliargs import UsageError, cascades_from_args
    from ..core import CONTROLLER

    ts = CONTROLLER["Ts"].start

    cascades = cascades_from_args(args, default=[1, 2, 3, 4])
    kv = parse_kv(args.kv)
    plant = plant_overrides(args.param)
    rows = []
    for label, sections in cascades:
        try:
            result = analyze(sections, kv=kv, plant=plant)
        except ValueError as error:
            raise UsageError(str(error)) from None
        row = {"controller": label, **result.to_dict()}
        # the ECU samples at Ts and holds: about a delay of Ts/2 in the loop
        row["hinf_tzw_with_hold"] = hinf_tzw_with_delay(0.5 * ts, sections, kv=kv, plant=plant)[0]
        rows.append(row)
        if args.plot:
            for path in plot_bode(args.plot, sections, kv=kv, plant=plant, label=label):
                print(f"wrote {path}", file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        kv_used = rows[0]["kv"]
        print(f"K_v = {kv_used:g}; Condition 1: GM > 0 dB and PM > 0 deg; Condition 2: ||T_zw|| < 1")
        print(format_table(rows))
    return 0
