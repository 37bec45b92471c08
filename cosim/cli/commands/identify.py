"""Identify J1, C1, J2, C2 of the two-mass plant from sine tests (paper Sec. II-B, eqs. 11-14).

The input is one of: an FRF file (--frf), a stepped-sine time series as a
rig records it (--timeseries), or the synthetic experiment of Table II
(--synthetic): by default the co-simulation master's sysid scenario on the
EpsPlant FMU (--runner fmu or core for the FMU in a loop of its own, or the
plant core).  K (--param plant.K=..., default the
declared 143.24 N.m/rad) and the motor constant K_m (--km) are known.  The
fit is the paper's: J1, C1 from |theta_2/tau_s| (eq. 13), then J2, C2 from
|theta_2/i_q| (eq. 11), by bounded least squares on log-magnitudes.
"""

import json
import math
import sys
import time

from cosim.base.errors import UsageError
from cosim.cli.args import parse_params

#: How the synthetic experiment runs each sine (``--runner``).
RUNNERS = ("master", "fmu", "core")

HELP = "identify the plant parameters from sine-sweep data (paper Sec. II-B)"

_FITTED = ("J1", "C1", "J2", "C2")
_UNITS = {"J1": "kg.m2", "C1": "N.m.s/rad", "J2": "kg.m2", "C2": "N.m.s/rad"}


def add_arguments(parser):
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--frf", metavar="FILE",
                        help="FRF CSV: freq_hz,mag_theta2_per_iq,mag_tau_s_per_iq,mag_theta2_per_tau_s (SI)")
    source.add_argument("--timeseries", metavar="FILE",
                        help="stepped-sine time series CSV: time,i_q,theta_2,tau_s [,freq_hz][,segment]"
                             "[,amplitude_nm]; without freq_hz the sines are found in i_q")
    source.add_argument("--synthetic", action="store_true",
                        help="run the Table II experiment on the plant model (lift-on, free handle)")
    parser.add_argument("--param", action="append", default=[], metavar="plant.NAME=VALUE",
                        help="plant.K used by the fit (all sources); with --synthetic any plant parameter "
                             "of the simulated plant (F_c is 0 unless set here)")
    parser.add_argument("--km", type=str, default=None, metavar="KM",
                        help="motor torque constant K_m in N.m/A (default 0.8764, Table II)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("--plot", metavar="DIR", help="write the paper's Figs. 3-4 (and eq. 11's fit) as PNG")
    parser.add_argument("--settle", type=str, default=None, metavar="S",
                        help="seconds discarded at the start of each sine (--synthetic, --timeseries; "
                             "default 2)")
    parser.add_argument("--write-frf", metavar="FILE",
                        help="also write the measured FRF as CSV (--synthetic, --timeseries)")
    synthetic = parser.add_argument_group("synthetic experiment (--synthetic)")
    synthetic.add_argument("--noise", type=str, default="0.01",
                           help="relative measurement noise on i_q, theta_2, tau_s (default 0.01)")
    synthetic.add_argument("--seed", type=str, default="0", help="seed of the noise (default 0)")
    synthetic.add_argument("--runner", choices=RUNNERS, default="master",
                           help="master (default): the co-simulation master's sysid scenario, a signal-source "
                                "instance 'rig' driving the EpsPlant FMU's tau_a_ref; fmu: the plant FMU in a "
                                "loop of its own, its state restored before each sine (about as fast); core: "
                                "the plant core without FMI (about 3x faster)")
    synthetic.add_argument("--native", action="store_true",
                           help="with --runner master or fmu: the native EpsPlant FMU (C, no Python inside) "
                                "instead of the pythonfmu one")
    synthetic.add_argument("--count", type=str, default="51",
                           help="number of frequencies (default 51, Table II: 1 Hz * 1.0615^(i-1)); another "
                                "count spans the same 1-19.8 Hz geometrically")
    synthetic.add_argument("--amplitudes", type=str, default="5,7,9",
                           help="sine amplitudes as assist torque, N.m, comma-separated (default 5,7,9)")
    synthetic.add_argument("--step", type=str, default=None,
                           help="sample and communication step in s (default 2e-4)")
    synthetic.add_argument("--write-timeseries", metavar="FILE",
                           help="also write the simulated time series as CSV (large: about 170 MB for the full sweep at the default step)")


def _number(text, option, low=None, low_inclusive=False, integer=False, high=None, why=""):
    try:
        value = int(text) if integer else float(text)
    except ValueError:
        raise UsageError(f"{option} {text!r} is not {'an integer' if integer else 'a number'}") from None
    if not integer and not math.isfinite(value):
        raise UsageError(f"{option} {text!r} is not finite")
    if low is not None and (value < low if low_inclusive else value <= low):
        raise UsageError(f"{option} {text!r} must be {'>=' if low_inclusive else '>'} {low:g}" + why)
    if high is not None and value > high:
        raise UsageError(f"{option} {text!r} must be <= {high:g}" + why)
    return value


