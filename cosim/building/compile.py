"""Compiling the project's C sources, with a timeout, a clear error and fmpy's FMI 2.0 headers.

Every C file that eps-cosim compiles when it runs or builds (the FMUs'
status guard, the master's C helper) goes through :func:`compile_c`: the C
compiler is ``$CC``, else ``cc``, and the official FMI 2.0 headers are the
ones fmpy ships (:func:`fmi_headers`), never a copy in this repository.

It compiles for this machine, or with ``target=`` for another platform
(:data:`TARGETS`, keyed by the FMI 3.0 platform tuple): Windows on x86_64 with
Debian's mingw-w64, Linux on aarch64 with Debian's aarch64 gcc.  This
machine's own platform is always compiled with ``$CC``/``cc``; the others with
their cross compiler, when it is installed (:func:`target_problem` says why not).
"""

import os
import platform
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

__all__ = ["TIMEOUT_S", "CompileError", "Target", "TARGETS", "TARGET_ALIASES", "compiler", "fmi_headers",
           "compile_c", "host_target", "target", "target_compiler", "target_problem", "available_targets",
           "install_sealed", "is_sealed"]

#: Seconds a compilation may take before :func:`compile_c` gives up.
TIMEOUT_S = 120


class CompileError(RuntimeError):
    """A C source could not be compiled: no compiler, a compile error, or a timeout."""


@dataclass(frozen=True)
class Target:
    """A platform the C sources are compiled for.

    Attributes
    ----------
    name : str
        The FMI 3.0 platform tuple (``"x86_64-windows"``): the folder of its
        binaries in an FMI 3.0 FMU.
    fmi2_folder : str or None
        The folder of its binaries in an FMI 2.0 FMU (``"win64"``); None where
        FMI 2.0 names none (it knows win32/64, linux32/64, darwin32/64 only).
    suffix : str
        Of a shared library: ``".so"``, ``".dll"``, ``".dylib"``.
    cross_compiler : str or None
        The compiler's command on another machine; None: only this platform
        itself compiles for it.
    package : str
        What to install for :attr:`cross_compiler` (Debian's package names).
    shared_flags : tuple of str
        Options that make a shared library.
    """

    name: str
    fmi2_folder: object
    suffix: str
    cross_compiler: object
    package: str
    shared_flags: tuple


#: The platforms eps-cosim compiles for, by FMI 3.0 platform tuple. The Windows DLL links libgcc
#: statically (-static-libgcc): it imports only KERNEL32.dll and msvcrt.dll, which every Windows has.
TARGETS = {
    "x86_64-linux": Target("x86_64-linux", "linux64", ".so", "x86_64-linux-gnu-gcc",
                           "gcc-x86-64-linux-gnu", ("-fPIC", "-shared")),
    "x86_64-windows": Target("x86_64-windows", "win64", ".dll", "x86_64-w64-mingw32-gcc",
                             "gcc-mingw-w64-x86-64", ("-shared", "-static-libgcc")),
    "aarch64-linux": Target("aarch64-linux", None, ".so", "aarch64-linux-gnu-gcc",
                            "gcc-aarch64-linux-gnu libc6-dev-arm64-cross", ("-fPIC", "-shared")),
    "x86_64-darwin": Target("x86_64-darwin", "darwin64", ".dylib", None, "Xcode's command line tools",
                            ("-fPIC", "-shared", "-dynamiclib")),
    "aarch64-darwin": Target("aarch64-darwin", None, ".dylib", None, "Xcode's command line tools",
                             ("-fPIC", "-shared", "-dynamiclib")),
}

#: Other spellings of the platforms: the FMI 2.0 folder names.
TARGET_ALIASES = {"linux64": "x86_64-linux", "win64": "x86_64-windows", "darwin64": "x86_64-darwin"}


def host_target():
    """The name of this machine's platform in :data:`TARGETS` (``"x86_64-linux"``), or None
    when it is none of them (then only :func:`compile_c` without ``target`` compiles)."""
    machine = platform.machine().lower()
    architecture = {"amd64": "x86_64", "x86_64": "x86_64", "aarch64": "aarch64", "arm64": "aarch64"}.get(machine)
    system = ("windows" if sys.platform.startswith("win") else "linux" if sys.platform.startswith("linux")
              else "darwin" if sys.platform == "darwin" else None)
    name = f"{architecture}-{system}"
    return name if architecture and system and sys.maxsize > 2**32 and name in TARGETS else None


def target(name):
    """The :class:`Target` named ``name``: an FMI 3.0 platform tuple or an FMI 2.0 folder
    (``"win64"``). Raises ValueError naming the known ones."""
    return _find(name)


def _find(name):
    found = TARGETS.get(TARGET_ALIASES.get(name, name)) if isinstance(name, str) else None
    if found is None:
        known = ", ".join([*TARGETS, *TARGET_ALIASES])
        raise ValueError(f"unknown platform {name!r}; known: {known}")
    return found


