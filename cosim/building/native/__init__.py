"""Native FMUs: FMI 2.0 co-simulation source-code FMUs that need no Python.

Each FMU carries its C99 sources under ``sources/`` (listed in
``<SourceFiles>``) and a binary for the build machine compiled from them at
build time.  The physics is C translated at build time from the Python cores
in ``cosim/models`` (:mod:`.translate`), the same floating-point operations in
the same order, so both give equal results bit for bit (the tests compare
them with ``==``); the modelDescription, the C variable table and the core
structs are generated from the cores' declarations (:mod:`.generate`).

    from cosim.building.native import build_all
    build_all("dist/native")          # EpsPlant.fmu, EpsController.fmu, ...
"""

import hashlib
import os
import sys
import tempfile
import zipfile
from pathlib import Path

from cosim.building.native.generate import (
    C_FLAGS,
    MODELS,
    SHARED_SOURCES,
    core_sources,
    model_description,
    model_header,
)

__all__ = [
    "NATIVE_MODELS",
    "C_FLAGS",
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
    """The official FMI 2.0 headers, as fmpy ships them (``fmpy/c-code``)."""
    from cosim.building.compile import fmi_headers

    return fmi_headers()


def platform_folder():
    """``(folder, suffix)`` of this machine's binaries in an FMU, e.g. ``("linux64", ".so")``."""
    import fmpy

    return fmpy.platform, fmpy.sharedLibraryExtension


def _source_names(model):
    return tuple(dict.fromkeys((*MODELS[model].sources, *SHARED_SOURCES)))


def source_files(model):
    """``{name: text}`` of every C source of ``model``'s FMU but ``eps_model.h``: its core and the
    inner cores generated from the Python cores (:func:`.generate.core_sources`), the rest from
    ``c/``."""
    generated = {}
    for name in (model, *MODELS[model].inner):
        generated.update(core_sources(name))
    return {name: generated[name] if name in generated else (_C_DIR / name).read_text()
            for name in _source_names(model)}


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


def build_fmu(model, out_dir):
    """Build the native FMU of ``model`` (e.g. ``"EpsPlant"``) into ``out_dir``; return its path."""
    if model not in MODELS:
        raise NativeBuildError(f"no native FMU {model!r}; they are: {', '.join(MODELS)}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = source_files(model)
    names = tuple(files)
    xml, guid = model_description(model, names, _c_digest(files))
    header = model_header(model, guid)
    folder, suffix = platform_folder()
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


def build_all(out_dir="dist/native", check=True, models=None):
    """Build the native FMUs into ``out_dir``; with ``check``, validate each with fmpy.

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
        path = build_fmu(model, out_dir)
        if check:
            problems = validate(path)
            if problems:
                raise NativeBuildError(f"{path} failed validation:\n  " + "\n  ".join(problems))
        built[instance] = path
    return built


def ensure_native_fmus():
    """Native FMUs built from the current sources, from the cache or built now.

    Returns
    -------
    dict
        Path of each FMU by instance name.
    """
    from cosim.building.pythonfmu import cache_dir, cached_build

    return cached_build(cache_dir() / f"native-{sources_hash()}", NATIVE_MODELS,
                        lambda folder: build_all(folder, check=True))
