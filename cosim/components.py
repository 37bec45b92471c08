"""Co-simulation components behind one interface: FMUs (via fmpy) and cores.

The master (:mod:`cosim.master`) sees every component as a
:class:`Component`: named variables with a causality and a type, values set
before initialisation, then ``step(t, h)``.  For the hot loop each component
compiles two closures once, :meth:`Component.output_reader` and
:meth:`Component.input_writer`, that move values between the component and
the master's flat list of signal values without per-step allocation.

:class:`FmuComponent` calls the FMI 2.0 functions of the FMU's shared
library directly, with value-reference arrays prepared once: fmpy's
convenience wrappers cost microseconds per call.
"""

import ctypes
import operator
import tempfile
from dataclasses import dataclass
from pathlib import Path

__all__ = ["VariableInfo", "Component", "CoreComponent", "FmuComponent", "SignalComponent", "ComponentError",
           "extract_fmu", "fmi2_callbacks"]

_STATUS = ["OK", "Warning", "Discard", "Error", "Fatal", "Pending"]
_FATAL = 4


class ComponentError(RuntimeError):
    """A component failed: an FMU call returned an error, or a core raised."""


@dataclass(frozen=True)
class VariableInfo:
    """What the master needs to know of one variable."""

    name: str
    causality: str  # parameter, input, output (FMUs may also report local, ...)
    type: str  # Real, Integer, Boolean, String
    unit: str = ""
    description: str = ""
    value_reference: int = -1


class Component:
    """Interface of a co-simulation component (see the module docstring)."""

    name = ""
    kind = ""
    variables = {}

    def set(self, name, value):
        """Set a parameter or an input's start value, before :meth:`initialize`."""
        raise NotImplementedError

    def initialize(self, start_time, stop_time):
        raise NotImplementedError

    def output_reader(self, names, values, offset):
        """A closure that copies outputs ``names`` into ``values[offset:offset+len(names)]``."""
        raise NotImplementedError

    def input_writer(self, names, values, slots):
        """A closure that sets inputs ``names`` from ``values[slot]``, slot by slot."""
        raise NotImplementedError

    def step(self, t, h):
        raise NotImplementedError

    def stage(self, input_names, slots, values, output_names, offset):
        """``advance(t, h)`` for a Gauss-Seidel master: set the inputs, step, read the outputs.

        The same as :meth:`input_writer`, the step and :meth:`output_reader`
        one after another (subclasses fuse them into one closure, which saves
        the calls in between).  ``advance`` returns the step's FMI status when
        it is above fmi2Warning (the outputs are then not read), else 0.
        """
        write = self.input_writer(input_names, values, slots) if input_names else None
        read = self.output_reader(output_names, values, offset) if output_names else None
        step = self.bind_step()

        def advance(t, h):
            if write is not None:
                write()
            code = step(t, h)
            if code and code > 1:
                return code
            if read is not None:
                read()
            return 0
        return advance

    def terminate(self):
        pass

    def describe_variables(self, causality=None):
        """Names of the variables of one causality (all when None), for messages."""
        return [v.name for v in self.variables.values() if causality is None or v.causality == causality]


class CoreComponent(Component):
    """A plain-Python core (``cosim.core``) as a component, without FMI."""

    kind = "core"

    def __init__(self, name, core_class):
        self.name = name
        self.core = core_class()
        self.variables = {
            v.name: VariableInfo(v.name, v.causality, v.type, v.unit, v.description)
            for v in core_class.SPEC.variables
        }

    def set(self, name, value):
        self.core.set(name, value)

    def initialize(self, start_time, stop_time):
        self.core.initialize(start_time)

    def output_reader(self, names, values, offset):
        core = self.core
        end = offset + len(names)
        if len(names) == 1:
            (name,) = names

            def read():
                values[offset] = getattr(core, name)
        else:
            getter = operator.attrgetter(*names)

            def read():
                values[offset:end] = getter(core)
        return read

    def input_writer(self, names, values, slots):
        core = self.core
        pairs = tuple(zip(names, slots))
        if len(pairs) == 1:
            ((name, slot),) = pairs

            def write():
                setattr(core, name, values[slot])
        else:
            def write():
                for name, slot in pairs:
                    setattr(core, name, values[slot])
        return write

    def step(self, t, h):
        self.core.step(t, h)

    def bind_step(self):
        """The core's bound ``step``, for the master's loop."""
        return self.core.step

    def stage(self, input_names, slots, values, output_names, offset):
        if not input_names or not output_names:
            return super().stage(input_names, slots, values, output_names, offset)
        core, step = self.core, self.core.step
        pairs = tuple(zip(input_names, slots))
        get = operator.attrgetter(*output_names)  # a value for one name, a tuple for more
        end = offset + len(output_names)
        where = offset if len(output_names) == 1 else slice(offset, end)

        def advance(t, h):
            for name, slot in pairs:
                setattr(core, name, values[slot])
            step(t, h)
            values[where] = get(core)
            return 0
        return advance


