"""One FMU's FMI calls of a communication step made from C (``fmi_stage.c``'s ``Stage``), the
CSV text of recorded rows made without the GIL (:func:`row_formatter`), and the vibration
index's band-pass recursion (``sosfilt``, which :mod:`cosim.scenarios.metrics` takes).

Through ctypes each of the three FMI calls an FMU gets per step costs its argument conversion
before the FMU does anything (measured in ``docs/performance.md``).  The extension is compiled
on first use (:func:`cosim.building.compile.compile_c`) with the running Python's and fmpy's FMI
2.0 headers and cached (:func:`cosim.building.pythonfmu.cache_dir`), named by the hash of its source and the
interpreter.  Without a compiler or headers :func:`load` returns None and the master makes the
same calls through ctypes, and formats rows in Python: slower, otherwise the same.
"""

import hashlib
import importlib.machinery
import importlib.util
import sys
import sysconfig
import tempfile
from pathlib import Path

from cosim.building.compile import CompileError, compile_c, fmi_headers, install_sealed, is_sealed

__all__ = ["load", "row_formatter", "status", "StageUnavailable"]

_SOURCE = Path(__file__).with_name("fmi_stage.c")
_MODULE = "cosim.hosting.fmu._fmi_stage"
_state = {}  # "module" or "problem", once per process
_formatter = {}  # module -> its format_rows, or None when the C library's text is not Python's


class StageUnavailable(RuntimeError):
    """The C helper cannot be built here (no compiler, no Python headers, compile error)."""


def _library_path():
    from cosim.building.pythonfmu import cache_dir

    digest = hashlib.sha256(_SOURCE.read_bytes())
    digest.update(sys.version.encode())
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
    return cache_dir() / "c_stage" / f"_fmi_stage_{digest.hexdigest()[:12]}{suffix}"


def _compile(target):
    include = sysconfig.get_paths().get("include")
    if not include or not (Path(include) / "Python.h").is_file():
        raise StageUnavailable(f"the Python headers are not installed (no Python.h in {include})")
    target.parent.mkdir(parents=True, exist_ok=True)
    # Compiled beside the target, then renamed: processes starting together
    # never load a half-written library.
    with tempfile.TemporaryDirectory(prefix="building_", dir=target.parent) as tmp:
        output = Path(tmp) / target.name
        # An extension takes the interpreter's symbols from the process; macOS's
        # linker must be told to leave them undefined.
        darwin = ["-undefined", "dynamic_lookup"] if sys.platform == "darwin" else []
        try:
            compile_c([_SOURCE], output, flags=["-O2", "-Wall", *darwin],
                      include_dirs=[include, fmi_headers()])
        except CompileError as error:
            raise StageUnavailable(str(error)) from None
        install_sealed(output, target)


def _import(path):
    spec = importlib.util.spec_from_file_location(_MODULE, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load():
    """The compiled helper module (with its ``Stage`` type), or None when it is not available.

    Compiled the first time (about a second), then taken from the cache.
    Never raises: why it is unavailable is in :func:`status`.
    """
    if not _state:
        try:
            path = _library_path()
            if not is_sealed(path):
                _compile(path)
            try:
                _state["module"] = _import(path)
            except ImportError:  # a damaged file in the cache (a full disk?): build it again, once
                _compile(path)
                _state["module"] = _import(path)
        except (StageUnavailable, OSError, ImportError) as error:
            _state["problem"] = str(error)
    return _state.get("module")


def status():
    """How the master makes FMU calls here: a sentence for ``eps-cosim bench`` and the README."""
    if load() is not None:
        return "the C helper (cosim/hosting/fmi_stage.c)"
    return f"ctypes (the C helper is unavailable: {_state.get('problem')})"


#: Values whose text the C library must print as Python does before its formatter is used:
#: signs, zeros, infinities, NaNs, subnormals, the extremes, ties at the 17th digit, the usual.
_CHECKED_VALUES = (0.0, -0.0, 1.0, -1.0, 0.1, 1.0 / 3.0, 2.0 / 3.0, 1e-5, 1e16, 1e17, 123456789012345678.0,
                   5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, float("inf"), float("-inf"),
                   float("nan"), -float("nan"), 1125899906842624.25, 1125899906842624.75, 562949953421312.125,
                   9007199254740993.0, 0.30000000000000004, 4.35e-5, -7.0373523580699255e-247)


def row_formatter():
    """``format_rows(block, width) -> bytes``: CSV text of rows of doubles, or None.

    The text is that of Python's ``"%.17g" % x`` for each value, ``,`` between
    the values of a row, a newline after each (see ``fmi_stage.c``); None
    where the helper is unavailable or the C library does not print
    :data:`_CHECKED_VALUES` as Python does.  The GIL is released while it
    formats.
    """
    module = load()
    if module is None:
        return None
    if module not in _formatter:
        from array import array

        values = array("d", _CHECKED_VALUES)
        expected = ",".join("%.17g" % x for x in _CHECKED_VALUES) + "\n"
        same = module.format_rows(values, len(values)) == expected.encode()
        _formatter[module] = module.format_rows if same else None
    return _formatter[module]

