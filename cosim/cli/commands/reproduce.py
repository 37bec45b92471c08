"""Reproduce the paper in one run and write a report an engineer can read.

System identification (Figs. 3-4), Table IV computed beside the paper's
values, the parking co-simulations of controllers 1-4 (Figs. 11-14), the
Bode plots of controller 4 (Figs. 15-16) and the optimised compensator with
its co-simulation.  Writes DIR/report.md, DIR/report.html, DIR/results.json
and the figures.  One to two minutes on a 2-core machine (--quick: 20-50 s),
with progress on stderr (--quiet: none).
"""

HELP = "reproduce the paper: identification, Table IV, Figs. 11-16, design; writes a report"


def add_arguments(parser):
    parser.add_argument("--out", default="report", metavar="DIR", help="output folder (default: report)")
    parser.add_argument("--quick", action="store_true",
                        help="reduced settings (8 frequencies, one amplitude, 0.9 s co-simulations)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise and of the design (default 0)")
    parser.add_argument("--quiet", action="store_true", help="no progress messages")


def run(args):
    import dataclasses

    from cosim.base.errors import UsageError
    from cosim.base.extras import require
    from cosim.cli.args import output_folder
    from cosim.studies.reproduce import QUICK, ReproductionSettings, print_progress, reproduce

    if not 0 <= args.seed < 2**32:  # numpy's seeds
        raise UsageError(f"--seed {args.seed} must be >= 0 and < 2**32")
    output_folder(args.out, "--out")
    require("matplotlib", "the report's figures")  # before minutes of work, not after
    settings = dataclasses.replace(QUICK if args.quick else ReproductionSettings(), seed=args.seed)
    result = reproduce(args.out, settings, progress=None if args.quiet else print_progress)
    print(f"report: {result.files['markdown']} ({result.files['html'].name}, {result.files['json'].name}); "
          f"{result.wall_time_s:.0f} s")
    return 0