_extracted = {}


def extract_fmu(path):
    """Unzip an FMU once per process (keyed by path and modification time)."""
    import fmpy

    path = Path(path).resolve()
    key = (str(path), path.stat().st_mtime_ns)
    folder = _extracted.get(key)
    if folder is None or not Path(folder).is_dir():
        folder = fmpy.extract(str(path), unzipdir=tempfile.mkdtemp(prefix=f"eps_{path.stem}_"))
        _extracted[key] = folder
    return folder


def _read_description(name, path):
    """fmpy's model description of ``path``, or a ComponentError naming the file and the problem."""
    import zipfile
    from xml.etree import ElementTree

    from fmpy import read_model_description

    if not path.exists():
        raise ComponentError(f"{name}: FMU file {path} does not exist")
    if path.is_dir():
        raise ComponentError(f"{name}: {path} is a folder; give the .fmu file")
    if not zipfile.is_zipfile(path):
        raise ComponentError(f"{name}: {path} is not an FMU: not a zip archive")
    try:
        with zipfile.ZipFile(path) as archive:
            archive.getinfo("modelDescription.xml")
    except KeyError:
        raise ComponentError(f"{name}: {path} is not an FMU: the archive has no modelDescription.xml") from None
    except Exception as error:
        raise ComponentError(f"{name}: {path} is not a readable zip archive: {error}") from None
    try:
        with zipfile.ZipFile(path) as archive, archive.open("modelDescription.xml") as xml:
            version = next(ElementTree.iterparse(xml, events=("start",)))[1].get("fmiVersion")
    except Exception as error:
        text = " ".join(str(error).split())
        raise ComponentError(f"{name}: {path} has an unreadable modelDescription.xml: {text}") from None
    if version != "2.0":
        raise ComponentError(f"{name}: {path} is an FMI {version or '(no fmiVersion)'} FMU; "
                             "only FMI 2.0 co-simulation FMUs are supported")
    try:
        return read_model_description(str(path), validate=False)
    except Exception as error:
        text = " ".join(str(error).split())
        raise ComponentError(f"{name}: {path} has an unreadable modelDescription.xml: {text}") from None


def fmi2_callbacks(log):
    """FMI 2.0 callback functions whose logger appends ``(status, message)`` to the list ``log``.

    Keep the returned object alive as long as the instance: the FMU holds its pointer.
    FMI 2.0 makes the message a printf format; ctypes cannot read the variable
    arguments, so only the one conversion a message without arguments can hold,
    ``%%``, is applied (eps-cosim's FMUs pass their text that way).
    """
    from fmpy import calloc, free
    from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                           fmi2CallbackLoggerTYPE)

    def logger(env, instance, status, category, message):
        log.append((status, message.decode("utf-8", "replace").replace("%%", "%")))

    callbacks = fmi2CallbackFunctions()
    callbacks.logger = fmi2CallbackLoggerTYPE(logger)
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    return callbacks


