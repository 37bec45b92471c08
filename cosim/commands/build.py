"""Build the FMUs (EpsPlant, EpsController, TireLoad, Driver, EpsSystem, Vehicle) and validate each with fmpy."""

HELP = "build and validate the six FMUs"


def add_arguments(parser):
    parser.add_argument("--out", default="dist", help="output folder (default: dist)")


def run(args):
    import sys
    import warnings

    from ..build import BuildError, NoCompilerWarning, build_all

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", NoCompilerWarning)
            built = build_all(args.out, check=True)
    except BuildError as error:
        raise RuntimeError(str(error)) from None
    for warning in caught:
        if issubclass(warning.category, NoCompilerWarning):
            print(f"eps-cosim: warning: {warning.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(warning.message, warning.category, warning.filename, warning.lineno)
    for path in built.values():
        print(f"{path}: No problems found")
    return 0
