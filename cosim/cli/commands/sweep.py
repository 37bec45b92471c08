"""Robustness sweep: how a controller holds up across the car-to-car spread of parameters.

Draws --samples cars, each plant or tire parameter given with --spread uniform
within +-PERCENT of its nominal value (the declared default, or the --param
value), by Latin hypercube (default) or Monte Carlo, and for each car computes
the margins of L, ||T_zw|| and Conditions 1 and 2; with --cosim also the
parking co-simulation (plant and controller as FMUs): the vibration index and
whether it diverged.  Runs in this process (--workers 1, or a small sweep
without --workers), on --workers local worker processes (a Dask cluster of
them for a sweep of more than 10 minutes of cars, when Dask is installed), or
on an existing Dask cluster (--scheduler tcp://HOST:PORT).

Writes DIR/sweep.json (the specification), DIR/samples.csv (one row per car,
appended as results arrive), DIR/summary.json and the plots DIR/hist_pm.png,
DIR/hist_gm.png, DIR/hist_hinf.png and, with --cosim, DIR/vibration_vs_hinf.png.
Running the same command again resumes an interrupted sweep.  Exit status 0
when done (or stopped at --limit), 1 when some samples failed or --timeout
was reached, 130 when interrupted.
"""

HELP = "Monte Carlo / Latin hypercube robustness sweep over plant and tire parameters, local or on Dask"


def add_arguments(parser):
    from cosim.cli.args import add_cascade_arguments
    from cosim.studies.sweep.spec import MAX_LHS_SAMPLES

    add_cascade_arguments(parser)
    parser.add_argument("--spread", action="append", default=[], metavar="INSTANCE.NAME=PCT%",
                        help="uniform spread of a plant or tire parameter around its nominal value, as a "
                             "relative half-width, e.g. plant.J1=10%% (repeatable; at least one)")
    parser.add_argument("--param", action="append", default=[], metavar="INSTANCE.NAME=VALUE",
                        help="nominal value of a plant or tire parameter instead of the declared default "
                             "(repeatable)")
    parser.add_argument("--samples", type=int, default=100, metavar="N", help="number of cars (default 100)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    parser.add_argument("--method", choices=("lhs", "mc"), default="lhs",
                        help=f"lhs: Latin hypercube (default; at most {MAX_LHS_SAMPLES:,} samples); mc: independent uniform "
                             "draws (Monte Carlo, any number)")
    parser.add_argument("--cosim", action="store_true",
                        help="also co-simulate parking for every car: vibration index and divergence")
    parser.add_argument("--native", action="store_true",
                        help="with --cosim: co-simulate with the native FMUs (C, no Python inside) instead of "
                             "the pythonfmu ones (the same results)")
    from cosim.cli.args import add_fmi_argument

    add_fmi_argument(parser, "the native FMUs of --cosim --native")
    parser.add_argument("--stop-time", type=float, metavar="T",
                        help="co-simulation stop time, s (default: the parking scenario's 4 s)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on an existing Dask cluster, e.g. tcp://10.0.0.5:8786 (default: local "
                             "worker processes, or this process)")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="local worker processes (default 2); 1: the cars are computed in this process; not "
                             "given, a small sweep (its cars take at most 1 s) also runs in this process")
    parser.add_argument("--batch-size", type=int, metavar="N",
                        help="cars per task of a worker (default: about 1 s of work per task)")
    parser.add_argument("--limit", type=int, metavar="N",
                        help="stop after N newly finished cars; running the command again continues")
    parser.add_argument("--timeout", type=float, metavar="SECONDS",
                        help="stop waiting after SECONDS (finished cars are kept; run again to continue)")
    parser.add_argument("--fresh", action="store_true",
                        help="discard an earlier sweep in DIR instead of resuming it")
    parser.add_argument("--worst", type=int, default=3, metavar="N",
                        help="worst cases listed per criterion (default 3)")
    parser.add_argument("--out", default="sweep", metavar="DIR", help="output folder (default: sweep)")
    parser.add_argument("--format", choices=("csv", "mat", "parquet"), default="csv",
                        help="also write the results as DIR/samples.mat (MATLAB, scipy.io.savemat: one variable "
                             "per column) or DIR/samples.parquet (needs pyarrow); DIR/samples.csv is always "
                             "written (default: csv only)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--no-plot", action="store_true", help="write no PNG plots")