class FmuComponent(Component):
    """An FMI 2.0 co-simulation FMU as a component, driven through fmpy."""

    kind = "fmu"

    def __init__(self, name, path):
        from fmpy.fmi2 import FMU2Slave

        self.name = name
        self.path = Path(path)
        description = _read_description(name, self.path)
        if description.fmiVersion != "2.0":
            raise ComponentError(f"{name}: {self.path} is an FMI {description.fmiVersion} FMU; "
                                 "only FMI 2.0 co-simulation FMUs are supported")
        if description.coSimulation is None:
            raise ComponentError(f"{name}: {self.path} has no co-simulation interface "
                                 "(model exchange only); an FMI 2.0 co-simulation FMU is needed")
        self.description = description
        self.model_name = description.modelName
        self.variables = {
            v.name: VariableInfo(v.name, v.causality, v.type, v.unit or "", v.description or "",
                                 v.valueReference)
            for v in description.modelVariables
        }
        self.log = []
        callbacks = fmi2_callbacks(self.log)
        self._callbacks = callbacks  # the FMU keeps the pointer: keep the object alive

        try:
            folder = extract_fmu(self.path)
            self.fmu = FMU2Slave(guid=description.guid, unzipDirectory=folder,
                                 modelIdentifier=description.coSimulation.modelIdentifier,
                                 instanceName=name)
        except Exception as error:
            raise ComponentError(f"{name}: could not load {self.path} (a corrupt archive, or no binary "
                                 f"for this platform?): {error}") from None
        try:
            self.fmu.instantiate(callbacks=callbacks, loggingOn=True)
        except Exception as error:
            raise ComponentError(f"{name}: could not instantiate {self.path}: {error}{self._log_text()}") from None
        self._pending = []
        self._do_step = self.fmu.dll.fmi2DoStep
        self._component = self.fmu.component
        # The calls of every step go through a second handle of the same
        # library, without argtypes, whose per-argument conversion costs more
        # than the call itself: the arguments are ready ctypes objects.  For an
        # eps-cosim FMU (its pythonfmu library beside the entry library) it is a
        # PyDLL handle, so the GIL stays held instead of being released and
        # taken back around each call: the model's Python code needs it at
        # once.  Measured: fmi2GetReal of 4 values 2.3 us through fmpy's
        # function, 0.5 us this way.  Other FMUs keep the GIL released while
        # they run, as they may call back (the logger) from threads of theirs.
        library = Path(self.fmu.dll._name)
        ours = library.with_name(library.stem + ".pythonfmu.so").is_file()
        hot = (ctypes.PyDLL if ours else ctypes.CDLL)(str(library))
        self._hot = {name: getattr(hot, name) for name in ("fmi2GetReal", "fmi2SetReal", "fmi2DoStep")}
        self._handle = ctypes.c_void_p(self._component)
        self._initialized = False
        self._freed = False
        self._fatal = False

    def _log_text(self):
        # One line: pythonfmu's fatal messages contain newlines.
        messages = [" ".join(message.split()) for status, message in self.log if status >= 2]
        return ("; FMU log: " + " | ".join(messages[-3:])) if messages else ""

    def _call(self, what, function, *args):
        try:
            return function(*args)
        except Exception as error:
            if getattr(error, "status", None) == _FATAL:
                self._fatal = True
            raise ComponentError(f"{self.name}: {what} failed ({error}){self._log_text()}") from None

    def set(self, name, value):
        var = self.variables[name]
        setter = {"Real": self.fmu.setReal, "Integer": self.fmu.setInteger,
                  "Boolean": self.fmu.setBoolean, "String": self.fmu.setString}[var.type]
        if var.type == "Real":
            value = float(value)
        elif var.type == "Integer":
            value = int(value)
        elif var.type == "String":
            value = str(value)  # fmpy's setString encodes to UTF-8 itself
        if self._initialized:
            self._call(f"setting {name}", setter, [var.value_reference], [value])
        else:
            self._pending.append((name, setter, var.value_reference, value))

    def initialize(self, start_time, stop_time):
        fmu = self.fmu
        self._call("fmi2SetupExperiment", fmu.setupExperiment, None, start_time, stop_time)
        self._call("fmi2EnterInitializationMode", fmu.enterInitializationMode)
        for name, setter, vr, value in self._pending:
            self._call(f"setting {name} = {value!r}", setter, [vr], [value])
        self._pending = []
        self._call("fmi2ExitInitializationMode", fmu.exitInitializationMode)
        self._initialized = True

    def _references(self, names):
        for name in names:
            if self.variables[name].type != "Real":
                raise ComponentError(f"{self.name}.{name} is {self.variables[name].type}: "
                                     "only Real variables can be connected or recorded")
        n = len(names)
        return (ctypes.c_uint * n)(*[self.variables[name].value_reference for name in names]), n

    def output_reader(self, names, values, offset):
        refs, n = self._references(names)
        buffer = (ctypes.c_double * n)()
        get_real = self._hot["fmi2GetReal"]
        handle, count = self._handle, ctypes.c_size_t(n)
        end = offset + n

        def read():
            status = get_real(handle, refs, count, buffer)
            if status > 1:
                self._fatal = self._fatal or status == _FATAL  # then no more FMI calls
                raise ComponentError(f"{self.name}: fmi2GetReal failed{self._log_text()}")
            values[offset:end] = buffer
        return read

    def input_writer(self, names, values, slots):
        refs, n = self._references(names)
        buffer = (ctypes.c_double * n)()
        set_real = self._hot["fmi2SetReal"]
        handle, count = self._handle, ctypes.c_size_t(n)
        def fail(status):
            self._fatal = self._fatal or status == _FATAL  # then no more FMI calls
            raise ComponentError(f"{self.name}: fmi2SetReal failed{self._log_text()}")

        if n == 1:
            (slot,) = slots

            def write():
                buffer[0] = values[slot]
                status = set_real(handle, refs, count, buffer)
                if status > 1:
                    fail(status)
        else:
            pick = operator.itemgetter(*slots)

            def write():
                buffer[:] = pick(values)
                status = set_real(handle, refs, count, buffer)
                if status > 1:
                    fail(status)
        return write

    def stage(self, input_names, slots, values, output_names, offset):
        if not input_names or not output_names:
            return super().stage(input_names, slots, values, output_names, offset)
        refs_in, n_in = self._references(input_names)
        refs_out, n_out = self._references(output_names)
        buffer_in, buffer_out = (ctypes.c_double * n_in)(), (ctypes.c_double * n_out)()
        count_in, count_out = ctypes.c_size_t(n_in), ctypes.c_size_t(n_out)
        get_real, set_real, do_step = (self._hot[name] for name in ("fmi2GetReal", "fmi2SetReal", "fmi2DoStep"))
        handle, c_double = self._handle, ctypes.c_double
        end = offset + n_out
        pick = operator.itemgetter(*slots)
        single = n_in == 1

        def fail(call, status):
            self._fatal = self._fatal or status == _FATAL  # then no more FMI calls
            raise ComponentError(f"{self.name}: {call} failed{self._log_text()}")

        def advance(t, h):
            if single:
                buffer_in[0] = pick(values)
            else:
                buffer_in[:] = pick(values)
            status = set_real(handle, refs_in, count_in, buffer_in)
            if status > 1:
                fail("fmi2SetReal", status)
            status = do_step(handle, c_double(t), c_double(h), 1)
            if status > 1:
                return status
            status = get_real(handle, refs_out, count_out, buffer_out)
            if status > 1:
                fail("fmi2GetReal", status)
            values[offset:end] = buffer_out
            return 0
        return advance

    def step(self, t, h):
        status = self._do_step(self._component, t, h, 1)
        if status > 1:
            raise ComponentError(self.step_failure(status, t, h))

    def step_failure(self, status, t, h):
        """The message for a failed fmi2DoStep (and, after fmi2Fatal, no more calls)."""
        if status == _FATAL:
            self._fatal = True
        if status in (2, 3) and any(message.startswith("KeyboardInterrupt") for _, message in self.log[-2:]):
            # Ctrl-C landed in the FMU's Python code (eps-cosim FMUs then refuse the step):
            # the run was interrupted, it did not fail.
            raise KeyboardInterrupt
        label = _STATUS[status] if 0 <= status < len(_STATUS) else str(status)
        return f"{self.name}: fmi2DoStep(t={t:.6g}, h={h:.6g}) returned fmi2{label}{self._log_text()}"

    def bind_step(self):
        """A ``step(t, h)`` that returns the FMI status instead of raising, for the master's loop."""
        do_step = self._hot["fmi2DoStep"]
        handle = self._handle
        c_double = ctypes.c_double

        def step(t, h):
            return do_step(handle, c_double(t), c_double(h), 1)
        return step

    def terminate(self):
        if self._freed:
            return
        self._freed = True
        if self._fatal:
            # FMI 2.0 allows no call after fmi2Fatal; pythonfmu has already
            # destroyed the Python side, and fmi2FreeInstance would free it twice.
            return
        try:
            if self._initialized:
                self.fmu.terminate()
        except Exception:
            pass
        try:
            # Free the instance but keep the library loaded: other instances of
            # the same FMU may still use it.
            self.fmu.fmi2FreeInstance(self._component)
        except Exception:
            pass



