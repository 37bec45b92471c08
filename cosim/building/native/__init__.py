"""Native FMUs: FMI 2.0 or FMI 3.0 co-simulation source-code FMUs that need no Python.

Each FMU carries its C99 sources under ``sources/`` (listed in
``<SourceFiles>``) and binaries compiled from them at build time: for this
machine, and for the other platforms of :data:`PLATFORMS` whose cross
compiler is installed (:func:`choose_platforms`; ``binaries/linux64`` and
``binaries/win64`` in an FMI 2.0 FMU, ``binaries/x86_64-linux``, ``x86_64-windows`` and
``aarch64-linux`` in an FMI 3.0 one).  The physics is C translated at build time from the Python cores
in ``cosim/models`` (:mod:`.translate`), the same floating-point operations in
the same order, so both give equal results bit for bit (the tests compare
them with ``==``); the modelDescription, the C variable table and the core
structs are generated from the cores' declarations (:mod:`.generate`).

    from cosim.building.native import build_all
    build_all("dist/native")          # EpsPlant.fmu, EpsController.fmu, ...
    build_all("dist/native3", fmi_version=3)   # the same as FMI 3.0 FMUs
    build_all("dist/native", platforms=["x86_64-linux"])   # the Linux binaries only

Both versions are built from the same sources: the FMI-independent ``c/eps_instance.c`` under a
thin entry file per version (``c/eps_fmi2.c``, ``c/eps_fmi3.c``), and the FMI 3.0
modelDescription is the FMI 2.0 one in FMI 3.0's terms.
"""

import hashlib
import os
import sys
import tempfile
import zipfile
from pathlib import Path

from cosim.building.compile import target as _target
from cosim.building.native.generate import (
    C_FLAGS,
    ENTRY_SOURCES,
    FMI_VERSIONS,
    MODELS,
    SHARED_SOURCES,
    build_description,
    core_sources,
    model_description,
    model_header,
    prefix_header,
)

__all__ = [
    "NATIVE_MODELS",
    "C_FLAGS",
    "FMI_VERSIONS",
    "PLATFORMS",
    "NativeBuildError",
    "c_source_dir",
    "fmi_include_dir",
    "sources_hash",
    "source_files",
    "build_fmu",
    "build_all",
    "ensure_native_fmus",
    "platform_folder",
    "binaries_folder",
    "choose_platforms",
    "compile_library",
]

#: Model name of the native FMU for each default instance name.
NATIVE_MODELS = {spec.spec.instance_name: model for model, spec in MODELS.items()}

#: The platforms (FMI 3.0 platform tuples, :data:`cosim.building.compile.TARGETS`) a native FMU
#: carries binaries for by default, by FMI version; this machine's own is always among them.
#: FMI 2.0 names a binaries folder for 64-bit Linux (``linux64``, x86_64 by convention: fmpy
#: looks there on aarch64 too) and Windows (``win64``), none for aarch64 Linux: an FMI 2.0 host
#: there compiles the FMU's sources (docs/native-fmus.md).
PLATFORMS = {2: ("x86_64-linux", "x86_64-windows"), 3: ("x86_64-linux", "x86_64-windows", "aarch64-linux")}

_C_DIR = Path(__file__).resolve().parent / "c"


class NativeBuildError(RuntimeError):
    """A native FMU could not be built, or it failed validation."""


def c_source_dir():
    """The folder of the hand-written C sources (the FMI layer, what is no equation)."""
    return _C_DIR


def fmi_include_dir():
    """The official FMI 2.0 and FMI 3.0 headers, as fmpy ships them (``fmpy/c-code``)."""
    from cosim.building.compile import fmi_headers

    return fmi_headers()


def platform_folder(fmi_version=2):
    """``(folder, suffix)`` of this machine's binaries in an FMU, e.g. ``("linux64", ".so")``
    (FMI 3.0: ``("x86_64-linux", ".so")``)."""
    import fmpy

    return fmpy.platform if fmi_version == 2 else fmpy.platform_tuple, fmpy.sharedLibraryExtension


def _check_version(fmi_version):
    if fmi_version not in FMI_VERSIONS:
        raise NativeBuildError(f"FMI version {fmi_version!r}: the native FMUs are built for FMI 2 or 3")


def binaries_folder(name, fmi_version=2):
    """The folder under ``binaries/`` of the platform ``name``'s library in an FMI ``fmi_version``
    FMU (``"win64"``; FMI 3.0: the platform tuple), or None where that FMI version names none.
    This machine's own goes where fmpy here looks (:func:`platform_folder`)."""
    from cosim.building.compile import host_target, target

    wanted = target(name)
    if fmi_version == 3:
        return wanted.name
    if fmi_version != 2:
        raise NativeBuildError(f"no FMI version {fmi_version!r}; eps-cosim builds FMI 2.0 and 3.0")
    return platform_folder()[0] if wanted.name == host_target() else wanted.fmi2_folder


