"""Build the FMUs from ``fmu_src/`` and the cores, and validate them.

Each FMU ships its adapter and the cores under module names that carry a
hash of their sources (see ``fmu_src/eps_fmu.py``).  :func:`ensure_fmus`
keeps built FMUs in a cache keyed by that hash, so a master gets FMUs that
match the checkout without rebuilding them on every run.
"""

import hashlib
import os
import re
import shutil
import sys
import tempfile
import warnings
import zipfile
from pathlib import Path

from cosim.building.binary_patch import BinaryPatchError, mend_exit_double_release
from cosim.building.compile import CompileError, compile_c, compiler, fmi_headers

__all__ = [
    "FMU_MODELS",
    "ALL_FMU_MODELS",
    "BuildError",
    "sources_hash",
    "build_fmu",
    "build_all",
    "build_each",
    "validate",
    "ensure_fmus",
    "cache_dir",
]

#: Model name of the FMU for each default instance name.
FMU_MODELS = {
    "plant": "EpsPlant",
    "controller": "EpsController",
    "tire": "TireLoad",
    "driver": "Driver",
}

#: Every FMU built: the four of the EPS loop, and for vehicle masters the controller and
#: plant in one (EpsSystem, for coarse communication steps) and a single-track Vehicle.
ALL_FMU_MODELS = {**FMU_MODELS, "system": "EpsSystem", "vehicle": "Vehicle"}

_PACKAGE = Path(__file__).resolve().parents[1]
_CORE_DIR = _PACKAGE / "models"
# A checkout has the adapters at its top; an installed wheel carries them as cosim/_fmu_src.
_FMU_SRC = _PACKAGE.parent / "fmu_src"
if not _FMU_SRC.is_dir():
    _FMU_SRC = _PACKAGE / "_fmu_src"
_ADAPTER = "eps_fmu"
_GUARD_SOURCE = "status_guard.c"

# pythonfmu FMUs report their state as JSON-compatible dicts, which CoreSlave
# fills with the complete core state, so both capabilities hold.
_CAPABILITIES = {"canGetAndSetFMUstate": True, "canSerializeFMUstate": True}


class BuildError(RuntimeError):
    """An FMU could not be built, or it failed validation."""


class NoCompilerWarning(UserWarning):
    """The FMUs were built without their entry library: no C compiler was found."""


#: What an FMU loses without its entry library (``fmu_src/status_guard.c``), in one line.
NO_COMPILER_LOSS = (
    "the FMUs are built with pythonfmu's own library as their entry point: a refused step is "
    "fmi2Discard, a refused call and a Python failure fmi2Fatal (not fmi2Error, with the instance kept), "
    "errors reach the logger only with loggingOn, and resource URIs and call arguments are not checked "
    "before pythonfmu")


def _source_files():
    if not _FMU_SRC.is_dir():
        raise BuildError(f"the FMU adapters are not at {_FMU_SRC}: reinstall eps-cosim or build from a checkout")
    files = sorted(_CORE_DIR.glob("*.py")) + sorted(_FMU_SRC.glob("*.py")) + [_FMU_SRC / _GUARD_SOURCE]
    # The mend changes the shipped binary, and this module puts the archive together (the
    # guard, the bytecode), so FMUs built before a change to either are stale.
    return files + [_PACKAGE / "building" / "binary_patch.py", _PACKAGE / "control" / "sampled.py", _PACKAGE / "building" / "pythonfmu.py"]


#: The oldest CPython the FMUs run in (docs/pythonfmu-fmus.md: tested 3.10 to 3.13 with one FMU);
#: pythonfmu's library uses the stable ABI, so any later 3.x will do.
PYTHON_MINIMUM = (3, 10)


def _python_facts():
    """What the entry library says of the Python the FMUs need, as C macro definitions.

    The minimum is :data:`PYTHON_MINIMUM`; the version built with, its shared library's name
    and, when it is installed, its path come from the interpreter building.
    """
    import sysconfig

    built = f"{sys.version_info.major}.{sys.version_info.minor}"
    minimum = ".".join(map(str, PYTHON_MINIMUM))
    name = sysconfig.get_config_var("INSTSONAME") or ""
    if ".so" not in name:  # a static build names its archive: the usual shared name instead
        name = f"libpython{built}.so.1.0"
    folder = sysconfig.get_config_var("LIBDIR") or ""
    path = str(Path(folder) / name) if folder and (Path(folder) / name).is_file() else ""
    return {"EPS_PYTHON_MINIMUM": minimum, "EPS_PYTHON_BUILT": built, "EPS_PYTHON_LIBRARY": name,
            "EPS_PYTHON_PATH": path}


