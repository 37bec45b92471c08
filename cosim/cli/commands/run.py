"""Run a co-simulation scenario of the EPS loop.

Scenarios: parking (paper Sec. IV-B, Figs. 11-14) and driving.  The
controller and the plant run as FMUs built from this checkout; the tire and
the driver as plain-Python cores (``--fmu-all``: as FMUs too); ``--native``
takes the FMUs from the native set (C, no Python inside).  Writes
DIR/result.csv (fmpy CSV, written as the run goes; or result.mat or
result.parquet with --format), DIR/tau_s.png and DIR/summary.json; they
replace the earlier ones in DIR when the run ends, and a second run into a
DIR in use is refused.  Exit status 0 for a completed or diverged run, 1 for
a run that failed, 2 for a usage error, 130 for a run interrupted (Ctrl-C or
SIGTERM; what it had is written and reported first, then
``eps-cosim: interrupted``), as for every command.

``--system`` runs EpsSystem (the controller and the plant in one FMU, their
torque loop stepped inside at the controller's sample time) in place of the
separate controller and plant, at 1 ms unless --step says otherwise: what a
vehicle master couples.  When the step is too coarse for the vibration
index's band, the run says so and reports EpsSystem's own measure,
``tau_s_vib``, instead.

``--ssp FILE`` runs an SSP file (from ``eps-cosim export-ssp``, or edited)
instead of a scenario: every component as an FMU from the file, with its
parameter bindings and its DefaultExperiment's stop time and step, which
--param, --stop-time and --step override.

``--scenario-file FILE.toml`` runs a scenario file (docs/scenarios.md; ``eps-cosim
scenarios --show parking`` prints the built-in one as a file): its stop time,
step, algorithm, speed, manoeuvre, instances and outputs, which --param,
--controller/--section, --stop-time, --step, --output-interval, --algorithm
and --fmu override.
"""

import json
import sys

from cosim.base.errors import UsageError
from cosim.cli.args import (
    add_cascade_arguments,
    add_fmi_argument,
    cascades_from_args,
    native_fmi_version,
    parse_params,
    print_summary,
    summary_lost,
)

HELP = "run a co-simulation scenario (parking, driving, driving-vehicle), a scenario file (--scenario-file) or an SSP file (--ssp)"


def add_arguments(parser):
    from cosim.scenarios.runner import SCENARIOS

    parser.add_argument("scenario", nargs="?", choices=sorted(SCENARIOS),
                        help="the scenario (or give --scenario-file or --ssp)")
    parser.add_argument("--scenario-file", metavar="FILE.toml",
                        help="run this scenario file (TOML, see docs/scenarios.md; "
                             "'eps-cosim scenarios --show parking' prints one)")
    parser.add_argument("--ssp", metavar="FILE",
                        help="run this SSP file (export-ssp's, or edited) instead of a scenario, "
                             "all components as FMUs")
    add_cascade_arguments(parser)
    parser.add_argument("--param", action="append", default=[], metavar="INSTANCE.NAME=VALUE",
                        help="override a parameter or input start value, e.g. plant.J1=0.05 (repeatable)")
    parser.add_argument("--stop-time", type=float, help="stop time, s (default: the scenario's)")
    parser.add_argument("--step", type=float,
                        help="communication step, s (default: the scenario's, 1e-4; with --system 1e-3)")
    parser.add_argument("--output-interval", type=float, help="recording interval, s (default: every step)")
    parser.add_argument("--algorithm", choices=("gauss-seidel", "jacobi"),
                        help="coupling: gauss-seidel (default, or the scenario file's; driver, tire, controller, "
                             "then plant) or jacobi")
    parser.add_argument("--system", action="store_true",
                        help="EpsSystem (controller and plant in one FMU, stepped inside at Ts) in place of the "
                             "separate controller and plant; default step 1 ms")
    parser.add_argument("--fmu-all", action="store_true",
                        help="run the load (tire or vehicle) and the driver as FMUs too")
    parser.add_argument("--native", action="store_true",
                        help="run the FMUs from the native set (C source-code FMUs, no Python inside) instead "
                             "of the pythonfmu ones")
    add_fmi_argument(parser, "the native FMUs (--native, or a scenario file's kind native)")
    parser.add_argument("--cores", action="store_true",
                        help="run every component as a plain-Python core (no FMI), for comparison")
    parser.add_argument("--fmu", action="append", default=[], metavar="INSTANCE=PATH",
                        help="run INSTANCE (plant, controller, tire, driver) as the FMU file PATH instead of "
                             "the one built from this checkout; it must have the same interface (repeatable)")
    parser.add_argument("--out", default="out", metavar="DIR", help="output folder (default: out)")
    parser.add_argument("--format", choices=("csv", "mat", "parquet"), default="csv",
                        help="result file format: csv (default, fmpy's), mat (MATLAB, scipy.io.savemat: one "
                             "variable per signal), parquet (needs pyarrow)")
    parser.add_argument("--no-plot", action="store_true", help="do not make tau_s.png")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args):
    import signal

    # SIGTERM stops a run as Ctrl-C does: status interrupted, the results so far kept.
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        with _private_tmpdir():
            return _run(args)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run(args):
    # The figure's process first: it imports matplotlib and makes the figure while this one loads
    # the FMUs and runs (a figure of another shape than the one made ahead is made when drawn).
    if args.no_plot or args.ssp is not None:
        return _checked_run(args, None)
    from cosim.scenarios.figure_worker import run_prepare, started

    with started(run_prepare(args.system)) as figures:
        return _checked_run(args, figures)