def choose_platforms(platforms=None, fmi_version=2):
    """The platforms to compile for, and why the others are left out.

    Parameters
    ----------
    platforms : sequence of str, optional
        Platform names (``"x86_64-windows"``, or the FMI 2.0 folders ``"win64"``,
        ``"linux64"``).  Default: this machine's and those of
        :data:`PLATFORMS` for ``fmi_version``, each that can be compiled here.
    fmi_version : int

    Returns
    -------
    (tuple of str, dict)
        The platform tuples to build, in order, and ``{name: why it is not
        built}`` for the default ones left out (a missing cross compiler).

    Raises
    ------
    NativeBuildError
        One line naming a requested platform that is unknown, has no folder in
        that FMI version or cannot be compiled here, and why; or, by default,
        when none can be.
    """
    from cosim.building.compile import host_target, target, target_problem

    explicit = platforms is not None
    if explicit:
        if isinstance(platforms, str):
            platforms = [platforms]
        try:
            names = list(dict.fromkeys(target(name).name for name in platforms))
        except ValueError as error:
            raise NativeBuildError(str(error)) from None
        if not names:
            raise NativeBuildError("no platform given")
    else:
        host = host_target()
        names = list(dict.fromkeys([*([host] if host else []), *PLATFORMS.get(fmi_version, ())]))
    chosen, missing, folders = [], {}, {}
    for name in names:
        folder = binaries_folder(name, fmi_version)
        if folder is None:
            problem = f"FMI {fmi_version}.0 names no binaries folder for it; an FMI {fmi_version}.0 host there " \
                      "compiles the FMU's sources"
        elif folder in folders:
            problem = f"its FMI {fmi_version}.0 folder {folder} holds the {folders[folder]} binaries"
        else:
            problem = target_problem(name)
        if problem is None:
            chosen.append(name)
            folders[folder] = name
        elif explicit:
            raise NativeBuildError(f"cannot build for platform {name}: {problem}")
        else:
            missing[name] = problem
    if not chosen:
        raise NativeBuildError("no platform to build the native FMUs for: "
                               + "; ".join(f"{name}: {why}" for name, why in missing.items()))
    return tuple(chosen), missing


def _source_names(model, fmi_version):
    return tuple(dict.fromkeys(("eps_prefix.h", *MODELS[model].sources, *SHARED_SOURCES,
                                ENTRY_SOURCES[fmi_version])))


def source_files(model, fmi_version=2):
    """``{name: text}`` of every C source of ``model``'s FMU but ``eps_model.h``: its core and the
    inner cores generated from the Python cores (:func:`.generate.core_sources`), ``eps_prefix.h``
    (the model's name as the prefix of every C name but the FMI functions), the rest from ``c/``:
    the FMI-independent layer and the entry file of ``fmi_version``."""
    _check_version(fmi_version)
    generated = {"eps_prefix.h": prefix_header(f"{model}_")}
    for name in (model, *MODELS[model].inner):
        generated.update(core_sources(name))
    return {name: generated[name] if name in generated else (_C_DIR / name).read_text()
            for name in _source_names(model, fmi_version)}


def sources_hash():
    """A short hash of everything that goes into the native FMUs."""
    from cosim.building.pythonfmu import _FMU_SRC

    digest = hashlib.sha256()
    package = Path(__file__).resolve().parent
    core = package.parent.parent / "models"
    for path in [*sorted(_C_DIR.glob("*.[ch]")), *sorted(package.glob("*.py")), *sorted(core.glob("*.py")),
                 *sorted(_FMU_SRC.glob("*.py")), package.parent.parent / "control" / "sampled.py"]:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    digest.update(" ".join(_compiler_command()).encode())
    return digest.hexdigest()[:12]


def _c_digest(files):
    digest = hashlib.sha256()
    for name, text in files.items():
        digest.update(name.encode())
        digest.update(text.encode())
    return digest.hexdigest()


def _compiler_command():
    from cosim.building.compile import compiler

    return compiler()


