"""List the built-in scenarios, print one as a scenario file, or check a scenario file.

``eps-cosim scenarios`` lists the built-in scenarios; ``--show NAME`` prints
one as a TOML scenario file that ``eps-cosim run --scenario-file`` runs to
the same results (edit it to make your own: docs/scenarios.md describes the
keys); ``--check FILE`` reads a scenario file and says what is wrong with it
(exit status 2), or that it is fine, without running it.
"""

from cosim.base.errors import UsageError

HELP = "list the built-in scenarios, print one as a TOML scenario file (--show), or check a file (--check)"


def add_arguments(parser):
    from cosim.scenarios.runner import SCENARIOS

    group = parser.add_mutually_exclusive_group()
    group.add_argument("--show", metavar="NAME", choices=sorted(SCENARIOS),
                       help="print this built-in scenario as a scenario file (" + ", ".join(sorted(SCENARIOS)) + ")")
    group.add_argument("--check", metavar="FILE.toml", help="read and check this scenario file, without running it")


def run(args):
    from cosim.scenarios.runner import SCENARIOS
    from cosim.scenarios.scenario_file import ScenarioFileError, dumps, load

    if args.show is not None:
        print(dumps(SCENARIOS[args.show]), end="")
        return 0
    if args.check is not None:
        try:
            found = load(args.check)
        except ScenarioFileError as error:
            raise UsageError(str(error)) from None
        scenario = found.scenario
        kinds = ", ".join(f"{instance} {kind}" for instance, kind in found.kinds.items())
        print(f"{args.check}: ok: scenario {scenario.name}, {scenario.stop_time:g} s at {scenario.step:g} s "
              f"({found.algorithm}), speed {scenario.v_car:g} m/s; {kinds}")
        return 0
    width = max(len(name) for name in SCENARIOS)
    for name, scenario in SCENARIOS.items():
        print(f"{name:<{width}}  {scenario.description}")
    return 0
