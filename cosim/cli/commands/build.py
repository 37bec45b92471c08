"""Build the FMUs (EpsPlant, EpsController, TireLoad, Driver, EpsSystem, Vehicle) and validate each with fmpy.

``--native`` builds them as FMI 2.0 source-code FMUs in C instead: their C
sources under ``sources/`` and a binary for this machine compiled from
them, no Python needed where they run.
"""

HELP = "build and validate the six FMUs (--native: as C source-code FMUs that need no Python)"


def add_arguments(parser):
    parser.add_argument("--out", metavar="DIR", help="output folder (default: dist, with --native dist/native)")
    parser.add_argument("--native", action="store_true",
                        help="build the native FMUs: C99 sources and a compiled binary, no Python inside")


def run(args):
    import sys
    import warnings
    from pathlib import Path

    from cosim.building.native import NativeBuildError
    from cosim.building.native import build_all as build_native
    from cosim.building.pythonfmu import BuildError, NoCompilerWarning, build_all
    from cosim.cli.args import output_folder

    out = Path(args.out or ("dist/native" if args.native else "dist"))
    output_folder(out, "--out")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", NoCompilerWarning)
            if args.native:
                built = build_native(args.out or "dist/native", check=True)
            else:
                built = build_all(args.out or "dist", check=True)
    except (BuildError, NativeBuildError) as error:
        raise RuntimeError(str(error)) from None
    for warning in caught:
        if issubclass(warning.category, NoCompilerWarning):
            print(f"eps-cosim: warning: {warning.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(warning.message, warning.category, warning.filename, warning.lineno)
    for path in built.values():
        print(f"{path}: No problems found")
    return 0
