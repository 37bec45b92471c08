"""The master's step loop in C (``c/eps_loop.c``) when every component is a native FMU.

:func:`native_advance` gives the master an ``advance(first, last)`` with the
contract of its compiled Python loop (``cosim/master.py``): the same FMI
calls in the same order, the same rows and traces, the same events; only
the loop itself runs in C, without Python between the calls.  It is used
only when every component is a plain :class:`~cosim.components.FmuComponent`
of a native FMU (whose calls need neither Python nor the GIL); set
``EPS_COSIM_C_LOOP=0`` to keep the Python loop.

The library is compiled on first use with the C compiler (as the master's
C helper is) and cached; without a compiler the Python loop is used.
"""

import ctypes
import hashlib
import os
import tempfile
from array import array
from pathlib import Path

__all__ = ["native_advance", "is_native", "load_library", "GENERATION_TOOL"]

#: ``generationTool`` of the native FMUs' modelDescription.
GENERATION_TOOL = "eps-cosim native C"

_SOURCE = Path(__file__).resolve().parent / "c" / "eps_loop.c"
_EVENT_NONE, _EVENT_NONFINITE, _EVENT_LIMIT, _EVENT_FAILED = 0, 1, 2, 3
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
    from ...build import cache_dir
    from ..compile import install_sealed, is_sealed
    from . import NativeBuildError, compile_library, fmi_include_dir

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


def is_native(component):
    """Whether ``component`` is a plain FmuComponent of a native FMU."""
    from .. import FmuComponent

    description = getattr(component, "description", None)
    return (type(component) is FmuComponent and description is not None
            and description.generationTool == GENERATION_TOOL)


def native_advance(master, values, slots, readers, start_time, stop_time, step, n_steps, every, record_slots,
                   watched, rows, traced, failed_at, traced_slots=()):
    """The C ``advance(first, last)`` for ``master``'s run, or None when it does not apply.

    The arguments are those of ``Master._compile_loop``.
    """
    if os.environ.get("EPS_COSIM_C_LOOP", "1") == "0":
        return None
    components = [master.components[instance] for instance in master.order]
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

    def doubles(n):
        block = (ctypes.c_double * max(1, n))()
        keep.append(block)
        return ctypes.cast(block, _c_double_p)

    def address(function):
        return ctypes.cast(function, ctypes.c_void_p).value

    parts = (_Component * len(components))()
    for k, instance in enumerate(master.order):
        component = master.components[instance]
        fed = [c for c in master.connections if c.target == instance]
        outputs, offset = readers.get(instance, ((), 0))
        part = parts[k]
        part.set_real = address(component._hot["fmi2SetReal"])
        part.do_step = address(component._hot["fmi2DoStep"])
        part.get_real = address(component._hot["fmi2GetReal"])
        part.component = component._handle.value
        if fed:
            refs, n = component._references([c.input for c in fed])
            keep.append(refs)
            part.n_inputs = n
            part.input_refs = ctypes.cast(refs, _c_uint_p)
            part.input_slots = longs([slots[f"{c.source}.{c.output}"] for c in fed])
            part.inputs = doubles(n)
        if outputs:
            refs, n = component._references(list(outputs))
            keep.append(refs)
            part.n_outputs = n
            part.output_refs = ctypes.cast(refs, _c_uint_p)
            part.output_offset = offset
            part.outputs = doubles(n)

    values_address, n_values = values.buffer_info()
    loop = _Loop()
    loop.n_components = len(components)
    loop.components = parts
    loop.jacobi = int(master.algorithm == "jacobi")
    loop.values = ctypes.cast(values_address, _c_double_p)
    loop.n_values = n_values
    loop.start_time, loop.stop_time, loop.step = float(start_time), float(stop_time), float(step)
    loop.n_steps, loop.every = n_steps, every
    loop.whole = int(record_slots is None)
    loop.n_record = 0 if record_slots is None else len(record_slots)
    loop.record_slots = longs(record_slots or [])
    loop.n_watched = len(watched)
    loop.watched_slots = longs([slot for _, slot, _ in watched])
    limits = (ctypes.c_double * max(1, len(watched)))(*[limit for _, _, limit in watched])
    keep.append(limits)
    loop.limits = ctypes.cast(limits, _c_double_p)
    loop.n_traced = len(traced_slots)
    loop.traced_slots = longs(list(traced_slots))
    width = 1 + (n_values if record_slots is None else len(record_slots))
    result = _Result()
    buffers = {}
    run = library.eps_loop_advance
    pointer = ctypes.byref(loop)
    result_pointer = ctypes.byref(result)

    def scratch(n_rows):
        if buffers.get("rows") is None or len(buffers["rows"]) < n_rows * width:
            buffers["rows"] = array("d", bytes(8 * max(1, n_rows * width)))
            buffers["traced"] = array("d", bytes(8 * max(1, n_rows * len(traced_slots))))
        return buffers["rows"], buffers["traced"]

    def advance(first, last):
        row_buffer, trace_buffer = scratch(last - first)
        event = run(pointer, first, last, ctypes.cast(row_buffer.buffer_info()[0], _c_double_p),
                    ctypes.cast(trace_buffer.buffer_info()[0], _c_double_p), result_pointer)
        _ = keep  # held as long as advance is
        if result.n_rows:
            rows.frombytes(memoryview(row_buffer)[:result.n_rows * width].tobytes())
        if result.n_traced:
            traced.frombytes(memoryview(trace_buffer)[:result.n_traced].tobytes())
        if event == _EVENT_NONE:
            return None
        if event == _EVENT_NONFINITE:
            return result.step, None
        if event == _EVENT_LIMIT:
            return result.step, result.watch
        i = result.step
        failed_at[0] = i
        component = components[result.component]
        call = _CALLS[result.call]
        if call == "fmi2DoStep":
            t = start_time + i * step
            h = step if i < n_steps - 1 else stop_time - t
            component.raise_step_failure(result.status, t, h)
        component._raise_call_failure(call, result.status)

    source = "advance(first, last) in C: cosim/fmi/native/c/eps_loop.c over " + ", ".join(master.order)
    return advance, source
