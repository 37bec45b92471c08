"""Compiling the project's C sources, with a timeout, a clear error and fmpy's FMI 2.0 headers.

Every C file that eps-cosim compiles when it runs or builds (the FMUs'
status guard, the master's C helper) goes through :func:`compile_c`: the C
compiler is ``$CC``, else ``cc``, and the official FMI 2.0 headers are the
ones fmpy ships (:func:`fmi_headers`), never a copy in this repository.
"""

import os
import shlex
import subprocess
from pathlib import Path

__all__ = ["TIMEOUT_S", "CompileError", "compiler", "fmi_headers", "compile_c", "install_sealed", "is_sealed"]

#: Seconds a compilation may take before :func:`compile_c` gives up.
TIMEOUT_S = 120


class CompileError(RuntimeError):
    """A C source could not be compiled: no compiler, a compile error, or a timeout."""


def compiler():
    """The C compiler's command, as a list: ``$CC`` (which may carry options), else ``cc``."""
    return shlex.split(os.environ.get("CC", "")) or ["cc"]


def fmi_headers():
    """The folder of the FMI 2.0 headers fmpy ships (``fmi2Functions.h``, ``fmi2FunctionTypes.h``, ...)."""
    import fmpy

    folder = Path(fmpy.__file__).parent / "c-code"
    if not (folder / "fmi2FunctionTypes.h").is_file():
        raise CompileError(f"fmpy's FMI 2.0 headers are missing: no fmi2FunctionTypes.h in {folder}")
    return folder


def compile_c(sources, output, flags=(), include_dirs=(), libraries=(), shared=True, timeout=TIMEOUT_S):
    """Compile C ``sources`` into ``output``: a shared library, or with ``shared=False`` a program.

    Parameters
    ----------
    sources : sequence of path-like
    output : path-like
        Written by the compiler; the caller picks a temporary name when
        other processes may be loading the final one.
    flags : sequence of str
        Compiler options (``-O2``, ``-Wall``, ``-D...``); ``-fPIC -shared``
        are added for a shared library.
    include_dirs : sequence of path-like
        ``-I`` folders, e.g. :func:`fmi_headers`.
    libraries : sequence of str
        Linker arguments after the sources (``-ldl``, ``-pthread``).
    timeout : float
        Seconds.

    Returns
    -------
    pathlib.Path
        ``output``.

    Raises
    ------
    CompileError
        Naming the problem: the compiler was not found, it took longer than
        ``timeout``, or it failed (then the message ends with the last 2000
        characters of the compiler's output).
    """
    command = compiler()
    names = ", ".join(Path(source).name for source in sources)
    arguments = [*command, *flags, *(["-fPIC", "-shared"] if shared else []),
                 *(f"-I{folder}" for folder in include_dirs), "-o", str(output), *map(str, sources), *libraries]
    try:
        result = subprocess.run(arguments, capture_output=True, text=True, timeout=timeout)
    except (FileNotFoundError, PermissionError):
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
