"""Native FMUs: FMI 2.0 or FMI 3.0 co-simulation source-code FMUs that need no Python.

Each FMU carries its C99 sources under ``sources/`` (listed in
``<SourceFiles>``) and a binary for the build machine compiled from them at
build time.  The physics is C translated at build time from the Python cores
in ``cosim/models`` (:mod:`.translate`), the same floating-point operations in
the same order, so both give equal results bit for bit (the tests compare
them with ``==``); the modelDescription, the C variable table and the core
structs are generated from the cores' declarations (:mod:`.generate`).

    from cosim.building.native import build_all
    build_all("dist/native")          # EpsPlant.fmu, EpsController.fmu, ...
    build_all("dist/native3", fmi_version=3)   # the same as FMI 3.0 FMUs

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
    "NativeBuildError",
    "c_source_dir",
    "fmi_include_dir",
    "sources_hash",
    "source_files",
    "build_fmu",
    "build_all",
    "ensure_native_fmus",
    "platform_folder",
]

#: Model name of the native FMU for each default instance name.
NATIVE_MODELS = {spec.spec.instance_name: model for model, spec in MODELS.items()}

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


def compile_library(sources, output, include_dirs=()):
    """Compile C ``sources`` into the shared library ``output`` with the required flags.

    Raises
    ------
    NativeBuildError
        When there is no C compiler, or it fails (with its messages).
    """
    from cosim.building.compile import CompileError, compile_c

    flags = [*C_FLAGS, "-Wall", "-fvisibility=hidden"]
    if sys.platform == "darwin":  # pragma: no cover - built and run on Linux here
        flags.append("-dynamiclib")
    try:
        compile_c(sources, output, flags=flags, include_dirs=include_dirs, libraries=("-lm",), timeout=300)
    except CompileError as error:
        raise NativeBuildError(f"building the native FMUs: {error}") from None


def build_fmu(model, out_dir, fmi_version=2):
    """Build the native FMU of ``model`` (e.g. ``"EpsPlant"``) for FMI ``fmi_version`` (2 or 3)
    into ``out_dir``; return its path."""
    if model not in MODELS:
        raise NativeBuildError(f"no native FMU {model!r}; they are: {', '.join(MODELS)}")
    _check_version(fmi_version)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = source_files(model, fmi_version)
    names = tuple(files)
    xml, guid = model_description(model, names, _c_digest(files), fmi_version)
    header = model_header(model, guid)
    if fmi_version == 3:
        files["buildDescription.xml"] = build_description(model, names)
    folder, suffix = platform_folder(fmi_version)
    with tempfile.TemporaryDirectory(prefix="eps_native_") as tmp:
        tmp = Path(tmp)
        (tmp / "eps_model.h").write_text(header)
        for name, text in files.items():
            (tmp / name).write_text(text)
        library = tmp / f"{model}{suffix}"
        compile_library([tmp / name for name in names if name.endswith(".c")], library,
                        include_dirs=(tmp, fmi_include_dir()))
        target = out_dir / f"{model}.fmu"
        staged = out_dir / f".{model}.fmu.part"
        try:
            with zipfile.ZipFile(staged, "w", zipfile.ZIP_DEFLATED) as archive:
                archive.writestr("modelDescription.xml", xml)
                archive.writestr("sources/eps_model.h", header)
                for name, text in files.items():
                    archive.writestr(f"sources/{name}", text)
                archive.write(library, f"binaries/{folder}/{model}{suffix}")
            os.replace(staged, target)
        finally:
            if staged.exists():
                staged.unlink()
    return target


def build_all(out_dir="dist/native", check=True, models=None, fmi_version=2):
    """Build the native FMUs for FMI ``fmi_version`` into ``out_dir``; with ``check``, validate each
    with fmpy.

    Returns
    -------
    dict
        Path of each FMU by instance name (``"plant"``, ...).
    """
    from cosim.building.pythonfmu import validate

    built = {}
    for instance, model in NATIVE_MODELS.items():
        if models is not None and model not in models:
            continue
        path = build_fmu(model, out_dir, fmi_version=fmi_version)
        if check:
            problems = validate(path)
            if problems:
                raise NativeBuildError(f"{path} failed validation:\n  " + "\n  ".join(problems))
        built[instance] = path
    return built


def ensure_native_fmus(fmi_version=2):
    """Native FMUs for FMI ``fmi_version`` built from the current sources, from the cache or built now.

    Returns
    -------
    dict
        Path of each FMU by instance name.
    """
    from cosim.building.pythonfmu import cache_dir, cached_build

    _check_version(fmi_version)
    folder = f"native-{sources_hash()}" if fmi_version == 2 else f"native{fmi_version}-{sources_hash()}"
    return cached_build(cache_dir() / folder, NATIVE_MODELS,
                        lambda folder: build_all(folder, check=True, fmi_version=fmi_version))
