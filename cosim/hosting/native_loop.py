"""The master's steps in C (``c/eps_loop.c``) when every component is a native FMU.

:func:`native_loop` gives the master an ``advance(first, last)`` with the contract of its
Python loop (:func:`cosim.master.fixed_step.python_loop`): the same FMI calls with the same arguments,
the same rows, traces and events; only the loop runs in C, without Python between the calls
(the native FMUs' calls need neither Python nor the GIL).  The library is compiled on first
use and cached; without a C compiler the master keeps to its Python loop.
"""

import ctypes
import hashlib
import os
import tempfile
from array import array
from pathlib import Path

__all__ = ["native_loop", "is_native", "load_library", "GENERATION_TOOL"]

#: ``generationTool`` of the native FMUs' modelDescription.
GENERATION_TOOL = "eps-cosim native C"

_SOURCE = Path(__file__).resolve().parents[1] / "building" / "native" / "c" / "eps_loop.c"
_EVENT_NONE, _EVENT_NONFINITE, _EVENT_LIMIT = 0, 1, 2
_CALLS = {1: "fmi2SetReal", 2: "fmi2DoStep", 3: "fmi2GetReal"}

_c_long_p = ctypes.POINTER(ctypes.c_long)
_c_uint_p = ctypes.POINTER(ctypes.c_uint)
_c_double_p = ctypes.POINTER(ctypes.c_double)


class _Component(ctypes.Structure):
    _fields_ = [("set_real", ctypes.c_void_p), ("do_step", ctypes.c_void_p), ("get_real", ctypes.c_void_p),
                ("component", ctypes.c_void_p), ("n_inputs", ctypes.c_size_t), ("n_outputs", ctypes.c_size_t),
                ("input_refs", _c_uint_p), ("input_slots", _c_long_p), ("output_refs", _c_uint_p),
                ("output_offset", ctypes.c_long), ("inputs", _c_double_p), ("outputs", _c_double_p)]


class _Loop(ctypes.Structure):
    _fields_ = [("n_components", ctypes.c_size_t), ("components", ctypes.POINTER(_Component)),
                ("jacobi", ctypes.c_int), ("values", _c_double_p), ("n_values", ctypes.c_size_t),
                ("start_time", ctypes.c_double), ("stop_time", ctypes.c_double), ("step", ctypes.c_double),
                ("n_steps", ctypes.c_long), ("every", ctypes.c_long), ("n_record", ctypes.c_size_t),
                ("record_slots", _c_long_p), ("whole", ctypes.c_int), ("n_watched", ctypes.c_size_t),
                ("watched_slots", _c_long_p), ("limits", _c_double_p), ("n_traced", ctypes.c_size_t),
                ("traced_slots", _c_long_p)]


class _Result(ctypes.Structure):
    _fields_ = [("step", ctypes.c_long), ("watch", ctypes.c_long), ("component", ctypes.c_long),
                ("call", ctypes.c_int), ("status", ctypes.c_int), ("n_rows", ctypes.c_size_t),
                ("n_traced", ctypes.c_size_t)]


_library = []


def load_library():
    """The compiled loop (a ctypes library), or None without a C compiler."""
    if _library:
        return _library[0]
    from cosim.building.compile import install_sealed, is_sealed
    from cosim.building.native import NativeBuildError, compile_library, fmi_include_dir
    from cosim.building.pythonfmu import cache_dir

    source = _SOURCE.read_bytes()
    digest = hashlib.sha256(source + os.environ.get("CC", "cc").encode()).hexdigest()[:12]
    path = cache_dir() / f"eps_loop-{digest}.so"
    if not is_sealed(path):  # not built yet, or cut (which would crash this process when loaded)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, staged = tempfile.mkstemp(prefix="eps_loop_", suffix=".so", dir=path.parent)
        os.close(fd)
        try:
            compile_library([_SOURCE], Path(staged), include_dirs=(fmi_include_dir(),))
            install_sealed(staged, path)
        except NativeBuildError:
            _library.append(None)
            return None
        finally:
            if os.path.exists(staged):
                os.unlink(staged)
    library = ctypes.CDLL(str(path))
    library.eps_loop_advance.restype = ctypes.c_int
    library.eps_loop_advance.argtypes = [ctypes.POINTER(_Loop), ctypes.c_long, ctypes.c_long, _c_double_p,
                                         _c_double_p, ctypes.POINTER(_Result)]
    _library.append(library)
    return library


#: Methods a wrapper may replace on a component instance (``component.bind_step = ...``): the master
#: calls the wrapper, which the C loop, calling the FMU's functions itself, would not.
WRAPPABLE = ("bind_step", "stage", "input_writer", "output_reader")