def _checked_run(args, figures):
    from cosim.base.errors import ConfigurationError
    from cosim.scenarios.runner import run_scenario

    _check_combinations(args)
    fmu_paths = _parse_fmu_options(args.fmu)
    if fmu_paths and (args.ssp is not None or args.cores):
        raise UsageError("--fmu does not apply to " + ("--ssp (the SSP names its FMUs)" if args.ssp is not None
                                                       else "--cores (every component a core)"))
    _check_fmus_and_numbers(args, fmu_paths)
    sections = None
    if args.section:
        ((_, sections),) = cascades_from_args(args)
    params = parse_params(args.param)
    fmus = ("plant", "controller", "tire", "driver") if args.fmu_all else () if args.cores else ("plant", "controller")
    scenario, algorithm, output_interval = args.scenario, args.algorithm or "gauss-seidel", args.output_interval
    if args.scenario_file is not None:
        from cosim.scenarios.scenario_file import ScenarioFileError, load

        try:
            found = load(args.scenario_file)
        except ScenarioFileError as error:
            raise UsageError(str(error)) from None
        scenario, fmus = found.scenario, found.fmus
        if args.fmi is not None:
            found = found.with_fmi_version(args.fmi)
        try:
            fmu_paths = found.all_fmu_paths(fmu_paths)
        except ScenarioFileError as error:
            raise UsageError(str(error)) from None
        algorithm = args.algorithm or found.algorithm
        output_interval = output_interval if output_interval is not None else found.output_interval
    fmus = fmus + tuple(instance for instance in fmu_paths if instance not in fmus)
    if args.ssp is None:
        _check_timing(args, scenario, output_interval)
    reported = {}

    def report(result):
        # The summary first (with Ctrl-C held); then the plot, and the files moved into place, whether or
        # not the summary could be printed (a reader that went away, a full disk): the results are not
        # lost for that.
        summary = result.summary()
        for warning in summary.get("warnings") or ():
            print(f"eps-cosim: warning: {warning}", file=sys.stderr)
        reported.update(result=result, summary=summary,
                        printed=print_summary(json.dumps(summary) if args.json else _text(summary)))

    late = False
    try:
        if args.ssp is not None:
            from cosim.ssp import run_ssp

            result = run_ssp(args.ssp, algorithm=algorithm, params=params, stop_time=args.stop_time,
                             step=args.step, out_dir=args.out, output_interval=args.output_interval,
                             quiet=args.quiet, report=report)
        else:
            # A Ctrl-C while the figure is drawn ends the command (130), the other results in place.
            result = run_scenario(scenario, sections=sections, controller=args.controller, params=params,
                                  stop_time=args.stop_time, step=args.step, algorithm=algorithm, fmus=fmus,
                                  fmu_paths=fmu_paths or None, out_dir=args.out,
                                  output_interval=output_interval, quiet=args.quiet, system=args.system,
                                  native=args.native, output_format=args.format, plot=not args.no_plot,
                                  fmi_version=args.fmi if args.native and args.fmi else 2,
                                  report=report, figures=figures)
    except ConfigurationError as error:
        raise UsageError(str(error)) from None
    except KeyboardInterrupt:
        if "result" not in reported:
            raise  # before the steps were over (or during them, in a step that hung)
        result, late = reported["result"], True  # the results are in place: say what they are first
    return _exit_status(result, reported, late)