def _spec(args):
    from cosim.base.errors import UsageError
    from cosim.cli.args import cascades_from_args, parse_params
    from cosim.studies.sweep import SweepError, SweepSpec, parse_spread

    if args.controller is not None and args.section:
        raise UsageError("give --controller or --section, not both")
    cascades = cascades_from_args(args)
    if not cascades:
        raise UsageError("give the controller: --controller N (Table IV) or --section P:Z (repeatable)")
    ((label, sections),) = cascades
    if not args.spread:
        raise UsageError("give at least one --spread INSTANCE.NAME=PCT%, e.g. --spread plant.J1=10%")
    for option in ("samples", "workers", "batch_size", "limit", "worst"):
        value = getattr(args, option)
        if value is not None and value < (0 if option == "worst" else 1):
            raise UsageError(f"--{option.replace('_', '-')} {value} must be >= {0 if option == 'worst' else 1}")
    most = max_workers()
    if args.workers is not None and args.workers > most:  # each is a process: 100000 of them forked without end
        raise UsageError(f"--workers {args.workers} is more than {most} (16 a core on this machine); a worker "
                         "per core is what helps")
    if args.timeout is not None and not (0 < args.timeout < float("inf")):
        raise UsageError(f"--timeout {args.timeout!r} must be a finite number of seconds > 0")
    if args.seed < 0:
        raise UsageError(f"--seed {args.seed} must be >= 0")
    if args.scheduler is not None and args.workers is not None:
        raise UsageError("--workers sizes the local cluster; with --scheduler the cluster's workers are used")
    if args.scheduler is not None and not args.scheduler.strip():
        raise UsageError("--scheduler needs an address, e.g. tcp://127.0.0.1:8786")
    try:
        spreads = [parse_spread(text) for text in args.spread]
        params = parse_params(args.param)
        return SweepSpec.create(sections, spreads, params=params, samples=args.samples, seed=args.seed,
                                method=args.method, cosim=args.cosim, stop_time=args.stop_time, controller=label)
    except SweepError as error:
        raise UsageError(str(error)) from None


def _fmt(value, spec=".3f"):
    return "n/a" if value is None else format(value, spec)


def _pct(value):
    return "n/a" if value is None else f"{100 * value:.1f}%"


def _case(case, targets):
    params = ", ".join(f"{t.split('.', 1)[1]}={case['params'][t]:.4g}" for t in targets)
    text = (f"#{case['sample']}: PM {_fmt(case['pm_deg'], '.2f')} deg, GM {_fmt(case['gm_db'], '.2f')} dB, "
            f"||T_zw|| {_fmt(case['hinf_tzw'], '.4f')}")
    if "status" in case:
        text += (", diverged" if case["status"] == "diverged" else
                 f", vibration {_fmt(case['vibration_index'], '.4f')} N.m" if case["vibration_index"] is not None
                 else f", {case['status']}")
    return f"{text}  ({params})"


def format_summary(summary):
    """The summary as readable text."""
    targets = list(summary["spreads"])
    spreads = ", ".join(f"{t} {v['nominal']:.4g} ±{100 * v['fraction']:g}%" for t, v in summary["spreads"].items())
    sections = " ".join(f"{p:g}:{z:g}" for p, z in summary["sections"]) or "(none)"
    nominal = summary["nominal"]
    fr, counts = summary["fractions"], summary["counts"]
    n = summary["finished"] - summary["errors"]
    lines = [
        f"sweep of controller {summary['controller']} (sections {sections}, K_v = {summary['kv']:g}), "
        f"{summary['method']} seed {summary['seed']}: {summary['finished']} of {summary['samples']} cars finished",
        f"  spreads: {spreads}",
        f"  nominal car: PM {_fmt(nominal['pm_deg'], '.2f')} deg, GM {_fmt(nominal['gm_db'], '.2f')} dB, "
        f"||T_zw|| {_fmt(nominal['hinf_tzw'], '.4f')}",
        f"  Condition 1 (GM > 0 dB, PM > 0 deg): {_pct(fr['condition_1'])} ({counts['condition_1']}/{n})",
        f"  Condition 2 (||T_zw|| < 1):          {_pct(fr['condition_2'])} ({counts['condition_2']}/{n})",
        f"  both:                                {_pct(fr['both'])} ({counts['both']}/{n})",
    ]
    stats = summary["stats"]
    for key, label in (("pm_deg", "PM (deg)"), ("gm_db", "GM (dB)"), ("hinf_tzw", "||T_zw||")):
        if stats.get(key):
            s = stats[key]
            lines.append(f"  {label:9s} min {s['min']:.4g}, 5% {s['p5']:.4g}, median {s['median']:.4g}, "
                         f"95% {s['p95']:.4g}, max {s['max']:.4g}")
    if "vibration_vs_hinf" in summary:
        corr = summary["vibration_vs_hinf"]
        lines.append(f"  parking co-simulation ({corr['stop_time']:g} s): diverged {_pct(fr['diverged'])} "
                     f"({counts['diverged']}), vibrating {_pct(fr['vibrates'])} ({counts['vibrates']} of the "
                     f"completed runs)")
        if stats.get("vibration_index"):
            s = stats["vibration_index"]
            lines.append(f"  vibration index (N.m) min {s['min']:.4g}, median {s['median']:.4g}, max {s['max']:.4g}")
        rho = corr["rho"]
        lines.append("  rank correlation (Spearman) of vibration with ||T_zw||: "
                     + ("n/a" if rho is None else f"{rho:.3f} (p = {corr['p_value']:.2g}, n = {corr['n']})"))
    if summary["errors"]:
        lines.append(f"  {summary['errors']} cars failed to evaluate (see the error column of samples.csv)")
    titles = {"pm_deg": "lowest PM", "gm_db": "lowest GM", "hinf_tzw": "highest ||T_zw||",
              "vibration_index": "strongest vibration", "diverged": "diverged"}
    for key, cases in summary["worst"].items():
        if cases:
            lines.append(f"  {titles[key]}:")
            lines.extend(f"    {_case(case, targets)}" for case in cases)
    files = summary.get("files", {})
    if files:
        lines.append(f"  results: {files['samples']}, {files['summary']}"
                     + "".join(f", {files[k]}" for k in ("samples_mat", "samples_parquet", "hist_pm", "hist_gm",
                                                        "hist_hinf", "vibration_vs_hinf")
                               if k in files))
    return "\n".join(lines)