class SignalComponent(Component):
    """A source of signals given as functions of time, e.g. a test rig's excitation.

    Parameters
    ----------
    name : str
    signals : dict
        ``{output name: function of t}``.  Like the other components, the
        value is evaluated at ``t`` in ``step(t, h)`` and holds over the step.
    """

    kind = "signal"

    def __init__(self, name, signals):
        self.name = name
        self.signals = dict(signals)
        self.values = {key: 0.0 for key in self.signals}
        self.variables = {key: VariableInfo(key, "output", "Real", description="signal source")
                          for key in self.signals}

    def set(self, name, value):
        raise KeyError(f"{self.name} has no parameters; it has the outputs {', '.join(self.signals)}")

    def initialize(self, start_time, stop_time):
        for key, function in self.signals.items():
            self.values[key] = float(function(start_time))

    def output_reader(self, names, values, offset):
        current = self.values
        pairs = tuple((offset + i, name) for i, name in enumerate(names))

        def read():
            for slot, name in pairs:
                values[slot] = current[name]
        return read

    def input_writer(self, names, values, slots):
        raise KeyError(f"{self.name} has no inputs")

    def step(self, t, h):
        current = self.values
        for key, function in self.signals.items():
            current[key] = function(t)

    def bind_step(self):
        return self.step