def compile_library(sources, output, include_dirs=(), target=None):
    """Compile C ``sources`` into the shared library ``output`` with the required flags, for this
    machine or the platform ``target`` (a name of :data:`cosim.building.compile.TARGETS`).

    Raises
    ------
    NativeBuildError
        When there is no C compiler (for ``target``), or it fails (with its messages).
    """
    from cosim.building.compile import CompileError, compile_c

    # ELF: only the FMI functions are exported (fmi2Functions.h marks them visible); a DLL exports
    # what the header marks dllexport, the same functions (mingw ignores -fvisibility).
    flags = [*C_FLAGS, "-Wall", "-fvisibility=hidden"]
    if target is None and sys.platform == "darwin":  # pragma: no cover - built and run on Linux here
        flags.append("-dynamiclib")
    try:
        compile_c(sources, output, flags=flags, include_dirs=include_dirs, libraries=("-lm",), timeout=300,
                  target=target)
    except CompileError as error:
        where = "" if target is None else f" for {target}"
        raise NativeBuildError(f"building the native FMUs{where}: {error}") from None


def build_fmu(model, out_dir, fmi_version=2, platforms=None):
    """Build the native FMU of ``model`` (e.g. ``"EpsPlant"``) for FMI ``fmi_version`` (2 or 3)
    into ``out_dir``; return its path.

    ``platforms``: the platforms to compile its binaries for, as :func:`choose_platforms` takes
    them (default: this machine's and every other of :data:`PLATFORMS` that can be compiled here).
    """
    if model not in MODELS:
        raise NativeBuildError(f"no native FMU {model!r}; they are: {', '.join(MODELS)}")
    _check_version(fmi_version)
    chosen, _ = choose_platforms(platforms, fmi_version)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = source_files(model, fmi_version)
    names = tuple(files)
    xml, guid = model_description(model, names, _c_digest(files), fmi_version)
    header = model_header(model, guid)
    if fmi_version == 3:
        files["buildDescription.xml"] = build_description(model, names)
    with tempfile.TemporaryDirectory(prefix="eps_native_") as tmp:
        tmp = Path(tmp)
        (tmp / "eps_model.h").write_text(header)
        for name, text in files.items():
            (tmp / name).write_text(text)
        libraries = {}
        for platform in chosen:
            library = tmp / platform / f"{model}{_target(platform).suffix}"
            library.parent.mkdir()
            compile_library([tmp / name for name in names if name.endswith(".c")], library,
                            include_dirs=(tmp, fmi_include_dir()), target=platform)
            libraries[f"binaries/{binaries_folder(platform, fmi_version)}/{library.name}"] = library
        target = out_dir / f"{model}.fmu"
        staged = out_dir / f".{model}.fmu.part"
        try:
            with zipfile.ZipFile(staged, "w", zipfile.ZIP_DEFLATED) as archive:
                archive.writestr("modelDescription.xml", xml)
                archive.writestr("sources/eps_model.h", header)
                for name, text in files.items():
                    archive.writestr(f"sources/{name}", text)
                for name, library in libraries.items():
                    archive.write(library, name)
            os.replace(staged, target)
        finally:
            if staged.exists():
                staged.unlink()
    return target


def build_all(out_dir="dist/native", check=True, models=None, platforms=None, fmi_version=2):
    """Build the native FMUs for FMI ``fmi_version`` into ``out_dir``; with ``check``, validate each
    with fmpy.

    ``platforms``: those to compile the binaries for (:func:`choose_platforms`; default: this
    machine's and every other of :data:`PLATFORMS` that can be compiled here).

    Returns
    -------
    dict
        Path of each FMU by instance name (``"plant"``, ...).
    """
    from cosim.building.pythonfmu import build_each

    platforms, _ = choose_platforms(platforms, fmi_version)
    chosen = {instance: model for instance, model in NATIVE_MODELS.items() if models is None or model in models}
    return build_each(chosen, lambda model: build_fmu(model, out_dir, fmi_version=fmi_version, platforms=platforms),
                      check, NativeBuildError)


def ensure_native_fmus(fmi_version=2):
    """Native FMUs for FMI ``fmi_version`` built from the current sources, from the cache or built
    now: with this machine's binaries only (what the master and the tests load; cross-compiling the
    six FMUs for Windows would add a few seconds to every change of the sources).

    Returns
    -------
    dict
        Path of each FMU by instance name.
    """
    from cosim.building.pythonfmu import cache_dir, cached_build

    _check_version(fmi_version)
    folder = f"native-{sources_hash()}" if fmi_version == 2 else f"native{fmi_version}-{sources_hash()}"
    return cached_build(cache_dir() / folder, NATIVE_MODELS,
                        lambda folder: build_all(folder, check=True, platforms=_host_only(), fmi_version=fmi_version))


def _host_only():
    """This machine's platform, as :func:`build_all` takes it; None (the default platforms) on a
    machine outside :data:`cosim.building.compile.TARGETS`, where building fails naming why."""
    from cosim.building.compile import host_target

    host = host_target()
    return None if host is None else (host,)
