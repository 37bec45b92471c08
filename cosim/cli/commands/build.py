"""Build the FMUs (EpsPlant, EpsController, TireLoad, Driver, EpsSystem, Vehicle) and validate each with fmpy.

``--native`` builds them as FMI 2.0 source-code FMUs in C instead: their C
sources under ``sources/`` and a binary for this machine compiled from
them, no Python needed where they run; ``--native --fmi 3`` as FMI 3.0 FMUs
(default folder ``dist/native3``) from the same sources.
"""

HELP = "build and validate the six FMUs (--native: as C source-code FMUs that need no Python)"


def add_arguments(parser):
    parser.add_argument("--out", metavar="DIR", help="output folder (default: dist, with --native dist/native)")
    parser.add_argument("--native", action="store_true",
                        help="build the native FMUs: C99 sources and a compiled binary, no Python inside")
    from cosim.cli.args import add_fmi_argument

    add_fmi_argument(parser, "the native FMUs built (default folder with 3: dist/native3)")


def run(args):
    import sys
    import warnings
    from pathlib import Path

    from cosim.building.native import NativeBuildError
    from cosim.building.native import build_all as build_native
    from cosim.building.pythonfmu import BuildError, NoCompilerWarning, build_all
    from cosim.cli.args import native_fmi_version, output_folder

    version = native_fmi_version(args)
    default = ("dist/native" if version == 2 else "dist/native3") if args.native else "dist"
    out = Path(args.out or default)
    output_folder(out, "--out")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", NoCompilerWarning)
            if args.native:
                built = build_native(out, check=True, fmi_version=version)
            else:
                built = build_all(out, check=True)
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