def max_workers():
    """The most local worker processes a sweep may ask for: 16 a core."""
    from cosim.scenarios.figure_worker import usable_cores

    return 16 * usable_cores()


def run(args):
    # The plots' process first: it imports matplotlib while the cars are computed.
    if args.no_plot:
        return _run(args, None)
    from cosim.scenarios.figure_worker import SWEEP_PREPARE, started

    with started(SWEEP_PREPARE) as figures:
        return _run(args, figures)


def _run(args, figures):
    import json
    import sys

    from cosim.base.errors import UsageError
    from cosim.base.extras import MissingExtra, installed, require
    from cosim.cli.args import native_fmi_version, print_summary, summary_lost
    from cosim.studies.sweep import SweepError, add_plots, run_sweep

    if args.native and not args.cosim:
        raise UsageError("--native applies to --cosim (it chooses the FMUs of the co-simulations)")
    if args.fmi == 3 and not args.cosim:
        raise UsageError("--fmi applies to --cosim --native (it chooses the FMUs of the co-simulations)")
    fmi_version = native_fmi_version(args)
    if not args.no_plot and not installed("matplotlib"):  # imported when the plots are drawn
        require("matplotlib", "sweep plots")  # names the extra in one line
    spec = _spec(args)
    try:
        from cosim.studies.sweep.store import check_format

        check_format(args.format)
        result = run_sweep(spec, args.out, scheduler=args.scheduler,
                           workers=args.workers if args.workers is not None else 2,
                           # --workers 1: this process; --workers N: a cluster; neither: by the sweep's size
                           in_process=None if args.workers is None or args.scheduler else args.workers == 1,
                           batch_size=args.batch_size, fresh=args.fresh, limit=args.limit,
                           progress=not args.quiet, worst=args.worst, timeout=args.timeout, native=args.native,
                           output_format=args.format, plots=False, fmi_version=fmi_version)
    except SweepError as error:
        raise UsageError(str(error)) from None
    except MissingExtra as error:  # Dask, for --scheduler
        print(f"eps-cosim: error: {error}", file=sys.stderr)
        return 1
    summary = result.summary
    if args.json:
        if not args.no_plot:
            add_plots(result, figures)
        printed = print_summary(json.dumps(summary))
    else:
        printed = print_summary(format_summary(summary))  # the summary first; the plots take a second
        if not args.no_plot:
            plots = add_plots(result, figures)
            if plots and printed is None:
                printed = print_summary(f"  plots: {', '.join(plots.values())}")
    lost = summary_lost(printed, summary["files"]["samples"])  # said on stderr; the cars are kept
    if result.status == "interrupted":
        print(f"eps-cosim: interrupted: {result.summary['finished']} of {spec.samples} cars are in "
              f"{summary['files']['samples']}; run the same command again to continue", file=sys.stderr)
        return 130
    if result.status == "timeout":
        print(f"eps-cosim: error: --timeout {args.timeout:g} s reached: {summary['finished']} of {spec.samples} "
              f"cars are in {summary['files']['samples']}; run the same command again to continue", file=sys.stderr)
        return 1
    if result.status == "failed":
        if result.failures:
            count = len(result.failures)
            print(f"eps-cosim: error: {result.failures[0]}" + (f" (and {count - 1} more failed batches)"
                                                               if count > 1 else "")
                  + f"; {summary['finished']} of {spec.samples} cars are in {summary['files']['samples']}; "
                  "run the same command again to compute the others", file=sys.stderr)
        else:
            failed = [row for row in result.rows if row.get("error") is not None]
            print(f"eps-cosim: error: {len(failed)} cars failed to evaluate (car {failed[0]['sample']}: "
                  f"{failed[0]['error']}); they are marked in {summary['files']['samples']}; run the same "
                  "command again to retry them", file=sys.stderr)
        return 1
    if result.status == "partial":
        print(f"eps-cosim: stopped at --limit {args.limit}: {summary['finished']} of {spec.samples} cars done; "
              "run the same command again to continue", file=sys.stderr)
    return 1 if lost else 0
