"""Build the FMUs (EpsPlant, EpsController, TireLoad, Driver, EpsSystem, Vehicle) and validate each with fmpy."""

HELP = "build and validate the six FMUs"


def add_arguments(parser):
    parser.add_argument("--out", default="dist", help="output folder (default: dist)")


def run(args):
    from ..build import BuildError, build_all

    try:
        built = build_all(args.out, check=True)
    except BuildError as error:
        raise RuntimeError(str(error)) from None
    for path in built.values():
        print(f"{path}: No problems found")
    return 0