def _check_combinations(args):
    """Usage errors of the options together: what to run given once, options that do not apply to it."""
    from cosim.scenarios.runner import SCENARIOS

    if args.controller is not None and args.section:
        raise UsageError("give --controller or --section, not both")
    given = [text for text, value in ((f"scenario {args.scenario}", args.scenario),
                                      ("--scenario-file", args.scenario_file), ("--ssp", args.ssp))
             if value is not None]
    if len(given) > 1:
        raise UsageError(f"{' and '.join(given)} given: give one of a scenario, --scenario-file FILE or --ssp FILE, "
                         + ("not both" if len(given) == 2 else "not all three"))
    if not given:
        raise UsageError("give a scenario (" + ", ".join(sorted(SCENARIOS)) + "), --scenario-file FILE or --ssp FILE")
    if args.scenario_file is not None:
        for flag, option in ((args.fmu_all, "--fmu-all"), (args.cores, "--cores")):
            if flag:
                raise UsageError(f"{option} does not apply to --scenario-file: the file sets each instance's "
                                 "kind ([instances.NAME] kind = ...; override one with --fmu INSTANCE=PATH)")
    if args.ssp is not None:
        for given, option in ((args.controller is not None or args.section, "--controller/--section"),
                              (args.fmu_all, "--fmu-all"), (args.cores, "--cores"), (args.system, "--system"),
                              (args.native, "--native"), (args.fmi is not None, "--fmi")):
            if given:
                raise UsageError(f"{option} does not apply to --ssp: the SSP's FMUs and bindings run "
                                 "(override parameters with --param)")
        if args.format != "csv":
            raise UsageError(f"--format {args.format} is not available with --ssp: an SSP run writes CSV")
    if args.fmu_all and args.cores:
        raise UsageError("give --fmu-all or --cores, not both")
    if args.native and args.cores:
        raise UsageError("give --native or --cores, not both")
    if args.fmi == 3 and not args.native and args.scenario_file is None:
        native_fmi_version(args)  # the error: FMI 3.0 is for the native FMUs


def _check_fmus_and_numbers(args, fmu_paths):
    """Usage errors of ``--fmu`` for the instances run, and of the numbers and the format."""
    from cosim.base.errors import ConfigurationError
    from cosim.master.fixed_step import check_format

    wrong = [i for i in fmu_paths if i in (("plant", "controller") if args.system else ("system",))]
    if wrong:
        raise UsageError(f"--fmu {wrong[0]}=...: " + ("with --system, EpsSystem (instance system) takes the place "
                                                      "of the plant and the controller" if args.system else
                                                      "the system instance (EpsSystem) runs only with --system"))
    for option in ("stop_time", "step", "output_interval"):
        value = getattr(args, option)
        if value is not None and not (value > 0 and value < float("inf")):
            raise UsageError(f"--{option.replace('_', '-')} {value!r} must be a finite number > 0")
    try:
        check_format(args.format)
    except ConfigurationError as error:
        raise UsageError(f"--format {args.format}: {error}") from None


def _check_timing(args, scenario, output_interval):
    """Usage errors of the run's stop time, step and output interval (given, or the scenario's)."""
    from cosim.master.fixed_step import MAX_STEPS
    from cosim.scenarios.runner import SCENARIOS

    scenario_object = scenario if not isinstance(scenario, str) else SCENARIOS[scenario]
    default_step = scenario_object.system_step if args.system else scenario_object.step
    stop_time = scenario_object.stop_time if args.stop_time is None else args.stop_time
    step = default_step if args.step is None else args.step
    steps = stop_time / step
    if not steps <= MAX_STEPS:
        if args.step is not None or args.stop_time is not None:
            option = "--step" if args.step is not None else "--stop-time"
            given = f"{option} {getattr(args, option[2:].replace('-', '_'))!r}"
        elif args.scenario_file is not None:  # neither given: the scenario file's own values
            given = f"{args.scenario_file}: stop_time and step"
        else:
            given = f"scenario {scenario_object.name}"
        raise UsageError(f"{given}: a stop time of "
                         f"{stop_time:g} s in steps of {step:g} s makes {_count(steps)} steps; at most "
                         f"{MAX_STEPS:.0e} are allowed (give a larger --step or a smaller --stop-time)")
    if args.step is not None and step > stop_time:  # a step that never runs as asked (the default step
        # of a scenario shortened by --stop-time is one short step: a run too short to say much, said so)
        raise UsageError(f"--step {args.step!r}: a step of {step:g} s is longer than the run ({stop_time:g} s); "
                         "give a --step of at most the --stop-time")
    if output_interval is not None and output_interval > stop_time:
        raise UsageError(f"--output-interval {output_interval!r} is longer than the run "
                         f"({stop_time:g} s)")