def compiler():
    """The C compiler's command, as a list: ``$CC`` (which may carry options), else ``cc``."""
    return shlex.split(os.environ.get("CC", "")) or ["cc"]


def target_compiler(name=None):
    """The compiler's command (a list) for the platform ``name`` (default: this machine's):
    :func:`compiler` for this machine, the target's cross compiler for another; None when
    there is none for it here (a macOS target on Linux)."""
    if name is None or target(name).name == host_target():
        return compiler()
    cross = target(name).cross_compiler
    return [cross] if cross else None


def target_problem(name):
    """Why this machine cannot compile for the platform ``name``, as a phrase; None when it can."""
    wanted = target(name)
    command = target_compiler(wanted.name)
    if command is None:
        return f"{wanted.name} binaries are compiled only on {wanted.name} ({wanted.package})"
    if shutil.which(command[0]) is None:
        if wanted.name == host_target():
            return f"no C compiler: {command[0]!r} was not found (install gcc or clang, or set CC)"
        return f"its cross compiler {command[0]} was not found (install {wanted.package})"
    return None


def available_targets(names=None):
    """``{name: problem}`` for the platforms ``names`` (default: all of :data:`TARGETS`):
    None for each this machine can compile for, else why not (:func:`target_problem`)."""
    return {target(name).name: target_problem(name) for name in (TARGETS if names is None else names)}


def fmi_headers():
    """The folder of the FMI 2.0 headers fmpy ships (``fmi2Functions.h``, ``fmi2FunctionTypes.h``, ...)."""
    import fmpy

    folder = Path(fmpy.__file__).parent / "c-code"
    if not (folder / "fmi2FunctionTypes.h").is_file():
        raise CompileError(f"fmpy's FMI 2.0 headers are missing: no fmi2FunctionTypes.h in {folder}")
    return folder


def compile_c(sources, output, flags=(), include_dirs=(), libraries=(), shared=True, timeout=TIMEOUT_S,
              target=None):
    """Compile C ``sources`` into ``output``: a shared library, or with ``shared=False`` a program.

    Parameters
    ----------
    sources : sequence of path-like
    output : path-like
        Written by the compiler; the caller picks a temporary name when
        other processes may be loading the final one.
    flags : sequence of str
        Compiler options (``-O2``, ``-Wall``, ``-D...``); the target's
        :attr:`Target.shared_flags` (``-fPIC -shared``) are added for a
        shared library.
    include_dirs : sequence of path-like
        ``-I`` folders, e.g. :func:`fmi_headers`.
    libraries : sequence of str
        Linker arguments after the sources (``-ldl``, ``-pthread``).
    timeout : float
        Seconds.
    target : str, optional
        The platform to compile for (a name of :data:`TARGETS` or
        :data:`TARGET_ALIASES`); default this machine, with :func:`compiler`.

    Returns
    -------
    pathlib.Path
        ``output``.

    Raises
    ------
    CompileError
        Naming the problem: the compiler was not found, it took longer than
        ``timeout``, or it failed (then the message ends with the last 2000
        characters of the compiler's output); an unknown ``target``.
    """
    if target is None:
        command, shared_flags = compiler(), ["-fPIC", "-shared"]
    else:
        try:
            wanted = _find(target)
        except ValueError as error:
            raise CompileError(str(error)) from None
        command, shared_flags = target_compiler(wanted.name), list(wanted.shared_flags)
        if command is None:
            raise CompileError(target_problem(wanted.name))
    names = ", ".join(Path(source).name for source in sources)
    arguments = [*command, *flags, *(shared_flags if shared else []),
                 *(f"-I{folder}" for folder in include_dirs), "-o", str(output), *map(str, sources), *libraries]
    try:
        result = subprocess.run(arguments, capture_output=True, text=True, timeout=timeout)
    except (FileNotFoundError, PermissionError):
        if target is not None and wanted.name != host_target():
            raise CompileError(f"no C compiler for {wanted.name}: {target_problem(wanted.name)}") from None
        raise CompileError(f"no C compiler: {command[0]!r} was not found (install gcc or clang, or set CC)") from None
    except subprocess.TimeoutExpired:
        raise CompileError(f"compiling {names} took more than {timeout:g} s") from None
    if result.returncode != 0:
        raise CompileError(f"compiling {names} failed: {result.stderr.strip()[-2000:]}")
    return Path(output)


def _seal_of(path):
    return Path(path).with_name(Path(path).name + ".sha256")


def _sha256(path):
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def install_sealed(built, path):
    """Move the library ``built`` to ``path`` (one rename), with its hash beside it (``NAME.sha256``)."""
    seal = _seal_of(built)
    seal.write_text(_sha256(built))
    os.replace(built, path)
    os.replace(seal, _seal_of(path))


def is_sealed(path):
    """Whether the cached library ``path`` is there and is the one built: a cut file (a full disk, a
    crash, an edit) crashes the process that loads it with SIGBUS instead of failing to load."""
    try:
        return _seal_of(path).read_text().strip() == _sha256(path)
    except OSError:
        return False