def sources_hash():
    """A short hash of every source that goes into the FMUs, of pythonfmu's version and of the Python building."""
    import pythonfmu

    digest = hashlib.sha256(pythonfmu.__version__.encode())
    # The entry library names the building Python (_python_facts) and the bytecode is its own.
    digest.update(repr(sorted(_python_facts().items())).encode())
    digest.update(str(sys.implementation.cache_tag).encode())
    for path in _source_files():
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def _rewrite_imports(text, core_module, adapter_module, origin):
    """Point the imports of ``cosim.models`` and ``eps_fmu`` at the shipped names."""
    text, n_core = re.subn(r"^(\s*from\s+)cosim\.models\b", rf"\g<1>{core_module}", text, flags=re.M)
    text, n_adapter = re.subn(rf"^(\s*from\s+){_ADAPTER}(\s+import)", rf"\g<1>{adapter_module}\g<2>",
                              text, flags=re.M)
    if n_core == 0:
        raise BuildError(f"{origin} does not import from cosim.models")
    return text, n_adapter


def _stage(model, stage_dir, digest):
    core_module = f"eps_core_{digest}"
    adapter_module = f"{_ADAPTER}_{digest}"
    script = _FMU_SRC / f"{model}.py"
    if not script.is_file():
        raise BuildError(f"no adapter {script}")
    text, n_adapter = _rewrite_imports(script.read_text(), core_module, adapter_module, script)
    if n_adapter == 0:
        raise BuildError(f"{script} does not import CoreSlave from {_ADAPTER}")
    staged_script = stage_dir / f"{model}_{digest}.py"
    staged_script.write_text(text)

    adapter_text, _ = _rewrite_imports((_FMU_SRC / f"{_ADAPTER}.py").read_text(), core_module,
                                       adapter_module, _FMU_SRC / f"{_ADAPTER}.py")
    staged_adapter = stage_dir / f"{adapter_module}.py"
    staged_adapter.write_text(adapter_text)

    staged_core = stage_dir / core_module
    staged_core.mkdir()
    for path in sorted(_CORE_DIR.glob("*.py")):
        shutil.copy2(path, staged_core / path.name)
    from cosim.control.sampled import default_step_limit_statement  # the description states the default step limit

    with open(staged_core / "controller.py", "a") as handle:
        note = " " + default_step_limit_statement("its default compensator")
        handle.write(f"\nobject.__setattr__(CONTROLLER, 'description', CONTROLLER.description + {note!r})\n")
    return staged_script, [staged_adapter, staged_core], [staged_script.stem, adapter_module, core_module]


def build_fmu(model, out_dir):
    """Build one FMU into ``out_dir`` and return its path.

    Parameters
    ----------
    model : str
        One of the values of :data:`ALL_FMU_MODELS`, e.g. ``"EpsPlant"``.
    out_dir : path-like
    """
    from pythonfmu.builder import FmuBuilder

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    digest = sources_hash()
    with tempfile.TemporaryDirectory(prefix="eps_fmu_stage_") as tmp:
        stage_dir = Path(tmp)
        script, project_files, modules = _stage(model, stage_dir, digest)
        saved_path = list(sys.path)
        # Modules of these names loaded before (by FMUs of the same sources running in this
        # process) stay: their instances, and the freed ones the entry library keeps for reuse,
        # run them, and a fresh instance must run the same module objects.
        loaded = {name for name in sys.modules if name.split(".")[0] in modules}
        try:
            path = FmuBuilder.build_FMU(script, dest=out_dir / f"{model}.fmu",
                                        project_files=project_files, **_CAPABILITIES)
        except BuildError:
            raise
        except Exception as error:
            raise BuildError(f"building {model} failed: {error}") from error
        finally:
            # pythonfmu imports the staged modules into this process; forget them.
            sys.path[:] = saved_path
            for name in list(sys.modules):
                if name.split(".")[0] in modules and name not in loaded:
                    del sys.modules[name]
    path = Path(path)
    _finish_archive(path, digest)
    return path