def _options(args):
    """Check every option before anything runs; return the parsed values."""
    from cosim.cli.args import output_file, output_folder
    from cosim.models import PLANT
    from cosim.studies import sysid

    if args.plot:
        output_folder(args.plot, "--plot")
    for option, path in (("--write-frf", args.write_frf), ("--write-timeseries", args.write_timeseries)):
        if path:
            output_file(path, option)
    params = parse_params(args.param)
    others = sorted(set(params) - {"plant"})
    if others:
        raise UsageError(f"--param: identify uses only plant parameters, not {', '.join(others)}")
    plant = params.get("plant", {})
    if not args.synthetic:
        extra = sorted(set(plant) - {"K"})
        if extra:
            raise UsageError(f"--param plant.{extra[0]}: only plant.K applies to --frf and --timeseries "
                             "(the other plant parameters are what is identified)")
        for name in ("noise", "count", "amplitudes", "step"):
            default = {"noise": "0.01", "count": "51", "amplitudes": "5,7,9", "step": None}[name]
            if getattr(args, name) != default:
                raise UsageError(f"--{name} applies only to --synthetic")
        if args.runner != "master" or args.write_timeseries:
            raise UsageError(f"--{'runner' if args.runner != 'master' else 'write-timeseries'} applies only "
                             "to --synthetic")
        if args.native:
            raise UsageError("--native applies only to --synthetic")
    if args.native and args.runner == "core":
        raise UsageError("--native applies to --runner master or fmu (the core runner runs no FMU)")
    if args.frf and (args.settle is not None or args.write_frf):
        raise UsageError(f"--{'settle' if args.settle is not None else 'write-frf'} does not apply to --frf")
    options = {
        "plant": plant,
        "K": plant.get("K", PLANT["K"].start),
        "K_m": (_number(args.km, "--km", low=1e-3, low_inclusive=True, high=1e3,
                        why=" N.m/A: Table II's motor has 0.876")
                if args.km is not None else sysid.K_M),
        "settle": (_number(args.settle, "--settle", low=0.0, low_inclusive=True, high=1000.0,
                           why=" s: a sine settles within seconds")
                   if args.settle is not None else sysid.SweepSettings.settle_s),
    }
    if args.synthetic:
        options["noise"] = _number(args.noise, "--noise", low=0.0, low_inclusive=True, high=1.0,
                                   why=": the noise is relative to each signal's amplitude (1 is 100 %)")
        options["seed"] = _number(args.seed, "--seed", low=0, low_inclusive=True, integer=True)
        options["count"] = _number(args.count, "--count", low=5, low_inclusive=True, integer=True)
        amplitudes = [part for part in args.amplitudes.split(",") if part.strip()]
        if not amplitudes:
            raise UsageError(f"--amplitudes {args.amplitudes!r} names no amplitude")
        options["amplitudes"] = [_number(a, f"--amplitudes {args.amplitudes!r}: amplitude", low=0.01,
                                         low_inclusive=True, high=1000.0,
                                         why=" N.m: from a sine a sensor resolves to more than any column's assist")
                                 for a in amplitudes]
        step = (_number(args.step, "--step", low=1e-6, low_inclusive=True,
                        why=" s: a finer step makes each sine test tens of millions of steps")
                if args.step is not None else sysid.SweepSettings.step_s)
        highest = float(sysid.table_ii_frequencies(options["count"])[-1])
        if step > 1.0 / (20.0 * highest):
            raise UsageError(f"--step {args.step}: too coarse for {highest:.3g} Hz; at least 20 samples "
                             f"per period need a step <= {1.0 / (20.0 * highest):.3g} s")
        options["step"] = step
        try:
            sysid.synthetic_plant_parameters(plant)
            sysid.CoreSineRunner(plant, options["K_m"])
        except ValueError as error:
            raise UsageError(f"--param: {error}") from None
        except KeyError as error:  # a name that is no plant parameter: its message says what is
            raise UsageError(f"--param: {error.args[0] if error.args else error}") from None
    return options


