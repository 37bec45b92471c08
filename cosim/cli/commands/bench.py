"""Benchmark the parking co-simulation: wall time, real-time factor and the cost per step.

Medians of several runs, all measured in this process taking turns: the
co-simulation, the bare master (its FMU calls through the C helper, and
through ctypes), a hand loop of the same FMU calls (both ways), the
monolithic loop of the cores, and libcosim on the exported SSP.  Then whole
processes, taking turns: ``eps-cosim run parking --controller 4`` (with and
without its plot) against a process running the monolithic loop alone; and
with ``--memory``, the peak memory of a 400 s run against a 4 s one.
"""

import json

HELP = "benchmark the parking co-simulation"


def add_arguments(parser):
    parser.add_argument("--repeat", type=int, default=5, help="runs per figure (default 5; medians)")
    parser.add_argument("--stop-time", type=float, default=4.0, help="simulated time, s (default 4)")
    parser.add_argument("--no-libcosim", action="store_true", help="skip the libcosim comparison")
    parser.add_argument("--no-processes", action="store_true",
                        help="skip the whole-process comparison (eps-cosim run against the monolithic loop)")
    parser.add_argument("--memory", action="store_true",
                        help="also the peak memory of a 400 s run against a 4 s one (a minute or more)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--sweeps", action="store_true",
                        help="also time sweeps as whole processes: eps-cosim sweep of 20 cars against a plain loop "
                             "over the same cars, and a --cosim sweep on 1 and 2 workers")


def run(args):
    from cosim.base.errors import UsageError
    from cosim.studies.bench import measure, report

    if args.repeat < 1 or not args.stop_time > 0:
        raise UsageError("--repeat must be >= 1 and --stop-time > 0")
    results = measure(repeat=args.repeat, stop_time=args.stop_time, libcosim=not args.no_libcosim)
    texts = [report(results)]
    if not args.no_processes:
        from cosim.studies.bench import measure_processes, report_processes

        results["processes"] = measure_processes(repeat=args.repeat, stop_time=args.stop_time)
        texts.append(report_processes(results["processes"]))
    if args.memory:
        from cosim.studies.bench import measure_memory, report_memory

        results["memory"] = measure_memory()
        texts.append(report_memory(results["memory"]))
    if args.sweeps:
        from cosim.studies.bench import measure_sweeps, report_sweeps

        results["sweeps"] = measure_sweeps(repeat=args.repeat)
        texts.append(report_sweeps(results["sweeps"]))
    print(json.dumps(results) if args.json else "\n\n".join(texts))
    return 0