_guard_libraries = {}  # sources hash -> compiled library, once per process


def _compiler():
    """The C compiler's command (``$CC``, else ``cc``) as a list, or None when it is not installed."""
    command = compiler()
    return command if shutil.which(command[0]) is not None else None


_warned_no_compiler = []


def _warn_no_compiler():
    if not _warned_no_compiler:
        _warned_no_compiler.append(True)
        compiler = os.environ.get("CC") or "cc"
        warnings.warn(f"no C compiler ({compiler!r} was not found; install gcc or set CC): {NO_COMPILER_LOSS}",
                      NoCompilerWarning, stacklevel=3)


def _guard_library(digest):
    """The compiled status guard (``fmu_src/status_guard.c``) as bytes, or None without a C compiler."""
    if digest in _guard_libraries:
        return _guard_libraries[digest]
    if _compiler() is None:
        _warn_no_compiler()
        return None
    source = _FMU_SRC / _GUARD_SOURCE
    with tempfile.TemporaryDirectory(prefix="eps_guard_") as tmp:
        output = Path(tmp) / "guard.so"
        try:
            defines = [f"-D{name}={_c_string(value)}" for name, value in _python_facts().items()]
            # -z nodelete: the library stays loaded after a host's dlclose, as pythonfmu's (which it
            # loads) does, so that the freed instances it keeps for reuse stay reachable.
            compile_c([source], output, flags=["-std=c99", "-O2", "-Wall", "-fvisibility=hidden", *defines],
                      include_dirs=[fmi_headers()], libraries=["-ldl", "-pthread", "-Wl,-z,nodelete"])
        except CompileError as error:
            raise BuildError(f"building the FMUs' Linux library: {error}") from None
        data = output.read_bytes()
    _guard_libraries[digest] = data
    return data


def _c_string(text):
    """``text`` as a C string literal (for a ``-D`` definition: no shell is involved)."""
    return '"' + "".join(c if c.isprintable() and c not in '"\\' else f"\\{ord(c):03o}"
                         for c in text) + '"'


def _finish_archive(fmu_path, digest):
    """Rewrite the FMU pythonfmu built: the status guard in front of its Linux library, and bytecode.

    * ``binaries/linux64/``: see below.
    * ``resources/``: beside each Python module, its bytecode for this
      interpreter (``__pycache__/NAME.cpython-3XX.pyc``, checked against the
      source's hash when imported, as PEP 552 defines), so that a host running
      the same Python version does not compile the FMU's modules every time it
      loads the FMU (a host unpacks it afresh each time); another version
      ignores them and compiles the sources as before.

    Put the status guard in front of pythonfmu's (mended) Linux library.

    ``binaries/linux64/<model>.so`` becomes the guard; pythonfmu's library
    moves beside it as ``<model>.pythonfmu.so``, where the guard loads it.
    The guard is compiled with the build machine's C compiler, so only a
    Linux build with a C compiler gets it; elsewhere pythonfmu's mended
    library stays the entry point (its statuses are then pythonfmu's, see
    :data:`NO_COMPILER_LOSS`; without a compiler a warning says so).
    """
    guard = _guard_library(digest) if sys.platform.startswith("linux") else None
    guarded = guard is not None
    with zipfile.ZipFile(fmu_path) as archive:
        entries = [(info, archive.read(info)) for info in archive.infolist()]
    rewritten = []
    for info, data in entries:
        name = info.filename
        if name.startswith("binaries/linux64/") and name.endswith(".so") and not name.endswith(".pythonfmu.so"):
            try:
                model_library = mend_exit_double_release(data)
            except BinaryPatchError as error:
                raise BuildError(f"{fmu_path.name}: cannot mend {name}: {error}") from error
            if not guarded:
                rewritten.append((info, model_library))
                continue
            moved = zipfile.ZipInfo(name[:-len(".so")] + ".pythonfmu.so", info.date_time)
            moved.external_attr = info.external_attr
            rewritten.append((moved, model_library))
            data = guard
        rewritten.append((info, data))
    rewritten += _bytecode(entries)
    staged = fmu_path.with_suffix(".staged")
    with zipfile.ZipFile(staged, "w", zipfile.ZIP_DEFLATED) as archive:
        for info, data in rewritten:
            archive.writestr(info, data)
    os.replace(staged, fmu_path)


