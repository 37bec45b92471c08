"""Build the FMUs (EpsPlant, EpsController, TireLoad, Driver, EpsSystem, Vehicle) and validate each with fmpy.

``--native`` builds them as FMI 2.0 source-code FMUs in C instead: their C
sources under ``sources/`` and binaries compiled from them, no Python needed
where they run: for this machine (``binaries/linux64``) and, cross-compiled
with Debian's mingw-w64 when it is installed, for 64-bit Windows
(``binaries/win64``). ``--platforms`` chooses; the build says which
platforms it made and why one is missing.
``--native --fmi 3`` builds them as FMI 3.0 FMUs (default folder ``dist/native3``) from the
same sources, with binaries for x86_64-linux, x86_64-windows and aarch64-linux (each whose
compiler is installed).
"""

HELP = "build and validate the six FMUs (--native: as C source-code FMUs that need no Python)"


def add_arguments(parser):
    parser.add_argument("--out", metavar="DIR", help="output folder (default: dist, with --native dist/native)")
    parser.add_argument("--native", action="store_true",
                        help="build the native FMUs: C99 sources and compiled binaries, no Python inside")
    from cosim.cli.args import add_fmi_argument

    add_fmi_argument(parser, "the native FMUs built (default folder with 3: dist/native3)")
    parser.add_argument("--platforms", metavar="LIST",
                        help="with --native: the platforms to compile the binaries for, comma-separated: "
                             "x86_64-linux (linux64), x86_64-windows (win64, with mingw-w64), with --fmi 3 also "
                             "aarch64-linux (with gcc-aarch64-linux-gnu); default: each of them whose compiler is "
                             "installed")


def platforms_from_args(args):
    """``--platforms`` as a tuple of platform names, or None (the default platforms); a bad or
    unavailable one is a UsageError naming it and why."""
    from cosim.building.compile import target
    from cosim.cli.args import UsageError

    if args.platforms is None:
        return None
    if not args.native:
        raise UsageError("--platforms needs --native (the pythonfmu FMUs carry pythonfmu's binaries)")
    names = [name.strip() for name in args.platforms.split(",")]
    if not any(names):
        raise UsageError(f"--platforms {args.platforms!r}: give platforms such as x86_64-linux,x86_64-windows")
    for name in names:
        try:
            target(name)
        except ValueError as error:
            raise UsageError(f"--platforms {args.platforms!r}: {error}") from None
    return tuple(names)


def run(args):
    import sys
    import warnings
    from pathlib import Path

    from cosim.building.native import NativeBuildError, binaries_folder, choose_platforms
    from cosim.building.native import build_all as build_native
    from cosim.building.pythonfmu import BuildError, NoCompilerWarning, build_all
    from cosim.cli.args import UsageError, native_fmi_version, output_folder

    version = native_fmi_version(args)
    default = ("dist/native" if version == 2 else "dist/native3") if args.native else "dist"
    out = Path(args.out or default)
    output_folder(out, "--out")
    platforms = platforms_from_args(args)
    if args.native:
        try:
            platforms, missing = choose_platforms(platforms, version)
        except NativeBuildError as error:
            if args.platforms is None:
                raise RuntimeError(str(error)) from None
            raise UsageError(f"--platforms {args.platforms!r}: {error}") from None
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", NoCompilerWarning)
            if args.native:
                built = build_native(out, check=True, platforms=platforms, fmi_version=version)
            else:
                built = build_all(out, check=True)
    except (BuildError, NativeBuildError) as error:
        raise RuntimeError(str(error)) from None
    for warning in caught:
        if issubclass(warning.category, NoCompilerWarning):
            print(f"eps-cosim: warning: {warning.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(warning.message, warning.category, warning.filename, warning.lineno)
    if args.native:
        print("binaries for " + ", ".join(f"{name} (binaries/{binaries_folder(name, version)})" for name in platforms))
        for name, why in missing.items():
            print(f"eps-cosim: note: no {name} binaries: {why}", file=sys.stderr)
    for path in built.values():
        print(f"{path}: No problems found")
    return 0
