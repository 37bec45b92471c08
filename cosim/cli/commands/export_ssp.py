"""Export a scenario of the EPS loop as an SSP 1.0 file, for other co-simulation tools.

The file (a zip archive) holds the run's FMUs under resources/ and
SystemStructure.ssd: the instances plant, controller, tire (or vehicle) and
driver, or with --system driver, tire (or vehicle) and EpsSystem as system,
with their inputs and outputs, the connections of the EPS loop, the run's
parameter values and the constant vehicle speed as parameter bindings, and
a DefaultExperiment with the stop time and, as the Open Simulation
Platform annotation libcosim reads and OMSimulator's own annotations, the
communication step.  Run it with 'eps-cosim run --ssp FILE', or with
libcosim, OMSimulator or fmpy (see docs/interop.md: OMSimulator's command
line takes the stop time from --stopTime, its Python API the step from
setFixedStepSize).
"""

from cosim.base.errors import UsageError
from cosim.base.paper import TABLE_IV
from cosim.cli.args import add_cascade_arguments, cascades_from_args, native_fmi_version, parse_params

HELP = "export a scenario as an SSP 1.0 file (FMUs, connections, parameters)"


def add_arguments(parser):
    from cosim.scenarios.runner import SCENARIOS

    parser.add_argument("scenario", nargs="?", metavar="SCENARIO",
                        help=f"the scenario, as for run: {', '.join(sorted(SCENARIOS))} (default: parking)")
    parser.add_argument("--out", metavar="FILE.ssp",
                        help="the SSP file to write, replaced if it exists (default: SCENARIO.ssp)")
    parser.add_argument("--scenario", choices=sorted(SCENARIOS), dest="old_scenario",
                        help="deprecated: give the scenario as the first argument, as for run")
    add_cascade_arguments(parser)
    parser.add_argument("--param", action="append", default=[], metavar="INSTANCE.NAME=VALUE",
                        help="override a parameter or input value, e.g. plant.J1=0.05 (repeatable)")
    parser.add_argument("--stop-time", type=float,
                        help="stop time of the DefaultExperiment, s (default: the scenario's)")
    parser.add_argument("--step", type=float,
                        help="communication step, s (default: the scenario's, 1e-4; with --system 1e-3)")
    parser.add_argument("--system", action="store_true",
                        help="EpsSystem (controller and plant in one FMU, stepped inside at Ts) in place of the "
                             "separate controller and plant, as run --system")
    parser.add_argument("--native", action="store_true",
                        help="put the native FMUs (C source-code FMUs, no Python inside) in the SSP instead of "
                             "the pythonfmu ones")
    from cosim.cli.args import add_fmi_argument

    add_fmi_argument(parser, "the native FMUs the SSP holds (--native)")


def _scenario_and_out(args):
    """The scenario and the file, from ``export-ssp [SCENARIO] [--out FILE.ssp]`` or the old
    ``export-ssp OUT.ssp [--scenario NAME]`` (which still works, with a note)."""
    from cosim.cli.args import deprecated
    from cosim.scenarios.runner import SCENARIOS

    scenario, out = args.scenario, args.out
    if scenario is not None and scenario not in SCENARIOS:
        if out is not None or not scenario.lower().endswith(".ssp"):
            raise UsageError(f"export-ssp {scenario}: not a scenario; choose from {', '.join(sorted(SCENARIOS))} "
                             "(the file goes in --out FILE.ssp)")
        deprecated(f"export-ssp {scenario}", f"export-ssp SCENARIO --out {scenario}")
        scenario, out = None, scenario
    if args.old_scenario is not None:
        if scenario is not None:
            raise UsageError(f"export-ssp: scenario given twice ({scenario} and --scenario {args.old_scenario})")
        deprecated("export-ssp --scenario NAME", "export-ssp NAME")
        scenario = args.old_scenario
    scenario = scenario or "parking"
    return scenario, out if out is not None else f"{scenario}.ssp"


def run(args):
    from cosim.base.errors import ConfigurationError
    from cosim.ssp import export_ssp

    args.scenario, args.out = _scenario_and_out(args)

    if args.controller is not None and args.section:
        raise UsageError("give --controller or --section, not both")
    for option in ("stop_time", "step"):
        value = getattr(args, option)
        if value is not None and not (value > 0 and value < float("inf")):
            raise UsageError(f"--{option.replace('_', '-')} {value!r} must be a finite number > 0")
    if not args.out.lower().endswith(".ssp"):
        raise UsageError(f"{args.out!r}: the output file must end in .ssp (libcosim tells archives by it)")
    sections = None
    if args.section:
        ((_, sections),) = cascades_from_args(args)
    params = parse_params(args.param)
    version = native_fmi_version(args)
    try:
        fmu_paths = None
        if args.native:
            from cosim.building.native import ensure_native_fmus

            fmu_paths = ensure_native_fmus(version)
        path = export_ssp(args.out, scenario=args.scenario, sections=sections, controller=args.controller,
                          params=params, stop_time=args.stop_time, step=args.step, system=args.system,
                          fmu_paths=fmu_paths)
    except ConfigurationError as error:
        raise UsageError(str(error)) from None
    except OSError as error:  # the SSP is written under a hidden name beside it: name the file asked for
        raise UsageError(f"cannot write {args.out}: {error.strerror or error}") from None
    from cosim.building.pythonfmu import ALL_FMU_MODELS
    from cosim.control.sampled import step_limit_statement
    from cosim.scenarios.runner import SCENARIOS, layout, resolve_parameters

    preset = SCENARIOS[args.scenario]
    wiring = layout(preset, args.system)
    instances = ", ".join(instance for instance in ALL_FMU_MODELS if instance in wiring.order)
    kind = (", native FMUs" + (" (FMI 3.0)" if version == 3 else "")) if args.native else ""
    print(f"{path}: SSP 1.0 of scenario {args.scenario} ({instances}){kind}")
    _note_string_bindings(params)
    if not args.system and wiring.load == "tire":
        cascade = sections or (TABLE_IV[args.controller] if args.controller else None)
        print(step_limit_statement(resolve_parameters(preset, cascade, params), preset.v_car))
    return 0


def _note_string_bindings(params):
    """Say on stderr which String values the file binds: OMSimulator 3.0 applies none (docs/interop.md)."""
    import sys

    from cosim.models import SPECS

    bound = [f"{instance}.{name}" for instance, values in params.items() for name, value in values.items()
             if SPECS[instance][name].type == "String" and value != (SPECS[instance][name].start or "")]
    if bound:
        print(f"eps-cosim: note: {', '.join(bound)} bound as String; OMSimulator 3.0 does not apply String "
              "bindings (its command line logs an error and runs with the FMU's own value; see docs/interop.md)",
              file=sys.stderr)
