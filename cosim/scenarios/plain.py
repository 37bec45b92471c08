"""The EPS loop in plain C with no FMI (``c/eps_plain.c``), on the native FMUs' generated cores.

It is the benchmark's physical floor; the tests hold it equal to the cores
bit for bit.  Compiled on first use and cached.
"""

import ctypes
import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np

from cosim.building.native import C_FLAGS, NativeBuildError, c_source_dir, compile_library, source_files
from cosim.building.native.generate import ENTRY_SOURCES, prefix_header, tables_header

__all__ = ["load_plain", "run_plain"]

_MODELS = ("EpsPlant", "EpsController", "TireLoad", "Driver")
_loaded = {}


def load_plain():
    """The compiled plain-C loop as a ctypes library (NativeBuildError without a C compiler)."""
    from cosim.building.compile import install_sealed, is_sealed
    from cosim.building.pythonfmu import cache_dir

    header = tables_header(_MODELS)
    files = {"eps_plain.c": (c_source_dir() / "eps_plain.c").read_text(), "eps_tables.h": header}
    for model in _MODELS:  # the cores and eps_format, not the FMI layer
        files.update({name: text for name, text in source_files(model).items()
                      if name not in (*ENTRY_SOURCES.values(), "eps_instance.h", "eps_instance.c")})
    files["eps_prefix.h"] = prefix_header("eps_plain_")
    digest = hashlib.sha256(" ".join(C_FLAGS).encode() + os.environ.get("CC", "cc").encode())
    for name, text in sorted(files.items()):
        digest.update(name.encode() + text.encode())
    key = digest.hexdigest()[:12]
    if key in _loaded:
        return _loaded[key]
    path = cache_dir() / f"eps_plain-{key}.so"
    if not is_sealed(path):  # not built yet, or cut (which would crash this process when loaded)
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="eps_plain_", dir=path.parent) as tmp:
            for name, text in files.items():
                (Path(tmp) / name).write_text(text)
            staged = Path(tmp) / "plain.so"
            compile_library([Path(tmp) / name for name in files if name.endswith(".c")], staged, include_dirs=(tmp,))
            install_sealed(staged, path)
    library = ctypes.CDLL(str(path))
    library.eps_plain_new.restype = ctypes.c_void_p
    library.eps_plain_free.argtypes = [ctypes.c_void_p]
    library.eps_plain_set.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_char_p, ctypes.c_double,
                                      ctypes.c_char_p]
    library.eps_plain_run.restype = ctypes.c_long
    library.eps_plain_run.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_double,
                                      ctypes.POINTER(ctypes.c_double)]
    _loaded[key] = library
    return library


def run_plain(scenario="parking", controller=None, params=None, stop_time=None, step=None):
    """tau_s after every step of the scenario's loop, computed in plain C (a numpy array).

    The arguments are :func:`cosim.scenarios.runner.run_scenario`'s; the array is
    shorter when a step function refused a step that would overflow.
    """
    from cosim.scenarios.runner import SCENARIOS, TABLE_IV, resolve_parameters

    chosen = SCENARIOS[scenario]
    sections = TABLE_IV[controller] if controller is not None else None
    parameters = resolve_parameters(chosen, sections, params)
    inputs = {"controller": {"v_car": chosen.v_car}, "tire": {"v_car": chosen.v_car}}
    stop_time = chosen.stop_time if stop_time is None else float(stop_time)
    step = chosen.step if step is None else float(step)
    library = load_plain()
    loop = library.eps_plain_new()
    if not loop:
        raise MemoryError("eps_plain_new")
    try:
        for source in (inputs, parameters):
            for instance, values in source.items():
                for name, value in values.items():
                    text = value.encode() if isinstance(value, str) else b""
                    number = 0.0 if isinstance(value, str) else float(value)
                    if library.eps_plain_set(loop, instance.encode(), name.encode(), number, text):
                        raise NativeBuildError(f"the plain-C loop has no variable {instance}.{name}")
        n = max(1, int(np.ceil((stop_time - 0.0) / step - 1e-9)))
        tau_s = np.zeros(n)
        taken = library.eps_plain_run(loop, 0.0, stop_time, step,
                                      tau_s.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
        if taken < 0:
            raise NativeBuildError("the plain-C loop could not set up its cores")
        return tau_s[:taken]
    finally:
        library.eps_plain_free(loop)