def is_native(component):
    """Whether ``component`` is a plain FmuComponent of an FMI 2.0 native FMU (the C loop calls
    FMI 2.0 functions: an FMI 3.0 one runs in the Python loop), with none of its :data:`WRAPPABLE`
    methods replaced on the instance."""
    from cosim.hosting.components import _overrides
    from cosim.hosting.fmu import FmuComponent

    description = getattr(component, "description", None)
    return (type(component) is FmuComponent and description is not None
            and description.generationTool == GENERATION_TOOL and description.fmiVersion == "2.0"
            and not _overrides(component, FmuComponent, WRAPPABLE))


def native_loop(plan):
    """The C ``advance(first, last)`` of ``plan`` (a :class:`cosim.master.fixed_step.StepPlan`), or None
    when a component is not a native FMU or the loop cannot be compiled here."""
    components = [part[1] for part in plan.parts]
    if not components or not all(is_native(component) for component in components):
        return None
    library = load_library()
    if library is None:
        return None
    keep = []  # every ctypes array the C side points at

    def longs(items):
        block = (ctypes.c_long * max(1, len(items)))(*items)
        keep.append(block)
        return ctypes.cast(block, _c_long_p)

    def doubles(n, items=()):
        block = (ctypes.c_double * max(1, n))(*items)
        keep.append(block)
        return ctypes.cast(block, _c_double_p)

    def refs(component, names):
        block = component._references(names)[0]
        keep.append(block)
        return ctypes.cast(block, _c_uint_p)

    def address(function):
        return ctypes.cast(function, ctypes.c_void_p).value

    parts = (_Component * len(components))()
    for part, (_, component, input_names, slots, output_names, offset) in zip(parts, plan.parts):
        part.set_real, part.do_step, part.get_real = (address(component._hot[name]) for name in
                                                      ("fmi2SetReal", "fmi2DoStep", "fmi2GetReal"))
        part.component = component._handle.value
        if input_names:
            part.n_inputs, part.input_refs = len(input_names), refs(component, input_names)
            part.input_slots, part.inputs = longs(slots), doubles(len(input_names))
        if output_names:
            part.n_outputs, part.output_refs = len(output_names), refs(component, output_names)
            part.output_offset, part.outputs = offset, doubles(len(output_names))
    values_address, n_values = plan.values.buffer_info()
    loop = _Loop(n_components=len(components), components=parts, jacobi=int(plan.jacobi),
                 values=ctypes.cast(values_address, _c_double_p), n_values=n_values,
                 start_time=plan.start_time, stop_time=plan.stop_time, step=plan.step, n_steps=plan.n_steps,
                 every=plan.every, n_record=len(plan.record_slots or ()), record_slots=longs(plan.record_slots or []),
                 whole=int(plan.record_slots is None), n_watched=len(plan.watched),
                 watched_slots=longs([slot for _, slot, _ in plan.watched]),
                 limits=doubles(len(plan.watched), [limit for _, _, limit in plan.watched]),
                 n_traced=len(plan.traced_slots), traced_slots=longs(plan.traced_slots))
    result, width, n_traced = _Result(), plan.width, len(plan.traced_slots)
    buffers = {"rows": array("d"), "traced": array("d")}

    def advance(first, last):
        if len(buffers["rows"]) < (last - first) * width:
            buffers["rows"] = array("d", bytes(8 * (last - first) * width))
            buffers["traced"] = array("d", bytes(8 * max(1, (last - first) * n_traced)))
        rows, traced = buffers["rows"], buffers["traced"]
        event = library.eps_loop_advance(ctypes.byref(loop), first, last,
                                         ctypes.cast(rows.buffer_info()[0], _c_double_p),
                                         ctypes.cast(traced.buffer_info()[0], _c_double_p), ctypes.byref(result))
        _ = keep  # held as long as advance is
        plan.rows.frombytes(memoryview(rows).cast("B")[:8 * result.n_rows * width])
        plan.traced.frombytes(memoryview(traced).cast("B")[:8 * result.n_traced])
        if event == _EVENT_NONE:
            return None
        if event in (_EVENT_NONFINITE, _EVENT_LIMIT):
            return result.step, (None if event == _EVENT_NONFINITE else result.watch)
        i = plan.failed_at[0] = result.step
        component, call = components[result.component], _CALLS[result.call]
        if call == "fmi2DoStep":
            t = plan.start_time + i * plan.step
            component.raise_step_failure(result.status, t, plan.step if i < plan.n_steps - 1 else plan.stop_time - t)
        component._raise_call_failure(call, result.status)
    return advance