def _exit_status(result, reported, late):
    """Say what went wrong (after the summary was printed) and give the exit status; 130 by
    KeyboardInterrupt for an interrupted run."""
    summary, printed = reported["summary"], reported["printed"]
    status = 0
    late = late or result.run.status == "interrupted"  # 130 as for any command, once the results are told
    if result.run.status == "failed":
        where = summary.get("result_file") or summary["result_csv"]
        print(f"eps-cosim: error: {result.run.reason}"
              + (f" (results so far in {where})" if where and where not in result.run.reason else ""),
              file=sys.stderr)
        status = 1
    error = getattr(result, "output_error", None) or getattr(getattr(result, "result", None), "output_error", None)
    if error:
        print(f"eps-cosim: error: {error}", file=sys.stderr)
        status = 1
    if summary_lost(printed, summary.get("result_file") or summary["result_csv"]):
        status = 1
    if late:  # interrupted (130), after the results and what went wrong are said
        raise KeyboardInterrupt
    return status


def _count(steps):
    return f"{steps:.3g}" if steps < float("inf") else "over 1e+308"


class _private_tmpdir:
    """Everything the run extracts (the FMUs) goes into one private temporary folder, removed at the end."""

    def __enter__(self):
        import tempfile

        from cosim.base.scratch import make_folder

        self.previous = tempfile.tempdir
        self.folder = make_folder("eps-cosim-run-")  # a killed run's folder is reclaimed by a later one
        tempfile.tempdir = self.folder
        return self

    def __exit__(self, *exc):
        import tempfile

        from cosim.base.scratch import release

        tempfile.tempdir = self.previous
        release(self.folder)
        return False


def _parse_fmu_options(texts):
    """``--fmu INSTANCE=PATH`` values -> ``{instance: path}``."""
    from cosim.models import SPECS

    found = {}
    for text in texts:
        instance, sep, path = text.partition("=")
        instance = instance.strip()
        if not sep or not path.strip():
            raise UsageError(f"--fmu {text!r} is not INSTANCE=PATH; instances: {', '.join(SPECS)}")
        if instance not in SPECS:
            raise UsageError(f"--fmu {text!r}: unknown instance {instance!r}; instances: {', '.join(SPECS)}")
        if instance in found:
            raise UsageError(f"--fmu given twice for {instance}")
        found[instance] = path.strip()
    return found


def _text(summary):
    from cosim.scenarios.runner import controller_title

    label = controller_title(summary["sections"], str(summary["controller"]))  # the figure's title says the same
    lines = [f"scenario {summary['scenario']}, {label}, sections {summary['sections']}"]
    if summary["diverged"]:
        lines.append(f"  DIVERGED at t = {summary['diverged_at']:.4f} s: {summary['reason']}")
    elif summary["status"] != "completed":
        lines.append(f"  {summary['status'].upper()}: {summary['reason']}")
    elif summary["vibration_index"] is None:
        lines.append(f"  completed; {summary['note']}")
        if summary.get("tau_s_vib") is not None:
            since = summary.get("vib_start")
            since = f"t >= {since:.3g} s" if since is not None else "from vib_start on"
            lines.append(f"  EpsSystem's own measure from its Ts samples: tau_s_vib {summary['tau_s_vib']:.4f} N.m "
                         f"(RMS of tau_s, 15-100 Hz, {since}): {_verdict(summary['vibrates'])}")
    else:
        lines.append(f"  vibration index {summary['vibration_index']:.4f} N.m (RMS of tau_s, 15-100 Hz, "
                     f"t >= {summary['stop_time'] / 3:.3g} s): {_verdict(summary['vibrates'])}")
    lines.append(f"  max |tau_s| {summary['max_abs_tau_s']:.3f} N.m; {summary['steps']} steps of "
                 f"{summary['step']:g} s ({summary['algorithm']}) in {summary['wall_time_s']:.2f} s")
    lines.append(f"  results: {summary.get('result_file') or summary['result_csv'] or 'none kept'}"
                 + (f", {summary['plot']}" if summary["plot"] else ""))
    return "\n".join(lines)


def _verdict(vibrates):
    from cosim.scenarios.runner import VIBRATION_THRESHOLD

    return (f"{'VIBRATES' if vibrates else 'no vibration'} (the threshold is {VIBRATION_THRESHOLD:g} N.m)"
            if vibrates is not None else "vibration not judged")