def _synthetic(args, options):
    from cosim.base.progress import shown
    from cosim.studies import sysid

    settings = sysid.SweepSettings(step_s=options["step"], settle_s=options["settle"])
    frequencies = sysid.table_ii_frequencies(options["count"])
    keep = bool(args.write_timeseries)
    progress = _Progress(args.quiet) if shown(args.quiet) else None
    started = time.perf_counter()
    try:
        if args.runner == "core":
            runner = sysid.CoreSineRunner(options["plant"], options["K_m"])
            outcome = sysid.run_experiment(runner, frequencies, options["amplitudes"], settings,
                                           options["noise"], options["seed"], keep_records=keep,
                                           progress=progress)
        else:
            if args.native:
                from cosim.building.native import ensure_native_fmus as ensure_fmus
            else:
                from cosim.building.pythonfmu import ensure_fmus

            path = ensure_fmus()["plant"]
            if args.runner == "master":
                runner = sysid.MasterSineRunner(path, options["plant"], options["K_m"])
                outcome = sysid.run_experiment(runner, frequencies, options["amplitudes"], settings,
                                               options["noise"], options["seed"], keep_records=keep,
                                               progress=progress)
            else:
                with sysid.FmuSineRunner(path, options["plant"], options["K_m"]) as runner:
                    outcome = sysid.run_experiment(runner, frequencies, options["amplitudes"], settings,
                                                   options["noise"], options["seed"], keep_records=keep,
                                                   progress=progress)
    finally:
        if progress is not None:
            progress.close()  # its line ends, also on Ctrl-C

    runtime = time.perf_counter() - started
    frf, records = outcome if keep else (outcome, None)
    if keep:
        sysid.write_timeseries_csv(args.write_timeseries, records)
    truth = sysid.synthetic_plant_parameters(options["plant"])
    info = {
        "source": "synthetic",
        "runner": args.runner,
        "frequencies": len(frequencies),
        "amplitudes_nm": options["amplitudes"],
        "noise": options["noise"],
        "seed": options["seed"],
        "step_s": settings.step_s,
        "settle_s": settings.settle_s,
        "F_c": truth["F_c"],
        "runtime_s": round(runtime, 3),
    }
    return frf, info, {name: truth[name] for name in _FITTED}


class _Progress:
    """The sines done on stderr (:func:`cosim.base.progress.bar`); closed when the last is done or the command ends."""

    def __init__(self, quiet=False):
        self.bar = None
        self.quiet = quiet

    def __call__(self, done, total):
        from cosim.base.progress import bar

        if self.bar is None:
            self.bar = bar(total, "identify --synthetic", unit="sines", quiet=self.quiet)
        self.bar.update(done - self.bar.n)
        if done >= total:
            self.close()

    def close(self):
        if self.bar is not None:
            self.bar.close()


def run(args):
    from cosim.studies import sysid

    options = _options(args)
    truth = None
    if args.frf:
        frf = sysid.read_frf_csv(args.frf)
        info = {"source": "frf", "file": str(args.frf)}
    elif args.timeseries:
        records = sysid.read_timeseries_csv(args.timeseries, options["settle"])
        frf = sysid.frf_from_records(records)
        info = {"source": "timeseries", "file": str(args.timeseries), "sines": len(records),
                "settle_s": options["settle"]}
    else:
        frf, info, truth = _synthetic(args, options)
    if args.write_frf:
        sysid.write_frf_csv(args.write_frf, frf)
    try:
        result = sysid.identify(frf, options["K"], options["K_m"])
    except ValueError as error:
        raise RuntimeError(f"the fit failed: {error}") from None
    summary = result.to_dict()
    summary["n_frequencies"] = frf.n_frequencies
    summary["input"] = info
    if truth is not None:
        summary["true"] = truth
        summary["relative_error"] = {name: summary[name] / truth[name] - 1.0 if truth[name] else None
                                     for name in _FITTED}
    if args.plot:
        summary["plots"] = [str(p) for p in sysid.plot_identification(result, frf, args.plot)]
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        _print_summary(summary)
    return 0


def _print_summary(summary):
    info = summary["input"]
    if info["source"] == "synthetic":
        amplitudes = ", ".join(f"{a:g}" for a in info["amplitudes_nm"])
        print(f"synthetic experiment on the plant {info['runner']}: {info['frequencies']} frequencies x "
              f"amplitudes {amplitudes} N.m, noise {100 * info['noise']:g} %, F_c = {info['F_c']:g} N.m, "
              f"{info['runtime_s']:.1f} s")
    else:
        print(f"{info['source']} {info['file']}: {summary['n_points']} points, "
              f"{summary['n_frequencies']} frequencies")
    print(f"known: K = {summary['K']:.6g} N.m/rad, K_m = {summary['K_m']:.6g} N.m/A")
    truth = summary.get("true")
    header = f"{'':4}{'value':>12}  {'std error':>10}  {'unit':<10}"
    if truth:
        header += f"{'true':>10}  {'error':>8}"
    print(header)
    for name in _FITTED:
        std = summary["uncertainty"][name]
        line = (f"{name:<4}{summary[name]:>12.6g}  {('%.2g' % std) if std is not None else 'n/a':>10}  "
                f"{_UNITS[name]:<10}")
        if truth:
            line += f"{truth[name]:>10.6g}  {100.0 * summary['relative_error'][name]:>+7.2f}%"
        print(line)
    print(f"fit residual (RMS of ln measured/model): {summary['residual']:.3g} "
          f"(eq. 13: {summary['residual_wheel']:.3g}, eq. 11: {summary['residual_column']:.3g})")
    if summary["at_bound"]:
        print(f"warning: {', '.join(summary['at_bound'])} ended on a bound of the fit")
    for path in summary.get("plots", []):
        print(f"wrote {path}")