def _bytecode(entries):
    """``[(ZipInfo, pyc bytes)]`` for the Python modules among ``entries`` under ``resources/``."""
    import importlib.util
    import py_compile

    if sys.implementation.cache_tag is None:
        return []
    found = []
    with tempfile.TemporaryDirectory(prefix="eps_pyc_") as tmp:
        for k, (info, data) in enumerate(entries):
            name = info.filename
            if not (name.startswith("resources/") and name.endswith(".py")):
                continue
            source, compiled = Path(tmp) / f"{k}.py", Path(tmp) / f"{k}.pyc"
            source.write_bytes(data)
            try:
                py_compile.compile(str(source), cfile=str(compiled), dfile=name, doraise=True,
                                   invalidation_mode=py_compile.PycInvalidationMode.CHECKED_HASH)
            except py_compile.PyCompileError as error:
                raise BuildError(f"{name} does not compile: {error.msg}") from None
            cached = zipfile.ZipInfo(importlib.util.cache_from_source(name), info.date_time)
            cached.external_attr = info.external_attr
            found.append((cached, compiled.read_bytes()))
    return found


def validate(path):
    """fmpy's validation problems of one FMU, as a list of strings (empty when valid)."""
    from fmpy.validation import validate_fmu

    return list(validate_fmu(str(path)))


def build_all(out_dir="dist", check=True):
    """Build every FMU (:data:`ALL_FMU_MODELS`) into ``out_dir``; with ``check``, validate each.

    Parameters
    ----------
    out_dir : path-like
        Created if missing.
    check : bool
        Validate each FMU with fmpy.

    Returns
    -------
    dict
        Path of each FMU by instance name (``"plant"``, ...).

    Raises
    ------
    BuildError
        Naming the FMU and every validation problem.
    """
    return build_each(ALL_FMU_MODELS, lambda model: build_fmu(model, out_dir), check, BuildError)


def build_each(models, build, check, error):
    """``build(model)`` for each of ``models`` (``{instance: model}``), each validated with fmpy when
    ``check`` (a problem raises ``error`` naming the FMU and every problem); the paths by instance."""
    built = {}
    for instance, model in models.items():
        path = build(model)
        if check:
            problems = validate(path)
            if problems:
                raise error(f"{path} failed validation:\n  " + "\n  ".join(problems))
        built[instance] = path
    return built


def cache_dir():
    """Where :func:`ensure_fmus` keeps built FMUs (``$EPS_COSIM_CACHE`` overrides)."""
    base = os.environ.get("EPS_COSIM_CACHE")
    if base:
        path = Path(base)
        if path.exists() and not path.is_dir():
            from cosim.base.errors import ConfigurationError

            raise ConfigurationError(f"EPS_COSIM_CACHE={base}: not a folder; name a folder for the built FMUs "
                                     "(or unset it for ~/.cache/eps-cosim)")
        return path
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "eps-cosim"


def ensure_fmus():
    """FMUs built from the current sources, from the cache or built now.

    A build goes to a temporary folder that is renamed into place, so that
    processes starting together never see a half-written FMU.

    Returns
    -------
    dict
        Path of each FMU by instance name.
    """
    # FMUs built without a C compiler lack the entry library: kept apart from the others.
    guarded = not sys.platform.startswith("linux") or _compiler() is not None
    target = cache_dir() / (sources_hash() + ("" if guarded else "-unguarded"))
    return cached_build(target, ALL_FMU_MODELS, lambda folder: build_all(folder, check=True))


def cached_build(target, models, build):
    """``{instance: path}`` of the FMUs ``models`` (instance -> model name) in the cache folder ``target``.

    When one is missing, ``build(folder)`` writes them all into a fresh folder
    beside ``target``, which then takes its place in one rename, so that
    processes building at the same time never see a half-written cache.
    """
    paths = {instance: target / f"{model}.fmu" for instance, model in models.items()}
    if all(path.is_file() for path in paths.values()):
        return paths
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="building_", dir=target.parent) as tmp:
        build(tmp)
        try:
            os.rename(tmp, target)
        except OSError:
            if not all(path.is_file() for path in paths.values()):
                raise
        else:
            os.mkdir(tmp)  # TemporaryDirectory wants something to remove
    return paths
